"""The policies that make the MuJoCo data: experts, behaviour policies, uniform random.

Experts are trained by ``data_scripts/train_expert.py`` (SAC) and stored as npz weights of a
tanh-squashed Gaussian MLP; ``data/<task>/policies.json`` lists them with their returns.
A policy is run either by its mean action (``act="mean"``: the experts) or by sampling
(``act="sample"``: the behaviour policies, whose noise is part of the data's coverage).
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from ..io import field, read_json, save_npz_atomic

LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0
ACT_MODES = ("mean", "sample", "uniform")


class SquashedGaussianMLP(nn.Module):
    """a = scale * tanh(u), u ~ N(mu(z), sigma(z)^2), z = clip((s - m) / sd, -c, c); SAC's actor.

    The input normaliser (m, sd, c) is part of the policy and of its file, so a stored policy
    is exactly the one that was trained."""

    def __init__(self, obs_dim: int, act_dim: int, hidden=(256, 256), act_scale: float = 1.0):
        super().__init__()
        layers, d = [], obs_dim
        for h in hidden:
            layers += [nn.Linear(d, h), nn.ReLU()]
            d = h
        self.body = nn.Sequential(*layers)
        self.head = nn.Linear(d, 2 * act_dim)
        self.obs_dim, self.act_dim, self.hidden = obs_dim, act_dim, tuple(hidden)
        self.act_scale = float(act_scale)
        self.register_buffer("obs_mean", torch.zeros(obs_dim))
        self.register_buffer("obs_std", torch.ones(obs_dim))
        self.register_buffer("obs_clip", torch.tensor(float("inf")))

    def normalize(self, s: torch.Tensor) -> torch.Tensor:
        c = float(self.obs_clip)
        return ((s - self.obs_mean) / self.obs_std).clamp(-c, c)

    def dist(self, s: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mu, log_std = self.head(self.body(self.normalize(s))).chunk(2, dim=-1)
        return mu, log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)

    def sample(self, s: torch.Tensor, generator: torch.Generator | None = None
               ) -> tuple[torch.Tensor, torch.Tensor]:
        """(action, log-probability of the action), reparameterised."""
        mu, log_std = self.dist(s)
        std = log_std.exp()
        # drawn on the (CPU) generator and moved: one seeded generator serves CPU and CUDA
        eps = torch.randn(mu.shape, generator=generator, dtype=mu.dtype).to(mu.device)
        u = mu + std * eps
        t = torch.tanh(u)
        # log N(u) minus the log-Jacobian of a = scale * tanh(u), in a stable form
        logp = (-0.5 * eps.pow(2) - log_std - 0.5 * np.log(2 * np.pi)).sum(-1)
        logp = logp - (2 * (np.log(2) - u - nn.functional.softplus(-2 * u))).sum(-1)
        logp = logp - self.act_dim * np.log(self.act_scale)
        return self.act_scale * t, logp

    def mean_action(self, s: torch.Tensor) -> torch.Tensor:
        return self.act_scale * torch.tanh(self.dist(s)[0])

    # npz storage: weights by state-dict name plus the shape, no pickle
    def save_npz(self, path, **meta) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        arrays = {f"w/{k}": v.detach().cpu().numpy() for k, v in self.state_dict().items()}
        arrays["shape"] = np.array([self.obs_dim, self.act_dim, *self.hidden], dtype=np.int64)
        arrays["act_scale"] = np.array(self.act_scale, dtype=np.float64)
        arrays["meta"] = np.array(json.dumps(meta))
        return save_npz_atomic(path, arrays)

    @classmethod
    def load_npz(cls, path) -> "SquashedGaussianMLP":
        """A policy written by :meth:`save_npz`, checked: sizes in range before anything is allocated,
        ``act_scale`` finite and > 0, weights finite, ``obs_std`` > 0, ``obs_clip`` > 0."""
        from ..io import check_sizes, load_state_checked
        path = Path(path)
        if not path.exists():
            raise FileNotFoundError(f"policy file {path} does not exist")
        try:
            with np.load(path, allow_pickle=False) as z:
                shape = z["shape"].tolist()
                scale = float(z["act_scale"])
                state = {k[2:]: torch.from_numpy(z[k]) for k in z.files if k.startswith("w/")}
        except Exception as e:  # KeyError, ValueError, OSError, zipfile.BadZipFile
            raise ValueError(f"policy file {path} is not a valid policy npz: {type(e).__name__}: {e}") from None
        if not isinstance(shape, list) or len(shape) < 2:
            raise ValueError(f"policy file {path}: field 'shape' is {shape}, expected [obs_dim, act_dim, hidden...]")
        shape = check_sizes(shape, path, "policy file")
        if not (np.isfinite(scale) and scale > 0):
            raise ValueError(f"policy file {path}: field 'act_scale' is {scale}, expected a finite number > 0")
        pol = cls(shape[0], shape[1], tuple(shape[2:]), act_scale=scale)
        for k, v in pol.state_dict().items():   # files without a normaliser: identity (a copy, never the buffer)
            if k.startswith("obs_"):
                state.setdefault(k, v.clone())
        clip_t = state.pop("obs_clip")            # may be inf (no clipping), never NaN or <= 0
        if clip_t.numel() != 1 or not float(clip_t) > 0:
            raise ValueError(f"policy file {path}: 'obs_clip' is {clip_t.tolist()}, expected one number > 0 (inf: none)")
        clip = float(clip_t)
        std = state.get("obs_std")
        if isinstance(std, torch.Tensor) and std.is_floating_point() and not (std > 0).all():
            raise ValueError(f"policy file {path}: 'obs_std' has entries <= 0 or NaN (the normaliser divides by it)")
        state["obs_clip"] = torch.tensor(1.0)    # checked above: keep it out of the finiteness check
        load_state_checked(pol, state, path, "policy file")
        pol.obs_clip.fill_(clip)
        return pol


@dataclass
class DataPolicy:
    """A policy as the data scripts run it (``milo_lite.data.mujoco.collect`` draws its noise)."""
    name: str
    act_mode: str
    net: SquashedGaussianMLP | None
    act_dim: int
    act_low: float = -1.0
    act_high: float = 1.0

    def __post_init__(self) -> None:
        if self.act_mode not in ACT_MODES:
            raise ValueError(f"policy {self.name!r}: act mode must be one of {ACT_MODES}, got {self.act_mode!r}")
        if self.act_mode != "uniform" and self.net is None:
            raise ValueError(f"policy {self.name!r}: act mode {self.act_mode!r} needs a network")


def load_policies(task: str, data_dir="data") -> dict:
    """``data/<task>/policies.json``, validated: the dict as written by ``data_scripts``."""
    path = Path(data_dir) / task / "policies.json"
    if not path.exists():
        raise FileNotFoundError(f"{path} does not exist: train and select the policies first "
                                f"(data_scripts/train_expert.py, data_scripts/select_policies.py)")
    meta = read_json(path, "policy list")
    pols = field(meta, "policies", dict, path)
    for name in ("expert", "behaviour_50", "behaviour_25", "random"):
        entry = pols.get(name)
        if entry is None:
            raise ValueError(f"{path}: policy {name!r} is missing (has {sorted(pols)})")
        where = f"{path} policy {name!r}:"
        if not isinstance(entry, dict):
            raise ValueError(f"{where} expected an object, got {type(entry).__name__}")
        if entry.get("act") not in ACT_MODES:
            raise ValueError(f"{where} field 'act' is {entry.get('act')!r}, expected one of {ACT_MODES}")
        field(entry, "return_mean", "number", path, f"policy {name!r} in")
        if entry["act"] != "uniform":
            f = field(entry, "file", str, path, f"policy {name!r} in")
            if Path(f).is_absolute() or ".." in Path(f).parts:
                raise ValueError(f"{where} field 'file' is {f!r}, expected a path inside data/{task}/")
    return meta


def load_policy(task: str, name: str, data_dir="data") -> DataPolicy:
    """One of the task's committed policies ("expert", "behaviour_50", "behaviour_25", "random")."""
    from ..envs.mujoco import action_bounds, get_task
    meta = load_policies(task, data_dir)
    entry = meta["policies"].get(name)
    if entry is None:
        raise ValueError(f"task {task}: no policy {name!r} (has {sorted(meta['policies'])})")
    spec = get_task(task)
    low, high = action_bounds(spec)
    net = None
    if entry["act"] != "uniform":
        net = SquashedGaussianMLP.load_npz(Path(data_dir) / task / entry["file"])
        if (net.obs_dim, net.act_dim) != (spec.obs_dim, spec.act_dim):
            raise ValueError(f"{entry['file']}: policy dims ({net.obs_dim}, {net.act_dim}) do not match "
                             f"task {spec.name} ({spec.obs_dim}, {spec.act_dim})")
    return DataPolicy(name, entry["act"], net, spec.act_dim, low, high)
