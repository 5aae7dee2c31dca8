"""Input validation shared by the neural modules: errors that name the problem."""
from __future__ import annotations

import math

import numpy as np
import torch


def as_tensor(x, name: str, ndim: int | None = None, dim: int | None = None, dtype=torch.float32,
              device=None) -> torch.Tensor:
    """A finite float tensor; optionally of ``ndim`` dimensions with last dimension ``dim``."""
    t = torch.as_tensor(x, dtype=dtype, device=device)
    if ndim is not None and t.ndim != ndim:
        raise ValueError(f"{name} must have {ndim} dimensions, got shape {tuple(t.shape)}")
    if dim is not None and t.shape[-1] != dim:
        raise ValueError(f"{name} must have last dimension {dim}, got shape {tuple(t.shape)}")
    if t.numel() == 0:
        raise ValueError(f"{name} is empty")
    if not torch.isfinite(t).all():
        bad = int((~torch.isfinite(t)).sum())
        raise ValueError(f"{name} has {bad} NaN or infinite entries")
    return t


def positive(value, name: str, allow_zero: bool = False) -> float:
    """A finite number > 0 (or >= 0 with ``allow_zero``)."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {value!r}") from None
    if not math.isfinite(v) or v < 0 or (v == 0 and not allow_zero):
        raise ValueError(f"{name} must be {'>= 0' if allow_zero else '> 0'} and finite, got {value!r}")
    return v


def integer(value, name: str, lo: int = 1, hi: int | None = None, none_ok: bool = False):
    """An integer in [lo, hi] (None passes where ``none_ok``), e.g. a count or a seed from the command line."""
    if value is None and none_ok:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < lo or \
            (hi is not None and value > hi):
        span = f"[{lo}, {hi}]" if hi is not None else f">= {lo}"
        raise ValueError(f"{name} must be an integer in {span}, got {value!r}")
    return int(value)


def number_in(value, name: str, lo: float, hi: float = math.inf, lo_open: bool = False, none_ok: bool = False):
    """A finite number in [lo, hi] ((lo, hi] where ``lo_open``); None passes where ``none_ok``."""
    if value is None and none_ok:
        return None
    ok = isinstance(value, (int, float, np.floating)) and not isinstance(value, bool) and math.isfinite(value) \
        and (value > lo if lo_open else value >= lo) and value <= hi
    if not ok:
        raise ValueError(f"{name} must be a finite number in {'(' if lo_open else '['}{lo}, {hi}], got {value!r}")
    return float(value)


def one_of(value, name: str, choices, none_ok: bool = False):
    """``value`` if it is one of ``choices`` (or None where ``none_ok``), e.g. a mode named by a string."""
    if not (value is None and none_ok) and value not in choices:
        raise ValueError(f"{name} must be one of {choices}{' or None' if none_ok else ''}, got {value!r}")
    return value


def same_length(**tensors) -> int:
    lengths = {k: len(v) for k, v in tensors.items()}
    if len(set(lengths.values())) != 1:
        raise ValueError(f"inputs must have the same number of rows, got {lengths}")
    return next(iter(lengths.values()))


def cholesky(A: torch.Tensor, what: str, hint: str) -> torch.Tensor:
    """Lower Cholesky factor of A, or an error naming the matrix and what to change (never NaN)."""
    L, info = torch.linalg.cholesky_ex(A)
    if int(info) != 0:
        raise ValueError(f"{what} is not positive definite (leading minor {int(info)} fails): {hint}")
    return L
