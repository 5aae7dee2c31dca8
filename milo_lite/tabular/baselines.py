"""Behaviour cloning baselines for the tabular chapters."""
from __future__ import annotations

import numpy as np


def behaviour_cloning(S: int, A: int, H: int, s, a) -> np.ndarray:
    """Maximum-likelihood stationary policy pi(a|s) = N_e(s,a) / N_e(s).

    At states absent from the data the likelihood says nothing: we play the
    uniform action there (any other fixed choice would be a guess).
    Returns shape (H, S, A).
    """
    s, a = np.asarray(s), np.asarray(a)
    if s.shape != a.shape or s.ndim != 1:
        raise ValueError(f"states and actions must be 1-D arrays of one length, got {s.shape}, {a.shape}")
    if s.size and (s.min() < 0 or s.max() >= S or a.min() < 0 or a.max() >= A):
        raise ValueError(f"pairs must lie in [0,{S}) x [0,{A})")
    n = np.zeros((S, A))
    np.add.at(n, (s, a), 1.0)
    tot = n.sum(axis=1, keepdims=True)
    pi = np.where(tot > 0, n / np.where(tot > 0, tot, 1.0), 1.0 / A)
    return np.broadcast_to(pi, (H, S, A)).copy()
