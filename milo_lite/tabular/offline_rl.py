"""The paper's specialisation to offline RL on the random MDPs: the cost c is known, and the same
pessimistic model gives

    pi_RL = argmin_pi E_{d^pi_{P_hat}}[c + b],       (paper, Section "Specialization to offline RL")
    V^{pi_RL}_{P,c} - V^{pi*}_{P,c} <= (6 H^2 + 2 H) E_{d^{pi*}_P}[min(sigma, 1)]   (Theorem "Bounds for RL"),

with the pi*-concentrability in place of pi_e's.  With a table the argmin is backward induction in
the model; the model's missing mass is treated as in MILO's variants (``random_mdps.Variant``:
"leave" the sub-stochastic P_hat, "halt" an absorbing unknown state of maximal cost).
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np

from .baselines import behaviour_cloning
from .mdp import TabularMDP, average_occupancy, concentrability, evaluate, sample_expert_data, sample_offline_counts
from .milo import empirical_distribution
from .model import EmpiricalModel, penalty
from ..stats import mean_se
from .random_mdps import WORLD_KNOBS, MapConfig, Variant, draw, halt_mdp, milo_policy, plan, random_world


def rl_bound(d_star: np.ndarray, sigma: np.ndarray, H: int) -> float:
    """(6 H^2 + 2 H) E_{d^{pi*}}[min(sigma, 1)]; ``d_star`` is pi*'s average occupancy in the true MDP."""
    d_star, sigma = np.asarray(d_star, float), np.asarray(sigma, float)
    if d_star.shape != sigma.shape:
        raise ValueError(f"d^pi* {d_star.shape} and sigma {sigma.shape} must have the same shape")
    return float((6 * H**2 + 2 * H) * (d_star * np.minimum(sigma, 1.0)).sum())


def offline_rl_policy(mdp: TabularMDP, model: EmpiricalModel, sigma: np.ndarray, variant: Variant) -> np.ndarray:
    """argmin_pi V^pi_{P_hat, c + b} with the known cost c = mdp.cost and b = scale * H min(sigma, 2),
    shape (H, S, A) over the true states.  "halt": the unknown state costs 1 (the largest c) plus the
    largest penalty, scale * 2H, at every step it is occupied."""
    b = variant.penalty_scale * penalty(sigma, mdp.H)
    if variant.missing == "leave":
        return plan(model.P_hat, mdp.cost + b, mdp.H)
    cost = np.vstack([mdp.cost + b, np.full((1, mdp.A), 1.0 + variant.penalty_scale * 2.0 * mdp.H)])
    return plan(halt_mdp(model, mdp).P, cost, mdp.H)[:, :mdp.S]


RL_VARIANTS = (Variant("leave", 1.0), Variant("leave", 0.0), Variant("halt", 1.0), Variant("halt", 0.0))
MILO_VARIANT = Variant("halt", 1.0)


def one_mdp(cfg: MapConfig, seed: int, variants=RL_VARIANTS) -> dict:
    """Suboptimality V^pi - V^{pi*} in the true MDP of offline RL (each variant), MILO (HALT, the
    theory's penalty), BC on the expert pairs and the behaviour policy, on MDP ``seed``'s data (the
    expert is pi*), with the RL bound and C^{pi*}."""
    w, rho, model, sigma, es, ea = draw(cfg, seed)
    mdp = w.mdp
    v_star = evaluate(mdp, w.expert)
    sub = lambda pi: evaluate(mdp, pi) - v_star    # noqa: E731
    # the behaviour policy: rho's conditional over actions (uniform where rho never visits)
    beh = np.where(rho.sum(1, keepdims=True) > 0, rho / np.maximum(rho.sum(1, keepdims=True), 1e-300), 1.0 / mdp.A)
    d_star = average_occupancy(mdp, w.expert)
    milo_pi, _ = milo_policy(mdp, model, sigma, empirical_distribution(mdp.S, mdp.A, es, ea), MILO_VARIANT)
    return {"rl": {v.name: sub(offline_rl_policy(mdp, model, sigma, v)) for v in variants},
            "milo": sub(milo_pi), "bc": sub(behaviour_cloning(mdp.S, mdp.A, mdp.H, es, ea)),
            "behaviour": sub(np.broadcast_to(beh, (mdp.H, mdp.S, mdp.A))),
            "bound": rl_bound(d_star, sigma, mdp.H), "C_pistar": concentrability(d_star, rho)}


def cell(cfg: MapConfig, variants=RL_VARIANTS, **knobs) -> dict:
    """``cfg`` with ``knobs`` changed, over cfg.n_mdps MDPs (seeds 0, 1, ...): per method the mean
    suboptimality and its standard error, per MDP; for each penalised variant the paired difference
    with its unpenalised twin; the bound over H and the share of MDPs where it is vacuous (>= H)."""
    c = replace(cfg, **knobs)
    runs = [one_mdp(c, seed, variants) for seed in range(c.n_mdps)]
    per = {f"rl, {v.name}": np.array([r["rl"][v.name] for r in runs]) for v in variants}
    per.update({k: np.array([r[k] for r in runs]) for k in ("milo", "bc", "behaviour")})
    out = {"knobs": knobs, "methods": {}}
    for k, x in per.items():
        mean, se = mean_se(x)
        out["methods"][k] = {"mean": mean, "se": se, "per_mdp": x.tolist()}
    out["penalty_gain"] = {}
    for v in variants:
        if v.penalty_scale > 0:
            twin = Variant(v.missing, 0.0)
            if twin in variants:
                d = per[f"rl, {twin.name}"] - per[f"rl, {v.name}"]        # > 0: the penalty helps
                mean, se = mean_se(d)
                out["penalty_gain"][v.missing] = {"mean": mean, "se": se, "better": int((d > 1e-9).sum()),
                                                  "worse": int((d < -1e-9).sum())}
    bound = np.array([r["bound"] for r in runs])
    rl_pen = per[f"rl, {variants[0].name}"]
    out["bound_over_H"] = float((bound / c.H).mean())
    out["vacuous_share"] = float((bound >= c.H).mean())
    out["under_bound"] = int((rl_pen <= bound + 1e-9).sum())
    out["n_mdps"] = c.n_mdps
    out["C_pistar"] = float(np.mean([r["C_pistar"] for r in runs]))
    return out


# ---- whose coverage: pi* for offline RL, pi_e for MILO ----------------------------------------

COVERAGE_DATA = ("covers_pi_e", "covers_pi_star")


def suboptimal_expert(mdp: TabularMDP, rng: np.random.Generator, noise: float) -> np.ndarray:
    """An expert that is not pi*: the optimal policy for the cost plus uniform noise in [0, noise) on
    every pair (a demonstrator with its own preferences); deterministic, shape (H, S, A)."""
    if noise <= 0:
        raise ValueError(f"noise must be > 0 (noise 0 is pi* itself), got {noise}")
    return plan(mdp.P, mdp.cost + noise * rng.random(mdp.cost.shape), mdp.H)


def covering(mdp: TabularMDP, cover: np.ndarray, avoid: np.ndarray, rng: np.random.Generator, *,
             weight: float = 0.5, other_share: float = 0.25) -> np.ndarray:
    """rho = w d^{cover} + (1 - w) uniform over a random ``other_share`` of the pairs that neither policy
    takes: the data cover ``cover`` and, of ``avoid``, only the pairs the two policies share."""
    d_c, d_a = average_occupancy(mdp, cover), average_occupancy(mdp, avoid)
    others = np.flatnonzero((d_c.ravel() <= 1e-12) & (d_a.ravel() <= 1e-12))
    u = np.zeros(d_c.size)
    if len(others):
        pick = rng.choice(others, max(1, int(round(other_share * len(others)))), replace=False)
        u[pick] = 1.0 / len(pick)
    else:
        weight = 1.0
    return weight * d_c + (1 - weight) * u.reshape(d_c.shape)


def coverage_mdp(cfg: MapConfig, seed: int, noise: float = 0.5, missing: str = "leave") -> dict:
    """On MDP ``seed`` (the random family of ``cfg``) with an expert pi_e that is not pi*
    (:func:`suboptimal_expert`): for data covering pi_e but not pi*, and data covering pi* but not
    pi_e (same size, same share of other pairs), the suboptimality V^pi - V^{pi*} of offline RL with
    and without b (``missing``: the paper's "leave" or "halt"), MILO (HALT, the theory's penalty, n_e
    pairs of pi_e), BC on those pairs,
    the expert and the behaviour policy, with C^{pi*} and C^{pi_e} of the data, and the share of
    (good state, step) pairs where pi_e differs from pi*."""
    rng = np.random.default_rng([seed, 29])
    w = random_world(rng, **{k: getattr(cfg, k) for k in WORLD_KNOBS})
    mdp, star = w.mdp, w.expert
    pi_e = suboptimal_expert(mdp, rng, noise)
    v_star = evaluate(mdp, star)
    sub = lambda pi: evaluate(mdp, pi) - v_star    # noqa: E731
    es, ea = sample_expert_data(mdp, pi_e, cfg.n_e, rng)
    d_e = empirical_distribution(mdp.S, mdp.A, es, ea)
    d_star, d_pie = average_occupancy(mdp, star), average_occupancy(mdp, pi_e)
    out = {"expert": sub(pi_e), "bc": sub(behaviour_cloning(mdp.S, mdp.A, mdp.H, es, ea)),
           # share of (good state, step) pairs where pi_e acts otherwise than pi* (in bad states every action costs 1)
           "differs": float((np.abs(star - pi_e).sum(-1) > 0)[:, :w.n_good].mean())}
    for name, (cover, avoid) in zip(COVERAGE_DATA, ((pi_e, star), (star, pi_e))):
        rho = covering(mdp, cover, avoid, rng, weight=cfg.expert_weight, other_share=cfg.other_share)
        model = EmpiricalModel(sample_offline_counts(mdp, rho, cfg.n_o, rng), cfg.lam)
        sigma = model.sigma(cfg.delta)
        beh = np.where(rho.sum(1, keepdims=True) > 0, rho / np.maximum(rho.sum(1, keepdims=True), 1e-300), 1.0 / mdp.A)
        milo_pi, _ = milo_policy(mdp, model, sigma, d_e, MILO_VARIANT)
        out[name] = {"rl": sub(offline_rl_policy(mdp, model, sigma, Variant(missing, 1.0))),
                     "rl_no_penalty": sub(offline_rl_policy(mdp, model, sigma, Variant(missing, 0.0))),
                     "milo": sub(milo_pi), "behaviour": sub(np.broadcast_to(beh, (mdp.H, mdp.S, mdp.A))),
                     "C_pistar": concentrability(d_star, rho), "C_pie": concentrability(d_pie, rho)}
    return out


def coverage_cell(cfg: MapConfig, noise: float = 0.5, missing: str = "leave") -> dict:
    """:func:`coverage_mdp` over cfg.n_mdps MDPs: per data and method the mean suboptimality, its
    standard error and the per-MDP values; the expert's and BC's the same way."""
    runs = [coverage_mdp(cfg, seed, noise, missing) for seed in range(cfg.n_mdps)]
    stat = lambda x: dict(zip(("mean", "se"), mean_se(np.asarray(x))), per_mdp=list(map(float, x)))   # noqa: E731
    out = {k: stat([r[k] for r in runs]) for k in ("expert", "bc", "differs")}
    for name in COVERAGE_DATA:
        out[name] = {k: stat([r[name][k] for r in runs]) for k in ("rl", "rl_no_penalty", "milo", "behaviour")}
        for k in ("C_pistar", "C_pie"):
            out[name][k] = [float(r[name][k]) for r in runs]
    out["n_mdps"], out["noise"], out["missing"] = cfg.n_mdps, noise, missing
    return out
