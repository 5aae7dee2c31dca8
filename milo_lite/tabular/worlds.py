"""The tabular MDPs the chapters construct.

``cliff_world``: K "good" states on which the expert walks.  Each good state
has three actions whose roles are shuffled per state (so that an unseen state's
correct action cannot be guessed):

* ``expert``  - cost 0, next state uniform over the good states;
* ``slip``    - cost 1; next state uniform over the good states, or, with
  ``detour=True``, a detour state D (cost 1) that returns to the good states;
* ``trap``    - cost 1, next state the absorbing state B (cost 1 forever).

A slip costs one or two steps; a trap costs every remaining step, which is what
makes one-step errors compound (the H^2 of behaviour cloning).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .mdp import TabularMDP, deterministic_policy



@dataclass(frozen=True)
class CliffWorld:
    mdp: TabularMDP
    roles: np.ndarray        # (S, A): action indices of expert, slip, then the traps, per state
    n_good: int
    detour: int | None       # index of D, if any
    bad: int                 # index of B

    @property
    def good(self) -> np.ndarray:
        return np.arange(self.n_good)

    def expert_policy(self) -> np.ndarray:
        """The deterministic expert pi_e (expert action everywhere), shape (H, S, A)."""
        return deterministic_policy(self.roles[:, 0], self.mdp.A, self.mdp.H)

    def behaviour_policy(self, p_expert: float, p_slip: float | None = None) -> np.ndarray:
        """At good states: expert action w.p. p_expert, slip otherwise (never the trap unless
        p_slip < 1 - p_expert, the rest going to the trap).  Uniform at D and B."""
        if not 0 <= p_expert <= 1:
            raise ValueError(f"p_expert must lie in [0, 1], got {p_expert}")
        p_slip = 1 - p_expert if p_slip is None else p_slip
        p_trap = 1 - p_expert - p_slip
        if p_slip < 0 or p_trap < -1e-12:
            raise ValueError("p_expert + p_slip must not exceed 1")
        S, A, H = self.mdp.S, self.mdp.A, self.mdp.H
        pi = np.full((S, A), 1.0 / A)
        g = self.good
        pi[g] = 0.0
        pi[g, self.roles[g, 0]] = p_expert
        pi[g, self.roles[g, 1]] = p_slip
        n_traps = self.roles.shape[1] - 2
        for j in range(n_traps):
            pi[g, self.roles[g, 2 + j]] = max(p_trap, 0.0) / n_traps
        return np.broadcast_to(pi, (H, S, A)).copy()


def cliff_world(n_good: int, H: int, rng: np.random.Generator, detour: bool = False,
                n_traps: int = 1) -> CliffWorld:
    """Build the cliff world; ``n_traps`` trap actions per good state (A = 2 + n_traps)."""
    if n_good < 1:
        raise ValueError(f"n_good must be >= 1, got {n_good}")
    if n_traps < 1:
        raise ValueError(f"n_traps must be >= 1, got {n_traps}")
    K, A = n_good, 2 + n_traps
    D = K if detour else None
    B = K + 1 if detour else K
    S = B + 1
    P = np.zeros((S, A, S))
    cost = np.ones((S, A))
    roles = np.tile(np.arange(A), (S, 1))
    uniform_good = np.zeros(S)
    uniform_good[:K] = 1.0 / K
    for s in range(K):
        roles[s] = rng.permutation(A)
        e, sl, traps = roles[s, 0], roles[s, 1], roles[s, 2:]
        P[s, e] = uniform_good
        cost[s, e] = 0.0
        if detour:
            P[s, sl, D] = 1.0
        else:
            P[s, sl] = uniform_good
        P[s, traps, B] = 1.0
    if detour:
        P[D, :] = uniform_good
    P[B, :, B] = 1.0
    return CliffWorld(TabularMDP(P, cost, uniform_good, H), roles, K, D, B)
