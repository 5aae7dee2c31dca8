"""Offline ValueDICE (Kostrikov, Nachum and Tompson, 2020): the paper's off-policy IL baseline.

ValueDICE learns nu(s, a) and pi by the saddle point (with Bellman-difference
d(s, a, s') = nu(s, a) - gamma nu(s', a'), a' ~ pi(.|s'))

    J(pi, nu) = log E_{mix}[exp d] - (1 - alpha)(1 - gamma) E_{s0 ~ D_e}[nu(s0, pi(s0))] - alpha E_{D_o}[d],

where "mix" weighs expert transitions by 1 - alpha and offline ("replay") transitions by alpha;
nu minimises J (with a gradient penalty), pi maximises it. Offline means the replay buffer is the
fixed offline data: there is no environment interaction. With alpha = 0 the offline data enters
only through the gradient penalty, so we keep the original paper's alpha = 0.1 (the replay
regulariser) and its gradient penalty 10 on nu. ValueDICE needs s' for its expert pairs; it gets
them from the same expert transitions (more than MILO's (s, a) pairs). Two simplifications: the
actor's samples are clipped to the action box (the original squashes with tanh), and there are
no absorbing states (terminal transitions bootstrap like the others).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

from ..engine.npg import GaussianPolicy, init_from, mlp


@dataclass
class ValueDiceConfig:
    iterations: int = 10_000
    """Gradient steps of nu and pi (the paper reports ValueDICE after 10 000)."""
    batch_size: int = 256
    gamma: float = 0.99
    alpha: float = 0.1
    """Weight of the offline (replay) data in the mixture; 0 ignores the offline data."""
    nu_lr: float = 1e-3
    actor_lr: float = 1e-5
    grad_penalty: float = 10.0
    """Coefficient of (||grad nu|| - 1)^2 on interpolates of expert and policy (s, a)."""
    orthogonal_reg: float = 1e-4
    """Orthogonal regularisation of the actor's hidden weights (the original)."""
    nu_hidden: tuple = (256, 256)


def _orthogonal_penalty(policy: GaussianPolicy) -> torch.Tensor:
    pen = 0.0
    for m in policy.net:
        if isinstance(m, nn.Linear) and m.out_features != policy.act_dim:
            w = m.weight
            prod = w @ w.T
            pen = pen + ((prod * (1 - torch.eye(len(prod)))) ** 2).sum()
    return pen


def log_mixture_mean_exp(d_e: torch.Tensor, d_o: torch.Tensor, alpha: float) -> torch.Tensor:
    """log((1 - alpha) mean(exp d_e) + alpha mean(exp d_o)), stably (logsumexp)."""
    if not 0 <= alpha < 1:
        raise ValueError(f"alpha must lie in [0, 1), got {alpha}")
    terms = [math.log(1 - alpha) + torch.logsumexp(d_e, 0) - math.log(len(d_e))]
    if alpha > 0:
        terms.append(math.log(alpha) + torch.logsumexp(d_o, 0) - math.log(len(d_o)))
    return torch.logsumexp(torch.stack(terms), 0)


def valuedice(policy: GaussianPolicy, expert: dict, offline: dict, cfg: ValueDiceConfig,
              generator: torch.Generator, act_low: float = -1.0, act_high: float = 1.0, log=None) -> nn.Module:
    """Train ``policy`` in place on expert (s, a, s') and offline (s, a, s'); returns nu."""
    ds, da = policy.obs_dim, policy.act_dim
    nu = mlp((ds + da,) + tuple(cfg.nu_hidden) + (1,), activation=nn.ReLU)
    init_from(nu, generator)
    opt_nu = torch.optim.Adam(nu.parameters(), lr=cfg.nu_lr)
    opt_pi = torch.optim.Adam(policy.parameters(), lr=cfg.actor_lr)
    es, ea, es2 = expert["s"], expert["a"], expert["s_next"]
    os_, oa, os2 = offline["s"], offline["a"], offline["s_next"]

    def act(s):   # reparameterised a ~ pi(.|s), clipped to the action box
        eps = torch.randn(s.shape[0], da, generator=generator)
        return (policy.mean(s) + policy.std_log().exp() * eps).clamp(act_low, act_high)

    def v(s, a):
        return nu(torch.cat([s, a], -1)).squeeze(-1)

    for it in range(cfg.iterations):
        ie = torch.randint(len(es), (cfg.batch_size,), generator=generator)
        io = torch.randint(len(os_), (cfg.batch_size,), generator=generator)
        s_e, a_e, s2_e = es[ie], ea[ie], es2[ie]
        s_o, a_o, s2_o = os_[io], oa[io], os2[io]
        s0 = es[torch.randint(len(es), (cfg.batch_size,), generator=generator)]
        a2_e, a2_o, a0 = act(s2_e), act(s2_o), act(s0)
        d_e = v(s_e, a_e) - cfg.gamma * v(s2_e, a2_e)
        d_o = v(s_o, a_o) - cfg.gamma * v(s2_o, a2_o)
        nonlinear = log_mixture_mean_exp(d_e, d_o, cfg.alpha)
        linear = (1 - cfg.alpha) * (1 - cfg.gamma) * v(s0, a0).mean() + cfg.alpha * d_o.mean()
        loss = nonlinear - linear
        # gradient penalty (the original's): on interpolates of expert and offline (s, a), and of
        # expert and offline (s', pi(s'))
        gp = 0.0
        for x_e, x_o in ((torch.cat([s_e, a_e], -1), torch.cat([s_o, a_o], -1)),
                         (torch.cat([s2_e, a2_e], -1).detach(), torch.cat([s2_o, a2_o], -1).detach())):
            u = torch.rand(len(x_e), 1, generator=generator)
            x = (u * x_e + (1 - u) * x_o).requires_grad_(True)
            g = torch.autograd.grad(nu(x).sum(), x, create_graph=True)[0]
            gp = gp + cfg.grad_penalty * ((g.norm(dim=-1) - 1) ** 2).mean()
        opt_nu.zero_grad(set_to_none=True), opt_pi.zero_grad(set_to_none=True)
        (loss + gp).backward(retain_graph=True, inputs=list(nu.parameters()))
        pi_loss = -loss + cfg.orthogonal_reg * _orthogonal_penalty(policy)
        pi_loss.backward(inputs=list(policy.parameters()))
        opt_nu.step(), opt_pi.step()
        if log is not None and (it + 1) % max(1, cfg.iterations // 20) == 0:
            log({"iteration": it + 1, "loss": float(loss.detach()), "grad_penalty": float(gp.detach())})
    return nu
