"""Batched rollouts, in the true system or in the learned ensemble, as padded tensors.

Every environment-like object here has ``horizon``, ``step(s, a, generator)`` and
``terminated(s)``; a model step also returns the penalty of the (s, a) it was
given, from the same batched forward.  Trajectories come back as (B, T, .) tensors
with ``mask[b, t] = 1`` on real steps and ``done[b, t] = 1`` where a termination
(not the time limit) ended the episode.  With ``action_clip`` a model sees the action
clamped to the box, as the simulator does; the batch keeps the action as sampled, whose
log-probability the policy gradient needs.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from .penalties import SigmaPenalty


def check_action_clip(c: float | None) -> float | None:
    if c is not None and not (isinstance(c, (int, float)) and math.isfinite(c) and c > 0):
        raise ValueError(f"action_clip must be a positive finite bound or None, got {c!r}")
    return None if c is None else float(c)


def clip_action(a: torch.Tensor, bound: float | None) -> torch.Tensor:
    """a clamped to the box [-bound, bound], as the simulator clamps ctrl to its range (None: a)."""
    return a if bound is None else a.clamp(-bound, bound)


@dataclass
class Batch:
    s: torch.Tensor        # (B, T, ds)
    a: torch.Tensor        # (B, T, da)
    s_next: torch.Tensor   # (B, T, ds)
    mask: torch.Tensor     # (B, T) 1 on real steps
    done: torch.Tensor     # (B, T) 1 where a termination ended the episode
    extra: dict            # per-step (B, T) tensors such as "penalty" or "reward"
    horizon: int = 0       # the episode limit (T can be shorter when every trajectory ended early)

    @property
    def n_steps(self) -> int:
        return int(self.mask.sum())


@torch.no_grad()
def rollout(env, policy_fn, s0: torch.Tensor, generator: torch.Generator | None = None,
            horizon: int | None = None) -> Batch:
    """Advance len(s0) trajectories together until termination or the horizon."""
    B, T = len(s0), horizon or env.horizon
    ds, dev = s0.shape[-1], s0.device
    s = s0.clone()
    alive = torch.ones(B, dtype=torch.bool, device=dev)
    S = torch.zeros(B, T, ds, device=dev)
    S2 = torch.zeros(B, T, ds, device=dev)
    A, mask, done, extra = None, torch.zeros(B, T, device=dev), torch.zeros(B, T, device=dev), {}
    for t in range(T):
        a = policy_fn(s)
        if A is None:
            A = torch.zeros(B, T, a.shape[-1], device=dev)
        out = env.step(s, a, generator)
        s2, info = out if isinstance(out, tuple) else (out, {})
        for k, v in info.items():
            extra.setdefault(k, torch.zeros(B, T, device=dev))[:, t] = v * alive
        term = env.terminated(s2) & alive          # a non-finite state terminates (ModelEnv)
        s2 = torch.where(torch.isfinite(s2), s2, s)   # ... and is never stored: no NaN reaches GAE
        S[:, t], A[:, t], S2[:, t] = s, a, s2
        mask[:, t] = alive.float()
        done[:, t] = term.float()
        s = torch.where(alive[:, None], s2, s)        # ended rows stay frozen (masked out anyway)
        alive = alive & ~term
        if not alive.any():
            mask, done, S, A, S2 = mask[:, :t + 1], done[:, :t + 1], S[:, :t + 1], A[:, :t + 1], S2[:, :t + 1]
            extra = {k: v[:, :t + 1] for k, v in extra.items()}
            break
    return Batch(S, A, S2, mask, done, extra, T)


def concat(batches: list) -> Batch:
    """Batches of trajectories as one batch, each padded to the longest with masked zeros."""
    if len(batches) == 1:
        return batches[0]
    T = max(b.mask.shape[1] for b in batches)

    def cat(xs):
        return torch.cat([torch.nn.functional.pad(x, (0, 0) * (x.ndim - 2) + (0, T - x.shape[1])) for x in xs])
    return Batch(cat([b.s for b in batches]), cat([b.a for b in batches]), cat([b.s_next for b in batches]),
                 cat([b.mask for b in batches]), cat([b.done for b in batches]),
                 {k: cat([b.extra[k] for b in batches]) for k in batches[0].extra}, batches[0].horizon)


class ModelEnv:
    """The learned ensemble as an environment, strictly offline.

    Each trajectory follows one member, drawn uniformly at random when its start
    state is drawn (the authors assign members round-robin per episode).  A fixed
    member per trajectory keeps each rollout a consistent sample of one model's
    dynamics, where switching members every step would average away the
    disagreement that the penalty measures.  Every step runs all members in one
    batched forward: the chosen member gives s', all of them give the penalty.
    """

    def __init__(self, ensemble, penalty, horizon: int, terminated_fn=None,
                 max_state_norm: float | None = None, action_clip: float | None = None):
        self.ensemble, self.penalty, self.horizon = ensemble, penalty, int(horizon)
        self.terminated_fn = terminated_fn
        self.max_state_norm = max_state_norm
        self.action_clip = check_action_clip(action_clip)
        self.members = None

    def start(self, s0: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        self.members = torch.randint(self.ensemble.n_members, (len(s0),), generator=generator).to(s0.device)
        return s0

    def step(self, s, a, generator=None):
        if self.members is None or len(self.members) != len(s):
            raise RuntimeError("call ModelEnv.start(s0) before stepping a new batch")
        a = clip_action(a, self.action_clip)
        delta = self.ensemble.predict_delta(s, a)   # (E, B, ds)
        # the ensemble's own penalty reads the members' predictions of this very step; any other is b(s, a)
        b = self.penalty.from_predictions(delta) if hasattr(self.penalty, "from_predictions") else self.penalty(s, a)
        s2 = s + delta[self.members, torch.arange(len(s), device=s.device)]
        return s2, {"penalty": b}

    def terminated(self, s) -> torch.Tensor:
        term = torch.zeros(len(s), dtype=torch.bool, device=s.device)
        if self.terminated_fn is not None:
            term |= self.terminated_fn(s)
        if self.max_state_norm is not None:   # a model that diverges ends its episode (as the authors)
            term |= s.norm(dim=-1) >= self.max_state_norm
        return term | ~torch.isfinite(s).all(dim=-1)


class CalibratedModelEnv:
    """A calibrated model (KNR, GP) as an environment: s' ~ P_hat(.|s, a), and the penalty.

    The model provides ``sample_next(s, a, generator)``; ``penalty(s, a)`` is any
    :mod:`milo_lite.engine.penalties` callable.  There are no members to choose: the model's
    own noise is the randomness, as in the paper's P_hat.
    """

    def __init__(self, model, penalty, horizon: int, terminated_fn=None, max_state_norm: float | None = None,
                 action_clip: float | None = None):
        self.model, self.penalty, self.horizon = model, penalty, int(horizon)
        self.terminated_fn, self.max_state_norm = terminated_fn, max_state_norm
        self.action_clip = check_action_clip(action_clip)

    def start(self, s0: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        return s0

    def step(self, s, a, generator=None):
        a = clip_action(a, self.action_clip)
        if isinstance(self.penalty, SigmaPenalty) and hasattr(self.model, "sample_with_sigma"):
            s2, sig = self.model.sample_with_sigma(s, a, generator)     # one posterior for both (GP)
            return s2, {"penalty": self.penalty.from_sigma(sig)}
        return self.model.sample_next(s, a, generator), {"penalty": self.penalty(s, a)}

    terminated = ModelEnv.terminated
