"""Random finite-horizon MDPs with knobs for what makes covariate shift bite, and a map of
MILO's suboptimality minus behaviour cloning's over those knobs.

The family (:func:`random_world`): ``n_good`` good states and ``n_bad`` bad ones.  At a good
state every action moves to a Dirichlet-random distribution over the good states, except one
*risky* action per state (drawn at random), which moves to the bad states with probability
``risk``.  Bad states cost 1 whatever the action; a bad state stays among the bad states with
probability ``stickiness`` and returns to the good states otherwise, so ``stickiness`` is the
knob of recoverability: 0 makes every mistake cost one step, 1 makes the bad states absorbing
(the cliff world's trap).  The other good state-actions cost uniform random amounts in [0, 1] (the
risky one costs 1, so the expert never takes it); the expert is the optimal policy.  ``risk = 0`` gives plain Dirichlet-random MDPs, where no mistake
compounds.

The offline distribution (:func:`offline_distribution`) mixes the expert's occupancy (weight
``expert_weight``, so C^{pi_e} <= 1 / expert_weight) with the uniform distribution over a random
share ``other_share`` of the state-action pairs the expert never takes.

MILO's variants (:class:`Variant`) differ in how the model treats its missing mass
lambda / (N(s, a) + lambda) and in the penalty's scale:

* ``missing="leave"``: the paper's sub-stochastic P_hat, the missing mass leaves the episode and
  collects no further cost;
* ``missing="halt"``: the missing mass moves to an absorbing unknown state charged the maximal
  cost, f = 1 (the expert is never there) plus the largest penalty, scale * 2H (MOReL's HALT);
* ``penalty_scale``: b = scale * H min(sigma, 2); 1 is the theory's penalty, 0.01 a practical
  lambda * b, 0 no penalty.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from ..presets import get_preset
from ..stats import mean_se
from .baselines import behaviour_cloning
from .bounds import log_card_indicator_class, theorem1_bound
from .mdp import (TabularMDP, average_occupancy, concentrability, evaluate, sample_expert_data, sample_offline_counts)
from .milo import empirical_distribution, solve_lp
from .model import EmpiricalModel, penalty


@dataclass(frozen=True)
class RandomWorld:
    mdp: TabularMDP
    n_good: int
    risky: np.ndarray       # (n_good,): the risky action of each good state
    expert: np.ndarray      # (H, S, A): the optimal (deterministic, non-stationary) policy


def optimal_policy(mdp: TabularMDP) -> np.ndarray:
    """argmin_pi V^pi by backward induction; deterministic, ties to the lowest action index."""
    return plan(mdp.P, mdp.cost, mdp.H)


def plan(P: np.ndarray, cost: np.ndarray, H: int) -> np.ndarray:
    """Backward induction for a (possibly sub-stochastic) kernel P (S, A, S) and any cost (S, A):
    the deterministic argmin policy, shape (H, S, A), ties to the lowest action index."""
    S, A = cost.shape
    V = np.zeros(S)
    pi = np.zeros((H, S, A))
    for t in range(H - 1, -1, -1):
        Q = cost + P @ V
        best = Q.argmin(axis=1)
        pi[t, np.arange(S), best] = 1.0
        V = Q[np.arange(S), best]
    return pi


def random_world(rng: np.random.Generator, *, n_good: int = 16, n_bad: int = 4, A: int = 4, H: int = 20,
                 stickiness: float = 1.0, risk: float = 0.9, concentration: float = 1.0) -> RandomWorld:
    """One draw of the family described in the module docstring."""
    if n_good < 1 or n_bad < 1 or A < 2:
        raise ValueError(f"need n_good >= 1, n_bad >= 1, A >= 2; got {n_good}, {n_bad}, {A}")
    for name, v in (("stickiness", stickiness), ("risk", risk)):
        if not 0 <= v <= 1:
            raise ValueError(f"{name} must lie in [0, 1], got {v}")
    if concentration <= 0:
        raise ValueError(f"concentration must be > 0, got {concentration}")
    S = n_good + n_bad
    G, B = np.arange(n_good), np.arange(n_good, S)
    P = np.zeros((S, A, S))
    P[:n_good, :, G] = rng.dirichlet(np.full(n_good, concentration), size=(n_good, A))
    risky = rng.integers(0, A, n_good)
    into_bad = rng.dirichlet(np.full(n_bad, concentration), size=n_good)
    P[G, risky] *= 1 - risk
    P[G[:, None], risky[:, None], B[None, :]] = risk * into_bad
    P[n_good:, :, B] = stickiness * rng.dirichlet(np.full(n_bad, concentration), size=(n_bad, A))
    P[n_good:, :, G] = (1 - stickiness) * rng.dirichlet(np.full(n_good, concentration), size=(n_bad, A))
    cost = np.ones((S, A))
    cost[:n_good] = rng.random((n_good, A))
    cost[G, risky] = 1.0        # the expert never takes it, not even at the last step
    d0 = np.zeros(S)
    d0[:n_good] = 1.0 / n_good
    mdp = TabularMDP(P, cost, d0, H)
    return RandomWorld(mdp, n_good, risky, optimal_policy(mdp))


def offline_distribution(world: RandomWorld, rng: np.random.Generator, *, expert_weight: float = 0.5,
                         other_share: float = 0.25) -> np.ndarray:
    """rho = w d^{pi_e} + (1 - w) uniform over a random ``other_share`` of the pairs pi_e never takes."""
    if not 0 < expert_weight <= 1:
        raise ValueError(f"expert_weight must lie in (0, 1], got {expert_weight}")
    if not 0 < other_share <= 1:
        raise ValueError(f"other_share must lie in (0, 1], got {other_share}")
    d_e = average_occupancy(world.mdp, world.expert)
    others = np.flatnonzero(d_e.ravel() <= 1e-12)
    pick = rng.choice(others, max(1, int(round(other_share * len(others)))), replace=False)
    u = np.zeros(d_e.size)
    u[pick] = 1.0 / len(pick)
    return expert_weight * d_e + (1 - expert_weight) * u.reshape(d_e.shape)


@dataclass(frozen=True)
class Variant:
    """How MILO's model treats its missing mass, and the penalty's scale (module docstring)."""

    missing: str = "leave"
    penalty_scale: float = 1.0

    def __post_init__(self):
        if self.missing not in ("leave", "halt"):
            raise ValueError(f"missing must be 'leave' or 'halt', got {self.missing!r}")
        if not self.penalty_scale >= 0:
            raise ValueError(f"penalty_scale must be >= 0, got {self.penalty_scale}")

    @property
    def name(self) -> str:
        return f"{self.missing}, b x {self.penalty_scale:g}"


VARIANTS = tuple(Variant(m, s) for m in ("leave", "halt") for s in (1.0, 0.01, 0.0))


def milo_policy(mdp: TabularMDP, model: EmpiricalModel, sigma: np.ndarray, d_e: np.ndarray,
                variant: Variant) -> tuple:
    """The exact MILO policy (LP) of one variant, shape (H, S, A) over the true states, and the
    share of the model's probability mass that has left (``leave``) or sits in the unknown
    state (``halt``) at the last step under that policy."""
    b = variant.penalty_scale * penalty(sigma, mdp.H)
    if variant.missing == "leave":
        lp = solve_lp(model.as_mdp(mdp), b, d_e)
        return lp.policy, float(1.0 - lp.occupancy[-1].sum())
    S, A, H = mdp.S, mdp.A, mdp.H
    b_halt = np.vstack([b, np.full((1, A), variant.penalty_scale * 2.0 * H)])   # the largest penalty
    d_e_halt = np.vstack([d_e, np.zeros((1, A))])                                 # the expert is never there
    lp = solve_lp(halt_mdp(model, mdp), b_halt, d_e_halt)
    return lp.policy[:, :S], float(lp.occupancy[-1, S].sum())


def halt_mdp(model: EmpiricalModel, mdp: TabularMDP) -> TabularMDP:
    """The model with one more state, S (the unknown, MOReL's HALT): P_hat(S | s, a) is the missing
    mass lambda / (N(s, a) + lambda), and S absorbs.  The cost is zeros: MILO's cost is f + b."""
    S, A = mdp.S, mdp.A
    P = np.zeros((S + 1, A, S + 1))
    P[:S, :, :S] = model.P_hat
    P[:S, :, S] = model.missing_mass
    P[S, :, S] = 1.0
    return TabularMDP(P, np.zeros((S + 1, A)), np.append(mdp.d0, 0.0), mdp.H)


@dataclass
class MapConfig:
    """Sizes of the map (see :func:`config_for_preset`); knobs not swept take these values."""

    n_mdps: int = 20
    """MDPs per cell (the same seeds in every cell)."""
    n_good: int = 16
    """Good states."""
    n_bad: int = 4
    """Bad states (cost 1)."""
    A: int = 4
    """Actions."""
    risk: float = 0.9
    """Probability that a good state's risky action moves to the bad states."""
    concentration: float = 1.0
    """Dirichlet concentration of every transition distribution (small = near-deterministic)."""
    H: int = 20
    """Horizon."""
    stickiness: float = 1.0
    """Probability that a bad state stays among the bad states (1: absorbing)."""
    expert_weight: float = 0.5
    """Share of the expert's occupancy in the offline distribution."""
    other_share: float = 0.25
    """Share of the pairs the expert never takes that the rest of the offline data covers."""
    n_e: int = 40
    """Expert pairs."""
    n_o: int = 20_000
    """Offline transitions."""
    lam: float = 1.0
    """lambda of P_hat."""
    delta: float = 0.1
    """delta of sigma and of Theorem 1."""
    maps: dict = field(default_factory=lambda: {
        "stickiness_x_H": {"stickiness": [0.0, 0.5, 0.9, 1.0], "H": [10, 20, 40]},
        "stickiness_x_n_e": {"stickiness": [0.0, 0.5, 0.9, 1.0], "n_e": [10, 40, 160, 640]}})
    """Two-knob maps: name -> {row knob: values, column knob: values}."""
    slices: dict = field(default_factory=lambda: {
        "risk": [0.0, 0.3, 0.9], "expert_weight": [0.1, 0.3, 0.5, 0.9], "n_o": [2_000, 20_000, 200_000]})
    """One-knob slices through the default point."""


WORLD_KNOBS = ("n_good", "n_bad", "A", "H", "stickiness", "risk", "concentration")


def config_for_preset(preset: str | None = None) -> MapConfig:
    preset = get_preset(preset)
    if preset == "smoke":
        return MapConfig(n_mdps=6, maps={"stickiness_x_H": {"stickiness": [0.0, 1.0], "H": [10, 40]}},
                         slices={"n_e": [40, 640]})
    if preset == "cpu":
        return MapConfig(n_mdps=30)
    return MapConfig(n_mdps=100)


def draw(cfg: MapConfig, seed: int) -> tuple:
    """MDP ``seed``'s world, offline distribution, model, sigma and expert pairs, in that order
    from one generator (every experiment on the random MDPs starts here)."""
    rng = np.random.default_rng(seed)
    w = random_world(rng, **{k: getattr(cfg, k) for k in WORLD_KNOBS})
    rho = offline_distribution(w, rng, expert_weight=cfg.expert_weight, other_share=cfg.other_share)
    model = EmpiricalModel(sample_offline_counts(w.mdp, rho, cfg.n_o, rng), cfg.lam)
    es, ea = sample_expert_data(w.mdp, w.expert, cfg.n_e, rng)
    return w, rho, model, model.sigma(cfg.delta), es, ea


def one_mdp(cfg: MapConfig, seed: int, variants=VARIANTS) -> dict:
    """Suboptimality V^pi - V^{pi_e} (true MDP) of BC and each variant on MDP ``seed`` under ``cfg``,
    with Theorem 1's bound and C^{pi_e}."""
    w, rho, model, sigma, es, ea = draw(cfg, seed)
    mdp = w.mdp
    d_e = empirical_distribution(mdp.S, mdp.A, es, ea)
    v_e = evaluate(mdp, w.expert)
    sub = lambda pi: evaluate(mdp, pi) - v_e    # noqa: E731
    d_pie = average_occupancy(mdp, w.expert)
    bound = theorem1_bound(d_pie, sigma, mdp.H, cfg.n_e, cfg.delta, log_card_indicator_class(mdp.S, mdp.A))
    milo, lost = {}, {}
    for v in variants:
        pi, lost[v.name] = milo_policy(mdp, model, sigma, d_e, v)
        milo[v.name] = sub(pi)
    return {"bc": sub(behaviour_cloning(mdp.S, mdp.A, mdp.H, es, ea)), "milo": milo, "model_mass_lost": lost,
            "bound": bound["bound"], "err_o": bound["err_o"], "err_e": bound["err_e"],
            "C_pie": concentrability(d_pie, rho)}


def cell(cfg: MapConfig, variants=VARIANTS, **knobs) -> dict:
    """One cell of the map: ``cfg`` with ``knobs`` changed, over cfg.n_mdps MDPs (seeds 0, 1, ...).
    Per variant: MILO's mean suboptimality, and the paired difference MILO - BC with its standard
    error (negative: MILO better); the best variant by that difference."""
    from dataclasses import replace
    c = replace(cfg, **knobs)
    runs = [one_mdp(c, seed, variants) for seed in range(c.n_mdps)]
    bc = np.array([r["bc"] for r in runs])
    out = {"knobs": knobs, "bc": dict(zip(("mean", "se"), mean_se(bc))), "variants": {}}
    for v in variants:
        m = np.array([r["milo"][v.name] for r in runs])
        mean, se = mean_se(m)
        dm, dse = mean_se(m - bc)
        out["variants"][v.name] = {"mean": mean, "se": se, "diff_mean": dm, "diff_se": dse,
                                   "milo_better": int((m < bc - 1e-9).sum()), "per_mdp": m.tolist(),
                                   "model_mass_lost": float(np.mean([r["model_mass_lost"][v.name] for r in runs]))}
    out["bc"]["per_mdp"] = bc.tolist()
    out["best_variant"] = min(out["variants"], key=lambda k: out["variants"][k]["diff_mean"])
    bound_over_H = np.array([r["bound"] / c.H for r in runs])
    out["bound_over_H"] = float(bound_over_H.mean())
    out["err_e_over_H"] = float(np.mean([r["err_e"] / c.H for r in runs]))
    out["vacuous_share"] = float((bound_over_H >= 1).mean())    # suboptimality never exceeds H
    out["C_pie"] = float(np.mean([r["C_pie"] for r in runs]))
    return out


def knob_map(cfg: MapConfig, variants=VARIANTS, progress: bool = True, log=None) -> dict:
    """Every map and slice of ``cfg``, each cell over cfg.n_mdps MDPs; ``log(row)`` gets one
    dict per finished cell."""
    jobs = []
    for name, grid in cfg.maps.items():
        (rk, rows), (ck, cols) = grid.items()
        jobs += [("maps", name, {rk: r, ck: c}) for r in rows for c in cols]
    jobs += [("slices", name, {name: v}) for name, vals in cfg.slices.items() for v in vals]
    it = jobs
    if progress:
        from tqdm.auto import tqdm
        it = tqdm(jobs, desc="cells")
    out = {"maps": {name: {"rows": dict([next(iter(g.items()))]), "cols": dict([list(g.items())[1]]),
                           "cells": []} for name, g in cfg.maps.items()},
           "slices": {name: [] for name in cfg.slices}}
    for kind, name, knobs in it:
        c = cell(cfg, variants, **knobs)
        (out["maps"][name]["cells"] if kind == "maps" else out["slices"][name]).append(c)
        if log is not None:
            log({"kind": kind, "name": name, "knobs": knobs, "best_variant": c["best_variant"],
                 "best_diff": c["variants"][c["best_variant"]]["diff_mean"]})
    out["config"] = asdict(cfg)
    out["variants"] = [asdict(v) | {"name": v.name} for v in variants]
    return out


def map_matrix(m: dict, key=lambda c: c["variants"][c["best_variant"]]["diff_mean"]) -> np.ndarray:
    """A map's cells as a (rows, cols) array of ``key(cell)`` (default: the best variant's MILO - BC)."""
    (_, rows), (_, cols) = next(iter(m["rows"].items())), next(iter(m["cols"].items()))
    return np.array([key(c) for c in m["cells"]], float).reshape(len(rows), len(cols))
