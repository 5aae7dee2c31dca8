"""Coverage and calibration diagnostics for the kernel chapters.

* The relative condition number (paper, Section "KNRs")
      C^{pi_e} = sup_x (x^T Sigma_{pi_e} x) / (x^T Sigma_rho x),
  the largest generalised eigenvalue of (Sigma_{pi_e}, Sigma_rho).  It is infinite
  exactly when Sigma_{pi_e} puts mass on a direction outside the range of Sigma_rho.
* Calibration (Assumption "calibration"): ||P_hat(.|s,a) - P(.|s,a)||_1 <= min(sigma, 2).
  For Gaussians with a shared covariance zeta^2 I the L1 distance has a closed form,
      ||N(m1, zeta^2 I) - N(m2, zeta^2 I)||_1 = 2 erf(||m1 - m2|| / (2 sqrt(2) zeta)),
  so the check is exact, not a Monte-Carlo estimate.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from ..checks import as_tensor


def second_moment(phi: torch.Tensor) -> torch.Tensor:
    """E[phi phi^T] over the rows of phi (float64)."""
    phi = as_tensor(phi, "features", ndim=2, dtype=torch.float64)
    return phi.T @ phi / len(phi)


@dataclass
class ConditionNumber:
    value: float
    """C^{pi_e}; ``inf`` when the expert leaves the span of the offline features."""
    rank_rho: int
    """rank of Sigma_rho (numerical, at tolerance ``rtol`` of its largest eigenvalue)."""
    mass_outside: float
    """Share of the expert's second moment (trace) outside the range of Sigma_rho."""
    direction: torch.Tensor
    """A maximising direction x."""


def relative_condition_number(sigma_expert: torch.Tensor, sigma_rho: torch.Tensor,
                              rtol: float = 1e-9) -> ConditionNumber:
    """sup_x x^T S_e x / x^T S_rho x for symmetric PSD matrices of the same size."""
    Se = torch.as_tensor(sigma_expert, dtype=torch.float64)
    Sr = torch.as_tensor(sigma_rho, dtype=torch.float64)
    if Se.ndim != 2 or Se.shape[0] != Se.shape[1] or Se.shape != Sr.shape:
        raise ValueError(f"need two square matrices of the same size, got {tuple(Se.shape)} and {tuple(Sr.shape)}")
    if not (torch.isfinite(Se).all() and torch.isfinite(Sr).all()):
        raise ValueError("second-moment matrices contain NaN or inf")
    Se, Sr = (Se + Se.T) / 2, (Sr + Sr.T) / 2
    lam, U = torch.linalg.eigh(Sr)
    if lam.max() <= 0:
        raise ValueError("Sigma_rho is zero: the offline features carry no information")
    keep = lam > rtol * lam.max()
    Ur, Un = U[:, keep], U[:, ~keep]
    outside = float(torch.trace(Un.T @ Se @ Un)) if Un.shape[1] else 0.0
    total = float(torch.trace(Se))
    share = outside / total if total > 0 else 0.0
    if share > 1e-9:
        # any direction with an expert component outside range(Sigma_rho) has ratio -> inf
        w, V = torch.linalg.eigh(Un.T @ Se @ Un)
        return ConditionNumber(math.inf, int(keep.sum()), share, Un @ V[:, -1])
    Mh = Ur / lam[keep].sqrt()                          # whitening of the range
    w, V = torch.linalg.eigh(Mh.T @ Se @ Mh)
    return ConditionNumber(float(w[-1]), int(keep.sum()), share, Mh @ V[:, -1])


def gaussian_l1(mean_a: torch.Tensor, mean_b: torch.Tensor, noise_std: float) -> torch.Tensor:
    """||N(mean_a, zeta^2 I) - N(mean_b, zeta^2 I)||_1 per row (closed form, in [0, 2))."""
    d = (torch.as_tensor(mean_a, dtype=torch.float64) - torch.as_tensor(mean_b, dtype=torch.float64)).norm(dim=-1)
    return 2 * torch.erf(d / (2 * math.sqrt(2) * noise_std))


def calibration_violations(model_mean, true_mean, sigma, noise_std: float) -> torch.Tensor:
    """Boolean per row: does ||P_hat - P||_1 exceed min(sigma, 2)?"""
    l1 = gaussian_l1(model_mean, true_mean, noise_std)
    return l1 > torch.as_tensor(sigma, dtype=torch.float64).clamp(max=2.0)
