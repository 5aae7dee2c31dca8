"""The discriminator of the practical algorithm: MMD with random Fourier features.

The paper (Appendix "Discriminator Update and Cost Function Details") takes
f(s,a) = w^T phi(s,a) with random Fourier features phi of an RBF kernel.  Over
the unit ball the best discriminator has a closed form,

    w = (E_{d^pi} phi - E_{D_e} phi) / ||E_{d^pi} phi - E_{D_e} phi||_2 ,

and its value ||E_{d^pi} phi - E_{D_e} phi||_2 is the RFF estimate of the MMD.
The paper's derivation (a Lagrangian with ||w||^2 <= eta) gives the same direction
without the normalisation, which is what the authors' code uses.

Frequencies: ``kind="gaussian"`` draws W ~ N(0, I / bw^2), which makes
E[phi(x) phi(y)] = exp(-||x - y||^2 / (2 bw^2)), the RBF kernel the paper names.
``kind="uniform"`` is the authors' code: W ~ U[0, 1)^{D x d} / bw, whose implied
kernel is prod_k sin(u_k / bw) / (u_k / bw) (u = x - y): not an RBF kernel, much
wider, and blind to the sign structure of the frequencies.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from ..checks import as_tensor, positive


# frequencies W ~ N(0, I) / bw (an RBF kernel, the paper) or U[0, 1) / bw (the authors' code)
RFF_KINDS = ("gaussian", "uniform")


@dataclass
class RandomFourierFeatures:
    """phi(x) = sqrt(2 / D) cos(W x + b), W: (D, d), b ~ U(-pi, pi)."""

    W: torch.Tensor
    b: torch.Tensor
    bandwidth: float
    kind: str

    @classmethod
    def create(cls, dim: int, n_features: int, bandwidth: float, generator: torch.Generator,
               kind: str = "gaussian", device=None, dtype=torch.float32) -> "RandomFourierFeatures":
        if dim < 1 or n_features < 1:
            raise ValueError(f"need dim >= 1 and n_features >= 1, got {dim}, {n_features}")
        bw = positive(bandwidth, "bandwidth")
        if kind == "gaussian":
            W = torch.randn(n_features, dim, generator=generator, dtype=dtype) / bw
        elif kind == "uniform":
            W = torch.rand(n_features, dim, generator=generator, dtype=dtype) / bw
        else:
            raise ValueError(f"kind must be one of {RFF_KINDS}, got {kind!r}")
        b = (torch.rand(n_features, generator=generator, dtype=dtype) * 2 - 1) * math.pi
        return cls(W.to(device), b.to(device), bw, kind)

    @property
    def dim(self) -> int:
        return self.W.shape[1]

    @property
    def n_features(self) -> int:
        return self.W.shape[0]

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        if x.shape[-1] != self.dim:
            raise ValueError(f"features expect inputs of dimension {self.dim}, got shape {tuple(x.shape)}")
        return math.sqrt(2.0 / self.n_features) * torch.cos(x @ self.W.T + self.b)


def rbf_kernel(x: torch.Tensor, y: torch.Tensor, bandwidth: float) -> torch.Tensor:
    """k(x, y) = exp(-||x - y||^2 / (2 bw^2)), shape (len(x), len(y))."""
    return torch.exp(-torch.cdist(x, y) ** 2 / (2 * bandwidth**2))


def quantile_bandwidth(x: torch.Tensor, q: float = 0.1, n_pairs: int = 100_000,
                       generator: torch.Generator | None = None) -> float:
    """The q-quantile of ||x_i - x_j|| over random pairs i != j (the authors use q = 0.1)."""
    x = as_tensor(x, "bandwidth data", ndim=2)
    if len(x) < 2:
        raise ValueError("need at least two points to pick a bandwidth")
    if not 0 < q < 1:
        raise ValueError(f"quantile q must lie in (0, 1), got {q}")
    i = torch.randint(len(x), (n_pairs,), generator=generator)
    j = torch.randint(len(x) - 1, (n_pairs,), generator=generator)
    j = j + (j >= i)  # j != i
    d = (x[i] - x[j]).norm(dim=1)
    bw = float(torch.quantile(d, q))
    if bw <= 0:
        raise ValueError("bandwidth is 0: more than a fraction q of the pairs coincide")
    return bw


def mean_embedding_gap(phi_policy: torch.Tensor, phi_expert: torch.Tensor) -> torch.Tensor:
    """E_{d^pi} phi - E_{D_e} phi."""
    return phi_policy.mean(0) - phi_expert.mean(0)


def discriminator(phi_policy: torch.Tensor, phi_expert: torch.Tensor, normalize: bool = True) -> torch.Tensor:
    """The maximising w: over the unit ball (``normalize=True``), or the paper's / authors' unnormalised gap."""
    gap = mean_embedding_gap(phi_policy, phi_expert)
    if not normalize:
        return gap
    n = gap.norm()
    return gap / n if n > 0 else gap


def mmd(phi_policy: torch.Tensor, phi_expert: torch.Tensor) -> float:
    """RFF estimate of MMD: max_{||w|| <= 1} w^T (E phi_pi - E phi_e) = ||E phi_pi - E phi_e||."""
    return float(mean_embedding_gap(phi_policy, phi_expert).norm())


def check_lambda(lam: float) -> float:
    """The cost's weight lambda must lie in [0, 1] (1: the penalty alone)."""
    if not 0 <= lam <= 1:
        raise ValueError(f"lambda_penalty must lie in [0, 1], got {lam}")
    return lam


def milo_cost(f: torch.Tensor, b: torch.Tensor, lam: float, clip: str = "none") -> torch.Tensor:
    """c(s,a) = (1 - lambda) f(s,a) + lambda b(s,a) (paper, Appendix "Cost Function Details").

    ``f = w^T phi`` is high where the policy visits more than the expert; the
    policy minimises c (the reward is -c).  ``clip="authors"`` clamps f to [-1, 0]
    as the authors' code does, so -c's IPM part lies in [0, 1 - lambda]: a bonus
    for surviving in terminating tasks.  ``clip="none"`` is the paper's cost; with a
    unit-norm w and |phi| <= sqrt(2), |f| <= sqrt(2) already.
    """
    check_lambda(lam)
    if clip == "authors":
        f = f.clamp(-1.0, 0.0)
    elif clip != "none":
        raise ValueError(f"clip must be 'none' or 'authors', got {clip!r}")
    return (1 - lam) * f + lam * b
