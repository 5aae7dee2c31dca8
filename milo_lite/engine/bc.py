"""Behaviour cloning of a Gaussian policy: the baselines (expert data; offline + expert data)
and the warm start of MILO's policy."""
from __future__ import annotations

from dataclasses import dataclass

import torch

from ..checks import as_tensor, positive, same_length
from .npg import GaussianPolicy


@dataclass
class BCConfig:
    """Supervised fitting of pi(a|s)."""

    loss: str = "nll"
    """'nll' (log-likelihood, also fits the log-std) or 'mse' (mean action only, the authors' warm start)."""
    epochs: int = 100
    """Passes over the data."""
    lr: float = 1e-3
    """Adam learning rate."""
    batch_size: int = 64
    """Minibatch size."""


def behaviour_cloning(policy: GaussianPolicy, s, a, cfg: BCConfig | None = None,
                      generator: torch.Generator | None = None) -> list:
    """Fit ``policy`` to (s, a) in place; returns the loss of each epoch."""
    cfg = cfg or BCConfig()
    s = as_tensor(s, "BC states", ndim=2, dim=policy.obs_dim)
    a = as_tensor(a, "BC actions", ndim=2, dim=policy.act_dim)
    same_length(states=s, actions=a)
    positive(cfg.lr, "lr")
    if cfg.loss not in ("nll", "mse"):
        raise ValueError(f"loss must be 'nll' or 'mse', got {cfg.loss!r}")
    params = list(policy.parameters()) if cfg.loss == "nll" else list(policy.net.parameters())
    opt = torch.optim.Adam(params, lr=cfg.lr)
    losses = []
    for _ in range(int(cfg.epochs)):
        perm = torch.randperm(len(s), generator=generator)
        total = 0.0
        for i in range(0, len(s), cfg.batch_size):
            idx = perm[i:i + cfg.batch_size]
            if cfg.loss == "nll":
                loss = -policy.log_prob(s[idx], a[idx]).mean()
            else:
                loss = ((policy.mean(s[idx]) - a[idx]) ** 2).sum(-1).mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            total += float(loss.detach()) * len(idx)
        losses.append(total / len(s))
    return losses
