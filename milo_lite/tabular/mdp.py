"""Finite-horizon tabular MDPs: exact evaluation, occupancy measures, data sampling.

Notation follows the paper's Setting section: states S, actions A, horizon H,
transition P(s'|s,a), initial distribution d0 and a cost c(s,a) in [0, 1].
Policies are non-stationary arrays ``pi[t, s, a]`` of shape (H, S, A); a
stationary (S, A) policy is broadcast over time.  Values are expected
*cumulative* costs, V^pi = E[sum_{t=1}^H c(s_t, a_t)], so that
V^pi = H * E_{d^pi}[c] with d^pi the average occupancy (1/H) sum_t d_t^pi.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

_TOL = 1e-8


def check_kernel(P: np.ndarray, name: str = "P", substochastic: bool = False) -> np.ndarray:
    """Validate a transition kernel of shape (S, A, S); return it as float64."""
    P = np.asarray(P, dtype=float)
    if P.ndim != 3 or P.shape[0] != P.shape[2]:
        raise ValueError(f"{name} must have shape (S, A, S), got {P.shape}")
    if not np.all(np.isfinite(P)) or np.any(P < -_TOL):
        raise ValueError(f"{name} has negative or non-finite entries")
    rows = P.sum(axis=2)
    if substochastic:
        if np.any(rows > 1 + 1e-6):
            bad = np.unravel_index(np.argmax(rows), rows.shape)
            raise ValueError(f"{name}(.|s,a) sums to {rows[bad]:.6f} > 1 at (s,a)={bad}")
    elif not np.allclose(rows, 1.0, atol=1e-6):
        bad = np.unravel_index(np.argmax(np.abs(rows - 1)), rows.shape)
        raise ValueError(f"{name}(.|s,a) must sum to 1; sums to {rows[bad]:.6f} at (s,a)={bad}")
    return P


def check_distribution(p: np.ndarray, name: str, shape: tuple | None = None) -> np.ndarray:
    p = np.asarray(p, dtype=float)
    if shape is not None and p.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {p.shape}")
    if not np.all(np.isfinite(p)) or np.any(p < -_TOL):
        raise ValueError(f"{name} has negative or non-finite entries")
    if not np.isclose(p.sum(), 1.0, atol=1e-6):
        raise ValueError(f"{name} must sum to 1, sums to {p.sum():.6f}")
    return p


def check_horizon(H) -> int:
    if isinstance(H, bool) or not float(H).is_integer() or int(H) < 1:
        raise ValueError(f"horizon H must be an integer >= 1, got {H!r}")
    return int(H)


@dataclass(frozen=True)
class TabularMDP:
    """A finite-horizon MDP (S, A, H, P, d0, c) with c in [0, 1].

    ``P`` may be sub-stochastic only when ``substochastic=True`` (an estimated
    model whose missing mass leaves the episode; see :mod:`.model`).
    """

    P: np.ndarray
    cost: np.ndarray
    d0: np.ndarray
    H: int
    substochastic: bool = False

    def __post_init__(self):
        P = check_kernel(self.P, "P", self.substochastic)
        S, A, _ = P.shape
        cost = np.asarray(self.cost, dtype=float)
        if cost.shape != (S, A):
            raise ValueError(f"cost must have shape (S, A) = {(S, A)}, got {cost.shape}")
        if not np.all(np.isfinite(cost)) or cost.min() < 0 or cost.max() > 1:
            raise ValueError("cost must lie in [0, 1]")
        object.__setattr__(self, "P", P)
        object.__setattr__(self, "cost", cost)
        object.__setattr__(self, "d0", check_distribution(self.d0, "d0", (S,)))
        object.__setattr__(self, "H", check_horizon(self.H))

    @property
    def S(self) -> int:
        return self.P.shape[0]

    @property
    def A(self) -> int:
        return self.P.shape[1]

    def with_kernel(self, P: np.ndarray, substochastic: bool = True) -> "TabularMDP":
        """Same S, A, H, d0 and cost, another kernel (e.g. an estimated P_hat)."""
        return TabularMDP(P, self.cost, self.d0, self.H, substochastic)

    def with_horizon(self, H: int) -> "TabularMDP":
        return TabularMDP(self.P, self.cost, self.d0, H, self.substochastic)


def as_policy(pi: np.ndarray, H: int, S: int, A: int) -> np.ndarray:
    """Validate a policy and return it non-stationary, shape (H, S, A)."""
    pi = np.asarray(pi, dtype=float)
    if pi.shape == (S, A):
        pi = np.broadcast_to(pi, (H, S, A))
    if pi.shape != (H, S, A):
        raise ValueError(f"policy must have shape (S, A)={(S, A)} or (H, S, A)={(H, S, A)}, got {pi.shape}")
    if np.any(pi < -_TOL) or not np.allclose(pi.sum(-1), 1.0, atol=1e-6):
        raise ValueError("policy rows pi[t, s, :] must be probability vectors")
    return pi


def uniform_policy(H: int, S: int, A: int) -> np.ndarray:
    return np.full((H, S, A), 1.0 / A)


def deterministic_policy(actions: np.ndarray, A: int, H: int | None = None) -> np.ndarray:
    """One-hot policy from an action per state (S,) or per step and state (H, S)."""
    actions = np.asarray(actions, dtype=int)
    pi = np.eye(A)[actions]
    if H is not None and pi.ndim == 2:
        pi = np.broadcast_to(pi, (H,) + pi.shape).copy()
    return pi


def occupancy(mdp: TabularMDP, pi: np.ndarray) -> np.ndarray:
    """Per-step occupancy d_t^pi(s, a), shape (H, S, A).

    Under a sub-stochastic kernel the mass of later steps is below one: the
    missing mass has left the episode.
    """
    pi = as_policy(pi, mdp.H, mdp.S, mdp.A)
    d = np.empty((mdp.H, mdp.S, mdp.A))
    state = mdp.d0
    for t in range(mdp.H):
        d[t] = state[:, None] * pi[t]
        state = np.einsum("sa,sax->x", d[t], mdp.P)
    return d


def average_occupancy(mdp: TabularMDP, pi: np.ndarray) -> np.ndarray:
    """d^pi = (1/H) sum_t d_t^pi, shape (S, A)."""
    return occupancy(mdp, pi).mean(axis=0)


def q_values(mdp: TabularMDP, pi: np.ndarray, cost: np.ndarray | None = None):
    """Backward induction: Q_t(s,a) = c(s,a) + sum_s' P(s'|s,a) V_{t+1}(s').

    Returns ``(Q, V)`` with shapes (H, S, A) and (H + 1, S); V[H] = 0.
    """
    pi = as_policy(pi, mdp.H, mdp.S, mdp.A)
    c = mdp.cost if cost is None else np.asarray(cost, dtype=float)
    if c.shape != (mdp.S, mdp.A):
        raise ValueError(f"cost must have shape {(mdp.S, mdp.A)}, got {c.shape}")
    Q = np.empty((mdp.H, mdp.S, mdp.A))
    V = np.zeros((mdp.H + 1, mdp.S))
    for t in range(mdp.H - 1, -1, -1):
        Q[t] = c + mdp.P @ V[t + 1]
        V[t] = (pi[t] * Q[t]).sum(-1)
    return Q, V


def evaluate(mdp: TabularMDP, pi: np.ndarray, cost: np.ndarray | None = None) -> float:
    """V^pi_{P,c}: expected cumulative cost from d0."""
    _, V = q_values(mdp, pi, cost)
    return float(mdp.d0 @ V[0])


def sample_pairs(dist: np.ndarray, n: int, rng: np.random.Generator):
    """n i.i.d. (s, a) pairs from a distribution over S x A (shape (S, A))."""
    dist = check_distribution(dist, "state-action distribution")
    if n < 0:
        raise ValueError(f"sample size must be >= 0, got {n}")
    idx = rng.choice(dist.size, size=int(n), p=dist.ravel() / dist.sum())
    return np.unravel_index(idx, dist.shape)


def sample_expert_data(mdp: TabularMDP, pi_e: np.ndarray, n_e: int, rng: np.random.Generator):
    """D_e = {(s_i, a_i)}: n_e i.i.d. draws from d^{pi_e}_P (paper, Setting)."""
    return sample_pairs(average_occupancy(mdp, pi_e), n_e, rng)


def sample_offline_data(mdp: TabularMDP, rho: np.ndarray, n_o: int, rng: np.random.Generator,
                        chunk: int = 100_000):
    """D_o = {(s_i, a_i, s'_i)}: (s, a) ~ rho, s' ~ P(.|s, a), i.i.d."""
    s, a = sample_pairs(rho, n_o, rng)
    s_next = np.empty(len(s), dtype=np.int64)
    cdf = np.cumsum(mdp.P, axis=2)
    cdf[..., -1] = 1.0  # guard against rounding at the top of the CDF
    for lo in range(0, len(s), chunk):
        sl = slice(lo, lo + chunk)
        u = rng.random(len(s[sl]))
        s_next[sl] = (u[:, None] > cdf[s[sl], a[sl]]).sum(axis=1)
    return s, a, s_next


def behaviour_distribution(mdp: TabularMDP, policies, weights=None) -> np.ndarray:
    """rho = sum_i w_i d^{pi_i}: the offline distribution of a mixture of behaviour policies."""
    policies = list(policies)
    w = np.full(len(policies), 1.0 / len(policies)) if weights is None else np.asarray(weights, float)
    w = check_distribution(w, "mixture weights", (len(policies),))
    return sum(wi * average_occupancy(mdp, p) for wi, p in zip(w, policies))


def concentrability(d_pi: np.ndarray, rho: np.ndarray) -> float:
    """C^pi = max_{s,a} d^pi(s,a) / rho(s,a); infinite if pi leaves rho's support."""
    d_pi, rho = np.asarray(d_pi, float), np.asarray(rho, float)
    if d_pi.shape != rho.shape:
        raise ValueError(f"d^pi {d_pi.shape} and rho {rho.shape} must have the same shape")
    on = d_pi > 1e-12
    if np.any(on & (rho <= 0)):
        return float("inf")
    return float(np.max(d_pi[on] / rho[on]))


def sample_offline_counts(mdp: TabularMDP, rho: np.ndarray, n_o: int, rng: np.random.Generator) -> np.ndarray:
    """Counts N(s, a, s') of n_o i.i.d. draws (s, a) ~ rho, s' ~ P(.|s, a).

    Same distribution as counting :func:`sample_offline_data`, drawn as
    multinomials so that millions of transitions cost nothing.
    """
    rho = check_distribution(rho, "rho", (mdp.S, mdp.A))
    n_sa = rng.multinomial(int(n_o), rho.ravel() / rho.sum()).reshape(mdp.S, mdp.A)
    N = np.zeros((mdp.S, mdp.A, mdp.S), dtype=np.int64)
    for s, a in zip(*np.nonzero(n_sa)):
        N[s, a] = rng.multinomial(n_sa[s, a], mdp.P[s, a] / mdp.P[s, a].sum())
    return N
