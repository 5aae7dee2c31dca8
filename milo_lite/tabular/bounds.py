"""Theorem 1 of the paper, evaluated with the explicit sigma of Example 1.

    V^{pi_IL} - V^{pi_e} <= Err_o + Err_e,
    Err_o = 8 H^2 E_{(s,a) ~ d^{pi_e}}[min(sigma(s,a), 1)],
    Err_e = 2 H sqrt(log(2 |F| / delta) / (2 n_e)),

with probability 1 - 2 delta.  Theorem 1 assumes a finite F.  We use the
indicator class F_01 = {0,1}^{S x A}: eq. (1) is linear in f, so its maximum over
[0,1]^{S x A} is attained on F_01, the cost c of our MDPs is {0,1}-valued (so
c in F_01: realizability holds), and log|F_01| = |S||A| log 2.
"""
from __future__ import annotations

import numpy as np


def log_card_indicator_class(S: int, A: int) -> float:
    """log |F_01| = |S||A| log 2 for F_01 = {0,1}^{S x A}."""
    return S * A * np.log(2.0)


def theorem1_bound(d_pie: np.ndarray, sigma: np.ndarray, H: int, n_e: int, delta: float,
                   log_F: float) -> dict:
    """Err_o, Err_e and their sum; ``d_pie`` is the expert's average occupancy d^{pi_e}_P."""
    d_pie, sigma = np.asarray(d_pie, float), np.asarray(sigma, float)
    if d_pie.shape != sigma.shape:
        raise ValueError(f"d^pi_e {d_pie.shape} and sigma {sigma.shape} must have the same shape")
    if n_e < 1 or not 0 < delta < 1:
        raise ValueError(f"need n_e >= 1 and 0 < delta < 1, got n_e={n_e}, delta={delta}")
    err_o = 8 * H**2 * float((d_pie * np.minimum(sigma, 1.0)).sum())
    err_e = 2 * H * np.sqrt((log_F + np.log(2.0 / delta)) / (2 * n_e))
    return {"err_o": err_o, "err_e": float(err_e), "bound": err_o + float(err_e)}
