"""MILO against BC on the pendulum test bed (chapter "The practical algorithm"), the ensemble's
calibration, and the pendulum ensemble's row of the penalty study (chapter "Neural MILO")."""
from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from ..engine.bc import BCConfig, behaviour_cloning
from ..checks import one_of
from ..io import config_from_dict
from ..models.coverage import gaussian_l1
from ..engine.milo import Milo, MiloConfig
from ..models.ensemble import DynamicsEnsemble, EnsembleFitConfig, fit_ensemble
from ..engine.npg import NPGConfig, PGConfig, ValueFunction
from ..engine.penalties import loop_penalty_terms, max_pairwise_discrepancy
from ..envs.pendulum import Pendulum, PendulumFeatures, cost_input, uniform_box
from ..data.pendulum import evaluate_policy, load_policies, make_datasets, new_policy
from ..parallel import check_runs, in_arm, per_seed
from ..presets import get_preset
from .. import stats

POLICY_DIR = Path(__file__).resolve().parents[2] / "data" / "pendulum"   # the repository's data/


def pendulum_loop(**changes) -> MiloConfig:
    """The pendulum chapters' MILO loop (KNR, GP and ensemble alike): every setting but the three a
    run sets itself, ``horizon`` (the simulator's), ``seed`` and ``use_penalty``."""
    return MiloConfig(**{**dict(iterations=60, rollouts_per_iter=100, lambda_penalty=0.5, progress=False,
                                npg=NPGConfig(max_kl=0.02, bc_coef=0.1),
                                pg=PGConfig(gamma=0.99, gae_lambda=0.95, value_epochs=5, value_lr=1e-3, value_batch=256)),
                         **changes})


def pendulum_fit(**changes) -> EnsembleFitConfig:
    """The pendulum ensemble's fit; ``split_seed`` is set per seed."""
    return EnsembleFitConfig(**{**dict(epochs=30, lr=1e-3, patience=5), **changes})


@dataclass
class PendulumAgent:
    """The pendulum chapters' policy, critic and BC (KNR, GP and ensemble alike)."""

    log_std_init: float = -0.5
    """Initial log-std of MILO's policy (BC's starts at 0 and learns its own)."""
    value_hidden: tuple = (64, 64)
    """Hidden layers of the critic (on :class:`~milo_lite.envs.pendulum.PendulumFeatures`)."""
    bc_epochs: int = 300
    """Epochs of BC on the expert pairs (on offline + expert: as many gradient steps)."""


def eval_iterations(cfg) -> list:
    """The iterations at which a pendulum run evaluates its policy in the simulator: every
    ``cfg.eval_every`` and the last."""
    n = cfg.milo.iterations
    return [i for i in range(1, n + 1) if i % cfg.eval_every == 0 or i == n]


@dataclass
class PendulumMiloConfig:
    """Sizes of the pendulum experiment."""

    seeds: list = field(default_factory=lambda: [0, 1, 2])
    """Seeds (data draw, ensemble, policy, rollouts)."""
    n_offline: int = 20_000
    """Offline transitions from the ~50% behaviour policy."""
    n_expert: int = 200
    """Expert (s, a) pairs (two trajectories' worth), subsampled from a pool of 100 expert trajectories."""
    ensemble_members: int = 4
    ensemble_hidden: tuple = (128, 128)
    fit: EnsembleFitConfig = field(default_factory=pendulum_fit)
    """The ensemble's fit (:func:`pendulum_fit`; its ``split_seed`` is each seed's)."""
    milo: MiloConfig = field(default_factory=pendulum_loop)
    """The MILO loop: iterations, rollouts, lambda, NPG and critic (:func:`pendulum_loop`; its
    ``horizon``, ``seed`` and ``use_penalty`` are each run's, and offline RL drops the expert terms)."""
    agent: PendulumAgent = field(default_factory=PendulumAgent)
    """The policy's initial spread, the critic's layers and BC's epochs."""
    eval_every: int = 5
    """True-environment evaluation (reporting only) every this many iterations."""
    eval_episodes: int = 30


LOOP_FIELDS = ("iterations", "rollouts_per_iter", "lambda_penalty")
"""The loop's settings the pendulum and kernel configs held themselves before they held a MiloConfig
(the rest were the runner's literals, now :func:`pendulum_loop`'s defaults)."""


def stored_config(data: dict, cls=PendulumMiloConfig):
    """The config (``cls``: PendulumMiloConfig or KernelConfig) a result file's ``config`` holds: the
    nested form, or the flat one of the files written before the configs held their loop and fit
    (their ``iterations``, ``rollouts_per_iter``, ``lambda_penalty`` then are the loop's and
    ``ensemble_epochs`` the fit's; a key such a file lacks takes ``cls``'s default)."""
    data, base = dict(data), cls()
    if "milo" not in data:
        data["milo"] = asdict(replace(base.milo, **{k: data.pop(k) for k in LOOP_FIELDS if k in data}))
    if hasattr(base, "fit") and "fit" not in data:
        legacy = {"epochs": data.pop("ensemble_epochs")} if "ensemble_epochs" in data else {}
        data["fit"] = asdict(replace(base.fit, **legacy))
    return config_from_dict(cls, data, cls.__name__)


def config_for_preset(preset: str | None = None) -> PendulumMiloConfig:
    p = get_preset(preset)
    if p == "smoke":
        # sized for about two minutes on two cores (AMD EPYC, AVX2); the cpu and paper presets
        # build on the dataclass defaults (60 iterations of 100 rollouts)
        return PendulumMiloConfig(milo=pendulum_loop(iterations=40, rollouts_per_iter=50))
    if p == "cpu":
        return PendulumMiloConfig(seeds=[0, 1, 2, 3, 4], n_offline=100_000, fit=pendulum_fit(epochs=100),
                                  milo=pendulum_loop(iterations=150), ensemble_hidden=(256, 256))
    return PendulumMiloConfig(seeds=list(range(5)), n_offline=1_000_000, ensemble_hidden=(1024, 1024),
                              fit=pendulum_fit(epochs=300), milo=pendulum_loop(iterations=300, rollouts_per_iter=400))


@dataclass
class PendulumData:
    """One seed's pendulum data, what the KNR, GP and ensemble chapters read
    (:func:`kernel.make_data`, and :func:`prepare` with the fitted ensemble)."""

    env: Pendulum
    """The simulator, whose exact mean dynamics are the chapters' truth."""
    offline: dict
    """The offline transitions from the behaviour policy: tensors ``s``, ``a``, ``s_next`` (N, .)."""
    expert: dict
    """The n_e expert pairs the cost and BC read (:func:`draw_expert_pairs` from ``pool``)."""
    pool: dict
    """The whole expert pool (100 trajectories): where the models' errors on expert states are measured."""
    policies: dict
    """The committed policies by name (``expert``, ``behaviour_50``, ...)."""
    returns: dict
    """Mean returns of the ``expert`` and the ``behaviour`` policy, from the collected episodes."""
    ensemble: DynamicsEnsemble | None = None
    """The dynamics ensemble fitted on ``offline`` (:func:`prepare`); None from :func:`kernel.make_data`."""


def draw_expert_pairs(pool: dict, n: int, seed: int) -> dict:
    """``n`` expert transitions drawn uniformly with replacement from ``pool`` (tensors), from a
    stream of their own (``10_000 + seed``, not the policy initialisation's)."""
    g = torch.Generator().manual_seed(10_000 + seed)
    idx = torch.randint(len(pool["s"]), (n,), generator=g)
    return {k: v[idx] for k, v in pool.items()}


def pendulum_data(env: Pendulum, policies: dict, behaviour, n_offline: int, n_expert: int, seed: int) -> PendulumData:
    """``n_offline`` transitions of ``behaviour``, the expert pool and ``n_expert`` pairs drawn from
    it (:func:`draw_expert_pairs`), as torch tensors."""
    d = make_datasets(env, policies["expert"], behaviour, n_offline, seed=seed)
    off = {k: torch.as_tensor(v) for k, v in d["offline"].items()}
    pool = {k: torch.as_tensor(v) for k, v in d["expert"].items()}
    return PendulumData(env=env, offline=off, expert=draw_expert_pairs(pool, n_expert, seed), pool=pool,
                        policies=policies, returns=d["returns"])


def prepare(cfg: PendulumMiloConfig, seed: int, policy_dir=POLICY_DIR) -> PendulumData:
    """Data and a fitted ensemble for one seed (strictly from the committed policies)."""
    pols = load_policies(policy_dir)
    data = pendulum_data(Pendulum(), pols, pols["behaviour_50"], cfg.n_offline, cfg.n_expert, seed)
    ens = DynamicsEnsemble(2, 1, cfg.ensemble_members, cfg.ensemble_hidden,
                           member_seeds=[100 * seed + k for k in range(cfg.ensemble_members)])
    off = data.offline
    fit_ensemble(ens, off["s"], off["a"], off["s_next"], replace(cfg.fit, split_seed=seed))
    return replace(data, ensemble=ens)


def run_bc(prep: PendulumData, cfg, seed: int, data: str = "expert") -> float:
    """The true return of BC (NLL) on ``prep``'s expert pairs, or on offline + expert with as many
    gradient steps; ``cfg`` (a PendulumMiloConfig or KernelConfig) gives the epochs."""
    s, a = prep.expert["s"], prep.expert["a"]
    epochs = cfg.agent.bc_epochs
    if data == "offline_expert":
        s, a = torch.cat([s, prep.offline["s"]]), torch.cat([a, prep.offline["a"]])
        epochs = max(1, epochs * len(prep.expert["s"]) // len(s))     # same number of gradient steps
    pol = new_policy(torch.Generator().manual_seed(seed))
    behaviour_cloning(pol, s, a, BCConfig(loss="nll", epochs=epochs), torch.Generator().manual_seed(seed))
    return evaluate_policy(prep.env, pol)["mean"]


def run_milo(prep: PendulumData, cfg: PendulumMiloConfig, seed: int, use_penalty: bool = True, out_dir=None,
             model=None, return_policy: bool = False, known_cost_fn=None):
    """MILO on ``prep``'s data with ``model`` (default: its ensemble; a KNR or GP model works alike);
    with ``known_cost_fn`` offline RL in the same loop (that cost in place of the discriminator's, and
    no expert data: no BC term, no rollouts started from expert states).

    Returns the history (and the final policy with ``return_policy``)."""
    env = prep.env
    pol = new_policy(torch.Generator().manual_seed(seed), log_std_init=cfg.agent.log_std_init)
    val = ValueFunction(2, hidden=cfg.agent.value_hidden, features=PendulumFeatures(),
                        generator=torch.Generator().manual_seed(seed + 1))
    def evaluate(policy, iteration):   # reporting only: the loop never reads it
        if iteration % cfg.eval_every and iteration != cfg.milo.iterations:
            return {"true_return": float("nan")}
        return {"true_return": evaluate_policy(env, policy, n=cfg.eval_episodes)["mean"]}

    # offline RL learns from the offline data alone: no BC term on expert pairs, no starts from them
    rl = dict(expert_start_fraction=0.0, npg=replace(cfg.milo.npg, bc_coef=0.0)) if known_cost_fn is not None else {}
    mcfg = replace(cfg.milo, horizon=env.horizon, use_penalty=use_penalty, seed=seed, **rl)
    m = Milo(prep.ensemble if model is None else model, prep.offline, prep.expert, pol, val, mcfg, eval_fn=evaluate, out_dir=out_dir,
             cost_input_fn=cost_input, known_cost_fn=known_cost_fn)
    h = m.run()
    return (h, pol) if return_policy else h


ARMS = ("milo", "milo_no_penalty")


def prepare_all(cfg: PendulumMiloConfig, workers: int | None = 1) -> list:
    """:func:`prepare` for every seed of ``cfg`` (in ``workers`` processes, one torch thread each)."""
    return per_seed(prepare, cfg, workers, "data and ensembles")


def _seed_runs(cfg: PendulumMiloConfig, seed: int, arm: str | None = None, prep: PendulumData | None = None) -> dict:
    """One seed: BC on the expert pairs and on offline + expert, MILO's true-return curve with and
    without the penalty, and the expert's and behaviour policy's returns.

    ``arm`` 'milo' (with BC and the reference returns) or 'milo_no_penalty' runs one half; both
    prepare the same data and ensemble, so the halves together equal the whole.  ``prep``: this
    seed's :func:`prepare`, made once for both halves (None: made here)."""
    one_of(arm, "arm", ARMS, none_ok=True)
    prep = prepare(cfg, seed) if prep is None else prep
    r = {}
    if in_arm(arm, "milo"):
        r = {"bc_expert": run_bc(prep, cfg, seed, "expert"),
             "bc_offline_expert": run_bc(prep, cfg, seed, "offline_expert")}
    for key, pen in (("milo", True), ("milo_no_penalty", False)):
        if in_arm(arm, key):
            r[key] = [h["true_return"] for h in run_milo(prep, cfg, seed, pen)]
    if in_arm(arm, "milo"):
        r["expert"] = evaluate_policy(prep.env, prep.policies["expert"])["mean"]
        r["behaviour"] = evaluate_policy(prep.env, prep.policies["behaviour_50"], deterministic=False)["mean"]
    return r


def seed_runs(cfg: PendulumMiloConfig, arms=ARMS, workers: int | None = 1, preps: list | None = None,
              seeds=None) -> list:
    """:func:`_seed_runs` of ``arms`` for ``seeds`` of ``cfg`` (None: every seed), in ``workers``
    processes (one job per seed and arm, one torch thread each, the same numbers as a one-thread
    serial loop; 1: a loop in this process), with a progress bar; ``preps`` (:func:`prepare_all`, one
    per seed of ``cfg``) saves each job its own fit.  Halves run apart and joined with
    :func:`parallel.join_arms` equal the whole, and so do groups of seeds concatenated in order."""
    return per_seed(_seed_runs, cfg, workers, "MILO runs", arms=tuple(arms), shared=preps, seeds=seeds)


def run_all(cfg: PendulumMiloConfig, workers: int = 1, preps: list | None = None, runs: list | None = None) -> dict:
    """BC, MILO's curves with and without the penalty and the reference returns over the seeds:
    :func:`seed_runs` of both arms, or ``runs`` made so beforehand."""
    runs = seed_runs(cfg, ARMS, workers, preps) if runs is None else check_runs(runs, cfg, ARMS)
    keys = ("bc_expert", "bc_offline_expert", "milo", "milo_no_penalty", "expert", "behaviour")
    out = {k: [r[k] for r in runs] for k in keys}
    out["iterations"] = list(range(1, cfg.milo.iterations + 1))
    for k in ("milo", "milo_no_penalty"):
        out[k] = np.array(out[k])
    return out


REGIONS = ("offline data", "expert pairs", "uniform over the box")


def ensemble_calibration(prep: PendulumData, n_points: int = 2000, seed: int = 0) -> dict:
    """Is the ensemble's disagreement a calibrated sigma?  Checked as the KNR's and GP's are, against
    the pendulum's exact mean dynamics, per region of (s, a): offline pairs, the expert pairs, and
    uniform draws over the box.  Per point: the model's error ||mean_i g_i(s, a) - E[s' | s, a]||_2,
    the disagreement D = max_{i<j} ||g_i - g_j||_2 and ||P_hat - P||_1 for the model's mean.  Per
    region: the share of points whose error exceeds D, the factor c that D needs to cover 95% of
    the errors (c * D >= error), the Spearman rank correlation of D with the error, medians; and the
    points themselves (s, a)."""
    from scipy.stats import spearmanr   # here, not at the top: scipy.stats adds seconds to every worker's start

    env, ens = prep.env, prep.ensemble
    g = torch.Generator().manual_seed(seed)
    off = torch.randperm(len(prep.offline["s"]), generator=g)[:n_points]
    box_s, box_a = uniform_box(n_points, g, env.cfg.max_torque)
    points = {REGIONS[0]: (prep.offline["s"][off], prep.offline["a"][off]),
              REGIONS[1]: (prep.expert["s"], prep.expert["a"]),
              REGIONS[2]: (box_s, box_a)}
    out = {}
    for name, (s, a) in points.items():
        s, a = s.float(), a.float()
        pred = ens.predict(s, a)
        mean, true = pred.mean(0), env.mean_next(s, a)
        err = (mean - true).norm(dim=-1).double()
        d = max_pairwise_discrepancy(pred).double()
        ratio = err / d.clamp(min=1e-12)
        out[name] = {"n": len(s), "violation_rate": float((err > d).double().mean()),
                     "c95": float(torch.quantile(ratio, 0.95)), "spearman": float(spearmanr(d, err)[0]),
                     "median_error": float(err.median()), "median_disagreement": float(d.median()),
                     "median_l1": float(gaussian_l1(mean, true, env.cfg.noise_std).median()),
                     "error": err.numpy(), "disagreement": d.numpy(), "s": s.numpy(), "a": a.numpy()}
    return out


def calibration_seed(cfg: PendulumMiloConfig, seed: int) -> dict:
    """:func:`ensemble_calibration` of one seed's data and ensemble."""
    return ensemble_calibration(prepare(cfg, seed), seed=seed)


def calibration_all(cfg: PendulumMiloConfig, workers: int | None = 1, preps: list | None = None) -> list:
    """:func:`calibration_seed` for every seed of ``cfg`` (in ``workers`` processes), or of the
    seeds' ``preps`` (:func:`prepare_all`) here."""
    if preps is not None:
        return [ensemble_calibration(p, seed=seed) for seed, p in zip(cfg.seeds, preps, strict=True)]
    return per_seed(calibration_seed, cfg, workers, "calibration seeds")


# the penalty in practice: the ensemble's row ------------------------------------------------
def _penalty_seed(cfg: PendulumMiloConfig, seed: int) -> dict:
    """One seed of the penalty study's ensemble row: this chapter's MILO run (its data, ensemble and
    loop: the run of its comparison), its final true return and curve, and its penalty against its
    MMD over the last iterations (:func:`loop_penalty_terms`); the expert's and behaviour policy's
    returns beside them."""
    prep = prepare(cfg, seed)
    h = run_milo(prep, cfg, seed, True)
    return {"ensemble": {"final": h[-1]["true_return"], "curve": [x["true_return"] for x in h],
                         **loop_penalty_terms(h, cfg.milo.lambda_penalty)},
            "ensemble_references": {
                "expert": evaluate_policy(prep.env, prep.policies["expert"])["mean"],
                "behaviour": evaluate_policy(prep.env, prep.policies["behaviour_50"], deterministic=False)["mean"]}}


def penalty_runs(cfg: PendulumMiloConfig, seeds, workers: int | None = 1) -> list:
    """:func:`_penalty_seed` for each of ``seeds``, one job per seed (in ``workers`` processes)."""
    return per_seed(_penalty_seed, replace(cfg, seeds=list(seeds)), workers, "penalty runs")


def penalty_summary(cfg: PendulumMiloConfig, runs: list) -> dict:
    """Mean and sample std over seeds of the final return, b, mmd and share (the schema of
    :func:`milo_lite.experiments.kernel.penalty_summary`, arm ``ensemble``)."""
    r = [x["ensemble"] for x in runs]
    res = {"ensemble": stats.mean_std([x["final"] for x in r], values=True)}
    for k in ("b", "mmd", "share"):
        res["ensemble"][k] = stats.mean_std([x[k] for x in r], values=True)
    res["ensemble"]["lambda"] = r[0]["lambda"]
    res["ensemble"]["curves"] = [x["curve"] for x in r]
    res["references"] = {"ensemble": {k: stats.mean_std([x["ensemble_references"][k] for x in runs], values=True)
                                      for k in ("expert", "behaviour")}}
    res["eval_iterations"] = eval_iterations(cfg)
    res["terms"] = ("over the last 10 iterations: b the mean penalty of the rollouts, mmd the MMD to the expert "
                    "pairs, share = lambda b / ((1 - lambda) mmd + lambda b), the penalty's part of the objective")
    res["score"] = "true return of the last iterate (higher is better)"
    return res
