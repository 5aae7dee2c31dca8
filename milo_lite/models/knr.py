"""Kernelized Nonlinear Regulators (paper, Example 2; Appendix "Calibrated models", KNRs).

The truth is s' = W* phi(s, a) + eps, eps ~ N(0, zeta^2 I), with phi known.  Ridge
regression on D_o gives

    W_hat = argmin_W sum_i ||W phi_i - s'_i||^2 + lambda ||W||_F^2 = (sum_i s'_i phi_i^T) Sigma_n^{-1},
    Sigma_n = sum_i phi_i phi_i^T + lambda I,

and the calibrated uncertainty

    sigma(s, a) = (beta_n / zeta) sqrt(phi^T Sigma_n^{-1} phi),
    beta_n = sqrt(2 lambda ||W*||_2^2 + 8 zeta^2 (d_S log 5 + log(1/delta) + I_n)),
    I_n = log det(Sigma_n / lambda)                                  (the information gain).

Example 2 writes the ridge loss with a 1/n_o in front; that is inconsistent with its
un-normalised Sigma_n (the confidence ball of Kakade et al. 2020 uses the sums), so
we use the sums.  The model keeps the sufficient statistics (Sigma_n and
sum s' phi^T) in float64, so adding data in any batches gives exactly the batch fit.
"""
from __future__ import annotations

import math
from typing import Callable

import torch

from ..checks import as_tensor, cholesky, positive, same_length


class KNRModel:
    """Ridge-regression KNR with its calibrated sigma; ``features(s, a) -> (..., d)``.

    ``beta`` is the width of the confidence ball.  ``None`` uses Example 2's beta_n,
    which needs a bound ``w_norm`` on ||W*||_2 and the failure probability ``delta``;
    a number is the practitioner's choice (Example 2's beta is loose by a large factor,
    see the chapter), and the calibration check measures what it costs.
    """

    def __init__(self, features: Callable, obs_dim: int, act_dim: int, feature_dim: int, noise_std: float,
                 lam: float = 1.0, beta: float | None = None, w_norm: float = 1.0, delta: float = 0.1):
        self.features, self.obs_dim, self.act_dim, self.feature_dim = features, obs_dim, act_dim, feature_dim
        self.noise_std = positive(noise_std, "noise_std (zeta)")
        self.lam = positive(lam, "ridge lambda")
        self.w_norm = positive(w_norm, "w_norm (bound on ||W*||_2)", allow_zero=True)
        if not 0 < delta < 1:
            raise ValueError(f"delta must lie in (0, 1), got {delta}")
        self.delta = delta
        self._beta = None if beta is None else positive(beta, "beta")
        self._reset()

    def _reset(self) -> None:
        d = self.feature_dim
        self.Sigma = self.lam * torch.eye(d, dtype=torch.float64)   # Sigma_n
        self.B = torch.zeros(self.obs_dim, d, dtype=torch.float64)  # sum s' phi^T
        self.n = 0
        self._refresh()

    # data -----------------------------------------------------------------------
    def _phi(self, s, a) -> torch.Tensor:
        phi = self.features(s, a)
        if phi.shape[-1] != self.feature_dim:
            raise ValueError(f"features return dimension {phi.shape[-1]}, the model expects {self.feature_dim}")
        return phi

    def update(self, s, a, s_next) -> "KNRModel":
        """Add transitions (one or many rows); the fit stays the exact ridge solution."""
        s = as_tensor(s, "states", ndim=2, dim=self.obs_dim)
        a = as_tensor(a, "actions", ndim=2, dim=self.act_dim)
        s2 = as_tensor(s_next, "next states", ndim=2, dim=self.obs_dim)
        same_length(states=s, actions=a, next_states=s2)
        phi = self._phi(s, a).double()
        if not torch.isfinite(phi).all():
            raise ValueError("features of the given (s, a) contain NaN or inf")
        self.Sigma += phi.T @ phi
        self.B += s2.double().T @ phi
        self.n += len(s)
        self._refresh()
        return self

    def fit(self, s, a, s_next) -> "KNRModel":
        """Fit on these transitions only (forgets earlier data; :meth:`update` adds to it)."""
        self._reset()
        return self.update(s, a, s_next)

    def _refresh(self) -> None:
        self.L = cholesky(self.Sigma, "Sigma_n", "increase the ridge lambda or check the features")
        self.W = torch.cholesky_solve(self.B.T, self.L).T          # (d_S, d)
        self.W32 = self.W.float()

    # the model ------------------------------------------------------------------
    @property
    def device(self):
        return torch.device("cpu")

    def information_gain(self) -> float:
        """I_n = log det(Sigma_n / lambda) = sum_i log(1 + mu_i / lambda) (mu: eigenvalues of sum phi phi^T)."""
        return float(2 * torch.log(torch.diagonal(self.L)).sum() - self.feature_dim * math.log(self.lam))

    def beta_theory(self, w_norm: float | None = None, delta: float | None = None) -> float:
        """beta_n of Example 2."""
        w = self.w_norm if w_norm is None else w_norm
        dl = self.delta if delta is None else delta
        z2 = self.noise_std**2
        return math.sqrt(2 * self.lam * w**2 + 8 * z2 * (self.obs_dim * math.log(5) + math.log(1 / dl)
                                                         + self.information_gain()))

    @property
    def beta(self) -> float:
        return self.beta_theory() if self._beta is None else self._beta

    def feature_norm(self, s, a) -> torch.Tensor:
        """||phi(s, a)||_{Sigma_n^{-1}} = sqrt(phi^T Sigma_n^{-1} phi), per row."""
        phi = self._phi(s, a).double()
        v = torch.linalg.solve_triangular(self.L, phi.reshape(-1, self.feature_dim).T, upper=False)
        return (v * v).sum(0).sqrt().reshape(phi.shape[:-1]).to(torch.float32)

    def sigma(self, s, a) -> torch.Tensor:
        """(beta_n / zeta) ||phi(s, a)||_{Sigma_n^{-1}}: the bound on ||P_hat - P||_1 (before the min with 2)."""
        return self.beta / self.noise_std * self.feature_norm(s, a)

    def predict_mean(self, s, a) -> torch.Tensor:
        return self._phi(s, a).float() @ self.W32.T

    def sample_next(self, s, a, generator: torch.Generator | None = None) -> torch.Tensor:
        mean = self.predict_mean(s, a)
        return mean + self.noise_std * torch.randn(mean.shape, generator=generator)
