"""Ensemble training precision: which dtype a fit runs in (bf16 where the CPU computes it fast,
float32 elsewhere, ``MILO_PRECISION`` to force one; bf16 emulated where it is forced without
hardware for it), and the optimisers that keep float32 master weights for a bf16 model
(AdamW, and a master-weight AdamW whose update ``torch.compile`` fuses where it can)."""
from __future__ import annotations

import math
import os
import warnings
from typing import TYPE_CHECKING

import torch
from torch import nn

if TYPE_CHECKING:        # (annotations only: the ensemble imports this module)
    from .ensemble import DynamicsEnsemble


PRECISION_ENV = "MILO_PRECISION"


def default_precision(device) -> torch.dtype:
    """bfloat16 where the hardware has fast bf16 matmuls (CPU AMX, CUDA with bf16), else float32.

    The environment variable ``MILO_PRECISION`` (``auto``, ``float32`` or ``bfloat16``) overrides
    the choice, so a machine with AMX can run everything as one without it would."""
    device = torch.device(device)
    forced = precision_override()
    if forced is not None:
        return getattr(torch, forced)
    if device.type == "cuda":
        return torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float32
    return torch.bfloat16 if device.type == "cpu" and fast_bf16_cpu() else torch.float32


def fast_bf16_cpu() -> bool:
    """Whether this CPU multiplies bf16 matrices at full speed: AMX tiles that oneDNN may use.

    Without AMX (AMD EPYC, older Xeons) bf16 matmuls run about 100x slower than float32;
    ``ONEDNN_MAX_CPU_ISA`` below AMX (as ``make test-avx2`` sets) turns them off as well."""
    amx = getattr(torch.cpu, "_is_amx_tile_supported", lambda: False)
    isa = os.environ.get("ONEDNN_MAX_CPU_ISA", "").strip().upper()
    return bool(amx()) and (not isa or "AMX" in isa or isa in ("ALL", "DEFAULT"))


def precision_override() -> str | None:
    """The precision ``MILO_PRECISION`` forces ('float32' or 'bfloat16'), None when it is unset or 'auto'."""
    forced = os.environ.get(PRECISION_ENV, "auto").strip().lower() or "auto"
    if forced not in ("auto", "float32", "bfloat16"):
        raise ValueError(f"{PRECISION_ENV} must be 'auto', 'float32' or 'bfloat16', got {forced!r}")
    return None if forced == "auto" else forced


BF16_ENV = "MILO_BF16"


def bf16_emulated(device) -> bool:
    """Whether bfloat16 layers on ``device`` are emulated: operands rounded to bfloat16, products
    accumulated in float32 and each layer's output rounded once, which is what AMX computes (measured
    on a Xeon with AMX: 99.99% of outputs bit-equal, the rest one bf16 ulp apart by summation order).

    ``MILO_BF16`` decides: 'auto' (the default) emulates on a CPU without fast bf16, where native
    bfloat16 matmuls run about 100x slower than float32 (1 against 130 GFLOP/s on an AMD EPYC); an
    emulated training step costs about 1.5x a float32 one (``benchmarks/run.py --only bf16_emulation``).
    'emulate' always (on CPU), 'native' never."""
    mode = os.environ.get(BF16_ENV, "auto").strip().lower() or "auto"
    if mode not in ("auto", "emulate", "native"):
        raise ValueError(f"{BF16_ENV} must be 'auto', 'emulate' or 'native', got {mode!r}")
    if torch.device(device).type != "cpu" or mode == "native":
        return False
    return mode == "emulate" or not fast_bf16_cpu()


def precision_name(dtype: torch.dtype, device) -> str:
    """'float32', 'bfloat16', or 'bfloat16_emulated' (see :func:`bf16_emulated`): what result files record."""
    name = str(dtype).replace("torch.", "")
    return name + "_emulated" if dtype == torch.bfloat16 and bf16_emulated(device) else name


def round_bf16(x: torch.Tensor) -> torch.Tensor:
    """x rounded to the nearest bfloat16 (ties to even), kept in x's dtype; gradients are rounded
    the same way on the way back, as bfloat16 autograd rounds them."""
    return x.to(torch.bfloat16).to(x.dtype)


def resolve_precision(precision: str, device) -> torch.dtype:
    if precision == "auto":
        return default_precision(device)
    if precision == "bfloat16" and torch.device(device).type == "cpu" and not fast_bf16_cpu() \
            and not bf16_emulated(device):
        warnings.warn(f"precision='bfloat16' on a CPU without AMX and {BF16_ENV}=native: bfloat16 matmuls "
                      "run about 100x slower than float32 here (1 against 130 GFLOP/s measured on an AMD "
                      f"EPYC); {BF16_ENV}=auto computes the same numbers at float32 speed", RuntimeWarning,
                      stacklevel=2)
    if precision in ("float32", "bfloat16"):
        return getattr(torch, precision)
    raise ValueError(f"precision must be 'auto', 'float32' or 'bfloat16', got {precision!r}")




def make_optimizer(model: nn.Module, lr: float, weight_decay: float = 0.0):
    """AdamW, fused (one pass over memory) where the build supports it."""
    try:
        return torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=weight_decay, fused=True)
    except (RuntimeError, TypeError):
        return torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=weight_decay)


def adamw_update(masters, grads, ms, vs, works, step_size, bc2_sqrt, decay, beta1: float, beta2: float,
                 eps: float) -> None:
    """One AdamW step in place on lists of tensors: float32 masters and moments from bfloat16 (or
    float32) gradients; where ``works[i]`` is not None, rewrites that bfloat16 working copy.

    The arithmetic of ``torch.optim.AdamW``; ``step_size`` = lr / (1 - beta1^t),
    ``bc2_sqrt`` = sqrt(1 - beta2^t), ``decay`` = 1 - lr * weight_decay (0-d tensors,
    so a compiled version does not recompile as t grows).  All tensors in one call, so a
    compiled version is one graph call per step, not one per tensor.
    """
    for master, grad, m, v, work in zip(masters, grads, ms, vs, works):
        g = grad.float()
        master.mul_(decay)
        m.lerp_(g, 1 - beta1)
        v.mul_(beta2).addcmul_(g, g, value=1 - beta2)
        master.sub_(m / (v.sqrt() / bc2_sqrt + eps) * step_size)
        if work is not None:
            work.copy_(master)


def use_master_weights(setting: str, model: DynamicsEnsemble, dtype: torch.dtype) -> bool:
    """Whether fit_ensemble trains with :class:`MasterWeightAdamW` (see EnsembleFitConfig.master_weights)."""
    if setting not in ("auto", "on", "off"):
        raise ValueError(f"master_weights must be 'auto', 'on' or 'off', got {setting!r}")
    largest = max((layer.weight.numel() for layer in model.layers[:-1]), default=0)
    if dtype != torch.bfloat16 or setting == "off" or largest == 0:
        return False
    if setting == "on":     # native bfloat16 working copies, even where bf16_emulated
        return True
    return (model.device.type == "cpu" and largest >= 2 ** 22 and not bf16_emulated(model.device)
            and _fused_update() is not None)


_FUSED_UPDATE = []      # [] not tried yet; [fn] compiled; [None] torch.compile cannot run here


def _fused_update():
    """adamw_update compiled into one loop over memory per tensor (a bfloat16-trained weight: reads 14,
    writes 14 bytes; a float32 one without working copy: reads 16, writes 12), or None.

    Compiling is tried once, on a small probe, so that a missing C++ compiler (say) surfaces
    here and not in the middle of a fit; then it warns once and returns None."""
    if not _FUSED_UPDATE:
        fn = torch.compile(adamw_update, fullgraph=True, dynamic=True)
        z = lambda dt=torch.float32: torch.zeros(16, dtype=dt)
        # both kinds of tensor, as a step passes them (a real step's list length recompiles once)
        probe = [[z(), z()], [z(torch.bfloat16), z()], [z(), z()], [z(), z()], [z(torch.bfloat16), None],
                 torch.tensor(0.1), torch.tensor(1.0), torch.tensor(1.0)]
        try:
            fn(*probe, 0.9, 0.999, 1e-8)
        except Exception as e:      # inductor's failures have no common base class
            warnings.warn(f"torch.compile of the master-weight AdamW failed ({type(e).__name__}: {e}); "
                          "'auto' trains with autocast and torch's fused AdamW instead")
            fn = None
        _FUSED_UPDATE.append(fn)
    return _FUSED_UPDATE[0]


class MasterWeightAdamW:
    """AdamW for bfloat16 training of the hidden layers, with the model's float32 parameters as master weights.

    The hidden layers run from bfloat16 working copies that are leaves of the graph, so
    neither pass holds a cast and backward writes bfloat16 gradients; the update reads
    them, updates the float32 master weights and moments and rewrites the working copies
    in one compiled pass per tensor.  Autocast with torch's fused AdamW does the same
    arithmetic in three passes (cast the weights, cast the gradients, update), which is
    most of a step's memory traffic at the paper's sizes.  The output layer stays float32
    (no working copy) and is updated in the same compiled call, so a step makes one call,
    not one per tensor.  ``compile=False``, or a machine where torch.compile cannot run,
    uses the same update eagerly (about ten elementwise passes: correct, but slower).
    Build it after the last write to the model's parameters: the working copies are taken
    once, here, and then only the update keeps them in step with the master weights.
    """

    def __init__(self, model: DynamicsEnsemble, lr: float, weight_decay: float = 0.0, betas=(0.9, 0.999),
                 eps: float = 1e-8, compile: bool = True):
        self.model, self.lr, self.weight_decay, self.betas, self.eps, self.t = model, lr, weight_decay, betas, eps, 0
        self.master = [p for layer in model.layers[:-1] for p in (layer.weight, layer.bias)]
        self.work = [p.detach().to(torch.bfloat16).requires_grad_() for p in self.master]
        self.out = [model.layers[-1].weight, model.layers[-1].bias]     # float32, trained as they are
        self.m = [torch.zeros_like(p) for p in self.master + self.out]
        self.v = [torch.zeros_like(p) for p in self.master + self.out]
        self.update = (_fused_update() if compile else None) or adamw_update

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """What ``model(x, torch.bfloat16)`` computes, from the working copies."""
        x = x.to(torch.bfloat16)
        for w, b in zip(self.work[0::2], self.work[1::2]):
            x = torch.relu(torch.baddbmm(b, x, w))
        return self.model.layers[-1](x.float())

    def zero_grad(self, set_to_none: bool = True) -> None:
        for w in self.work + self.out:
            w.grad = None

    def state_dict(self) -> dict:
        """The step count and moments (tensors and ints: saveable for ``weights_only`` loading);
        the master weights are the model's and the working copies their bfloat16 casts."""
        return {"t": self.t, "m": [x.clone() for x in self.m], "v": [x.clone() for x in self.v]}

    @torch.no_grad()
    def load_state_dict(self, state: dict) -> None:
        """Restore :meth:`state_dict`'s output; the working copies are recast from the model's
        (restored) float32 weights, which is what every step leaves them at."""
        for name, mine in (("m", self.m), ("v", self.v)):
            got = state[name]
            if len(got) != len(mine) or any(g.shape != x.shape for g, x in zip(got, mine)):
                raise ValueError(f"MasterWeightAdamW state: {name!r} holds shapes {[tuple(g.shape) for g in got]}, "
                                 f"expected {[tuple(x.shape) for x in mine]}")
            for x, g in zip(mine, got):
                x.copy_(g)
        self.t = int(state["t"])
        for w, p in zip(self.work, self.master):
            w.copy_(p)

    @torch.no_grad()
    def step(self) -> None:
        self.t += 1
        (b1, b2), dev = self.betas, self.model.device
        scalars = [torch.tensor(x, device=dev) for x in
                   (self.lr / (1 - b1 ** self.t), math.sqrt(1 - b2 ** self.t), 1 - self.lr * self.weight_decay)]
        # (master, gradient holder, working copy or None) of every trained tensor, as 1-D views
        rows = [(p, w, w.detach().view(-1)) for p, w in zip(self.master, self.work)] + [(p, p, None) for p in self.out]
        lists = [[], [], [], [], []]
        for (p, holder, work), m, v in zip(rows, self.m, self.v):
            if holder.grad is not None:
                for lst, x in zip(lists, (p.detach().view(-1), holder.grad.view(-1), m.view(-1), v.view(-1), work)):
                    lst.append(x)
        try:
            self.update(*lists, *scalars, b1, b2, self.eps)
        except Exception as e:      # a compile of this step's tensor list failed (before any write)
            if self.update is adamw_update:
                raise
            warnings.warn(f"compiled master-weight update failed ({type(e).__name__}: {e}); updating eagerly")
            self.update = adamw_update
            self.update(*lists, *scalars, b1, b2, self.eps)


def ensemble_optimizer(model: DynamicsEnsemble, lr: float, weight_decay: float, dtype: torch.dtype,
                       master_weights: str = "auto"):
    """The optimiser fit_ensemble trains with: MasterWeightAdamW where use_master_weights says so, else AdamW."""
    if use_master_weights(master_weights, model, dtype):
        return MasterWeightAdamW(model, lr, weight_decay)
    return make_optimizer(model, lr, weight_decay)
