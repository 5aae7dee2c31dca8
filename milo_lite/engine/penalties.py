"""Pessimism penalties b(s, a): one interface for tabular, ensemble, KNR and GP uncertainty.

A penalty is a callable ``penalty(s, a) -> b`` returning one non-negative number
per row.  The paper's b = H min(sigma, 2) (tabular) and the practical algorithm's
normalised ensemble disagreement both fit; later chapters add the KNR and GP sigmas.
"""
from __future__ import annotations

from typing import Protocol

import numpy as np
import torch


class Penalty(Protocol):
    def __call__(self, s, a): ...


def max_pairwise_discrepancy(preds: torch.Tensor) -> torch.Tensor:
    """max_{i<j} ||g_i - g_j||_2 for predictions of shape (E, B, D); returns (B,).

    One vectorised pass: pairwise distances of the E predictions of each row.
    """
    if preds.ndim != 3:
        raise ValueError(f"predictions must have shape (E, B, D), got {tuple(preds.shape)}")
    if preds.shape[0] < 2:
        raise ValueError("the discrepancy needs at least two ensemble members")
    p = preds.transpose(0, 1).float()                     # (B, E, D)
    return torch.cdist(p, p).amax(dim=(1, 2))


class EnsembleDiscrepancy:
    """b(s, a) = min(max_{i<j} ||g_i - g_j|| / threshold, 1), the practical algorithm's penalty.

    ``threshold`` is the maximum (``quantile=1.0``, the authors' choice) or a chosen
    quantile of the discrepancy over the offline data.
    """

    def __init__(self, ensemble, threshold: float):
        if not np.isfinite(threshold) or threshold <= 0:
            raise ValueError(f"threshold must be > 0 and finite, got {threshold}")
        self.ensemble = ensemble
        self.threshold = float(threshold)

    @classmethod
    def fit(cls, ensemble, s, a, quantile: float = 1.0, batch_size: int = 65536) -> "EnsembleDiscrepancy":
        if not 0 < quantile <= 1:
            raise ValueError(f"quantile must lie in (0, 1], got {quantile}")
        d = torch.cat([max_pairwise_discrepancy(ensemble.predict_delta(s[i:i + batch_size], a[i:i + batch_size]))
                       for i in range(0, len(s), batch_size)])
        thr = float(d.max()) if quantile == 1.0 else float(torch.quantile(d, quantile))
        return cls(ensemble, thr)

    def from_predictions(self, preds: torch.Tensor) -> torch.Tensor:
        return (max_pairwise_discrepancy(preds) / self.threshold).clamp(max=1.0)

    def __call__(self, s, a) -> torch.Tensor:
        return self.from_predictions(self.ensemble.predict_delta(s, a))


class SigmaPenalty:
    """b(s, a) = min(sigma(s, a), 2) / 2 for a calibrated model's sigma (KNR, GP).

    The paper's b = H min(sigma, 2) divided by 2H: the same shape on [0, 1], like the
    ensemble penalty, so that lambda in c = (1 - lambda) f + lambda b weighs them alike.
    """

    def __init__(self, model):
        self.model = model

    @staticmethod
    def from_sigma(sigma: torch.Tensor) -> torch.Tensor:
        return sigma.clamp(max=2.0) / 2

    def __call__(self, s, a) -> torch.Tensor:
        return self.from_sigma(self.model.sigma(s, a))


def penalty_share(lam: float, b_mean: float, f_mean: float) -> float:
    """lambda b's part of the size of the charge, lambda b / (|(1 - lambda) f| + lambda b), with b and
    f means (of the rollouts' steps, or the MMD for f): 0 where the penalty adds nothing, 1 where it
    is all of it (0 for a charge of size 0)."""
    pen, ipm = lam * b_mean, abs((1 - lam) * f_mean)
    return pen / (pen + ipm) if pen + ipm > 0 else 0.0


def loop_penalty_terms(history: list, lam: float, last: int = 10) -> dict:
    """A MILO loop's penalty against its imitation term over its last ``last`` iterations. With a
    unit-norm w, E_pi[f] - E_e[f] is the MMD, so the loop minimises (1 - lambda) MMD + lambda E_pi[b];
    returned: the mean b of its rollouts, the logged MMD, and lambda b's share of that objective,
    lambda b / ((1 - lambda) MMD + lambda b) (for a run without b: the share it would have had)."""
    if not 0 <= lam < 1:
        raise ValueError(f"lambda must lie in [0, 1), got {lam}")
    rows = history[-last:]
    if not rows:
        raise ValueError("the loop's history is empty")
    b = float(np.mean([r["mean_penalty"] for r in rows]))
    gap = float(np.mean([r["mmd"] for r in rows]))
    return {"b": b, "mmd": gap, "lambda": lam, "share": penalty_share(lam, b, gap), "iterations": len(rows)}
