"""Gaussian-process dynamics (paper, Example 3; Appendix "Calibrated models", GPs).

The truth is s' = g*(s, a) + eps, eps ~ N(0, zeta^2 I), g* in the RKHS of k.  We model
the change h(x) = s' - s with x = input_fn(s, a) (a zero-mean prior on s' itself
would pull every prediction to 0); g = s + h is the same class.  With the Gram matrix
K and L = chol(K + zeta^2 I), for each output dimension (one shared kernel)

    h_hat(x)  = k_n(x)^T (K + zeta^2 I)^{-1} Y,
    k_n(x, x) = k(x, x) - k_n(x)^T (K + zeta^2 I)^{-1} k_n(x),
    sigma(x)  = beta_n sqrt(k_n(x, x)) / zeta,
    beta_n    = sqrt(d_S (2 + 150 log^3(d_S n / delta) I_n)),  I_n = log det(I + K / zeta^2).

Example 3 prints sigma = beta k_n(x, x) / zeta, without the square root; the proof
(Appendix, Lemma for GPs) bounds ||h_hat - h|| by beta sqrt(k_n(x, x)), so the
square root is right: ``form="paper_example"`` keeps the printed form for comparison.

:class:`RFFGP` is the scalable variant: Bayesian linear regression on random Fourier
features of the same kernel, O(n D^2) instead of O(n^3).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import torch

from ..checks import as_tensor, cholesky, positive, same_length


# kernels -----------------------------------------------------------------------
@dataclass
class Kernel:
    """Stationary kernel s^2 kappa(||(x - y) / l||): ``kind`` 'rbf', 'matern32' or 'matern52'."""

    lengthscales: torch.Tensor
    variance: float = 1.0
    kind: str = "rbf"

    def __post_init__(self):
        if self.kind not in ("rbf", "matern32", "matern52"):
            raise ValueError(f"kernel kind must be 'rbf', 'matern32' or 'matern52', got {self.kind!r}")
        self.lengthscales = torch.as_tensor(self.lengthscales, dtype=torch.float64).reshape(-1)
        if not (torch.isfinite(self.lengthscales).all() and (self.lengthscales > 0).all()):
            raise ValueError(f"lengthscales must be > 0 and finite, got {self.lengthscales.tolist()}")
        positive(self.variance, "kernel variance")

    @staticmethod
    def _profile(r2: torch.Tensor, kind: str) -> torch.Tensor:
        if kind == "rbf":
            return torch.exp(-0.5 * r2)
        # sqrt has an infinite slope at 0 (the diagonal): guard it only when differentiating
        r = r2.clamp_min(1e-300).sqrt() * (r2 > 0) if r2.requires_grad else r2.sqrt()
        if kind == "matern32":
            return (1 + math.sqrt(3) * r) * torch.exp(-math.sqrt(3) * r)
        return (1 + math.sqrt(5) * r + 5 * r2 / 3) * torch.exp(-math.sqrt(5) * r)

    def __call__(self, x: torch.Tensor, y: torch.Tensor, log_ls: torch.Tensor | None = None,
                 log_var: torch.Tensor | None = None) -> torch.Tensor:
        ls = self.lengthscales if log_ls is None else log_ls.exp()
        var = self.variance if log_var is None else log_var.exp()
        if x.shape[-1] != len(ls) or y.shape[-1] != len(ls):
            raise ValueError(f"kernel has {len(ls)} lengthscales, inputs have dimension "
                             f"{x.shape[-1]} and {y.shape[-1]}")
        xs, ys = x.double() / ls, y.double() / ls
        r2 = ((xs * xs).sum(-1)[:, None] + (ys * ys).sum(-1)[None, :] - 2 * xs @ ys.T).clamp_min(0)
        return var * self._profile(r2, self.kind)

    def diag(self, x: torch.Tensor) -> torch.Tensor:
        return torch.full((len(x),), float(self.variance), dtype=torch.float64)


def _chol(A: torch.Tensor, what: str) -> torch.Tensor:
    return cholesky(A, what, "the noise is too small for this kernel or the inputs hold duplicates; "
                             "raise noise_std or add jitter")


def beta_theory(obs_dim: int, n: int, information_gain: float, delta: float = 0.1) -> float:
    """beta_n of Example 3 with the constants of the Appendix's lemma."""
    if not 0 < delta < 1:
        raise ValueError(f"delta must lie in (0, 1), got {delta}")
    return math.sqrt(obs_dim * (2 + 150 * math.log(obs_dim * max(n, 1) / delta) ** 3 * information_gain))


def bayes_beta(obs_dim: int, delta: float, n_points: int = 1) -> float:
    """Radius, in posterior standard deviations, of the Gaussian posterior's credible ball.

    If h ~ GP, then h(x) - h_hat(x) ~ N(0, k_n(x, x) I) per point, and
    ||h - h_hat|| <= beta sqrt(k_n) with beta^2 the (1 - delta / n_points) quantile of
    chi^2_{d_S}: at one point (``n_points=1``), or at all of n_points at once (a union bound,
    as for the finite sets of Srinivas et al. 2010).  A practical alternative to Example 3's
    beta_n, which is orders of magnitude larger.
    """
    from scipy import stats

    if not 0 < delta < 1:
        raise ValueError(f"delta must lie in (0, 1), got {delta}")
    if n_points < 1:
        raise ValueError(f"n_points must be >= 1, got {n_points}")
    return math.sqrt(stats.chi2.ppf(1 - delta / n_points, obs_dim))


class _SigmaMixin:
    """sigma and sampling for any model with ``posterior(s, a) -> (mean delta, variance)``."""

    obs_dim: int
    noise_std: float

    @property
    def beta(self) -> float:
        return beta_theory(self.obs_dim, self.n, self.information_gain(), self.delta) if self._beta is None \
            else self._beta

    def sigma(self, s, a, form: str = "sqrt") -> torch.Tensor:
        """beta sqrt(k_n(x, x)) / zeta (the lemma, default) or beta k_n(x, x) / zeta (Example 3 as printed)."""
        _, var = self.posterior(s, a)
        if form == "sqrt":
            return (self.beta * var.sqrt() / self.noise_std).float()
        if form == "paper_example":
            return (self.beta * var / self.noise_std).float()
        raise ValueError(f"form must be 'sqrt' or 'paper_example', got {form!r}")

    def predict_mean(self, s, a) -> torch.Tensor:
        return s + self.posterior(s, a, variance=False)[0].float()

    def sample_next(self, s, a, generator: torch.Generator | None = None) -> torch.Tensor:
        mean = self.predict_mean(s, a)
        return mean + self.noise_std * torch.randn(mean.shape, generator=generator)

    def sample_with_sigma(self, s, a, generator: torch.Generator | None = None):
        """(s' ~ P_hat(.|s, a), sigma(s, a)) from one posterior evaluation (the rollouts' step)."""
        mean, var = self.posterior(s, a)
        s2 = s + mean.float()
        s2 = s2 + self.noise_std * torch.randn(s2.shape, generator=generator)
        return s2, (self.beta * var.sqrt() / self.noise_std).float()

    @property
    def device(self):
        return torch.device("cpu")


class GPModel(_SigmaMixin):
    """Exact GP posterior on s' - s with one shared kernel and known noise zeta."""

    def __init__(self, kernel: Kernel, input_fn: Callable, obs_dim: int, act_dim: int, noise_std: float,
                 beta: float | None = None, delta: float = 0.1):
        self.kernel, self.input_fn, self.obs_dim, self.act_dim = kernel, input_fn, obs_dim, act_dim
        self.noise_std = positive(noise_std, "noise_std (zeta)")
        self._beta = None if beta is None else positive(beta, "beta")
        if not 0 < delta < 1:
            raise ValueError(f"delta must lie in (0, 1), got {delta}")
        self.delta = delta
        self.n = 0

    def _data(self, s, a, s_next=None):
        s = as_tensor(s, "states", ndim=2, dim=self.obs_dim)
        a = as_tensor(a, "actions", ndim=2, dim=self.act_dim)
        if s_next is None:
            same_length(states=s, actions=a)
            return self.input_fn(s, a).double(), None
        s2 = as_tensor(s_next, "next states", ndim=2, dim=self.obs_dim)
        same_length(states=s, actions=a, next_states=s2)
        return self.input_fn(s, a).double(), (s2 - s).double()

    def fit(self, s, a, s_next) -> "GPModel":
        self.X, self.Y = self._data(s, a, s_next)
        self.n = len(self.X)
        K = self.kernel(self.X, self.X)
        self.L = _chol(K + self.noise_std**2 * torch.eye(self.n, dtype=torch.float64), "K + zeta^2 I")
        self.alpha = torch.cholesky_solve(self.Y, self.L)              # (K + zeta^2 I)^{-1} Y
        return self

    def _check_fitted(self):
        if self.n == 0:
            raise RuntimeError("the GP has no data: call fit(s, a, s_next) first")

    def posterior(self, s, a, variance: bool = True):
        """(mean of s' - s, shape (B, d_S); k_n(x, x), shape (B,))."""
        self._check_fitted()
        x, _ = self._data(s, a)
        Ks = self.kernel(x, self.X)                                     # (B, n)
        mean = Ks @ self.alpha
        if not variance:
            return mean, None
        v = torch.linalg.solve_triangular(self.L, Ks.T, upper=False)
        var = (self.kernel.diag(x) - (v * v).sum(0)).clamp_min(0.0)
        return mean, var

    def information_gain(self) -> float:
        """I_n = log det(I + K / zeta^2)."""
        self._check_fitted()
        return float(2 * torch.log(torch.diagonal(self.L)).sum() - self.n * math.log(self.noise_std**2))

    def log_marginal_likelihood(self) -> float:
        self._check_fitted()
        d = self.Y.shape[1]
        return float(-0.5 * (self.Y * self.alpha).sum() - d * torch.log(torch.diagonal(self.L)).sum()
                     - 0.5 * d * self.n * math.log(2 * math.pi))


def fit_hyperparameters(kernel: Kernel, x: torch.Tensor, y: torch.Tensor, noise_std: float,
                        steps: int = 60, fit_variance: bool = True) -> Kernel:
    """Lengthscales (and signal variance) by maximising the log marginal likelihood (L-BFGS, float64).

    The noise zeta stays fixed: in the book it is known, and the calibrated sigma needs it.
    """
    x = as_tensor(x, "GP inputs", ndim=2, dtype=torch.float64)
    y = as_tensor(y, "GP targets", ndim=2, dtype=torch.float64)
    same_length(inputs=x, targets=y)
    n, d = len(x), y.shape[1]
    log_ls = kernel.lengthscales.log().clone().requires_grad_(True)
    log_var = torch.tensor(math.log(kernel.variance), dtype=torch.float64, requires_grad=fit_variance)
    params = [log_ls] + ([log_var] if fit_variance else [])
    opt = torch.optim.LBFGS(params, lr=0.5, max_iter=steps, line_search_fn="strong_wolfe")
    eye = noise_std**2 * torch.eye(n, dtype=torch.float64)

    def nll():
        opt.zero_grad()
        L, info = torch.linalg.cholesky_ex(kernel(x, x, log_ls, log_var) + eye)
        if int(info) != 0:
            raise ValueError("marginal likelihood: K + zeta^2 I lost positive definiteness during the fit")
        alpha = torch.cholesky_solve(y, L)
        loss = 0.5 * (y * alpha).sum() + d * torch.log(torch.diagonal(L)).sum()
        loss.backward()
        return loss

    opt.step(nll)
    if not torch.isfinite(log_ls).all():
        raise ValueError("marginal-likelihood fit diverged (non-finite lengthscales)")
    return Kernel(log_ls.detach().exp(), float(log_var.detach().exp()), kernel.kind)


class RFFGP(_SigmaMixin):
    """The scalable GP: Bayesian linear regression on D random Fourier features of ``kernel``.

    phi(x) = s sqrt(2/D) cos(W x / l + b) with W ~ N(0, I) (RBF) or multivariate t with
    2 nu degrees of freedom (Matern nu); then with A = Phi^T Phi + zeta^2 I,
    mean = phi^T A^{-1} Phi^T Y and k_n(x, x) = zeta^2 phi^T A^{-1} phi.
    """

    def __init__(self, kernel: Kernel, input_fn: Callable, obs_dim: int, act_dim: int, noise_std: float,
                 n_features: int = 512, generator: torch.Generator | None = None, beta: float | None = None,
                 delta: float = 0.1):
        self.kernel, self.input_fn, self.obs_dim, self.act_dim = kernel, input_fn, obs_dim, act_dim
        self.noise_std = positive(noise_std, "noise_std (zeta)")
        self._beta = None if beta is None else positive(beta, "beta")
        self.delta = delta
        dim = len(kernel.lengthscales)
        W = torch.randn(n_features, dim, generator=generator, dtype=torch.float64)
        if kernel.kind != "rbf":
            nu = 1.5 if kernel.kind == "matern32" else 2.5
            chi2 = 2 * torch._standard_gamma(torch.full((n_features, 1), nu, dtype=torch.float64), generator=generator)
            W = W * torch.sqrt(2 * nu / chi2)
        self.W = W / kernel.lengthscales
        self.b = (torch.rand(n_features, generator=generator, dtype=torch.float64) * 2 - 1) * math.pi
        self.scale = math.sqrt(2 * kernel.variance / n_features)
        self.n = 0

    _data = GPModel._data
    _check_fitted = GPModel._check_fitted

    def phi(self, x: torch.Tensor) -> torch.Tensor:
        return self.scale * torch.cos(x @ self.W.T + self.b)

    def fit(self, s, a, s_next) -> "RFFGP":
        x, y = self._data(s, a, s_next)
        self.n = len(x)
        P = self.phi(x)
        A = P.T @ P + self.noise_std**2 * torch.eye(P.shape[1], dtype=torch.float64)
        self.L = _chol(A, "Phi^T Phi + zeta^2 I")
        self.coef = torch.cholesky_solve(P.T @ y, self.L)
        self._logdet_ratio = float(2 * torch.log(torch.diagonal(self.L)).sum()
                                   - P.shape[1] * math.log(self.noise_std**2))
        return self

    def posterior(self, s, a, variance: bool = True):
        self._check_fitted()
        x, _ = self._data(s, a)
        P = self.phi(x)
        mean = P @ self.coef
        if not variance:
            return mean, None
        v = torch.linalg.solve_triangular(self.L, P.T, upper=False)
        return mean, self.noise_std**2 * (v * v).sum(0)

    def information_gain(self) -> float:
        """log det(I + Phi Phi^T / zeta^2) = log det(I + Phi^T Phi / zeta^2) (Sylvester)."""
        self._check_fitted()
        return self._logdet_ratio


# effective dimension -------------------------------------------------------------
def nystrom_eigenvalues(kernel: Kernel, x: torch.Tensor) -> torch.Tensor:
    """Eigenvalues mu_1 >= mu_2 >= ... of the kernel's integral operator under rho, estimated by
    those of K_m / m on m samples x ~ rho (exact when rho is uniform on the m points)."""
    x = as_tensor(x, "samples of rho", ndim=2, dtype=torch.float64)
    K = kernel(x, x) / len(x)
    return torch.linalg.eigvalsh(K).flip(0).clamp_min(0.0)


def effective_dimension(eigenvalues, n_o: int, noise_std: float) -> int:
    """d* = min{ j >= 1 : j >= B(j + 1) n_o / zeta^2 },  B(j) = sum_{k >= j} mu_k (paper, Definition).

    With m estimated eigenvalues the tail beyond m counts as 0, so the answer is at most m.
    """
    mu = torch.as_tensor(eigenvalues, dtype=torch.float64)
    if mu.ndim != 1 or len(mu) == 0 or not torch.isfinite(mu).all() or (mu < -1e-12).any():
        raise ValueError("eigenvalues must be a non-empty 1-D array of finite non-negative numbers")
    positive(n_o, "n_o")
    mu = mu.clamp_min(0).sort(descending=True).values
    tail = torch.cat([mu.flip(0).cumsum(0).flip(0), torch.zeros(1, dtype=torch.float64)])  # tail[j-1] = B(j)
    scale = n_o / noise_std**2
    for j in range(1, len(mu) + 1):
        if j >= float(tail[j]) * scale:          # B(j + 1) = tail[j]
            return j
    return len(mu)
