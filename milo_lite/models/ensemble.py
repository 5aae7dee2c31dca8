"""Dynamics ensemble: E MLPs trained at once through one vectorised layer.

Each member predicts the normalised state change (s' - s - mean) / scale from the
normalised (s, a), as in the paper (Appendix "Dynamics Ensemble Architecture").
Weights are stored as (E, in, out) tensors, so one batched matmul runs all
members; member k's initial weights and its minibatch order come from its own
seed, so the ensemble trains exactly as E separate models would.
"""
from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field

import numpy as np
import torch
from torch import nn

from ..checks import as_tensor, positive, same_length
from .precision import (MasterWeightAdamW, bf16_emulated, ensemble_optimizer, precision_name, resolve_precision,
                        round_bf16)


class EnsembleLinear(nn.Module):
    """y_k = x_k W_k + b_k for k = 1..E; x of shape (E, B, in)."""

    def __init__(self, n_members: int, in_features: int, out_features: int):
        super().__init__()
        self.weight = nn.Parameter(torch.empty(n_members, in_features, out_features))
        self.bias = nn.Parameter(torch.empty(n_members, 1, out_features))

    def reset_member(self, k: int, generator: torch.Generator) -> None:
        """PyTorch's nn.Linear initialisation, drawn from the member's own generator."""
        fan_in = self.weight.shape[1]
        bound = 1.0 / math.sqrt(fan_in)
        with torch.no_grad():
            self.weight[k].uniform_(-bound, bound, generator=generator)
            self.bias[k].uniform_(-bound, bound, generator=generator)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.baddbmm(self.bias, x, self.weight)


@dataclass
class Normalizer:
    """Per-dimension (x - mean) / scale, with scale the std (default) or the authors' mean absolute deviation."""

    mean: torch.Tensor
    scale: torch.Tensor

    @classmethod
    def fit(cls, x: torch.Tensor, kind: str = "std") -> "Normalizer":
        mean = x.mean(0)
        if kind == "std":
            scale = x.std(0, unbiased=False)
        elif kind == "mad":
            scale = (x - mean).abs().mean(0)
        else:
            raise ValueError(f"normalisation kind must be 'std' or 'mad', got {kind!r}")
        return cls(mean, scale.clamp_min(1e-6))

    def __call__(self, x):
        return (x - self.mean) / self.scale


class DynamicsEnsemble(nn.Module):
    """E members (ds + da) -> hidden -> ... -> ds with ReLU, predicting normalised deltas."""

    def __init__(self, obs_dim: int, act_dim: int, n_members: int = 4, hidden=(1024, 1024),
                 member_seeds=None, precision: str = "auto"):
        super().__init__()
        self.precision = precision     # of predictions; training has its own setting
        if obs_dim < 1 or act_dim < 1 or n_members < 1:
            raise ValueError(f"need obs_dim, act_dim, n_members >= 1, got {obs_dim}, {act_dim}, {n_members}")
        self.obs_dim, self.act_dim, self.n_members = obs_dim, act_dim, n_members
        self.hidden = tuple(int(h) for h in hidden)
        sizes = (obs_dim + act_dim,) + self.hidden + (obs_dim,)
        self.layers = nn.ModuleList(EnsembleLinear(n_members, i, o) for i, o in zip(sizes[:-1], sizes[1:]))
        self.member_seeds = list(range(n_members)) if member_seeds is None else [int(s) for s in member_seeds]
        if len(self.member_seeds) != n_members:
            raise ValueError(f"need {n_members} member seeds, got {len(self.member_seeds)}")
        for k, seed in enumerate(self.member_seeds):
            g = torch.Generator().manual_seed(seed)
            for layer in self.layers:
                layer.reset_member(k, g)
        for name, dim in (("s", obs_dim), ("a", act_dim), ("d", obs_dim)):
            self.register_buffer(f"{name}_mean", torch.zeros(dim))
            self.register_buffer(f"{name}_scale", torch.ones(dim))

    @property
    def device(self) -> torch.device:
        return self.s_mean.device

    # normalisation -------------------------------------------------------------
    def set_normalization(self, s, a, s_next, kind: str = "std") -> None:
        for name, x in (("s", s), ("a", a), ("d", s_next - s)):
            n = Normalizer.fit(x, kind)
            getattr(self, f"{name}_mean").copy_(n.mean)
            getattr(self, f"{name}_scale").copy_(n.scale)

    def inputs(self, s, a) -> torch.Tensor:
        return torch.cat([(s - self.s_mean) / self.s_scale, (a - self.a_mean) / self.a_scale], dim=-1)

    def targets(self, s, s_next) -> torch.Tensor:
        return (s_next - s - self.d_mean) / self.d_scale

    # forward -------------------------------------------------------------------
    def forward(self, x: torch.Tensor, dtype: torch.dtype = torch.float32) -> torch.Tensor:
        """Normalised inputs (E, B, in) -> normalised deltas (E, B, ds), float32.

        With ``dtype=torch.bfloat16`` the hidden layers run in bfloat16 (fp32
        accumulation; emulated in float32 where :func:`bf16_emulated` says so); the
        output layer always runs in float32, so the predictions, and the disagreement
        between members, are not rounded to bfloat16.
        """
        return self.layers[-1](self.hidden_features(x, dtype).float())

    def hidden_features(self, x: torch.Tensor, dtype: torch.dtype = torch.float32) -> torch.Tensor:
        """The last hidden layer's activations (E, B, h), in ``dtype`` (float32 where emulated)."""
        if dtype == torch.bfloat16 and bf16_emulated(x.device):
            for layer in self.layers[:-1]:   # autocast's arithmetic, in float32 (see bf16_emulated)
                x = torch.relu(round_bf16(torch.baddbmm(round_bf16(layer.bias), round_bf16(x),
                                                        round_bf16(layer.weight))))
            return x
        with torch.autocast(x.device.type, dtype=torch.bfloat16, enabled=dtype == torch.bfloat16):
            for layer in self.layers[:-1]:
                x = torch.relu(layer(x))
        return x

    @torch.no_grad()
    def predict_delta(self, s, a) -> torch.Tensor:
        """Raw state changes of every member for the same inputs, shape (E, B, ds)."""
        s, a = self._check(s, a)
        x = self.inputs(s, a).unsqueeze(0).expand(self.n_members, -1, -1)
        return self(x, resolve_precision(self.precision, x.device)) * self.d_scale + self.d_mean

    @torch.no_grad()
    def predict(self, s, a) -> torch.Tensor:
        """Next states of every member, shape (E, B, ds)."""
        s, a = self._check(s, a)
        return s.unsqueeze(0) + self.predict_delta(s, a)

    def _check(self, s, a):
        dev = self.s_mean.device
        s = torch.as_tensor(s, dtype=torch.float32, device=dev)
        a = torch.as_tensor(a, dtype=torch.float32, device=dev)
        if s.shape[-1] != self.obs_dim or a.shape[-1] != self.act_dim or s.shape[:-1] != a.shape[:-1]:
            raise ValueError(f"expected states (B, {self.obs_dim}) and actions (B, {self.act_dim}), "
                             f"got {tuple(s.shape)} and {tuple(a.shape)}")
        return s, a

    def config(self) -> dict:
        return {"obs_dim": self.obs_dim, "act_dim": self.act_dim, "n_members": self.n_members,
                "hidden": list(self.hidden), "member_seeds": self.member_seeds}


@dataclass
class EnsembleFitConfig:
    """How :func:`fit_ensemble` trains (defaults: the paper's Table, except epochs)."""

    epochs: int = 300
    """Passes over each member's training set (the paper: 300)."""
    batch_size: int = 256
    """Minibatch per member (the paper: 256)."""
    lr: float = 5e-5
    """Adam learning rate (the paper: 5e-5)."""
    weight_decay: float = 0.0
    """Decoupled weight decay (AdamW); 0 is plain Adam."""
    holdout_fraction: float = 0.1
    """Share of the data held out for early stopping (the same rows for every member)."""
    patience: int = 10
    """A member stops after this many epochs without holdout improvement; its best snapshot is kept."""
    bootstrap: bool = False
    """Train each member on its own bootstrap resample of the training rows."""
    normalization: str = "std"
    """'std', or 'mad' (mean absolute deviation, the authors' code)."""
    precision: str = "auto"
    """Hidden layers in 'bfloat16' (default where matmuls are fast in it: CPU AMX, recent CUDA) or 'float32'."""
    master_weights: str = "auto"
    """How bfloat16 training keeps its float32 master weights: 'on' (bfloat16 working copies and a
    compiled one-pass AdamW, :class:`MasterWeightAdamW`), 'off' (autocast + torch's fused AdamW), or
    'auto': on when training in native (not emulated) bfloat16 on CPU, the largest hidden weight
    tensor (all members) holds at least 2**22 weights (the paper's 4 x 1024 x 1024) and torch.compile
    works here. There the update's memory traffic dominates the step (measured on this machine: 20 -> 16 ms per step; no gain
    at 4 x 512 x 512) and repays the one-off compile (~10-40 s, then cached on disk)."""
    split_seed: int = 0
    """Seed of the holdout split."""
    progress: bool = False
    """Show a tqdm bar over epochs."""


@dataclass
class FitReport:
    best_epoch: list
    best_holdout_mse: list
    history: list = field(default_factory=list)   # per epoch: {"epoch", "train_mse", "holdout_mse": [E]}
    resumed_from_epoch: int = 0                     # > 0: the fit went on from a checkpoint of that epoch
    wall_s: float = 0.0                             # seconds spent fitting, over every segment of a resumed fit

    def to_dict(self) -> dict:
        return asdict(self)


def _check_transitions(s, a, s_next, obs_dim, act_dim):
    s = as_tensor(s, "states", ndim=2, dim=obs_dim)
    a = as_tensor(a, "actions", ndim=2, dim=act_dim)
    s_next = as_tensor(s_next, "next states", ndim=2, dim=obs_dim)
    same_length(states=s, actions=a, next_states=s_next)
    return s, a, s_next


def train_step(model: DynamicsEnsemble, opt, x: torch.Tensor, y: torch.Tensor, active: torch.Tensor,
               dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """One optimiser step on member batches x (E, b, in), y (E, b, ds); returns each member's MSE.

    The loss is the sum of the members' own mean losses, so each member's gradient
    is exactly its own; stopped members (``active`` False) get none.
    """
    if isinstance(opt, MasterWeightAdamW):
        if opt.model is not model or dtype != torch.bfloat16:
            raise ValueError("a MasterWeightAdamW trains its own model, in bfloat16 "
                             f"(got another model or dtype={dtype})")
        pred = opt.forward(x)
    else:
        pred = model(x, dtype)
    per_member = ((pred - y) ** 2).mean(dim=(1, 2))
    loss = (per_member * active).sum()
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()
    return per_member.detach()


def fit_ensemble(model: DynamicsEnsemble, s, a, s_next, cfg: EnsembleFitConfig | None = None,
                 log=None, checkpoint=None, checkpoint_every: int = 1) -> FitReport:
    """Train every member on (s, a, s'), with per-member early stopping on a holdout split.

    Member k shuffles (and, with ``bootstrap``, resamples) its rows with a generator
    seeded by its own seed, so member k ends exactly where a one-member ensemble with
    that seed would.  The best holdout snapshot of each member is copied (not
    aliased) and restored at the end.  ``log(row)`` receives one dict per epoch.

    With ``checkpoint`` (a path), the whole state of the fit (weights, optimiser, the
    members' generators, best snapshots, early-stopping counters, history) is written
    there atomically every ``checkpoint_every`` epochs and after the last; a call that
    finds the file resumes after its epoch and ends bit for bit where an uninterrupted
    fit would.  A checkpoint of another fit (data size, config, architecture or seeds)
    is refused.  The file is left in place: the caller deletes it once the result is saved.
    The report's ``wall_s`` adds the time the checkpoint's earlier segments took to this call's.
    """
    t_start = time.perf_counter()
    cfg = cfg or EnsembleFitConfig()
    for name in ("lr", "batch_size", "epochs"):
        positive(getattr(cfg, name), name)
    positive(cfg.weight_decay, "weight_decay", allow_zero=True)
    if not 0 < cfg.holdout_fraction < 1:
        raise ValueError(f"holdout_fraction must lie in (0, 1), got {cfg.holdout_fraction}")
    dev = model.s_mean.device
    s, a, s_next = (x.to(dev) for x in _check_transitions(s, a, s_next, model.obs_dim, model.act_dim))
    n = len(s)
    n_hold = max(1, int(round(cfg.holdout_fraction * n)))
    if n - n_hold < 1:
        raise ValueError(f"dataset of {n} rows is too small for a holdout split")
    perm = torch.randperm(n, generator=torch.Generator().manual_seed(cfg.split_seed)).to(dev)
    hold, train = perm[:n_hold], perm[n_hold:]
    model.set_normalization(s[train], a[train], s_next[train], cfg.normalization)
    X, Y = model.inputs(s, a), model.targets(s, s_next)
    E, n_tr, B = model.n_members, len(train), int(cfg.batch_size)
    gens = [torch.Generator().manual_seed(seed + 7919) for seed in model.member_seeds]
    rows = torch.stack([train[torch.randint(n_tr, (n_tr,), generator=g).to(dev)] if cfg.bootstrap else train
                        for g in gens])                                     # (E, n_tr)
    dtype = resolve_precision(cfg.precision, dev)
    positive(checkpoint_every, "checkpoint_every")
    identity = _fit_identity(model, cfg, n, precision_name(dtype, dev), (s, a, s_next)) if checkpoint is not None else ""
    saved = _load_fit_checkpoint(checkpoint, identity) if checkpoint is not None else None
    if saved is not None:     # before the optimiser: MasterWeightAdamW copies the weights it finds
        model.load_state_dict(saved["model"])
    opt = ensemble_optimizer(model, cfg.lr, cfg.weight_decay, dtype, cfg.master_weights)
    best = [float("inf")] * E
    best_epoch = [0] * E
    snapshot = [[p[k].detach().clone() for p in model.parameters()] for k in range(E)]
    stale = torch.zeros(E, dtype=torch.long)
    active = torch.ones(E, dtype=torch.bool, device=dev)
    report = FitReport(best_epoch, best)
    start = 0
    if saved is not None:
        opt.load_state_dict(saved["optimizer"])
        for g, state in zip(gens, saved["generators"]):
            g.set_state(state)
        best[:], best_epoch[:] = [float(x) for x in saved["best"]], [int(x) for x in saved["best_epoch"]]
        snapshot = [[t.to(dev) for t in member] for member in saved["snapshot"]]
        stale.copy_(saved["stale"])
        active.copy_(saved["active"].to(dev))
        report.history[:] = saved["history"]
        start = report.resumed_from_epoch = int(saved["epoch"])
        report.wall_s = float(saved.get("wall_s", 0.0))   # a checkpoint written before the field: from the resume
    earlier = report.wall_s
    epochs = range(start + 1, int(cfg.epochs) + 1) if active.any() else range(0)
    if cfg.progress:
        from tqdm.auto import tqdm
        epochs = tqdm(epochs, desc="ensemble", initial=start, total=int(cfg.epochs))
    for epoch in epochs:
        order = torch.stack([rows[k][torch.randperm(n_tr, generator=gens[k]).to(dev)] for k in range(E)])
        tr_loss, tr_count = torch.zeros(E, device=dev), 0
        for i in range(0, n_tr, B):
            idx = order[:, i:i + B]                                         # (E, b)
            per_member = train_step(model, opt, X[idx], Y[idx], active, dtype)
            tr_loss += per_member * idx.shape[1]
            tr_count += idx.shape[1]
        with torch.no_grad():
            xh = X[hold].unsqueeze(0).expand(E, -1, -1)
            hold_mse = ((model(xh) - Y[hold]) ** 2).mean(dim=(1, 2)).cpu()
        for k in range(E):
            if not active[k]:
                continue
            if hold_mse[k] < best[k]:
                best[k], best_epoch[k], stale[k] = float(hold_mse[k]), epoch, 0
                snapshot[k] = [p[k].detach().clone() for p in model.parameters()]
            else:
                stale[k] += 1
                if stale[k] >= cfg.patience:
                    active[k] = False
        row = {"epoch": epoch, "train_mse": (tr_loss / tr_count).cpu().tolist(),
               "holdout_mse": hold_mse.tolist(), "active": active.cpu().tolist()}
        report.history.append(row)
        done = epoch == int(cfg.epochs) or not active.any()
        report.wall_s = earlier + time.perf_counter() - t_start
        if checkpoint is not None and (epoch % checkpoint_every == 0 or done):
            _save_fit_checkpoint(checkpoint, identity, epoch, model, opt, gens, best, best_epoch, snapshot,
                                 stale, active, report.history, report.wall_s)
        if log is not None:
            log(row)
        if done:
            break
    with torch.no_grad():
        for k in range(E):
            for p, saved in zip(model.parameters(), snapshot[k]):
                p[k].copy_(saved)
    report.wall_s = earlier + time.perf_counter() - t_start
    return report


def _fit_identity(model: DynamicsEnsemble, cfg: EnsembleFitConfig, n: int, precision: str, data) -> str:
    """What a checkpoint must match to be resumed: the fit's settings (progress aside) and the
    precision they resolved to, the data (its size and float64 column sums, a cheap fingerprint) and
    the architecture with its member seeds."""
    import json
    fit = {k: v for k, v in asdict(cfg).items() if k != "progress"}
    sums = [x.double().sum(dim=0).cpu().tolist() for x in data]
    return json.dumps({"fit": fit, "precision": precision, "n": n, "data_sums": sums,
                       "architecture": model.config()}, sort_keys=True)


def _save_fit_checkpoint(path, identity, epoch, model, opt, gens, best, best_epoch, snapshot, stale, active,
                         history, wall_s: float) -> None:
    from ..io import atomic_torch_save
    atomic_torch_save({"identity": identity, "epoch": epoch, "model": model.state_dict(),
                       "optimizer": opt.state_dict(), "generators": [g.get_state() for g in gens],
                       "best": list(best), "best_epoch": list(best_epoch), "snapshot": snapshot,
                       "stale": stale.clone(), "active": active.cpu().clone(), "history": list(history),
                       "wall_s": float(wall_s)}, path)


def _load_fit_checkpoint(path, identity: str):
    """The checkpoint's contents, None if there is none; refused if it belongs to another fit."""
    from pathlib import Path
    from ..io import FileCheckError, load_torch
    path = Path(path)
    if not path.exists():
        return None
    saved = load_torch(path, "ensemble fit checkpoint", "delete it to fit from the start")
    keys = ("identity", "epoch", "model", "optimizer", "generators", "best", "best_epoch", "snapshot",
            "stale", "active", "history")
    missing = [k for k in keys if k not in saved]
    if missing:
        raise FileCheckError(f"ensemble fit checkpoint {path} lacks {missing}; delete it to fit from the start")
    if saved["identity"] != identity:
        raise FileCheckError(f"ensemble fit checkpoint {path} belongs to another fit (its settings, data size or "
                             f"architecture differ: {saved['identity']:.200} ...); delete it or pass another path")
    return saved


def holdout_mse(model: DynamicsEnsemble, s, a, s_next) -> np.ndarray:
    """Normalised-delta MSE of each member on the given transitions, shape (E,)."""
    s, a, s_next = _check_transitions(s, a, s_next, model.obs_dim, model.act_dim)
    with torch.no_grad():
        x = model.inputs(s, a).unsqueeze(0).expand(model.n_members, -1, -1)
        return ((model(x) - model.targets(s, s_next)) ** 2).mean(dim=(1, 2)).cpu().numpy()


def save_ensemble(model: DynamicsEnsemble, path) -> None:
    """Weights (torch state dict, loadable with weights_only=True) and the architecture as JSON.
    The JSON is written first: the weights file, written last, is what marks the pair complete."""
    from pathlib import Path
    from ..io import atomic_torch_save, write_json_atomic
    path = Path(path)
    write_json_atomic(path.with_suffix(".json"), model.config())
    atomic_torch_save(model.state_dict(), path)


def load_ensemble(path, device=None) -> DynamicsEnsemble:
    """The ensemble written by :func:`save_ensemble` (no pickle: weights_only=True), checked: the
    architecture's fields and sizes, finite weights of the declared shapes."""
    from pathlib import Path
    from ..io import FileCheckError, check_sizes, field, load_state_checked, load_torch, read_json
    path = Path(path)
    if not path.exists() or not path.with_suffix(".json").exists():
        raise FileNotFoundError(f"ensemble {path} (and {path.with_suffix('.json')}) not found")
    side = path.with_suffix(".json")
    cfg = read_json(side, "ensemble architecture", "delete the ensemble to fit it again")
    dims = [field(cfg, k, "count", side, "ensemble architecture") for k in ("obs_dim", "act_dim", "n_members")]
    check_sizes(dims + list(field(cfg, "hidden", list, side, "ensemble architecture")), side,
                "ensemble architecture", "sizes")
    seeds = field(cfg, "member_seeds", list, side, "ensemble architecture")
    if len(seeds) != cfg["n_members"] or not all(isinstance(x, int) and x >= 0 for x in seeds):
        raise FileCheckError(f"ensemble architecture {side}: member_seeds {seeds!r:.80} is not "
                             f"{cfg['n_members']} non-negative integers")
    model = DynamicsEnsemble(cfg["obs_dim"], cfg["act_dim"], cfg["n_members"], cfg["hidden"], seeds)
    load_state_checked(model, load_torch(path, "ensemble", "delete it to fit it again"), path, "ensemble")
    return model.to(device) if device is not None else model
