"""Natural policy gradient / TRPO with the BC regulariser of Algorithm 2, line 6.

    theta <- theta + alpha F^{-1} (g_PG + lambda_BC g_BC),

g_PG the gradient of the importance-weighted surrogate E[ratio * A] (A: advantage of
the reward -c), g_BC the gradient of E_{D_e}[log pi(a|s)] (the BC loss l is the
negative log-likelihood), F the Fisher matrix of pi, applied as Fisher-vector
products by double back-propagation of the mean KL, and F^{-1} applied by
conjugate gradient.  alpha = sqrt(2 delta / x^T F x) puts the quadratic KL model at
delta; an optional backtracking line search enforces the measured KL <= delta
and an improvement of the surrogate.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn
from torch.nn.utils import parameters_to_vector, vector_to_parameters

from ..checks import positive


def mlp(sizes, activation=nn.Tanh) -> nn.Sequential:
    layers = []
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
        layers.append(nn.Linear(a, b))
        if i < len(sizes) - 2:
            layers.append(activation())
    return nn.Sequential(*layers)


def init_from(net: nn.Module, generator: torch.Generator) -> None:
    """nn.Linear's default uniform initialisation, drawn from ``generator`` (not the global RNG)."""
    with torch.no_grad():
        for m in net.modules():
            if isinstance(m, nn.Linear):
                bound = 1.0 / m.in_features ** 0.5
                m.weight.uniform_(-bound, bound, generator=generator)
                m.bias.uniform_(-bound, bound, generator=generator)


class GaussianPolicy(nn.Module):
    """pi(a|s) = N(mu_theta(s), diag(exp(2 log_std))); tanh MLP, state-independent log-std with a floor."""

    def __init__(self, obs_dim: int, act_dim: int, hidden=(32, 32), log_std_init: float = -0.25,
                 min_log_std: float = -2.0, generator: torch.Generator | None = None,
                 features: nn.Module | None = None):
        super().__init__()
        self.obs_dim, self.act_dim = obs_dim, act_dim
        self.features = features if features is not None else nn.Identity()
        in_dim = getattr(features, "out_dim", obs_dim)
        self.net = mlp((in_dim,) + tuple(hidden) + (act_dim,))
        if generator is not None:
            init_from(self.net, generator)
        with torch.no_grad():  # small last layer: the initial policy is near-zero mean (as mjrl)
            self.net[-1].weight.mul_(1e-2)
            self.net[-1].bias.mul_(1e-2)
        self.log_std = nn.Parameter(torch.full((act_dim,), float(log_std_init)))
        self.min_log_std = float(min_log_std)

    def mean(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net(self.features(obs))

    def std_log(self) -> torch.Tensor:
        return self.log_std.clamp(min=self.min_log_std)

    def log_prob(self, obs, act) -> torch.Tensor:
        mu, ls = self.mean(obs), self.std_log()
        return (-0.5 * ((act - mu) / ls.exp()) ** 2 - ls - 0.5 * torch.log(torch.tensor(2 * torch.pi))).sum(-1)

    @torch.no_grad()
    def sample(self, obs, generator: torch.Generator | None = None) -> torch.Tensor:
        mu = self.mean(obs)
        # drawn on the CPU generator and moved, so one seeded generator serves CPU and CUDA alike
        noise = torch.randn(mu.shape, generator=generator, dtype=mu.dtype).to(mu.device)
        return mu + self.std_log().exp() * noise

    @torch.no_grad()
    def act(self, obs, deterministic: bool = False, generator=None) -> torch.Tensor:
        return self.mean(obs) if deterministic else self.sample(obs, generator)

    def kl_from(self, obs, old_mean, old_log_std) -> torch.Tensor:
        """Mean KL(pi_old || pi_theta) over ``obs`` (closed form for diagonal Gaussians)."""
        mu, ls = self.mean(obs), self.std_log()
        var, old_var = (2 * ls).exp(), (2 * old_log_std).exp()
        kl = ls - old_log_std + (old_var + (old_mean - mu) ** 2) / (2 * var) - 0.5
        return kl.sum(-1).mean()


class ValueFunction(nn.Module):
    """V(s) baseline: an MLP fitted to returns by Adam with L2 regularisation."""

    def __init__(self, obs_dim: int, hidden=(128, 128), features: nn.Module | None = None,
                 generator: torch.Generator | None = None):
        super().__init__()
        self.features = features if features is not None else nn.Identity()
        in_dim = getattr(features, "out_dim", obs_dim) + 1          # + time feature t / T
        self.net = mlp((in_dim,) + tuple(hidden) + (1,), activation=nn.ReLU)
        if generator is not None:
            init_from(self.net, generator)

    def forward(self, obs, time_frac=None):
        x = self.features(obs)
        tf = torch.zeros(x.shape[:-1] + (1,), dtype=x.dtype, device=x.device) if time_frac is None else time_frac.unsqueeze(-1)
        return self.net(torch.cat([x, tf], dim=-1)).squeeze(-1)

    def fit(self, obs, time_frac, targets, epochs: int = 2, lr: float = 1e-4, weight_decay: float = 1e-4,
            batch_size: int = 64, generator: torch.Generator | None = None) -> float:
        """Regress V(s, t/T) on return targets; returns the final mean squared error."""
        opt = torch.optim.Adam(self.parameters(), lr=lr, weight_decay=weight_decay)
        n = len(obs)
        for _ in range(epochs):
            perm = torch.randperm(n, generator=generator)
            for i in range(0, n, batch_size):
                idx = perm[i:i + batch_size]
                loss = ((self(obs[idx], time_frac[idx]) - targets[idx]) ** 2).mean()
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
        with torch.no_grad():
            return float(((self(obs, time_frac) - targets) ** 2).mean())


def gae(rewards, values, dones, mask, gamma: float, lam: float):
    """Generalised advantage estimation on padded batches.

    rewards, dones, mask: (B, T); values: (B, T + 1) (V(s_T) for bootstrapping).
    ``dones[b, t] = 1`` stops bootstrapping after step t (a termination);
    ``mask[b, t] = 0`` marks padding after an episode ended.  Returns (advantages,
    returns) of shape (B, T), zero where masked.
    """
    B, T = rewards.shape
    adv = torch.zeros_like(rewards)
    last = torch.zeros(B, dtype=rewards.dtype, device=rewards.device)
    for t in range(T - 1, -1, -1):
        nonterminal = 1.0 - dones[:, t]
        delta = rewards[:, t] + gamma * values[:, t + 1] * nonterminal - values[:, t]
        last = (delta + gamma * lam * nonterminal * last) * mask[:, t]
        adv[:, t] = last
    return adv, (adv + values[:, :-1]) * mask


def conjugate_gradient(Avp, b: torch.Tensor, iters: int = 25, tol: float = 1e-10) -> torch.Tensor:
    """Solve A x = b for symmetric positive definite A given only x -> A x."""
    x = torch.zeros_like(b)
    r, p = b.clone(), b.clone()
    rr = r @ r
    for _ in range(iters):
        if rr < tol:
            break
        Ap = Avp(p)
        alpha = rr / (p @ Ap)
        x += alpha * p
        r -= alpha * Ap
        rr_new = r @ r
        p = r + (rr_new / rr) * p
        rr = rr_new
    return x


@dataclass
class NPGConfig:
    """The natural-gradient step (defaults: the paper's Table "TRPO/NPG hyperparameters")."""

    max_kl: float = 0.01
    """KL bound delta of the step (paper 0.01; the authors' code 0.05)."""
    cg_iters: int = 25
    """Conjugate-gradient iterations."""
    cg_damping: float = 1e-5
    """Damping added to the Fisher-vector product (paper 1e-5; the authors' code 1e-4)."""
    bc_coef: float = 0.1
    """lambda_BC of Algorithm 2 (paper 0.1)."""
    line_search: bool = True
    """Backtrack until the measured KL <= max_kl and the surrogate improves (mjrl/authors: off)."""
    backtrack_steps: int = 10
    """Halvings tried by the line search."""
    normalize_advantages: bool = True
    """Whiten advantages before the step (as the authors' code)."""


def npg_step(policy: GaussianPolicy, obs, act, adv, cfg: NPGConfig, bc_obs=None, bc_act=None) -> dict:
    """One natural-gradient (TRPO) step of ``policy``; returns diagnostics."""
    positive(cfg.max_kl, "max_kl")
    positive(cfg.cg_damping, "cg_damping", allow_zero=True)
    positive(cfg.bc_coef, "bc_coef", allow_zero=True)
    if len(obs) == 0:
        raise ValueError("npg_step needs a non-empty batch")
    if cfg.normalize_advantages and len(adv) > 1:
        adv = (adv - adv.mean()) / (adv.std() + 1e-8)
    params = [p for p in policy.parameters() if p.requires_grad]
    with torch.no_grad():
        old_logp = policy.log_prob(obs, act)
        old_mean, old_ls = policy.mean(obs), policy.std_log()
    use_bc = cfg.bc_coef > 0 and bc_obs is not None and len(bc_obs) > 0

    def surrogate():
        ratio = (policy.log_prob(obs, act) - old_logp).exp()
        s = (ratio * adv).mean()
        if use_bc:
            s = s + cfg.bc_coef * policy.log_prob(bc_obs, bc_act).mean()
        return s

    L0 = surrogate()
    g = parameters_to_vector(torch.autograd.grad(L0, params))

    def fvp(v):
        kl = policy.kl_from(obs, old_mean, old_ls)
        grads = parameters_to_vector(torch.autograd.grad(kl, params, create_graph=True))
        return parameters_to_vector(torch.autograd.grad(grads @ v, params)) + cfg.cg_damping * v

    x = conjugate_gradient(fvp, g, cfg.cg_iters)
    xFx = float(x @ fvp(x))
    info = {"surrogate_before": float(L0.detach()), "grad_norm": float(g.norm()), "xFx": xFx}
    if not xFx > 0:
        info.update(kl=0.0, step_fraction=0.0, accepted=False)
        return info
    full = (2 * cfg.max_kl / xFx) ** 0.5 * x
    theta0 = parameters_to_vector(params).detach().clone()
    fractions = [0.5**k for k in range(cfg.backtrack_steps)] if cfg.line_search else [1.0]
    for frac in fractions:
        vector_to_parameters(theta0 + frac * full, params)
        with torch.no_grad():
            kl = float(policy.kl_from(obs, old_mean, old_ls))
            L = float(surrogate())
        if not cfg.line_search or (kl <= cfg.max_kl and L > float(L0.detach())):
            info.update(kl=kl, surrogate_after=L, step_fraction=frac, accepted=True)
            return info
    vector_to_parameters(theta0, params)
    info.update(kl=0.0, surrogate_after=float(L0), step_fraction=0.0, accepted=False)
    return info


@dataclass
class PGConfig:
    """Returns, advantages and the critic (defaults: the paper's Table, critic lr 1e-4)."""

    gamma: float = 0.995
    """Discount (paper 0.995)."""
    gae_lambda: float = 0.97
    """GAE lambda (paper 0.97)."""
    value_epochs: int = 2
    """Critic epochs per iteration (paper 2)."""
    value_lr: float = 1e-4
    """Critic Adam learning rate (paper 1e-4)."""
    value_l2: float = 1e-4
    """Critic L2 regularisation (paper 1e-4)."""
    value_batch: int = 64
    """Critic minibatch."""
    bootstrap_timeouts: bool = True
    """Bootstrap V(s_T) at the time limit (the authors treat time-limit ends as terminal)."""


def policy_update(policy: GaussianPolicy, value: ValueFunction, batch, rewards: torch.Tensor,
                  npg_cfg: NPGConfig, pg_cfg: PGConfig, bc_obs=None, bc_act=None,
                  generator: torch.Generator | None = None) -> dict:
    """GAE on ``batch`` with per-step ``rewards`` (B, T), one NPG step, then the critic fit."""
    B, T = batch.mask.shape
    horizon = batch.horizon or T
    tf = (torch.arange(T, dtype=torch.float32, device=batch.mask.device) / horizon).expand(B, T)
    with torch.no_grad():
        v = value(batch.s, tf)
        v_last = value(batch.s_next[:, -1], torch.full((B,), T / horizon, device=batch.mask.device))
        v_next_T = v_last * (1.0 if pg_cfg.bootstrap_timeouts else 0.0)
    values = torch.cat([v, v_next_T.unsqueeze(1)], dim=1)
    # a trajectory that ended earlier than T has mask 0 after its end: its own last real step
    # carries done (termination) or is the horizon; padding is zeroed by the mask
    adv, ret = gae(rewards * batch.mask, values * torch.cat([batch.mask, batch.mask[:, -1:]], 1),
                   batch.done, batch.mask, pg_cfg.gamma, pg_cfg.gae_lambda)
    m = batch.mask.bool()
    info = npg_step(policy, batch.s[m], batch.a[m], adv[m], npg_cfg, bc_obs, bc_act)
    info["value_mse"] = value.fit(batch.s[m], tf[m], ret[m], pg_cfg.value_epochs, pg_cfg.value_lr,
                                  pg_cfg.value_l2, pg_cfg.value_batch, generator)
    return info
