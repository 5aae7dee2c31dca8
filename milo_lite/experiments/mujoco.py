"""MILO and its baselines on the MuJoCo tasks (chapters "Neural MILO on MuJoCo" and "Reproducing
the paper"; script ``data_scripts/reproduce.py``).

One run = (task, method, seed, preset): load the regenerated data, draw the expert pairs, fit (or
load) the dynamics ensemble, then run the method. The simulator is used only to *report* returns;
the reported score is the last iterate's.
"""
from __future__ import annotations

import hashlib
import json
import time
import warnings
from contextlib import nullcontext
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from ..data import mujoco as mujoco_data
from ..engine.bc import BCConfig, behaviour_cloning
from ..checks import integer, number_in, one_of
from ..envs.mujoco import action_bounds, get_task, make, reward_fn, termination_fn
from ..io import (MAX_ROWS, FileCheckError, config_from_dict, file_lock, load_state_checked, load_torch, read_json,
                  write_json_atomic)
from ..engine.milo import Milo, MiloConfig
from ..engine.mmd import RFF_KINDS, check_lambda
from ..models.ensemble import DynamicsEnsemble, EnsembleFitConfig, fit_ensemble, load_ensemble, save_ensemble
from ..models.precision import precision_name, precision_override, resolve_precision, use_master_weights
from ..engine.npg import GaussianPolicy, NPGConfig, PGConfig, ValueFunction
from ..presets import get_preset
from ..stats import sample_std
from ..utils import torch_threads
from ..baselines.valuedice import ValueDiceConfig, valuedice

IMITATION_METHODS = ("milo", "milo_no_penalty", "bc_expert", "bc_offline_expert", "valuedice")
"""MILO and the imitation baselines (the paper's Figure 2 and Table 3)."""
RL_METHODS = ("rl", "rl_no_penalty")
"""Offline RL with the known cost, with and without the penalty (chapter "Offline RL")."""
METHODS = IMITATION_METHODS + RL_METHODS
LOOP_METHODS = ("milo", "milo_no_penalty", "rl", "rl_no_penalty")
"""The methods that run the MILO loop in the seed's fitted ensemble: imitation (the MMD cost) and
offline RL (the task's known cost, paper "Specialization to offline RL"), each with and without b."""
RL_LAMBDA = 0.5
"""Offline RL's lambda: (1 - lambda) c + lambda b = (c + b) / 2, the paper's argmin_pi E[c + b] with
b on [0, 1] and c on the scale of :func:`known_cost` (chosen before any run, the pendulum's too)."""
RL_REWARD_QUANTILE = 0.99
"""The known cost is -r / r_ref with r_ref this quantile of r over the offline transitions."""
# the paper's lambda_penalty table (the authors' code uses 2.5e-3 for Hopper)
PAPER_LAMBDA = {"Hopper": 2.5e-4, "Walker2d": 1e-7, "HalfCheetah": 1e-4, "Ant": 1e-4, "Humanoid": 5e-4}
EVAL_SEED = 3_000_000


@dataclass
class ReproConfig:
    """Sizes and hyperparameters of one MuJoCo run."""

    offline: str = "main"
    """Offline dataset: 'main' (Hopper: behaviour_25, others: behaviour_50, as Table 1), or a level."""
    n_offline: int | None = None
    """Offline transitions used (None: the whole file of the preset)."""
    n_expert: int = 500
    """Expert (s, a) pairs drawn with replacement from the pool (the authors' 500)."""
    expert_trajectories: int = 0
    """If > 0: use this many whole expert trajectories instead of n_expert pairs."""
    ensemble_members: int = 4
    ensemble_hidden: tuple = (1024, 1024)
    fit: EnsembleFitConfig = field(default_factory=EnsembleFitConfig)
    """The ensemble's fit (the paper's: 300 passes at lr 5e-5); its ``split_seed`` is each seed's."""
    iterations: int = 300
    """MILO iterations (one NPG step each)."""
    samples_per_iter: int = 40_000
    """Model steps per iteration (the paper's 40 000): without ``fill_samples``, the number of
    trajectories is this over the horizon, fewer steps where they end early."""
    fill_samples: bool = False
    """Roll out more trajectories until samples_per_iter model steps, as the authors' sampler does."""
    lambda_penalty: float | None = None
    """None: the paper's per-task value."""
    normalize_w: bool = False
    """The authors' unnormalised discriminator gap (its scale sets the cost's against the penalty)."""
    cost_clip: str = "authors"
    npg: NPGConfig = field(default_factory=lambda: NPGConfig(max_kl=0.01, cg_damping=1e-4, bc_coef=0.1))
    pg: PGConfig = field(default_factory=PGConfig)
    policy_hidden: tuple = (32, 32)
    value_hidden: tuple = (128, 128)
    bc_epochs: int = 1000
    """Epochs of the BC baselines on the expert pairs (the paper's 1000; offline + expert: the same number of steps)."""
    valuedice: ValueDiceConfig = field(default_factory=ValueDiceConfig)
    valuedice_hidden: tuple = (256, 256)
    """ValueDICE's actor (the original's size; its policy class is the same Gaussian MLP)."""
    initial_start_fraction: float = 0.0
    """Share of MILO's model rollouts started from the offline episodes' first states (samples of
    the reset distribution; the authors' code starts 0.8 from simulator resets); the rest from
    the expert (0.2) and offline states."""
    eval_every: int = 10
    eval_episodes: int = 10
    """Real-simulator episodes per evaluation (reporting only)."""
    clip_actions: bool = False
    """Clamp each sampled action to the action box before the model, the penalty and the cost, as
    the simulator clamps it to the control range and the authors clip before the model step."""
    state_norm: str = "fixed"
    """When a model rollout that leaves the data ends: 'fixed' at ||s|| >= 1e3 (a diverging model),
    'expert' at ||s|| >= 2 max ||s_e|| over the expert pairs (the authors' rule; offline RL, which
    has no expert data, over the offline states)."""
    rff_kind: str = "gaussian"
    """MMD features: 'gaussian' (the paper's RBF kernel) or 'uniform' (the authors' frequencies, the
    cost scale for which the paper's lambda table was set)."""
    known_cost_range: str = "none"
    """Offline RL's known cost on a model step: 'none' (the task's reward at the predicted state, as
    large as the model makes it) or 'data' (clipped to the range the cost takes on the offline
    transitions, so that no predicted state pays more than the best the data shows)."""


STATE_NORM_RULES = ("fixed", "expert")
KNOWN_COST_RANGES = ("none", "data")
FIXED_STATE_NORM = 1e3


def state_norm_bound(cfg: ReproConfig, expert_s: torch.Tensor) -> float:
    """The ||s|| at which a model rollout ends: 1e3, or twice the largest expert-state norm (the authors)."""
    if cfg.state_norm == "fixed":
        return FIXED_STATE_NORM
    if cfg.state_norm == "expert":
        return 2.0 * float(torch.as_tensor(expert_s).norm(dim=-1).max())
    raise ValueError(f"state_norm must be one of {STATE_NORM_RULES}, got {cfg.state_norm!r}")


CPU_ITERATIONS = {"HalfCheetah": 200, "Walker2d": 200}
"""MILO iterations of the cpu preset where not 100."""


def config_for(task: str, preset: str | None = None) -> ReproConfig:
    p = get_preset(preset)
    spec = get_task(task)
    base = ReproConfig(n_expert=100 if spec.name == "Humanoid" else 500)
    if p == "smoke":
        return replace(base, ensemble_hidden=(64, 64), fit=replace(base.fit, epochs=3, lr=1e-3), iterations=3,
                       samples_per_iter=4_000, bc_epochs=20, eval_every=3,
                       valuedice=ValueDiceConfig(iterations=200))
    if p == "cpu":   # one (task, seed) on one core of this 2-core machine: ensemble ~15 min, MILO ~3-8 min;
        # a third (Hopper) or two thirds (HalfCheetah, Walker2d: their curves still rise at 100) of the
        # paper's 300 iterations, so the authors' code's KL bound 0.05 (the paper: 0.01)
        its = CPU_ITERATIONS.get(spec.name, 100)
        return replace(base, ensemble_hidden=(512, 512), fit=replace(base.fit, epochs=15, lr=1e-3), iterations=its,
                       samples_per_iter=20_000, npg=replace(base.npg, max_kl=0.05))
    return replace(base, fill_samples=True)    # the paper's batch counts model steps, as the authors' sampler


OFFLINE_LEVELS = ("behaviour_50", "behaviour_25", "random")
# Table 3: MILO's normalised score per offline level (~50%, ~25%, random); Hopper's columns are
# its 25% (main) / 12% / random datasets, the others' 50% (main) / 25% / random
PAPER_COVERAGE = {"Hopper": (0.95, 0.66, 0.42), "Walker2d": (0.72, 0.27, 0.23), "HalfCheetah": (0.96, 0.01, 0.01),
                  "Ant": (1.02, 0.99, 0.21), "Humanoid": (0.88, 0.72, 0.08)}
# the paper's MILO score on the main data: Table 3's first column (the main datasets, a table rather
# than a reading of Figure 2's bars). None for Humanoid: Table 3 has 0.88, but the text counts it as
# not solved with Figure 2's small expert sets
PAPER_MILO_SCORE = {t: PAPER_COVERAGE[t][0] for t in ("Hopper", "Walker2d", "HalfCheetah", "Ant")}


MAX_SAMPLES_PER_ITER = 1_000_000   # model steps in one iteration (the paper: 40 000): about 1.6 GB on Humanoid


def field_docs(cls) -> dict:
    """{field: its docstring} of a dataclass whose fields are documented by a string right below them."""
    import ast
    import inspect
    import textwrap

    body = ast.parse(textwrap.dedent(inspect.getsource(cls))).body[0].body
    out = {}
    for a, b in zip(body, body[1:]):
        if isinstance(a, ast.AnnAssign) and isinstance(b, ast.Expr) and isinstance(b.value, ast.Constant):
            out[a.target.id] = " ".join(str(b.value.value).split())
    return out


@dataclass(frozen=True, kw_only=True)
class Variant:
    """One experiment's change to a preset's configuration (defaults: none).  Each field is an option
    of ``reproduce.py run`` (``--`` and its name with '-' for '_', unless its metadata names another
    flag), whose help is the field's docstring; :meth:`apply` validates it and names the result
    folder (``<preset>/<variant>/``, 'main' if nothing changes)."""

    offline: str = field(default="main", metadata={"choices": ("main",) + OFFLINE_LEVELS})
    """offline dataset (Table 3's coverage experiment); results go to <preset>/offline_<level>/"""
    n_expert: int | None = None
    """expert (s, a) pairs (default: the task's); results go to <preset>/expert_pairs<N>/"""
    expert_trajectories: int = 0
    """whole expert trajectories instead of pairs; results go to <preset>/expert_traj<N>/"""
    max_kl: float | None = None
    """NPG's KL bound (default: the preset's); results go to <preset>/max_kl<X>/"""
    plain_step: bool = False
    """NPG takes the authors' step sqrt(delta / x'Fx) with no backtracking line search (quadratic-model
    KL delta / 2); results go to <preset>/plain_step/"""
    cg_damping: float | None = None
    """damping of the Fisher-vector product in NPG's conjugate gradient (default: the preset's 1e-4, the
    authors'; the paper's table: 1e-5); results go to <preset>/cg_damping<X>/"""
    lambda_penalty: float | None = None
    """the penalty's weight in the cost (default: the paper's per task); results go to <preset>/lambda<X>/"""
    reset_starts: float | None = None
    """share of MILO's model rollouts started from the offline episodes' first states (the authors: 0.8
    from resets); results go to <preset>/reset_starts<X>/"""
    ensemble_epochs: int | None = None
    """passes over the offline data when fitting the ensemble (default: the preset's); results go to
    <preset>/ensemble_epochs<N>/"""
    iterations: int | None = None
    """MILO iterations, one NPG step each (default: the preset's); results go to <preset>/iterations<N>/"""
    samples_per_iter: int | None = None
    """model steps per MILO iteration (default: the preset's); results go to <preset>/samples<N>/"""
    fill_samples: bool = False
    """roll out trajectories until --samples-per-iter model steps, as the authors' sampler (default:
    samples / horizon trajectories, fewer steps where they end early); results go to <preset>/fill_samples/"""
    clip_actions: bool = False
    """clamp sampled actions to the action box before the model, the penalty and the cost (the simulator
    and the authors); results go to <preset>/clip_actions/"""
    state_norm: str | None = field(default=None, metadata={"choices": STATE_NORM_RULES})
    """end a model rollout at ||s|| >= 1e3 ('fixed', the default) or at twice the largest expert-state
    norm ('expert', the authors); results go to <preset>/state_norm_expert/"""
    rff_kind: str | None = field(default=None, metadata={"choices": RFF_KINDS, "flag": "--rff"})
    """MMD random-feature frequencies: 'gaussian' (the default, the paper's RBF kernel) or 'uniform' (the
    authors' code); results go to <preset>/rff_uniform/"""
    known_cost_range: str | None = field(default=None, metadata={"choices": KNOWN_COST_RANGES})
    """offline RL's known cost as the model predicts it ('none', the default) or clipped to the range it
    takes on the offline transitions ('data'); results go to <preset>/known_cost_range_data/"""

    def apply(self, task: str, preset: str | None) -> tuple:
        """(the preset's config with this change, validated, and the variant's folder name, 'main' if none)."""
        cfg = base = config_for(task, preset)
        one_of(self.state_norm, "state_norm", STATE_NORM_RULES, none_ok=True)
        one_of(self.rff_kind, "rff_kind", RFF_KINDS, none_ok=True)
        one_of(self.known_cost_range, "known_cost_range", KNOWN_COST_RANGES, none_ok=True)
        if self.lambda_penalty is not None:
            check_lambda(self.lambda_penalty)     # before an ensemble fit, not after it
        # every budget is bounded here, before any data is read or any ensemble fitted
        number_in(self.max_kl, "max_kl", 0.0, 10.0, lo_open=True, none_ok=True)
        number_in(self.cg_damping, "cg_damping", 0.0, 1.0, none_ok=True)
        integer(self.n_expert, "n_expert", 1, MAX_ROWS, none_ok=True)
        integer(self.expert_trajectories, "expert_trajectories", 0, mujoco_data.MAX_EXPERT_EPISODES)
        for name, value, hi in (("ensemble_epochs", self.ensemble_epochs, 100_000),
                                ("iterations", self.iterations, 1_000_000),
                                ("samples_per_iter", self.samples_per_iter, MAX_SAMPLES_PER_ITER)):
            integer(value, name, 1, hi, none_ok=True)
        if self.max_kl is not None and self.max_kl != cfg.npg.max_kl:
            cfg = replace(cfg, npg=replace(cfg.npg, max_kl=float(self.max_kl)))
        if self.offline != "main" and self.offline not in OFFLINE_LEVELS:
            raise ValueError(f"offline must be 'main' or one of {OFFLINE_LEVELS}, got {self.offline!r}")
        parts = []
        if self.offline != "main" and self.offline != main_offline(task):
            parts.append(f"offline_{self.offline.replace('behaviour_', 'b')}")
        if self.n_expert is not None and self.n_expert != cfg.n_expert:
            parts.append(f"expert_pairs{self.n_expert}")
        if self.expert_trajectories:
            parts.append(f"expert_traj{self.expert_trajectories}")
        if self.max_kl is not None and self.max_kl != base.npg.max_kl:
            parts.append(f"max_kl{self.max_kl:g}")
        # the NPG step's two departures from the authors' / the paper's loop, one flag each
        if self.plain_step and base.npg.line_search:
            # the authors' step sqrt(delta / x'Fx) with no backtracking: its quadratic-model KL is delta / 2
            cfg = replace(cfg, npg=replace(cfg.npg, line_search=False, max_kl=cfg.npg.max_kl / 2))
            parts.append("plain_step")
        if self.cg_damping is not None and self.cg_damping != base.npg.cg_damping:
            cfg = replace(cfg, npg=replace(cfg.npg, cg_damping=float(self.cg_damping)))
            parts.append(f"cg_damping{self.cg_damping:g}")
        if self.reset_starts is not None and self.reset_starts != base.initial_start_fraction:
            if not 0 <= self.reset_starts <= 1 - 0.2:
                raise ValueError("reset_starts must lie in [0, 0.8] (0.2 start from expert states), "
                                 f"got {self.reset_starts}")
            cfg = replace(cfg, initial_start_fraction=float(self.reset_starts))
            parts.append(f"reset_starts{self.reset_starts:g}")
        # the integer budgets: (config field, value asked, folder prefix)
        if self.ensemble_epochs is not None and self.ensemble_epochs != base.fit.epochs:
            cfg = replace(cfg, fit=replace(cfg.fit, epochs=int(self.ensemble_epochs)))
            parts.append(f"ensemble_epochs{self.ensemble_epochs}")
        for name, value, prefix in (("iterations", self.iterations, "iterations"),
                                    ("samples_per_iter", self.samples_per_iter, "samples")):
            if value is not None and value != getattr(base, name):
                cfg = replace(cfg, **{name: int(value)})
                parts.append(f"{prefix}{value}")
        if self.fill_samples and not base.fill_samples:
            cfg = replace(cfg, fill_samples=True)
            parts.append("fill_samples")
        # the authors' model-rollout rules, one flag each
        if self.clip_actions and not base.clip_actions:
            cfg = replace(cfg, clip_actions=True)
            parts.append("clip_actions")
        if self.state_norm is not None and self.state_norm != base.state_norm:
            cfg = replace(cfg, state_norm=self.state_norm)
            parts.append(f"state_norm_{self.state_norm}")
        if self.rff_kind is not None and self.rff_kind != base.rff_kind:
            cfg = replace(cfg, rff_kind=self.rff_kind)
            parts.append(f"rff_{self.rff_kind}")
        if self.known_cost_range is not None and self.known_cost_range != base.known_cost_range:
            cfg = replace(cfg, known_cost_range=self.known_cost_range)
            parts.append(f"known_cost_range_{self.known_cost_range}")
        lam = self.lambda_penalty
        if lam is not None and lam != PAPER_LAMBDA[get_task(task).name]:
            parts.append(f"lambda{lam:g}")
        else:
            lam = None     # the paper's: the main run's config
        cfg = replace(cfg, offline=self.offline, n_expert=cfg.n_expert if self.n_expert is None else self.n_expert,
                      expert_trajectories=self.expert_trajectories,
                      lambda_penalty=cfg.lambda_penalty if lam is None else float(lam))
        return cfg, "_".join(parts) or "main"


def variant_config(task: str, preset: str | None, **changes) -> tuple:
    """The preset's config with one experiment's change (``changes``: :class:`Variant`'s fields), and
    the variant's folder name ('main' if none)."""
    return Variant(**changes).apply(task, preset)


def paper_score(task: str, method: str, variant: str = "main"):
    """The paper's normalised score for a (task, method, variant) where it states one, else None."""
    if method != "milo":
        return None
    if variant == "main":
        return PAPER_MILO_SCORE.get(get_task(task).name)
    cov = PAPER_COVERAGE.get(get_task(task).name)
    col = {"offline_b25": 1, "offline_random": 2}.get(variant)
    # (Hopper's second column is a 12% policy: our Hopper variants are offline_b50 and offline_random)
    return None if cov is None or col is None else cov[col]


def penalty_weight(task: str, cfg: ReproConfig, method: str = "milo") -> float:
    """The lambda of the cost (1 - lambda) f + lambda b: the config's where it sets one, else the
    paper's for the task (imitation) or ``RL_LAMBDA`` (offline RL, c in the place of f)."""
    if cfg.lambda_penalty is not None:
        return cfg.lambda_penalty
    return RL_LAMBDA if is_rl(method) else PAPER_LAMBDA[get_task(task).name]


def is_rl(method: str) -> bool:
    """Offline RL with the known cost (rather than imitation)."""
    return method in RL_METHODS


def check_loop_method(method: str) -> None:
    if method not in LOOP_METHODS:
        raise ValueError(f"method {method!r} does not run the MILO loop; expected one of {LOOP_METHODS}")


def check_method_config(method: str, cfg: ReproConfig) -> None:
    """Refuse a config option that ``method`` would ignore without a word (only offline RL has a known cost)."""
    if cfg.known_cost_range != "none" and not is_rl(method):
        raise ValueError(f"known_cost_range={cfg.known_cost_range!r} changes offline RL's known cost; {method!r} has "
                         f"none (offline RL: {', '.join(RL_METHODS)})")


def known_cost(task: str, offline: dict, batch_size: int = 65536, cost_range: str = "none") -> tuple:
    """(c, r_ref): offline RL's known cost c(s, a, s') = -r(s, a, s') / r_ref, r the task's reward
    (the simulator's, in torch: :func:`milo_lite.envs.mujoco.reward_fn`) and r_ref the
    ``RL_REWARD_QUANTILE`` quantile of r over the offline transitions. c is about -1 at the best
    rewards the data shows, the size of MILO's clamped cost, so b on [0, 1] weighs alike; it stays
    negative where r > 0, so that surviving pays, as the healthy bonus makes it in the simulator.
    ``cost_range`` 'data' clips c to [min, max] of c over the offline transitions, held as c.range
    (None unclipped)."""
    reward = reward_fn(task)
    s, a, s2 = offline["s"], offline["a"], offline["s_next"]
    r = torch.cat([reward(s[i:i + batch_size], a[i:i + batch_size], s2[i:i + batch_size])
                   for i in range(0, len(s), batch_size)]).double()
    if len(r) == 0:
        raise ValueError(f"{task}: the known cost needs offline transitions, got none")
    r_ref = float(np.quantile(r.numpy(), RL_REWARD_QUANTILE))
    if not r_ref > 0:
        raise ValueError(f"{task}: the {RL_REWARD_QUANTILE} quantile of the offline rewards is {r_ref}; the cost "
                         "-r / r_ref needs it > 0")
    one_of(cost_range, "cost_range", KNOWN_COST_RANGES)
    bounds = (float(-r.max() / r_ref), float(-r.min() / r_ref)) if cost_range == "data" else None

    def cost(s, a, s_next):
        c = -reward(s, a, s_next) / r_ref
        return c if bounds is None else c.clamp(*bounds)

    cost.range = bounds
    return cost, r_ref


def policy_hidden(method: str, cfg) -> tuple:
    """Hidden sizes of a method's policy (ValueDICE keeps the original's larger actor), from a
    ReproConfig or its dict as stored in a result file."""
    name = policy_hidden_field(method)
    return tuple(cfg[name] if isinstance(cfg, dict) else getattr(cfg, name))


def main_offline(task: str) -> str:
    return "behaviour_25" if get_task(task).name == "Hopper" else "behaviour_50"


def ensemble_identity(task: str, cfg: ReproConfig, seed: int) -> dict:
    """The settings one seed's ensemble fit depends on besides its data: the cache key of
    :func:`prepare` holds them (with the data's size and digests), and a sweep groups its cells
    onto one fit by them (``reproduce.plan_run``)."""
    spec = get_task(task)
    fit = replace(cfg.fit, split_seed=seed)
    return {"task": spec.name, "level": main_offline(spec.name) if cfg.offline == "main" else cfg.offline,
            "seed": seed, "members": cfg.ensemble_members, "hidden": list(cfg.ensemble_hidden), "fit": asdict(fit)}


@dataclass
class Prepared:
    """What one seed of a MuJoCo run reads: its data, expert pairs and fitted ensemble."""

    task: str
    """The task's canonical name."""
    offline: dict
    """The offline transitions used, tensors ``s``, ``a``, ``s_next`` (N, .), and ``initial_s``, the
    first state of every offline episode (samples of the reset distribution)."""
    offline_level: str
    """The offline dataset's behaviour level (``behaviour_50``, ``behaviour_25``, ``random``)."""
    expert: dict
    """The expert pairs of the cost and the rollout starts: ``s``, ``a``, ``s_next`` (n_e, .)."""
    expert_bc: dict
    """The expert pairs of the BC term and the BC baselines (``s``, ``a``), a second draw."""
    ensemble: DynamicsEnsemble | None
    """The fitted ensemble (None when the method needs no model)."""
    fit: dict | None
    """The ensemble's fit record (best epoch, holdout MSE, wall time, cache key), or None."""
    key: str
    """The cache key of the ensemble: data identity, digests and the whole fit configuration (JSON)."""
    data_sha256: dict
    """The digests of the two dataset files read, {file: sha256}."""
    pool: dict
    """The expert pool as loaded (arrays and ``meta``)."""
    pool_return: float
    """The mean return of the expert pool's episodes."""


def prepare(task: str, cfg: ReproConfig, seed: int, preset: str, data_dir="data", cache_dir=None,
            device=None, need_model: bool = True, progress: bool = False) -> Prepared:
    """Data (offline, expert pairs, expert pool) and the fitted ensemble for one seed."""
    spec = get_task(task)
    ident = ensemble_identity(spec.name, cfg, seed)
    level = ident["level"]
    d = mujoco_data.load_task_data(spec.name, preset, data_dir, ("expert_pool", f"offline_{level}"))
    off = d[f"offline_{level}"]
    n = len(off["s"]) if cfg.n_offline is None else min(cfg.n_offline, len(off["s"]))
    offline = {k: torch.as_tensor(off[k][:n]) for k in ("s", "a", "s_next")}
    first = [e.start for e in mujoco_data.episodes({k: off[k][:n] for k in ("terminated", "truncated")})]
    offline["initial_s"] = offline["s"][first]      # the offline episodes' reset states
    pool = d["expert_pool"]
    rng = np.random.default_rng([seed, 7])
    if cfg.expert_trajectories > 0:
        eps = mujoco_data.episodes(pool)
        if cfg.expert_trajectories > len(eps):
            raise ValueError(f"expert_trajectories is {cfg.expert_trajectories}, but the expert pool of "
                             f"{spec.name} ({preset}) holds {len(eps)} episodes")
        pick = rng.choice(len(eps), cfg.expert_trajectories, replace=False)
        idx = np.concatenate([np.arange(eps[i].start, eps[i].stop) for i in sorted(pick)])
        bc_idx = idx
    else:   # two independent draws, as the authors: one for the cost and starts, one for BC
        idx = rng.integers(0, len(pool["s"]), cfg.n_expert)
        bc_idx = rng.integers(0, len(pool["s"]), cfg.n_expert)
    expert = {"s": torch.as_tensor(pool["s"][idx]), "a": torch.as_tensor(pool["a"][idx]),
              "s_next": torch.as_tensor(pool["s_next"][idx])}   # s' only for ValueDICE
    expert_bc = {"s": torch.as_tensor(pool["s"][bc_idx]), "a": torch.as_tensor(pool["a"][bc_idx])}
    ens, fit_info = None, None
    fit_cfg = EnsembleFitConfig(**ident["fit"])
    fresh = DynamicsEnsemble(spec.obs_dim, spec.act_dim, cfg.ensemble_members, cfg.ensemble_hidden,
                             member_seeds=[1000 * seed + k for k in range(cfg.ensemble_members)])
    if device is not None:
        fresh = fresh.to(device)
    fit_key = dict(ident["fit"])
    if not use_master_weights(fit_cfg.master_weights, fresh, resolve_precision(fit_cfg.precision, fresh.device)):
        del fit_key["master_weights"]     # trains as before the option existed: the same key as then
    if fit_cfg.precision == "auto" and precision_override():
        # MILO_PRECISION forces another dtype than the hardware's: never meet a model fitted in the other
        fit_key["resolved_precision"] = precision_name(resolve_precision("auto", fresh.device), fresh.device)
    # the cache is keyed by the data's digests and the whole fit: new data never meets an old model
    key = json.dumps({**ident, "n": n, "data_sha256": off["meta"].get("sha256"), "fit": fit_key}, sort_keys=True)
    path = None
    if cache_dir is not None:
        path = Path(cache_dir) / f"ensemble_{hashlib.sha256(key.encode()).hexdigest()[:16]}.pt"
    if need_model:
        # two runs of one seed (variants side by side) fit the shared entry once: the second waits
        with (file_lock(path) if path is not None else nullcontext()):
            ens, fit_info = _cached_ensemble(path, key, device)
            if ens is None:
                ens = fresh
                # a killed fit resumes from its last epoch (the checkpoint goes once the model is saved)
                ckpt = path.with_suffix(".fit_checkpoint.pt") if path is not None else None
                rep = fit_ensemble(ens, offline["s"], offline["a"], offline["s_next"],
                                   replace(fit_cfg, progress=progress), checkpoint=ckpt)
                fit_info = {"best_epoch": rep.best_epoch, "best_holdout_mse": rep.best_holdout_mse,
                            "wall_s": rep.wall_s, "key": json.loads(key)}
                if rep.resumed_from_epoch:   # wall_s still covers the whole fit, its earlier segments too
                    fit_info["resumed_from_epoch"] = rep.resumed_from_epoch
                if path is not None:   # the fit record first, the weights last: the weights mark it whole
                    write_json_atomic(path.with_suffix(".fit.json"), fit_info)
                    save_ensemble(ens, path)
                    ckpt.unlink()
    # the digests of both files this seed reads (BC and ValueDICE have no ensemble key to hold them)
    data_sha256 = {"expert_pool": pool["meta"].get("sha256"), f"offline_{level}": off["meta"].get("sha256")}
    return Prepared(task=spec.name, offline=offline, offline_level=level, expert=expert, expert_bc=expert_bc,
                    ensemble=ens, fit=fit_info, key=key, data_sha256=data_sha256, pool=pool,
                    pool_return=float(np.mean(pool["meta"]["episode_returns"])))


def _cached_ensemble(path, key: str, device):
    """(ensemble, fit record) of a complete cache entry, or (None, None) to fit one: a damaged or
    half-written entry (weights without their JSON, a torn file, another key) is refitted, with a
    warning, not left to fail every later run."""
    if path is None or not path.exists():
        return None, None
    try:
        fit_info = read_json(path.with_suffix(".fit.json"), "ensemble fit record")
        if fit_info.get("key") != json.loads(key):
            raise FileCheckError(f"ensemble fit record {path.with_suffix('.fit.json')} holds another key")
        return load_ensemble(path, device), fit_info
    except (ValueError, OSError) as e:
        warnings.warn(f"refitting the cached ensemble {path}: {e}", RuntimeWarning)
        return None, None


def real_episodes(task: str, policy: GaussianPolicy, n: int, seed: int = EVAL_SEED, record: bool = False) -> dict:
    """n real-simulator episodes (reset seeds seed, seed + 1, ...) of ``policy``'s mean action clipped
    to the action box, stepped together.  Returns each episode's return and whether it terminated;
    with ``record`` also its observations (T + 1, ds) and actions (T, da)."""
    spec = get_task(task)
    envs_ = [make(spec) for _ in range(n)]
    obs = np.stack([e.reset(seed=seed + i)[0] for i, e in enumerate(envs_)])
    ret, alive, terminated = np.zeros(n), np.ones(n, dtype=bool), np.zeros(n, dtype=bool)
    traj_obs, traj_act = [[o.copy()] for o in obs], [[] for _ in range(n)]
    dev = next(policy.parameters()).device
    while alive.any():
        with torch.no_grad():
            a = policy.mean(torch.as_tensor(obs, dtype=torch.float32, device=dev)).cpu().numpy()
        for i in np.flatnonzero(alive):
            a_i = np.clip(a[i], envs_[i].action_space.low, envs_[i].action_space.high)
            o, r, term, trunc, _ = envs_[i].step(a_i)
            obs[i], ret[i] = o, ret[i] + r
            alive[i], terminated[i] = not (term or trunc), term
            if record:
                traj_obs[i].append(o)
                traj_act[i].append(a_i)
    for e in envs_:
        e.close()
    out = {"returns": ret, "terminated": terminated}
    if record:
        out["obs"] = [np.array(o, dtype=np.float32) for o in traj_obs]
        out["actions"] = [np.array(a, dtype=np.float32).reshape(-1, spec.act_dim) for a in traj_act]
    return out


def evaluate(task: str, policy: GaussianPolicy, n: int, seed: int = EVAL_SEED) -> dict:
    """Mean-action returns of ``policy`` in the real simulator over n episodes (reporting only)."""
    ret = real_episodes(task, policy, n, seed)["returns"]
    return {"return_mean": float(ret.mean()), "return_std": float(ret.std()), "returns": ret.tolist()}


def mean_action_fn(policy: GaussianPolicy, task: str):
    """obs -> the policy's mean action clipped to the action box, as :func:`evaluate` acts (for rendering)."""
    low, high = action_bounds(task)
    dev = next(policy.parameters()).device

    def act(obs):
        with torch.no_grad():
            a = policy.mean(torch.as_tensor(obs, dtype=torch.float32, device=dev)[None])[0].cpu().numpy()
        return np.clip(a, low, high)
    return act


def new_policy(task: str, cfg: ReproConfig, seed: int, hidden=None) -> GaussianPolicy:
    spec = get_task(task)
    return GaussianPolicy(spec.obs_dim, spec.act_dim, hidden or cfg.policy_hidden, log_std_init=-0.25,
                          min_log_std=-2.0, generator=torch.Generator().manual_seed(seed))


def run_valuedice(prep: Prepared, cfg: ReproConfig, seed: int) -> dict:
    task = prep.task
    pol = new_policy(task, cfg, seed, policy_hidden("valuedice", cfg))
    g = torch.Generator().manual_seed(10_000 + seed)   # not the policy initialisation's stream
    # warm start as MILO's: one epoch of MSE BC on the offline data (the paper, Section 6.1)
    behaviour_cloning(pol, prep.offline["s"], prep.offline["a"], BCConfig(loss="mse", epochs=1), g)
    low, high = action_bounds(task)
    log = []
    valuedice(pol, prep.expert, prep.offline, cfg.valuedice, g, low, high, log=log.append)
    ev = evaluate(task, pol, cfg.eval_episodes)
    return {"curve": [{"iteration": cfg.valuedice.iterations, "return_mean": ev["return_mean"],
                       "return_std": ev["return_std"]}], "final": ev, "train_log": log, "policy": pol}


def run_bc(prep: Prepared, cfg: ReproConfig, seed: int, data: str) -> dict:
    s, a = prep.expert_bc["s"], prep.expert_bc["a"]
    epochs = cfg.bc_epochs
    g = torch.Generator().manual_seed(10_000 + seed)
    if data == "offline_expert":
        # the same number of gradient steps on the same number of samples: one pass over
        # epochs * n_e rows drawn uniformly from offline + expert
        s_all, a_all = torch.cat([s, prep.offline["s"]]), torch.cat([a, prep.offline["a"]])
        idx = torch.randint(len(s_all), (epochs * len(s),), generator=g)
        s, a, epochs = s_all[idx], a_all[idx], 1
    pol = new_policy(prep.task, cfg, seed)
    losses = behaviour_cloning(pol, s, a, BCConfig(loss="nll", epochs=epochs), g)
    ev = evaluate(prep.task, pol, cfg.eval_episodes)
    return {"curve": [{"iteration": 0, **{k: ev[k] for k in ("return_mean", "return_std")}}],
            "final": ev, "bc_losses": losses[-1:], "policy": pol}


LEGACY_FIT_FIELDS = {"ensemble_epochs": "epochs", "ensemble_lr": "lr"}
"""The fit's settings a ReproConfig held itself before it held an EnsembleFitConfig."""


def stored_config(data: dict) -> ReproConfig:
    """The ReproConfig a result file's or run key's ``config`` holds: the nested form, or the flat one
    written before the config held its fit (``ensemble_epochs``, ``ensemble_lr``); a field added
    after the file was written takes its default, and a key that names no field is refused."""
    data = dict(data)
    legacy = {new: data.pop(old) for old, new in LEGACY_FIT_FIELDS.items() if old in data}
    if legacy:
        if "fit" in data:
            raise ValueError(f"config holds both 'fit' and the flat {sorted(LEGACY_FIT_FIELDS)}")
        data["fit"] = asdict(replace(ReproConfig().fit, **legacy))
    return config_from_dict(ReproConfig, data, "ReproConfig")


def resumable(old: dict, new: dict) -> bool:
    """Whether a MILO checkpoint written under run key ``old`` may continue under ``new``: the same
    data and configuration, except that the iteration count may grow (the loop never reads it, so
    resuming a finished shorter run equals one longer run; tested). Both configs are read by
    :func:`stored_config`, so a field added after ``old`` was written counts as its default."""
    as_json = lambda c: json.loads(json.dumps(asdict(stored_config(c))))
    try:
        old_cfg, new_cfg = as_json(old["config"]), as_json(new["config"])
    except ValueError:      # a field this version no longer has: another configuration
        return False
    n_old, n_new = old_cfg.pop("iterations"), new_cfg.pop("iterations")
    return n_old <= n_new and {**old, "config": old_cfg} == {**new, "config": new_cfg}


CHECKPOINT_EVERY = 5
"""Loop iterations between a MuJoCo run's checkpoints (in ``results/<task>/scratch/``): a killed
run loses at most this many; it does not change the run's numbers, so no config holds it."""


def milo_config(task: str, cfg: ReproConfig, seed: int, use_penalty: bool, progress: bool = False,
                rl: bool = False) -> MiloConfig:
    """The MILO loop's settings of one run of ``cfg`` (the paper's lambda unless cfg sets one). With
    ``rl`` offline RL's: no expert data reaches the policy (no BC term, no starts from expert states),
    the known cost used as it is, lambda ``RL_LAMBDA``; everything else as MILO's."""
    spec = get_task(task)
    rl_fields = dict(cost_clip="none", expert_start_fraction=0.0, npg=replace(cfg.npg, bc_coef=0.0)) if rl else {}
    return MiloConfig(**{**dict(
        iterations=cfg.iterations, rollouts_per_iter=max(1, cfg.samples_per_iter // spec.horizon),
        min_samples=cfg.samples_per_iter if cfg.fill_samples else None,
        horizon=spec.horizon, lambda_penalty=penalty_weight(task, cfg, "rl" if rl else "milo"), use_penalty=use_penalty,
        seed=10_000 + seed, normalize_w=cfg.normalize_w, cost_clip=cfg.cost_clip, npg=cfg.npg,
        pg=cfg.pg, progress=progress, checkpoint_every=CHECKPOINT_EVERY,
        initial_start_fraction=cfg.initial_start_fraction, rff_kind=cfg.rff_kind,
        action_clip=symmetric_bound(task) if cfg.clip_actions else None), **rl_fields})


def symmetric_bound(task: str) -> float:
    """c of the task's action box [-c, c] (every MuJoCo task's box is symmetric)."""
    low, high = action_bounds(task)
    if low != -high:
        raise ValueError(f"{task}'s action box [{low}, {high}] is not symmetric: clip_actions needs [-c, c]")
    return high


def milo_loop(prep: Prepared, cfg: ReproConfig, mcfg: MiloConfig, policy: GaussianPolicy, value: ValueFunction,
              eval_fn=None, out_dir=None, known_cost_fn=None) -> Milo:
    """The MILO loop on one seed's prepared data and ensemble, with the task's termination and the
    run's rule for rollouts that leave the data (offline RL: with ``known_cost_fn``)."""
    task = prep.task
    # offline RL has no expert data: the authors' rule 2 max ||s|| over the offline states instead
    ref_s = prep.expert["s"] if known_cost_fn is None else prep.offline["s"]
    return Milo(prep.ensemble, prep.offline, prep.expert, policy, value, mcfg,
                terminated_fn=termination_fn(task), eval_fn=eval_fn, out_dir=out_dir,
                max_state_norm=state_norm_bound(cfg, ref_s), bc_expert=prep.expert_bc,
                initial_states=prep.offline["initial_s"], known_cost_fn=known_cost_fn)


def run_milo(prep: Prepared, cfg: ReproConfig, seed: int, method: str = "milo", out_dir=None,
             progress: bool = False) -> dict:
    """One run of the loop: ``method`` is imitation ('milo', 'milo_no_penalty') or offline RL with
    the known cost ('rl', 'rl_no_penalty'), in the same ensemble, penalty and NPG."""
    check_loop_method(method)
    check_method_config(method, cfg)
    task = prep.task
    spec = get_task(task)
    pol = new_policy(task, cfg, seed)
    val = ValueFunction(spec.obs_dim, cfg.value_hidden, generator=torch.Generator().manual_seed(seed + 1))
    use_penalty, rl = not method.endswith("no_penalty"), is_rl(method)
    lam = penalty_weight(task, cfg, method)
    cost_fn, r_ref = known_cost(task, prep.offline, cost_range=cfg.known_cost_range) if rl else (None, None)
    t0 = time.time()

    def evaluate_cb(policy, it):   # reporting only: the loop never reads it
        if it % cfg.eval_every and it != cfg.iterations:
            return {"return_mean": float("nan"), "return_std": float("nan"), "wall_s": time.time() - t0}
        ev = evaluate(task, policy, cfg.eval_episodes)
        return {"return_mean": ev["return_mean"], "return_std": ev["return_std"], "wall_s": time.time() - t0}

    if out_dir is not None:   # a checkpoint of another configuration or other data is not resumed
        out_dir = Path(out_dir)
        run_key = {"data": json.loads(prep.key), "config": asdict(cfg), "use_penalty": use_penalty,
                   "lambda_penalty": lam}
        if rl:      # (MILO's key as before, so that its checkpoints resume)
            run_key |= {"known_cost": True, "reward_scale": r_ref}
        run_key = json.loads(json.dumps(run_key))
        key_file = out_dir / "run_key.json"
        if key_file.exists() and not resumable(read_json(key_file, "run key", f"delete {out_dir} to start over"),
                                                run_key):
            raise ValueError(f"{out_dir} holds a checkpoint of another configuration, other data or more "
                             f"iterations than {cfg.iterations}; delete it to start over")
        write_json_atomic(key_file, run_key)
    m = milo_loop(prep, cfg, milo_config(task, cfg, seed, use_penalty, progress, rl), pol, val, eval_fn=evaluate_cb,
                  out_dir=out_dir, known_cost_fn=cost_fn)
    resumed = m.iteration
    if resumed and m.history and "wall_s" in m.history[-1]:
        t0 -= m.history[-1]["wall_s"]        # the curve's wall time continues across a resume
    hist = m.run()
    ev = evaluate(task, pol, cfg.eval_episodes)   # the last iterate, never the best one
    out = {"curve": hist, "final": ev, "policy": pol, "resumed_from_iteration": resumed}
    if rl:
        out["known_cost"] = {"cost": "-r(s, a, s') / reward_scale, r the task's reward", "reward_scale": r_ref,
                             "reward_quantile": RL_REWARD_QUANTILE}
        if cfg.known_cost_range == "data":
            out["known_cost"] |= {"cost": "-r(s, a, s') / reward_scale clipped to range, its [min, max] over "
                                          "the offline transitions", "range": list(cost_fn.range)}
    return out


# ---- the statistics a summary reports -------------------------------------------------------
# One convention everywhere: a spread over seeds is the sample standard deviation (ddof = 1).
FALL_LEVEL = 0.15     # an evaluation below this share of the expert's return counts as a fall


def evaluation_scores(result: dict) -> np.ndarray:
    """The normalised return R / R_expert at each evaluated iteration of a run's curve, in order."""
    r = [row["return_mean"] for row in result.get("curve", []) if np.isfinite(row.get("return_mean", np.nan))]
    return np.asarray(r, dtype=float) / result["expert_return"]


def late_half(result: dict) -> dict:
    """Over the second half of a run's evaluations: the mean normalised return and the fall rate
    (the share below FALL_LEVEL). A run with no curve (BC, ValueDICE) gives its final score."""
    ev = evaluation_scores(result)
    ev = ev[len(ev) // 2:] if len(ev) else np.array([result["final"]["normalized"]])
    return {"late_half_mean": float(ev.mean()), "fall_rate": float((ev < FALL_LEVEL).mean())}


def paired_difference(a: list[dict], b: list[dict], key: str = "normalized") -> dict | None:
    """Per seed found in both lists, final score of a minus b: mean, standard error (sample std /
    sqrt(n)), the differences and their seeds; None without a shared seed."""
    fa = {r["seed"]: r["final"][key] for r in a}
    fb = {r["seed"]: r["final"][key] for r in b}
    seeds = sorted(set(fa) & set(fb))
    if not seeds:
        return None
    d = np.array([fa[k] - fb[k] for k in seeds])
    sd = sample_std(d)
    return {"mean": float(d.mean()), "se": None if sd is None else float(sd / np.sqrt(len(d))), "n": len(d),
            "seeds": seeds, "differences": d.tolist()}


def summarize(results: dict) -> dict:
    """{method: row} for ``{method: [result dicts]}``: the last iterate's normalised scores (mean and
    sample std over seeds), the late-half mean and the fall rate (mean over seeds), and under
    "paired" milo minus milo_no_penalty (and rl minus rl_no_penalty) seed by seed."""
    rows = {}
    for m, res in results.items():
        sc = np.array([r["final"]["normalized"] for r in res])
        sr = np.array([r["final"]["normalized_random"] for r in res])
        late = [late_half(r) for r in res]
        rows[m] = {"seeds": [r["seed"] for r in res], "normalized_mean": float(sc.mean()),
                   "normalized_std": sample_std(sc), "normalized_random_mean": float(sr.mean()),
                   "normalized_random_std": sample_std(sr),
                   "late_half_mean": float(np.mean([x["late_half_mean"] for x in late])),
                   "late_half_std": sample_std([x["late_half_mean"] for x in late]),
                   "fall_rate": float(np.mean([x["fall_rate"] for x in late])),
                   "return_mean": float(np.mean([r["final"]["return_mean"] for r in res]))}
    out = {"methods": rows}
    pairs = {f"{m} - {m}_no_penalty": paired_difference(results[m], results[f"{m}_no_penalty"])
             for m in ("milo", "rl") if m in results and f"{m}_no_penalty" in results}
    if pairs:
        out["paired"] = pairs
    return out


def score(ret: float, expert: float, random: float) -> dict:
    """The paper's normalised score R / R_expert, and (R - R_random) / (R_expert - R_random)."""
    return {"normalized": ret / expert, "normalized_random": (ret - random) / (expert - random)}


def run(task: str, method: str, seed: int, preset: str | None = None, data_dir="data", scratch=None,
        cfg: ReproConfig | None = None, progress: bool = False, device=None, ensemble_cache=None) -> dict:
    """One (task, method, seed): the result dict that ``reproduce.py`` writes (without provenance),
    plus the final policy under "policy" (reproduce.py stores it beside the JSON)."""
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; valid: {', '.join(METHODS)}")
    preset = get_preset(preset)
    spec = get_task(task)
    cfg = cfg or config_for(spec.name, preset)
    check_method_config(method, cfg)   # before the data is read or an ensemble fitted
    t0 = time.time()
    # the ensemble cache (default: scratch) is keyed by data and fit, so variants may share it
    prep = prepare(spec.name, cfg, seed, preset, data_dir, cache_dir=ensemble_cache or scratch, device=device,
                   need_model=method in LOOP_METHODS, progress=progress)
    if method.startswith("bc_"):
        res = run_bc(prep, cfg, seed, method[3:])
    elif method == "valuedice":
        res = run_valuedice(prep, cfg, seed)
    else:
        out = None if scratch is None else Path(scratch) / f"{method}_seed{seed}"
        res = run_milo(prep, cfg, seed, method, out_dir=out, progress=progress)
    from ..data.policies import load_policies
    pols = load_policies(spec.name, data_dir)["policies"]
    r_exp, r_rand = pols["expert"]["return_mean"], pols["random"]["return_mean"]
    final = res["final"]
    lam = penalty_weight(spec.name, cfg, method)
    extra = {"known_cost": res["known_cost"]} if "known_cost" in res else {}
    return {"task": spec.name, "method": method, "seed": seed, "preset": preset, "config": asdict(cfg),
            "lambda_penalty": lam if method in LOOP_METHODS else None, **extra,
            "offline": prep.offline_level, "n_offline": len(prep.offline["s"]),
            "n_expert_pairs": len(prep.expert["s"]), "data_sha256": prep.data_sha256, "ensemble_fit": prep.fit,
            "curve": res["curve"], "final": {**final, **score(final["return_mean"], r_exp, r_rand)},
            "expert_return": r_exp, "random_return": r_rand, "wall_s": time.time() - t0,
            "model_precision": precision_name(resolve_precision("auto", device or "cpu"), device or "cpu"),
            "resumed_from_iteration": res.get("resumed_from_iteration", 0),
            "policy": res["policy"]}


def ensemble_cache_dir(results, task: str, preset: str) -> Path:
    """Where reproduce.py caches fitted ensembles of a task and preset, shared by every variant (the
    cache is keyed by the data and the whole fit, so a variant only reuses a model it would fit)."""
    return Path(results) / get_task(task).name / "scratch" / preset / "ensembles"


def policy_file(result_file) -> Path:
    """Where reproduce.py keeps the final policy of a result file (a torch state dict)."""
    p = Path(result_file)
    return p.with_name(p.stem + ".policy.pt")


def read_result(result_file) -> dict:
    """A result file written by ``reproduce.py run``, checked: every field the scripts and chapters
    read is there, of its type, and the final scores are finite numbers."""
    from ..io import check_sizes, field as need
    path, what = Path(result_file), "result file"
    res = read_json(path, what, "rerun the command it holds")
    task = need(res, "task", str, path, what)
    try:
        get_task(task)
    except ValueError as e:
        raise FileCheckError(f"{what} {path}: {e}") from None
    if need(res, "method", str, path, what) not in METHODS:
        raise FileCheckError(f"{what} {path}: method is {res['method']!r}, expected one of {METHODS}")
    seed = need(res, "seed", int, path, what)
    if isinstance(seed, bool) or seed < 0:
        raise FileCheckError(f"{what} {path}: seed is {seed!r}, expected an integer >= 0")
    cfg = need(res, "config", dict, path, what)
    check_sizes(need(cfg, policy_hidden_field(res["method"]), list, path, f"{what} config in"), path, what,
                policy_hidden_field(res["method"]))
    final = need(res, "final", dict, path, what)
    for k in ("return_mean", "normalized", "normalized_random"):
        need(final, k, "number", path, f"{what} (final)")
    if not isinstance(res.get("curve", []), list):
        raise FileCheckError(f"{what} {path}: field 'curve' is {type(res['curve']).__name__}, expected a list")
    return res


def policy_hidden_field(method: str) -> str:
    return "valuedice_hidden" if method == "valuedice" else "policy_hidden"


def load_result_policy(result_file, result: dict | None = None) -> GaussianPolicy:
    """The final (last-iterate) policy stored beside ``result_file`` (weights_only=True, no pickle),
    checked: finite weights of the shapes the result's task and configuration give."""
    result = result or read_result(result_file)
    hidden = policy_hidden(result["method"], result["config"])
    spec = get_task(result["task"])
    pol = GaussianPolicy(spec.obs_dim, spec.act_dim, hidden)
    path = policy_file(result_file)
    if not path.exists():
        raise FileNotFoundError(f"policy {path} of result {result_file} not found")
    fix = f"rerun the command in {Path(result_file).name}"
    load_state_checked(pol, load_torch(path, f"final policy of {spec.name} {result['method']}", fix), path,
                       f"final policy ({spec.name}, {result['method']})")
    return pol


def reevaluate_result(result_file) -> dict:
    """The stored final policy of ``result_file`` re-run as the run evaluated it: the same episodes
    and reset seed, on the thread count the file records. On the machine that made the file, its
    returns equal the file's ``final["returns"]``."""
    result = read_result(result_file)   # names the file if it is missing or damaged
    with torch_threads(result.get("threads")):
        return evaluate(result["task"], load_result_policy(result_file, result), result["config"]["eval_episodes"])
