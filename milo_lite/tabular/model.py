"""The empirical model P_hat and the calibrated uncertainty sigma of the paper's Example 1.

P_hat(s'|s,a) = N(s',s,a) / (N(s,a) + lambda) sums to N(s,a) / (N(s,a) + lambda) < 1.
The *missing mass* lambda / (N(s,a) + lambda) is kept as it is: a model rollout
that draws it leaves the episode and collects no further cost (equivalently, it
moves to a zero-cost absorbing state outside S).  We do not renormalise, because
the missing mass is exactly the bias term of sigma, so the penalty
b = H min(sigma, 2) always charges at least H times the mass that can leak: an
exit through an unseen (s, a) is never free under pessimism (Lemma "Pessimistic
Policy Evaluation 1" in the paper's appendix), and is free without it.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .mdp import TabularMDP


def transition_counts(S: int, A: int, s, a, s_next) -> np.ndarray:
    """N(s, a, s') as an (S, A, S) integer array."""
    s, a, s_next = (np.asarray(x) for x in (s, a, s_next))
    if not (s.shape == a.shape == s_next.shape) or s.ndim != 1:
        raise ValueError(f"s, a, s' must be 1-D arrays of one length, got {s.shape}, {a.shape}, {s_next.shape}")
    for name, x, hi in (("s", s, S), ("a", a, A), ("s'", s_next, S)):
        if x.size and (x.min() < 0 or x.max() >= hi or not np.issubdtype(x.dtype, np.integer)):
            raise ValueError(f"{name} must hold integers in [0, {hi})")
    N = np.zeros((S, A, S), dtype=np.int64)
    np.add.at(N, (s, a, s_next), 1)
    return N


@dataclass(frozen=True)
class EmpiricalModel:
    """Counts N(s,a,s') of an offline dataset and the regulariser lambda > 0."""

    counts: np.ndarray
    lam: float = 1.0

    def __post_init__(self):
        N = np.asarray(self.counts)
        if N.ndim != 3 or N.shape[0] != N.shape[2]:
            raise ValueError(f"counts must have shape (S, A, S), got {N.shape}")
        if np.any(N < 0):
            raise ValueError("counts must be non-negative")
        if not np.all(np.equal(np.mod(N, 1), 0)):
            raise ValueError("counts must be integers")
        if not np.isfinite(self.lam) or self.lam <= 0:
            raise ValueError(f"lambda must be > 0 (P_hat is undefined at N(s,a)=0 otherwise), got {self.lam}")
        object.__setattr__(self, "counts", N.astype(np.int64))

    @classmethod
    def from_transitions(cls, S: int, A: int, s, a, s_next, lam: float = 1.0) -> "EmpiricalModel":
        return cls(transition_counts(S, A, s, a, s_next), lam)

    @property
    def S(self) -> int:
        return self.counts.shape[0]

    @property
    def A(self) -> int:
        return self.counts.shape[1]

    @property
    def n_sa(self) -> np.ndarray:
        """N(s, a), shape (S, A)."""
        return self.counts.sum(axis=2)

    @property
    def P_hat(self) -> np.ndarray:
        """N(s',s,a) / (N(s,a) + lambda), shape (S, A, S); rows sum to < 1."""
        return self.counts / (self.n_sa + self.lam)[..., None]

    @property
    def missing_mass(self) -> np.ndarray:
        """1 - sum_s' P_hat(s'|s,a) = lambda / (N(s,a) + lambda)."""
        return self.lam / (self.n_sa + self.lam)

    def as_mdp(self, like: TabularMDP) -> TabularMDP:
        """The model MDP: ``like``'s S, A, H, d0 and cost with kernel P_hat."""
        if (like.S, like.A) != (self.S, self.A):
            raise ValueError(f"model is {(self.S, self.A)}, MDP is {(like.S, like.A)}")
        return like.with_kernel(self.P_hat, substochastic=True)

    def sigma(self, delta: float = 0.1, form: str = "hoeffding") -> np.ndarray:
        """The uncertainty sigma(s, a), shape (S, A).

        ``form="paper"``: Example 1 exactly as printed,
            sqrt((|S| log 2 + log(2|S||A|/delta)) / (2 (N + lambda))) + lambda / (N + lambda).
        ``form="hoeffding"``: the same with the constant the concentration argument gives,
            sqrt(2 (|S| log 2 + log(2|S||A|/delta)) / (N + lambda)) + lambda / (N + lambda).
        ||p_hat - p||_1 = max_{g in {-1,1}^S} <g, p_hat - p> is a mean of N terms of range 2,
        so Hoeffding and a union bound over the 2^|S| sign vectors and the |S||A| pairs give
        exp(-N eps^2 / 2) per vector, not exp(-2 N eps^2): the paper's first term is too small
        by a factor of 2, and its sigma is not calibrated (chapter 3 measures this).  The
        default is the calibrated form, which pessimism and Theorem 1 rest on.
        """
        if not 0 < delta < 1:
            raise ValueError(f"delta must lie in (0, 1), got {delta}")
        S, A = self.S, self.A
        n = self.n_sa + self.lam
        log_term = S * np.log(2) + np.log(2 * S * A / delta)
        if form == "paper":
            return np.sqrt(log_term / (2 * n)) + self.lam / n
        if form == "hoeffding":
            return np.sqrt(2 * log_term / n) + self.lam / n
        raise ValueError(f"form must be 'paper' or 'hoeffding', got {form!r}")


def penalty(sigma: np.ndarray, H: int) -> np.ndarray:
    """b(s, a) = H min(sigma(s, a), 2) (paper, Assumption 2)."""
    return H * np.minimum(np.asarray(sigma, float), 2.0)


def l1_model_error(model: EmpiricalModel, P: np.ndarray) -> np.ndarray:
    """||P_hat(.|s,a) - P(.|s,a)||_1 including the missing mass, shape (S, A)."""
    return np.abs(model.P_hat - P).sum(axis=2)
