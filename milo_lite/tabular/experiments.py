"""The tabular experiments of chapters 2 and 3, shared by the notebooks and
``data_scripts/tabular_experiments.py``.  Each returns the JSON section of the
same name; suboptimality V^pi - V^{pi_e} is measured exactly in the true MDP
(lower is better).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from ..presets import get_preset
from ..stats import mean_std as _mean_std
from .baselines import behaviour_cloning
from .bounds import log_card_indicator_class, theorem1_bound
from .mdp import (average_occupancy, behaviour_distribution, concentrability, evaluate, occupancy, sample_expert_data, sample_offline_counts)
from .milo import empirical_distribution, solve_game, solve_lp
from .model import EmpiricalModel, l1_model_error, penalty
from .worlds import cliff_world

METHODS = ("bc_expert", "bc_offline_expert", "milo", "milo_no_penalty")


@dataclass
class Problem:
    """One draw of the tabular offline imitation problem."""

    world: object
    rho: np.ndarray
    model: EmpiricalModel
    sigma: np.ndarray
    b: np.ndarray
    expert_s: np.ndarray
    expert_a: np.ndarray
    d_e: np.ndarray
    delta: float

    @property
    def mdp(self):
        return self.world.mdp

    @property
    def model_mdp(self):
        return self.model.as_mdp(self.mdp)


def make_problem(seed: int, *, n_good: int, H: int, n_e: int, n_o: int, lam: float, delta: float,
                 detour: bool, n_traps: int = 1, p_expert: float | None = None,
                 sigma_form: str = "hoeffding") -> Problem:
    """World, offline counts and expert data from one seed.

    ``p_expert=None`` draws (s, a) uniformly over S x A (full coverage);
    otherwise rho = d^{pi_b} for the behaviour policy that plays the expert
    action w.p. p_expert and the slip otherwise (never a trap).
    """
    rng = np.random.default_rng(seed)
    world = cliff_world(n_good, H, rng, detour=detour, n_traps=n_traps)
    mdp = world.mdp
    if p_expert is None:
        rho = np.full((mdp.S, mdp.A), 1.0 / (mdp.S * mdp.A))
    else:
        rho = behaviour_distribution(mdp, [world.behaviour_policy(p_expert)])
    model = EmpiricalModel(sample_offline_counts(mdp, rho, n_o, rng), lam)
    sigma = model.sigma(delta, sigma_form)
    es, ea = sample_expert_data(mdp, world.expert_policy(), n_e, rng)
    return Problem(world, rho, model, sigma, penalty(sigma, H), es, ea,
                   empirical_distribution(mdp.S, mdp.A, es, ea), delta)


def fit_policy(problem: Problem, method: str) -> np.ndarray:
    """The policy each method returns, shape (H, S, A)."""
    mdp = problem.mdp
    if method == "milo":
        return solve_lp(problem.model_mdp, problem.b, problem.d_e).policy
    if method == "milo_no_penalty":
        return solve_lp(problem.model_mdp, np.zeros_like(problem.b), problem.d_e).policy
    if method == "bc_expert":
        return behaviour_cloning(mdp.S, mdp.A, mdp.H, problem.expert_s, problem.expert_a)
    if method == "bc_offline_expert":
        n_sa = problem.model.n_sa
        os_, oa_ = np.nonzero(n_sa)
        reps = n_sa[os_, oa_]
        s = np.concatenate([problem.expert_s, np.repeat(os_, reps)])
        a = np.concatenate([problem.expert_a, np.repeat(oa_, reps)])
        return behaviour_cloning(mdp.S, mdp.A, mdp.H, s, a)
    raise ValueError(f"unknown method {method!r}; expected one of {METHODS}")


def loss_by_step(problem: Problem, pi: np.ndarray) -> np.ndarray:
    """Expected cost at each step minus the expert's, shape (H,); sums to the suboptimality."""
    mdp = problem.mdp
    step = lambda p: (occupancy(mdp, p) * mdp.cost).sum(axis=(1, 2))
    return step(pi) - step(problem.world.expert_policy())


def trap_probability(problem: Problem, pi: np.ndarray) -> float:
    """Probability that an episode takes a trap action (then stays in B)."""
    w = problem.world
    d = occupancy(w.mdp, pi)
    g = w.good
    return float(sum(d[:, g, w.roles[g, j]].sum() for j in range(2, w.roles.shape[1])))


def suboptimality(problem: Problem, pi: np.ndarray) -> float:
    """V^pi_{P,c} - V^{pi_e}_{P,c} in the true MDP."""
    return evaluate(problem.mdp, pi) - evaluate(problem.mdp, problem.world.expert_policy())


def loglog_slope(x, y) -> float:
    """Least-squares slope of log y against log x."""
    return float(np.polyfit(np.log(x), np.log(y), 1)[0])


@dataclass
class TabularConfig:
    """Sizes of every tabular experiment (see :func:`config_for_preset`)."""

    seeds: list = field(default_factory=lambda: list(range(10)))
    """Seeds; each draws a world (action roles), offline data and expert data."""
    lam: float = 1.0
    """lambda of P_hat = N(s',s,a) / (N(s,a) + lambda)."""
    delta: float = 0.1
    """Failure probability delta in sigma (Example 1) and in Theorem 1."""
    sigma_form: str = "hoeffding"
    """sigma used for the penalty: "hoeffding" (calibrated) or "paper" (Example 1 as printed)."""
    # chapter 2: horizon scaling (full coverage, fixed expert budget)
    horizons: list = field(default_factory=lambda: [4, 8, 16, 32])
    """Horizons H of the covariate-shift experiment."""
    hs_n_good: int = 20
    """Good states of the horizon-scaling cliff world."""
    hs_n_traps: int = 3
    """Trap actions per good state there."""
    hs_n_e: int = 60
    """Expert pairs, fixed for every H."""
    hs_n_o: int = 200_000
    """Offline transitions, (s, a) uniform over S x A."""
    # chapter 3: partial coverage
    pc_n_good: int = 10
    """Good states of the partial-coverage world (with detour)."""
    pc_H: int = 10
    """Horizon of the partial-coverage experiment."""
    pc_n_e: int = 20
    """Expert pairs."""
    pc_n_o: int = 2_000_000
    """Offline transitions from the behaviour policy."""
    pc_p_expert: float = 0.3
    """Behaviour policy: expert action w.p. p_expert, slip otherwise, never the trap."""
    # chapter 3: coverage and n_o sweeps against Theorem 1
    cs_n_good: int = 4
    """Good states of the (small) sweep world, where Theorem 1 is not vacuous."""
    cs_H: int = 5
    """Horizon of the sweeps."""
    cs_n_e: int = 500
    """Expert pairs in the sweeps."""
    cs_n_o: int = 3_000_000
    """Offline transitions in the coverage sweep."""
    cs_p_experts: list = field(default_factory=lambda: [0.9, 0.7, 0.5, 0.3, 0.15])
    """Behaviour quality levels of the coverage sweep (lower = larger C^{pi_e})."""
    cs_n_os: list = field(default_factory=lambda: [30_000, 100_000, 300_000, 1_000_000, 3_000_000])
    """n_o values of the n_o sweep (at p_expert = 0.5)."""
    game_iters: int = 1000
    """Iterations of the best-response / NPG game."""
    game_eta: float = 30.0
    """Step size of the game's mirror-descent step (units of the largest Q)."""


def config_for_preset(preset: str | None = None) -> TabularConfig:
    preset = get_preset(preset)
    if preset == "smoke":
        return TabularConfig()
    if preset == "cpu":
        return TabularConfig(seeds=list(range(30)), horizons=[4, 8, 16, 32, 64], game_iters=3000)
    return TabularConfig(seeds=list(range(100)), horizons=[4, 8, 16, 32, 64], game_iters=5000)


def horizon_scaling(cfg: TabularConfig) -> dict:
    """Chapter 2: BC and MILO suboptimality against H at a fixed expert budget."""
    res = {m: np.zeros((len(cfg.seeds), len(cfg.horizons))) for m in ("bc_expert", "milo")}
    for i, seed in enumerate(cfg.seeds):
        for j, H in enumerate(cfg.horizons):
            pb = make_problem(seed, n_good=cfg.hs_n_good, H=H, n_e=cfg.hs_n_e, n_o=cfg.hs_n_o,
                              lam=cfg.lam, delta=cfg.delta, detour=False, n_traps=cfg.hs_n_traps,
                              sigma_form=cfg.sigma_form)
            for m in res:
                res[m][i, j] = suboptimality(pb, fit_policy(pb, m))
    bc, milo = res["bc_expert"].mean(0), res["milo"].mean(0)
    return {"horizons": list(cfg.horizons), "bc": bc, "milo": milo,
            "bc_std": res["bc_expert"].std(0, ddof=1), "milo_std": res["milo"].std(0, ddof=1),
            "bc_slope": loglog_slope(cfg.horizons, bc), "milo_slope": loglog_slope(cfg.horizons, milo),
            "n_e": cfg.hs_n_e, "n_o": cfg.hs_n_o}


def partial_coverage(cfg: TabularConfig, n_o: int | None = None, n_e: int | None = None,
                     p_expert: float | None = None, lam: float | None = None,
                     seeds=None) -> dict:
    """Chapter 3: the four methods under partial coverage (trap never in the data)."""
    seeds = cfg.seeds if seeds is None else seeds
    vals = {m: [] for m in METHODS}
    p_trap = {m: [] for m in METHODS}
    C, last_share = [], []
    for seed in seeds:
        pb = make_problem(seed, n_good=cfg.pc_n_good, H=cfg.pc_H,
                          n_e=cfg.pc_n_e if n_e is None else n_e,
                          n_o=cfg.pc_n_o if n_o is None else n_o,
                          lam=cfg.lam if lam is None else lam, delta=cfg.delta, detour=True,
                          p_expert=cfg.pc_p_expert if p_expert is None else p_expert,
                          sigma_form=cfg.sigma_form)
        for m in METHODS:
            pi = fit_policy(pb, m)
            vals[m].append(suboptimality(pb, pi))
            p_trap[m].append(trap_probability(pb, pi))
            if m == "milo":
                steps = loss_by_step(pb, pi)
                last_share.append(steps[-1] / steps.sum() if steps.sum() > 1e-12 else 0.0)
        C.append(concentrability(average_occupancy(pb.mdp, pb.world.expert_policy()), pb.rho))
    out = {m: _mean_std(v) for m, v in vals.items()}
    out["C_pie"] = float(np.mean(C))
    out["p_trap"] = {m: float(np.mean(v)) for m, v in p_trap.items()}
    out["milo_last_step_share"] = float(np.mean(last_share))
    out["per_seed"] = {m: v for m, v in vals.items()}
    return out


def penalty_shares(cfg: TabularConfig, seeds=None) -> list:
    """Per seed of the partial-coverage problem: E_d[b]'s share of MILO's optimal objective
    E_d[b] + sum (d - d_e)_+ (eq. (1), with d the LP policy's occupancy in the model), the tabular
    counterpart of lambda b's share of the practical loop's charge."""
    from ..engine.penalties import penalty_share
    out = []
    for seed in cfg.seeds if seeds is None else seeds:
        pb = make_problem(seed, n_good=cfg.pc_n_good, H=cfg.pc_H, n_e=cfg.pc_n_e, n_o=cfg.pc_n_o, lam=cfg.lam,
                          delta=cfg.delta, detour=True, p_expert=cfg.pc_p_expert, sigma_form=cfg.sigma_form)
        d = occupancy(pb.model_mdp, fit_policy(pb, "milo")).mean(axis=0)
        out.append(penalty_share(0.5, float((d * pb.b).sum()), float(np.clip(d - pb.d_e, 0, None).sum())))
    return out


def _sweep_point(cfg: TabularConfig, seed: int, n_o: int, p_expert: float) -> tuple:
    pb = make_problem(seed, n_good=cfg.cs_n_good, H=cfg.cs_H, n_e=cfg.cs_n_e, n_o=n_o,
                      lam=cfg.lam, delta=cfg.delta, detour=True, p_expert=p_expert,
                      sigma_form=cfg.sigma_form)
    d_pie = average_occupancy(pb.mdp, pb.world.expert_policy())
    bound = theorem1_bound(d_pie, pb.sigma, cfg.cs_H, cfg.cs_n_e, cfg.delta,
                           log_card_indicator_class(pb.mdp.S, pb.mdp.A))
    return (suboptimality(pb, fit_policy(pb, "milo")), bound, concentrability(d_pie, pb.rho))


def _sweep(cfg: TabularConfig, points) -> dict:
    milo, milo_std, bound, err_o, err_e, C = [], [], [], [], [], []
    for n_o, p in points:
        r = [_sweep_point(cfg, seed, n_o, p) for seed in cfg.seeds]
        sub = np.array([x[0] for x in r])
        milo.append(sub.mean())
        milo_std.append(sub.std(ddof=1))
        bound.append(np.mean([x[1]["bound"] for x in r]))
        err_o.append(np.mean([x[1]["err_o"] for x in r]))
        err_e.append(np.mean([x[1]["err_e"] for x in r]))
        C.append(np.mean([x[2] for x in r]))
    return {"C_pie": C, "milo": milo, "milo_std": milo_std, "bound": bound,
            "err_o": err_o, "err_e": err_e}


def coverage_sweep(cfg: TabularConfig) -> dict:
    """MILO against Theorem 1's bound as coverage worsens (C^{pi_e} grows)."""
    out = _sweep(cfg, [(cfg.cs_n_o, p) for p in cfg.cs_p_experts])
    out["p_expert"] = list(cfg.cs_p_experts)
    return out


def n_o_sweep(cfg: TabularConfig) -> dict:
    """MILO against Theorem 1's bound as the offline data grows (p_expert = 0.5)."""
    out = _sweep(cfg, [(n, 0.5) for n in cfg.cs_n_os])
    out["n_o"] = list(cfg.cs_n_os)
    return out


def solver_agreement(cfg: TabularConfig, record_every: int = 10) -> dict:
    """LP optimum against the game's final objective on the partial-coverage problems."""
    gaps, curve = [], None
    for seed in cfg.seeds:
        pb = make_problem(seed, n_good=cfg.pc_n_good, H=cfg.pc_H, n_e=cfg.pc_n_e, n_o=cfg.pc_n_o,
                          lam=cfg.lam, delta=cfg.delta, detour=True, p_expert=cfg.pc_p_expert,
                          sigma_form=cfg.sigma_form)
        lp = solve_lp(pb.model_mdp, pb.b, pb.d_e)
        game = solve_game(pb.model_mdp, pb.b, pb.d_e, iters=cfg.game_iters, eta=cfg.game_eta,
                          record_every=record_every)
        gaps.append(game.objective - lp.objective)
        if curve is None:
            curve = {"iteration": game.history["iteration"],
                     "iterate_gap": game.history["objective"] - lp.objective,
                     "best_gap": game.history["best"] - lp.objective,
                     "average_gap": game.history["average"] - lp.objective}
    return {"max_abs_objective_gap": float(np.max(np.abs(gaps))), "gaps": gaps,
            "curve_seed0": curve, "iterations": cfg.game_iters}


def config_dict(cfg: TabularConfig) -> dict:
    return asdict(cfg)


def calibration(cfg: TabularConfig, n_os=(2_000, 20_000, 200_000, 2_000_000)) -> dict:
    """How often ||P_hat - P||_1 > min(sigma, 2) somewhere (Assumption 2 fails), per form of sigma.

    Assumption 2 asks that it hold for all (s, a) at once with probability 1 - delta, so the
    fraction of draws with any violation should be at most delta.
    """
    out = {"delta": cfg.delta, "n_o": list(n_os)}
    for form in ("paper", "hoeffding"):
        any_rate, pair_rate = [], []
        for n_o in n_os:
            v, r = [], []
            for seed in cfg.seeds:
                pb = make_problem(seed, n_good=cfg.pc_n_good, H=cfg.pc_H, n_e=cfg.pc_n_e, n_o=n_o,
                                  lam=cfg.lam, delta=cfg.delta, detour=True, p_expert=cfg.pc_p_expert)
                bad = l1_model_error(pb.model, pb.mdp.P) > np.minimum(pb.model.sigma(cfg.delta, form), 2.0)
                v.append(bool(bad.any()))
                r.append(float(bad.mean()))
            any_rate.append(float(np.mean(v)))
            pair_rate.append(float(np.mean(r)))
        out[form] = {"any_violation_rate": any_rate, "pair_violation_rate": pair_rate}
    return out
