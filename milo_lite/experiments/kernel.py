"""MILO with KNR and GP models on the pendulum test beds (chapters "KNR" and "Gaussian processes").

MILO here is the engine's loop (:class:`milo_lite.engine.milo.Milo`) with a calibrated model
in place of the ensemble: its sigma is the penalty, its P_hat the simulator.

The KNR experiment uses offline data from a behaviour policy whose actuator is limited
to |a| <= 1 (``torque_limit``), while the expert uses up to the full torque 2: the
expert's (s, a) with |a| > 1 have zero offline density, so d^{pi_e}/rho is infinite,
but phi = (theta, theta_dot, sin theta, u) spans the same space on both sides, so the
relative condition number is finite.
"""
from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import torch
from ..models.coverage import calibration_violations, relative_condition_number, second_moment
from ..checks import one_of
from ..engine.milo import MiloConfig
from ..io import read_json
from ..models.gp import (GPModel, Kernel, RFFGP, bayes_beta, effective_dimension, fit_hyperparameters, nystrom_eigenvalues)
from ..models.knr import KNRModel
from ..envs.pendulum import TASKS, Pendulum, uniform_box
from ..data.pendulum import load_policies
from .pendulum import PendulumAgent, PendulumData, eval_iterations, pendulum_data, pendulum_loop, run_bc, run_milo
from .pendulum import stored_config as pendulum_stored_config
from ..parallel import check_runs, in_arm, per_seed
from ..presets import get_preset
from .. import stats
from ..engine.penalties import loop_penalty_terms
from ..engine.rollouts import CalibratedModelEnv, rollout

DATA = Path(__file__).resolve().parents[2] / "data"   # the repository's data/


@dataclass
class KernelConfig:
    """Sizes of the kernel chapters' experiments."""

    seeds: list = field(default_factory=lambda: [0, 1, 2, 3, 4])
    """Seeds of the main comparisons (data draw, policy, rollouts)."""
    n_offline: int = 2000
    """Offline transitions for the KNR (20 behaviour episodes)."""
    n_expert: int = 200
    """Expert (s, a) pairs, subsampled from a pool of 100 expert trajectories."""
    behaviour: str = "behaviour_50"
    """Behaviour policy of the offline data ('behaviour_50' or 'random')."""
    behaviour_noise: float = 1.0
    """Scale of the behaviour's action noise (1: its own Gaussian)."""
    torque_limit: float = 1.0
    """The behaviour's actuator limit |a| <= this (the expert's is 2)."""
    ridge: float = 1e-3
    """KNR ridge lambda."""
    delta: float = 0.1
    """Failure probability of the calibration (Assumption "calibration")."""
    knr_beta: str = "theory"
    """'theory' (Example 2's beta_n, with ||W*||_2 known), 'bayes' (the posterior radius at one
    point) or 'union' (at ``union_points`` points at once)."""
    union_points: int = 20_000
    """Size of the finite set on which the 'union' radius holds at once (the check uses ~13,000)."""
    milo: MiloConfig = field(default_factory=lambda: pendulum_loop(iterations=40))
    """The MILO loop, the pendulum chapters' (:func:`~milo_lite.experiments.pendulum.pendulum_loop`;
    its ``horizon``, ``seed`` and ``use_penalty`` are each run's, and offline RL drops the expert terms)."""
    agent: PendulumAgent = field(default_factory=PendulumAgent)
    """The policy's initial spread, the critic's layers and BC's epochs (the pendulum chapters')."""
    eval_every: int = 10
    """True-environment evaluation (reporting only) every this many iterations."""
    eval_episodes: int = 30
    gp_n_offline: int = 1000
    """Offline transitions for the exact GP (and the KNR it is compared with)."""
    gp_hyper_points: int = 300
    """Points used to fit the GP's lengthscales by marginal likelihood."""
    gp_kernel: str = "matern52"
    """The GP's kernel: 'matern52' (default: its posterior is calibrated here), 'matern32' or 'rbf'."""
    gp_features: int = 1000
    """Random features of the scalable GP."""
    n_o_grid: list = field(default_factory=lambda: [250, 500, 1000, 2000, 4000, 8000, 16000])
    """n_o values of Err_o, information gain and d*."""
    calibration_draws: int = 20
    """Independent datasets of the calibration check."""
    n_e_grid: list = field(default_factory=lambda: [50, 200, 1000])
    """Expert sizes of the sweep."""
    behaviour_grid: list = field(default_factory=lambda: ["random", "behaviour_50"])
    sweep_seeds: list = field(default_factory=lambda: [0, 1])
    """Seeds of the n_e and behaviour sweeps."""


def config_for_preset(preset: str | None = None) -> KernelConfig:
    p = get_preset(preset)
    if p == "smoke":
        # sized for about a minute per experiment cell on two cores (AMD EPYC, AVX2); the dataclass
        # defaults, which the cpu preset builds on, run 40 iterations of 100 rollouts on five seeds
        return KernelConfig(seeds=[0, 1, 2, 3], milo=pendulum_loop(iterations=30, rollouts_per_iter=50))
    if p == "cpu":
        return KernelConfig(milo=pendulum_loop(iterations=80), sweep_seeds=[0, 1, 2, 3, 4], calibration_draws=100,
                            n_e_grid=[25, 100, 400, 1000], behaviour_grid=["random", "behaviour_50"])
    return KernelConfig(seeds=list(range(10)), milo=pendulum_loop(iterations=150), sweep_seeds=list(range(10)),
                        calibration_draws=200, n_e_grid=[25, 50, 100, 200, 500, 1000], gp_n_offline=2000)


def stored_config(data: dict) -> KernelConfig:
    """The KernelConfig a result file's ``config`` holds, nested or flat (:func:`pendulum.stored_config`)."""
    return pendulum_stored_config(data, KernelConfig)


# data ------------------------------------------------------------------------------
class LimitedPolicy:
    """A behaviour policy with a weaker actuator (|a| <= limit) and scaled action noise."""

    def __init__(self, policy, limit: float, noise: float = 1.0):
        self.policy, self.limit, self.noise = policy, limit, noise

    def mean(self, s):
        return self.policy.mean(s).clamp(-self.limit, self.limit)

    def act(self, s, deterministic: bool = False, generator=None):
        mu = self.policy.mean(s)
        if deterministic or self.noise == 0:
            return mu.clamp(-self.limit, self.limit)
        eps = torch.randn(mu.shape, generator=generator)
        return (mu + self.noise * self.policy.std_log().exp() * eps).clamp(-self.limit, self.limit)


def task_env(task: str) -> Pendulum:
    if task not in TASKS:
        raise ValueError(f"unknown task {task!r}; expected one of {sorted(TASKS)}")
    return Pendulum(TASKS[task])


def make_data(task: str, cfg: KernelConfig, seed: int, n_offline: int | None = None, behaviour: str | None = None,
              n_expert: int | None = None, noise: float | None = None) -> PendulumData:
    """Offline data (limited behaviour), the expert pool and an n_e subsample, as torch tensors."""
    env = task_env(task)
    pols = load_policies(DATA / task)
    beh = LimitedPolicy(pols[behaviour or cfg.behaviour], cfg.torque_limit,
                        cfg.behaviour_noise if noise is None else noise)
    return pendulum_data(env, pols, beh, n_offline or cfg.n_offline, n_expert or cfg.n_expert, seed)


def w_star_norm(env: Pendulum) -> float:
    return float(torch.linalg.matrix_norm(env.W_star, 2))


def fit_knr(env: Pendulum, off: dict, cfg: KernelConfig, beta: str | None = None) -> KNRModel:
    kind = beta or cfg.knr_beta
    if kind not in ("theory", "bayes", "union"):
        raise ValueError(f"KNR beta must be 'theory', 'bayes' or 'union', got {kind!r}")
    # the ridge posterior of W under a N(0, zeta^2 / lambda) prior: (W_hat - W) phi ~ N(0, zeta^2 ||phi||^2 I)
    b = None if kind == "theory" else env.cfg.noise_std * bayes_beta(
        env.obs_dim, cfg.delta, cfg.union_points if kind == "union" else 1)
    return KNRModel(env.features, env.obs_dim, env.act_dim, env.feature_dim, env.cfg.noise_std, lam=cfg.ridge,
                    beta=b, w_norm=w_star_norm(env), delta=cfg.delta).fit(off["s"], off["a"], off["s_next"])


def gp_input(env: Pendulum):
    """x = (cos theta, sin theta, theta_dot, u): the GP's view of (s, a)."""
    def f(s, a):
        u = a[..., :1].clamp(-env.cfg.max_torque, env.cfg.max_torque)
        return torch.cat([torch.cos(s[..., :1]), torch.sin(s[..., :1]), s[..., 1:], u], dim=-1)
    return f


def fit_gp(env: Pendulum, off: dict, cfg: KernelConfig, seed: int, beta: float | None = None,
           kernel: Kernel | None = None) -> GPModel:
    """Exact GP on the first ``gp_n_offline`` transitions; lengthscales by marginal likelihood."""
    f = gp_input(env)
    n = min(cfg.gp_n_offline, len(off["s"]))
    s, a, s2 = off["s"][:n], off["a"][:n], off["s_next"][:n]
    if kernel is None:
        g = torch.Generator().manual_seed(seed)
        idx = torch.randperm(n, generator=g)[: cfg.gp_hyper_points]
        kernel = fit_hyperparameters(Kernel(torch.ones(4), 1.0, cfg.gp_kernel), f(s[idx], a[idx]), s2[idx] - s[idx],
                                     env.cfg.noise_std)
    b = bayes_beta(env.obs_dim, cfg.delta, cfg.union_points) if beta is None else beta
    return GPModel(kernel, f, env.obs_dim, env.act_dim, env.cfg.noise_std, beta=b, delta=cfg.delta).fit(s, a, s2)


def mean_std(x) -> dict:
    """Mean and sample standard deviation (ddof = 1, the book's one convention) over seeds."""
    return stats.mean_std(x, values=True)


def read_results(path) -> dict:
    """A results file of data_scripts/kernel_experiments.py, every {mean, std, values} entry's std
    recomputed from its per-seed values as the sample std (ddof = 1): files written before the
    convention was fixed store the population std (ddof = 0)."""
    def fix(x):
        if isinstance(x, dict):
            if {"mean", "std", "values"} <= x.keys() and isinstance(x["values"], list):
                return {**x, **mean_std(x["values"])}
            return {k: fix(v) for k, v in x.items()}
        if isinstance(x, list):
            return [fix(v) for v in x]
        return x
    return fix(read_json(path))


def _milo_return(prep, cfg, seed, model, use_penalty=True) -> dict:
    """MILO's last true return, its curve, the mean penalty over the run, the final policy's
    return inside the model, and the share of its (true-rollout) actions beyond ``torque_limit``."""
    h, pol = run_milo(prep, cfg, seed, use_penalty, model=model, return_policy=True)
    curve = [r["true_return"] for r in h]
    env = prep.env
    with torch.no_grad():
        g = torch.Generator().manual_seed(12345)
        b = rollout(env, lambda s: pol.act(s, True, g), env.reset(cfg.eval_episodes, g), g)
    return {"final": curve[-1], "curve": curve, "mean_penalty": float(np.mean([r["mean_penalty"] for r in h])),
            "model_return": model_return(env, model, pol, cfg.eval_episodes),
            "share_beyond_limit": float((b.a.abs() > cfg.torque_limit + 1e-6).double().mean())}


def _seed_arms(d: PendulumData, cfg: KernelConfig, seed: int, arm: str | None, diagnostics, loops: dict) -> dict:
    """One seed's share of a comparison whose first arm in ``loops`` (name: (model, use_penalty)) also
    carries ``diagnostics()``, BC and the reference returns: ``arm`` None runs every arm."""
    lead = next(iter(loops))
    r = {**diagnostics(), "bc": run_bc(d, cfg, seed)} if in_arm(arm, lead) else {}
    for key, (model, use_penalty) in loops.items():
        if in_arm(arm, key):
            r[key] = _milo_return(d, cfg, seed, model, use_penalty)
    if in_arm(arm, lead):
        r["expert"], r["behaviour"] = d.returns["expert"], d.returns["behaviour"]
    return r


@torch.no_grad()
def model_return(env: Pendulum, model, policy, n: int, seed: int = 12345) -> float:
    """The policy's return inside the model, from the start states :func:`evaluate_policy` uses.

    Beside the true return it tells model exploitation (a model return far above the true
    one) from a policy that is simply worse in both.
    """
    g = torch.Generator().manual_seed(seed)
    s0 = env.reset(n, g)
    mdl = CalibratedModelEnv(model, lambda s, a: torch.zeros(len(s)), env.horizon)
    b = rollout(mdl, lambda s: policy.act(s, True, g), s0, g)
    return float(env.reward(b.s, b.a).sum(1).mean())


def evaluation_points(d: dict, n_random: int = 2000, seed: int = 0) -> tuple:
    """(s, a) where calibration is checked: offline, expert pool, and uniform over the box."""
    rs, ra = uniform_box(n_random, torch.Generator().manual_seed(seed))
    s = torch.cat([d.offline["s"], d.pool["s"], rs])
    a = torch.cat([d.offline["a"], d.pool["a"], ra])
    return s, a


def calibration(task: str, cfg: KernelConfig, make_model, n_offline: int, draws: int) -> dict:
    """Share of independent datasets on which ||P_hat - P||_1 > min(sigma, 2) somewhere."""
    any_viol, point_rate, saturated = [], [], []
    for k in range(draws):
        d = make_data(task, cfg, 1000 + k, n_offline=n_offline)
        m = make_model(d, k)
        s, a = evaluation_points(d, seed=k)
        sig = m.sigma(s, a)
        v = calibration_violations(m.predict_mean(s, a), d.env.mean_next(s, a), sig, d.env.cfg.noise_std)
        any_viol.append(bool(v.any()))
        point_rate.append(float(v.double().mean()))
        saturated.append(float((sig >= 2).double().mean()))
    return {"violation_rate": float(np.mean(any_viol)), "draws": draws, "pointwise_rate": float(np.mean(point_rate)),
            "share_sigma_saturated": float(np.mean(saturated))}


# the KNR chapter -------------------------------------------------------------------------
KNR_ARMS = ("milo", "milo_no_penalty")


def _knr_seed(cfg: KernelConfig, seed: int, arm: str | None = None) -> dict:
    """One seed of the KNR comparison: data, the fitted KNR, BC and MILO with and without b.

    ``arm`` 'milo' (with the data's statistics and BC) or 'milo_no_penalty' runs one half; each half
    draws the same data and fits the same KNR, so the two halves together equal the whole."""
    one_of(arm, "arm", KNR_ARMS, none_ok=True)
    d = make_data("pendulum", cfg, seed)
    m = fit_knr(d.env, d.offline, cfg)

    def diagnostics():
        c = relative_condition_number(second_moment(d.env.features(d.pool["s"], d.pool["a"])),
                                      second_moment(d.env.features(d.offline["s"], d.offline["a"])))
        return {"beta": m.beta, "rcn": c.value,
                "share_beyond": float((d.pool["a"].abs() > cfg.torque_limit + 1e-6).double().mean())}
    return _seed_arms(d, cfg, seed, arm, diagnostics, {"milo": (m, True), "milo_no_penalty": (m, False)})


def knr_runs(cfg: KernelConfig, arms=KNR_ARMS, workers: int | None = 1) -> list:
    """The KNR comparison's per-seed runs of ``arms`` (one job per seed and arm, in ``workers``
    processes). Halves run apart and joined with :func:`parallel.join_arms` equal the whole."""
    return per_seed(_knr_seed, cfg, workers, "KNR runs", arms=tuple(arms))


def gather(runs: list, values: tuple, arms: tuple, arm_fields: tuple) -> dict:
    """Per-seed lists from per-seed runs: ``values[k]: [r[k] for r in runs]``, each arm's final score
    ``arm: [r[arm]["final"] ...]``, and ``field: {arm: [r[arm][field] ...]}`` ('curve' filed as 'curves')."""
    out = {k: [r[k] for r in runs] for k in values}
    out |= {arm: [r[arm]["final"] for r in runs] for arm in arms}
    out |= {("curves" if f == "curve" else f): {arm: [r[arm][f] for r in runs] for arm in arms} for f in arm_fields}
    return out


def knr_experiments(cfg: KernelConfig, sweeps: bool = True, progress=None, workers: int = 1,
                    runs: list | None = None) -> dict:
    """MILO (KNR) with and without the penalty vs BC on the torque-limited pendulum, per seed (in
    ``workers`` processes, or ``runs``: :func:`knr_runs` of both arms, made beforehand); then
    calibration, Err_o and (``sweeps``) the n_e / behaviour sweeps."""
    task = "pendulum"
    runs = knr_runs(cfg, KNR_ARMS, workers) if runs is None else check_runs(runs, cfg, KNR_ARMS)
    out = gather(runs, ("bc", "expert", "behaviour", "beta", "rcn", "share_beyond"), ("milo", "milo_no_penalty"),
                 ("curve", "mean_penalty", "model_return", "share_beyond_limit"))
    rcn, share_beyond, beta_theory = out["rcn"], out["share_beyond"], out["beta"]
    if progress:
        for seed, m, m0, b in zip(cfg.seeds, out["milo"], out["milo_no_penalty"], out["bc"]):
            progress(f"KNR seed {seed}: milo {m:.0f}, no penalty {m0:.0f}, bc {b:.0f}")
    res = {k: mean_std(out[k]) for k in ("bc", "milo", "milo_no_penalty", "expert", "behaviour")}
    res.update({
        "curves": out["curves"], "mean_penalty": out["mean_penalty"],
        "model_return": {k: mean_std(v) for k, v in out["model_return"].items()},
        "share_beyond_limit": {k: mean_std(v) for k, v in out["share_beyond_limit"].items()},
        "eval_iterations": eval_iterations(cfg),
        "relative_condition_number": float(np.mean(rcn)), "relative_condition_number_values": rcn,
        "expert_share_beyond_torque_limit": float(np.mean(share_beyond)),
        "density_ratio_finite": bool(np.mean(share_beyond) == 0),
        "beta_theory": float(np.mean(beta_theory)), "bayes_beta": cfg_bayes_knr(cfg),
        "score": "true return of the last iterate (higher is better)",
    })
    env = task_env(task)
    cal = {kind: calibration(task, cfg, lambda d, k, kind=kind: fit_knr(d.env, d.offline, cfg, kind),
                             cfg.n_offline, cfg.calibration_draws) for kind in ("theory", "union", "bayes")}
    res["calibration_violation_rate"] = cal[cfg.knr_beta]["violation_rate"]
    res["calibration"] = dict(cal, delta=cfg.delta, union_points=cfg.union_points)
    res["union_beta"] = TASKS["pendulum"].noise_std * bayes_beta(2, cfg.delta, cfg.union_points)
    res["err_o"] = err_o_curve(task, cfg, env)
    if sweeps:
        res["sweeps"] = knr_sweeps(cfg, progress)
    return res


def knr_for(n_o: int, noise: float, cfg: KernelConfig, seed: int = 0, return_states: bool = False):
    """The KNR fitted on n_o transitions of the limited behaviour with scaled noise (for the views)."""
    d = make_data("pendulum", cfg, seed, n_offline=n_o, noise=noise)
    m = fit_knr(d.env, d.offline, cfg)
    return (m, d.offline["s"]) if return_states else m


def gp_for(n_o: int, noise: float, cfg: KernelConfig, seed: int = 0, return_states: bool = False):
    """The GP fitted on n_o transitions of the non-KNR pendulum's behaviour with scaled noise (for the views)."""
    gcfg = replace(cfg, torque_limit=2.0, gp_n_offline=n_o)
    d = make_data("pendulum_nonknr", gcfg, seed, n_offline=n_o, noise=noise)
    m = fit_gp(d.env, d.offline, gcfg, seed)
    return (m, d.offline["s"]) if return_states else m


def cfg_bayes_knr(cfg: KernelConfig) -> float:
    return TASKS["pendulum"].noise_std * bayes_beta(2, cfg.delta)


def err_o_curve(task: str, cfg: KernelConfig, env: Pendulum) -> dict:
    """E_{d^pi_e}[min(sigma, 1)] against n_o (Err_o / 8H^2), with Theorem 3's rate sqrt(log(1 + n) / n)."""
    d = make_data(task, cfg, 0, n_offline=max(cfg.n_o_grid))
    e_s, e_a = d.pool["s"], d.pool["a"]
    vals, fnorm, igain = [], [], []
    for n in cfg.n_o_grid:
        off = {k: v[:n] for k, v in d.offline.items()}
        m = fit_knr(env, off, cfg, "theory")
        vals.append(float(m.sigma(e_s, e_a).clamp(max=1).mean()))
        fnorm.append(float(m.feature_norm(e_s, e_a).mean()))
        igain.append(m.information_gain())
    n = np.asarray(cfg.n_o_grid, float)
    rate = np.sqrt(np.log1p(n) / n)
    return {"n_o": cfg.n_o_grid, "expected_min_sigma": vals, "expected_feature_norm": fnorm,
            "information_gain": igain, "rate": (rate / rate[0] * fnorm[0]).tolist(), "horizon": env.horizon}


def knr_sweeps(cfg: KernelConfig, progress=None) -> dict:
    """MILO (KNR), MILO without penalty and BC over n_e, and over behaviour quality."""
    out = {"n_e": {"grid": cfg.n_e_grid, "bc": [], "milo": [], "milo_no_penalty": []},
           "behaviour": {"grid": cfg.behaviour_grid, "bc": [], "milo": [], "milo_no_penalty": []}}
    for axis, grid in (("n_e", cfg.n_e_grid), ("behaviour", cfg.behaviour_grid)):
        for v in grid:
            row = {"bc": [], "milo": [], "milo_no_penalty": []}
            for seed in cfg.sweep_seeds:
                d = make_data("pendulum", cfg, seed, **({"n_expert": v} if axis == "n_e" else {"behaviour": v}))
                m = fit_knr(d.env, d.offline, cfg)
                row["bc"].append(run_bc(d, cfg, seed))
                row["milo"].append(_milo_return(d, cfg, seed, m, True)["final"])
                row["milo_no_penalty"].append(_milo_return(d, cfg, seed, m, False)["final"])
            for k in row:
                out[axis][k].append(mean_std(row[k]))
            if progress:
                progress(f"sweep {axis}={v}: " + ", ".join(f"{k} {np.mean(x):.0f}" for k, x in row.items()))
    return out


# the GP chapter ----------------------------------------------------------------------------
GP_ARMS = ("milo_gp", "milo_knr")


def _gp_seed(cfg: KernelConfig, seed: int, arm: str | None = None) -> dict:
    """One seed of the GP comparison (full actuator): the exact GP and the misspecified KNR, their
    one-step errors on the expert pool, BC, and MILO with each model.

    ``arm`` 'milo_gp' (with the errors and BC) or 'milo_knr' runs one half, on the same data and models."""
    one_of(arm, "arm", GP_ARMS, none_ok=True)
    gcfg = replace(cfg, torque_limit=2.0)
    d = make_data("pendulum_nonknr", gcfg, seed, n_offline=cfg.gp_n_offline)
    gp = fit_gp(d.env, d.offline, gcfg, seed) if in_arm(arm, "milo_gp") else None
    knr = fit_knr(d.env, d.offline, gcfg, "union")

    def diagnostics():
        s, a = d.pool["s"], d.pool["a"]
        truth = d.env.mean_next(s, a)
        return {"lengthscales": gp.kernel.lengthscales.tolist(),
                "error_gp": float((gp.predict_mean(s, a) - truth).norm(dim=-1).mean()),
                "error_knr": float((knr.predict_mean(s, a) - truth).norm(dim=-1).mean())}
    return _seed_arms(d, gcfg, seed, arm, diagnostics, {"milo_gp": (gp, True), "milo_knr": (knr, True)})


def gp_experiments(cfg: KernelConfig, progress=None, workers: int = 1, parts=("compare", "information", "calibration")) -> dict:
    """MILO (GP) vs MILO (KNR) vs BC on the non-KNR pendulum, per seed (in ``workers`` processes);
    d*, information gain and calibration.  ``parts`` picks some of the three (a chapter runs them in
    cells of their own); the default, all three, is what the committed results hold."""
    task = "pendulum_nonknr"
    gcfg = replace(cfg, torque_limit=2.0)          # full actuator: the question here is the model class
    unknown = set(parts) - {"compare", "information", "calibration"}
    if unknown:
        raise ValueError(f"parts must be among 'compare', 'information', 'calibration', got {sorted(unknown)}")
    res = {}
    if "compare" in parts:
        res.update(gp_compare(cfg, gp_runs(cfg, GP_ARMS, workers), progress))
    if "information" in parts:
        res.update(gp_information(task, gcfg))
    if "calibration" in parts:
        res.update(_gp_calibration(cfg))
    return res


def gp_runs(cfg: KernelConfig, arms=GP_ARMS, workers: int | None = 1, seeds=None) -> list:
    """The GP comparison's per-seed runs of ``arms`` (one job per seed and arm, in ``workers``
    processes), for ``seeds`` of ``cfg`` (None: all). Halves run apart and joined with
    :func:`parallel.join_arms` equal the whole, and so do groups of seeds concatenated in order."""
    return per_seed(_gp_seed, cfg, workers, "GP runs", arms=tuple(arms), seeds=seeds)


def gp_compare(cfg: KernelConfig, runs: list, progress=None) -> dict:
    """The GP comparison's summary (MILO with the GP and with the KNR, BC, the models' errors) from
    :func:`gp_runs` of both arms."""
    check_runs(runs, cfg, GP_ARMS)
    out = gather(runs, ("bc", "expert", "behaviour", "lengthscales", "error_gp", "error_knr"), ("milo_gp", "milo_knr"),
                 ("model_return", "curve"))
    out["model_error"] = {"gp": out["error_gp"], "knr": out["error_knr"]}
    kernels = out["lengthscales"]
    if progress:
        for seed, g, k, b in zip(cfg.seeds, out["milo_gp"], out["milo_knr"], out["bc"]):
            progress(f"GP seed {seed}: milo_gp {g:.0f}, milo_knr {k:.0f}, bc {b:.0f}")
    res = {k: mean_std(out[k]) for k in ("bc", "milo_gp", "milo_knr", "expert", "behaviour")}
    res["curves"] = out["curves"]
    res["model_error"] = {k: mean_std(v) for k, v in out["model_error"].items()}
    res["model_return"] = {k: mean_std(v) for k, v in out["model_return"].items()}
    res["eval_iterations"] = eval_iterations(cfg)
    res["lengthscales"] = kernels
    res["score"] = "true return of the last iterate (higher is better)"
    return res


def _gp_calibration(cfg: KernelConfig) -> dict:
    task, gcfg = "pendulum_nonknr", replace(cfg, torque_limit=2.0)
    cal = calibration(task, gcfg, lambda d, k: fit_gp(d.env, d.offline, gcfg, k), cfg.gp_n_offline,
                      max(5, cfg.calibration_draws // 2))
    cal_knr = calibration(task, gcfg, lambda d, k: fit_knr(d.env, d.offline, gcfg, "union"), cfg.gp_n_offline,
                          max(5, cfg.calibration_draws // 2))
    return {"calibration_violation_rate": cal["violation_rate"],
            "calibration": {"gp": cal, "knr_misspecified": cal_knr, "delta": cfg.delta,
                            "beta": bayes_beta(2, cfg.delta, cfg.union_points), "union_points": cfg.union_points}}


def gp_information(task: str, cfg: KernelConfig) -> dict:
    """d* (Nystrom) and information gain against n_o; the scalable GP's error against the exact one."""
    d = make_data(task, cfg, 0, n_offline=max(cfg.n_o_grid))
    env = d.env
    gp = fit_gp(env, d.offline, cfg, 0)
    kern, f, z = gp.kernel, gp_input(env), env.cfg.noise_std
    x = f(d.offline["s"], d.offline["a"])
    g = torch.Generator().manual_seed(0)
    eig = nystrom_eigenvalues(kern, x[torch.randperm(len(x), generator=g)[:1500]])
    d_star, info, info_eig = [], [], []
    for n in cfg.n_o_grid:
        d_star.append(effective_dimension(eig, n, z))
        # E[I_n] ~ sum_k log(1 + n mu_k / zeta^2) from the same eigenvalues; exact log det up to 4000 points
        info_eig.append(float(torch.log1p(n * eig / z**2).sum()))
        if n <= 4000:
            m = GPModel(kern, f, 2, 1, z, beta=1.0).fit(d.offline["s"][:n], d.offline["a"][:n],
                                                        d.offline["s_next"][:n])
            info.append(m.information_gain())
    # the scalable variant against the exact posterior, at n = gp_n_offline
    n = cfg.gp_n_offline
    sl = {k: v[:n] for k, v in d.offline.items()}
    ex = GPModel(kern, f, 2, 1, z, beta=1.0).fit(sl["s"], sl["a"], sl["s_next"])
    rf = RFFGP(kern, f, 2, 1, z, cfg.gp_features, torch.Generator().manual_seed(1), beta=1.0).fit(
        sl["s"], sl["a"], sl["s_next"])
    s, a = d.pool["s"][:2000], d.pool["a"][:2000]
    (m1, v1), (m2, v2) = ex.posterior(s, a), rf.posterior(s, a)
    scale = float((sl["s_next"] - sl["s"]).std())
    return {"n_o": cfg.n_o_grid, "d_star": d_star, "information_gain": info_eig,
            "information_gain_exact": info, "information_gain_exact_n_o": [n for n in cfg.n_o_grid if n <= 4000],
            "nystrom_points": 1500, "eigenvalues": eig[:50].tolist(),
            "scalable_gp": {"n": n, "features": cfg.gp_features,
                            "mean_error_relative": float((m1 - m2).norm(dim=-1).mean() / scale),
                            "std_error_relative": float(((v1.sqrt() - v2.sqrt()).abs() / v1.sqrt()).mean()),
                            "information_gain_exact": ex.information_gain(),
                            "information_gain_rff": rf.information_gain()}}


# offline RL on the pendulum (chapter "Offline RL") --------------------------------------------------
#: the reward's size at |theta| = pi, |theta_dot| = 8, |u| = 2: the cost -r / R_REF lies in [0, 1] on
#: the box the calibration checks use (and is clipped at 1 beyond it)
R_REF = math.pi ** 2 + 0.1 * 8 ** 2 + 0.001 * 2 ** 2
RL_ARMS = ("rl_gp", "rl_gp_no_penalty", "rl_knr", "rl_knr_no_penalty")


def pendulum_cost(env: Pendulum):
    """The known cost of offline RL on the pendulum, c(s, a, s') = min(-r(s, a) / R_REF, 1)."""
    return lambda s, a, s_next: (-env.reward(s, a) / R_REF).clamp(max=1.0)


def _rl_seed(cfg: KernelConfig, seed: int, arm: str) -> dict:
    """One seed and arm of offline RL on the non-KNR pendulum (the GP chapter's data, models and
    loop): the known cost with or without the penalty, in the exact GP or the misspecified KNR.
    Its final policy's true return, its return inside the model, and the mean penalty of its
    rollouts (of the arm's own model, also where the cost does not charge it)."""
    one_of(arm, "arm", RL_ARMS)
    gcfg = replace(cfg, torque_limit=2.0)
    d = make_data("pendulum_nonknr", gcfg, seed, n_offline=cfg.gp_n_offline)
    model = fit_gp(d.env, d.offline, gcfg, seed) if "gp" in arm else fit_knr(d.env, d.offline, gcfg, "union")
    h, pol = run_milo(d, gcfg, seed, not arm.endswith("no_penalty"), model=model, return_policy=True,
                      known_cost_fn=pendulum_cost(d.env))
    r = {"final": h[-1]["true_return"], "curve": [x["true_return"] for x in h],
         "mean_penalty": float(np.mean([x["mean_penalty"] for x in h])),
         "model_return": model_return(d.env, model, pol, cfg.eval_episodes)}
    out = {arm: r}
    if arm == RL_ARMS[0]:
        out["behaviour"] = d.returns["behaviour"]
        out["expert"] = d.returns["expert"]
    return out


def offline_rl_runs(cfg: KernelConfig, seeds, workers: int | None = 1) -> list:
    """:func:`_rl_seed`'s arms for each of ``seeds``, one job per seed and arm (in ``workers``
    processes), merged per seed."""
    return per_seed(_rl_seed, replace(cfg, seeds=list(seeds)), workers, "offline RL runs", arms=RL_ARMS)


def offline_rl_summary(cfg: KernelConfig, runs: list) -> dict:
    """Mean and sample std over seeds of every arm's final true return, model return and penalty."""
    res = {k: mean_std([r[k] for r in runs]) for k in ("behaviour", "expert")}
    for arm in RL_ARMS:
        res[arm] = mean_std([r[arm]["final"] for r in runs])
        res[arm]["model_return"] = mean_std([r[arm]["model_return"] for r in runs])
        res[arm]["mean_penalty"] = mean_std([r[arm]["mean_penalty"] for r in runs])
        res[arm]["curves"] = [r[arm]["curve"] for r in runs]
    res["eval_iterations"] = eval_iterations(cfg)
    res["cost"] = f"min(-r(s, a) / {R_REF:.4f}, 1), r the pendulum's reward"
    res["score"] = "true return of the last iterate (higher is better)"
    return res


def offline_rl_experiments(cfg: KernelConfig, workers: int | None = 1) -> dict:
    """Offline RL with and without the penalty, in the GP and in the misspecified KNR, over cfg.seeds:
    the continuous counterpart of the tabular offline-RL chapter, on the data, seeds and loop of the
    GP chapter's MILO comparison."""
    return offline_rl_summary(cfg, offline_rl_runs(cfg, cfg.seeds, workers))


# the penalty in practice ---------------------------------------------------------------------
PENALTY_ARMS = ("knr", "gp", "gp_no_penalty")
"""MILO with the KNR chapter's model and data; with the GP chapter's exact GP and data, with and
without b (the GP's penalty ablation)."""


def _penalty_seed(cfg: KernelConfig, seed: int, arm: str) -> dict:
    """One seed and arm of the penalty study: MILO's final true return and curve, and its penalty
    against its MMD over the last iterations (:func:`loop_penalty_terms`). The KNR arm is the KNR
    chapter's MILO (its data, model and loop: the same run as its comparison's), the GP arms the GP
    chapter's MILO-GP and the same run without b."""
    one_of(arm, "arm", PENALTY_ARMS)
    if arm == "knr":
        run_cfg = cfg
        d = make_data("pendulum", cfg, seed)
        model = fit_knr(d.env, d.offline, cfg)
    else:
        run_cfg = replace(cfg, torque_limit=2.0)
        d = make_data("pendulum_nonknr", run_cfg, seed, n_offline=cfg.gp_n_offline)
        model = fit_gp(d.env, d.offline, run_cfg, seed)
    use_penalty = arm != "gp_no_penalty"
    h = run_milo(d, run_cfg, seed, use_penalty, model=model)
    return {arm: {"final": h[-1]["true_return"], "curve": [x["true_return"] for x in h],
                  **loop_penalty_terms(h, run_cfg.milo.lambda_penalty)},
            f"{arm}_references": {"expert": d.returns["expert"], "behaviour": d.returns["behaviour"]}}


def penalty_runs(cfg: KernelConfig, seeds, workers: int | None = 1) -> list:
    """:func:`_penalty_seed`'s arms for each of ``seeds``, one job per seed and arm, merged per seed."""
    return per_seed(_penalty_seed, replace(cfg, seeds=list(seeds)), workers, "penalty runs", arms=PENALTY_ARMS)


def penalty_summary(cfg: KernelConfig, runs: list) -> dict:
    """Mean and sample std over seeds of each arm's final return, b, mmd and share."""
    res = {}
    for arm in PENALTY_ARMS:
        res[arm] = mean_std([r[arm]["final"] for r in runs])
        for k in ("b", "mmd", "share"):
            res[arm][k] = mean_std([r[arm][k] for r in runs])
        res[arm]["lambda"] = runs[0][arm]["lambda"]
        res[arm]["curves"] = [r[arm]["curve"] for r in runs]
    res["references"] = {arm: {k: mean_std([r[f"{arm}_references"][k] for r in runs]) for k in ("expert", "behaviour")}
                         for arm in ("knr", "gp")}
    res["eval_iterations"] = eval_iterations(cfg)
    res["terms"] = ("over the last 10 iterations: b the mean penalty of the rollouts, mmd the MMD to the expert "
                    "pairs, share = lambda b / ((1 - lambda) mmd + lambda b), the penalty's part of the objective")
    res["score"] = "true return of the last iterate (higher is better)"
    return res


def run_all(cfg: KernelConfig, progress=None) -> dict:
    t0 = time.time()
    knr = knr_experiments(cfg, progress=progress)
    gp = gp_experiments(cfg, progress=progress)
    return {"knr": knr, "gp": gp, "config": asdict(cfg), "wall_time_s": time.time() - t0}
