"""A torque-limited pendulum swing-up, vectorised in torch, whose dynamics are exactly a KNR.

State s = (theta, theta_dot), theta = 0 upright, not wrapped.  With the
semi-implicit Euler step of gymnasium's Pendulum (without its speed clip, which
would break linearity),

    theta_dot' = theta_dot + dt (3 g / (2 l) sin theta + 3 / (m l^2) u)
    theta'     = theta + dt theta_dot',      u = clip(a, -max_torque, max_torque),

s' = W* phi(s, a) + zeta eps with phi(s, a) = (theta, theta_dot, sin theta, u): a
Kernelized Nonlinear Regulator (paper, Example 2) with a known feature map.
``TASKS["pendulum_nonknr"]`` adds quadratic drag and an angle-dependent motor gain,
which no linear function of phi represents (the GP chapter's test bed).
The reward is gymnasium's: -(wrap(theta)^2 + 0.1 theta_dot^2 + 0.001 u^2).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn


@dataclass(frozen=True)
class PendulumConfig:
    dt: float = 0.05
    g: float = 10.0
    m: float = 1.0
    l: float = 1.0
    max_torque: float = 2.0
    noise_std: float = 0.01
    """zeta: standard deviation of the Gaussian transition noise."""
    horizon: int = 100
    drag: float = 0.0
    """Quadratic air drag c: adds -c theta_dot |theta_dot| to the angular acceleration (not a KNR)."""
    gain_dip: float = 0.0
    """Motor gain 1 - g (1 - cos theta) / 2: full at the top, 1 - g hanging down (not a KNR)."""

    @property
    def is_knr(self) -> bool:
        return self.drag == 0 and self.gain_dip == 0


#: The two test beds: the KNR pendulum, and a variant whose dynamics are not linear in phi.
TASKS = {"pendulum": PendulumConfig(), "pendulum_nonknr": PendulumConfig(drag=0.1, gain_dip=-0.8)}


def wrap_angle(theta: torch.Tensor) -> torch.Tensor:
    return torch.remainder(theta + math.pi, 2 * math.pi) - math.pi


def uniform_box(n: int, generator: torch.Generator, max_torque: float = 2.0, max_speed: float = 8.0) -> tuple:
    """n (s, a) uniform over theta in [-pi, pi], |theta_dot| <= max_speed, |a| <= max_torque: the box
    where the calibration checks look beyond the data."""
    u = torch.rand(n, 3, generator=generator)
    s = torch.stack([(2 * u[:, 0] - 1) * math.pi, (2 * u[:, 1] - 1) * max_speed], -1)
    return s, (2 * u[:, 2:] - 1) * max_torque


class PendulumFeatures(nn.Module):
    """Policy input (cos theta, sin theta, theta_dot) from the state (theta, theta_dot)."""

    out_dim = 3

    def forward(self, s):
        return torch.stack([torch.cos(s[..., 0]), torch.sin(s[..., 0]), s[..., 1]], dim=-1)


def cost_input(s, a) -> torch.Tensor:
    """(cos theta, sin theta, theta_dot, a): the discriminator's view of (s, a), blind to full turns."""
    return torch.cat([torch.cos(s[..., :1]), torch.sin(s[..., :1]), s[..., 1:], a], dim=-1)


class Pendulum:
    obs_dim, act_dim, feature_dim = 2, 1, 4

    def __init__(self, cfg: PendulumConfig = PendulumConfig()):
        self.cfg = cfg
        c = cfg
        k_g, k_u = 3 * c.g / (2 * c.l), 3 / (c.m * c.l**2)
        # rows: theta', theta_dot'; columns: theta, theta_dot, sin theta, u
        self.W_star = torch.tensor([[1.0, c.dt, c.dt**2 * k_g, c.dt**2 * k_u],
                                    [0.0, 1.0, c.dt * k_g, c.dt * k_u]])

    @property
    def horizon(self) -> int:
        return self.cfg.horizon

    def features(self, s, a) -> torch.Tensor:
        """phi(s, a) = (theta, theta_dot, sin theta, clip(a)), shape (..., 4)."""
        u = a[..., 0].clamp(-self.cfg.max_torque, self.cfg.max_torque)
        return torch.stack([s[..., 0], s[..., 1], torch.sin(s[..., 0]), u], dim=-1)

    def mean_next(self, s, a) -> torch.Tensor:
        if self.cfg.is_knr:
            return self.features(s, a) @ self.W_star.T
        c = self.cfg
        th, thd = s[..., 0], s[..., 1]
        u = a[..., 0].clamp(-c.max_torque, c.max_torque) * (1 - c.gain_dip * (1 - torch.cos(th)) / 2)
        thd2 = thd + c.dt * (3 * c.g / (2 * c.l) * torch.sin(th) + 3 / (c.m * c.l**2) * u - c.drag * thd * thd.abs())
        return torch.stack([th + c.dt * thd2, thd2], dim=-1)

    def step(self, s, a, generator: torch.Generator | None = None) -> torch.Tensor:
        noise = torch.randn(s.shape, generator=generator, dtype=s.dtype)
        return self.mean_next(s, a) + self.cfg.noise_std * noise

    def reward(self, s, a) -> torch.Tensor:
        u = a[..., 0].clamp(-self.cfg.max_torque, self.cfg.max_torque)
        return -(wrap_angle(s[..., 0]) ** 2 + 0.1 * s[..., 1] ** 2 + 0.001 * u**2)

    def terminated(self, s) -> torch.Tensor:
        """The pendulum never terminates (time limit only)."""
        return torch.zeros(s.shape[:-1], dtype=torch.bool, device=s.device)

    def reset(self, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
        u = torch.rand(n, 2, generator=generator)
        return torch.stack([(2 * u[:, 0] - 1) * math.pi, 2 * u[:, 1] - 1], dim=-1)

    @torch.no_grad()
    def rollout(self, policy_fn, n: int, generator: torch.Generator | None = None, s0=None):
        """n episodes of the horizon; ``policy_fn(s) -> a``.  Returns dict of (n, T, .) tensors."""
        s = self.reset(n, generator) if s0 is None else s0.clone()
        T = self.horizon
        S = torch.empty(n, T, 2)
        A = torch.empty(n, T, 1)
        R = torch.empty(n, T)
        S2 = torch.empty(n, T, 2)
        for t in range(T):
            a = policy_fn(s)
            s2 = self.step(s, a, generator)
            S[:, t], A[:, t], R[:, t], S2[:, t] = s, a, self.reward(s, a), s2
            s = s2
        return {"s": S, "a": A, "r": R, "s_next": S2}
