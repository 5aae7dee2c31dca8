"""An independent reference: cross-entropy-method MPC on known dynamics (no learning)."""
from __future__ import annotations

import torch


@torch.no_grad()
def cem_mpc_returns(env, s0: torch.Tensor, generator: torch.Generator, plan_horizon: int = 30,
                    population: int = 300, elites: int = 30, iters: int = 5, init_std: float = 1.5,
                    act_low: float = -2.0, act_high: float = 2.0) -> torch.Tensor:
    """Return of each episode when every action is planned by CEM on the noise-free model.

    At each step, for every episode at once: sample ``population`` open-loop action
    sequences, score them by the summed reward of the mean dynamics, refit a
    Gaussian to the ``elites`` best, repeat ``iters`` times; play the first action of
    the final mean, shift the plan by one step.
    """
    s = s0.clone()
    N, H, P = len(s0), plan_horizon, population
    mean = torch.zeros(N, H, 1)
    total = torch.zeros(N)
    for _ in range(env.horizon):
        std = torch.full((N, H, 1), init_std)
        for _ in range(iters):
            acts = (mean.unsqueeze(1) + std.unsqueeze(1) * torch.randn(N, P, H, 1, generator=generator))
            acts = acts.clamp(act_low, act_high)
            x = s.unsqueeze(1).expand(N, P, s.shape[-1]).reshape(N * P, -1)
            score = torch.zeros(N * P)
            flat = acts.reshape(N * P, H, 1)
            for h in range(H):
                score += env.reward(x, flat[:, h])
                x = env.mean_next(x, flat[:, h])
            top = score.view(N, P).topk(elites, dim=1).indices
            el = torch.gather(acts, 1, top[..., None, None].expand(N, elites, H, 1))
            mean, std = el.mean(1), el.std(1) + 1e-3
        a = mean[:, 0]
        total += env.reward(s, a)
        s = env.step(s, a, generator)
        mean = torch.cat([mean[:, 1:], torch.zeros(N, 1, 1)], dim=1)
    return total
