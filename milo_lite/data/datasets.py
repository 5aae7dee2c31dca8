"""Offline and expert datasets on disk: npz (no pickle) with a JSON sidecar, validated on load."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..io import read_json, save_npz_atomic, write_json_atomic

FIELDS = {"offline": ("s", "a", "s_next"), "expert": ("s", "a")}


def save_dataset(path, arrays: dict, meta: dict) -> Path:
    """Write ``arrays`` to PATH.npz and ``meta`` to PATH.json, each atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    save_npz_atomic(path.with_suffix(".npz"), {k: np.ascontiguousarray(v, dtype=np.float32) for k, v in arrays.items()})
    write_json_atomic(path.with_suffix(".json"), meta)
    return path.with_suffix(".npz")


def load_dataset(path, kind: str, obs_dim: int, act_dim: int) -> dict:
    """Load and validate an ``offline`` (s, a, s_next) or ``expert`` (s, a) dataset."""
    path = Path(path).with_suffix(".npz")
    if kind not in FIELDS:
        raise ValueError(f"kind must be one of {list(FIELDS)}, got {kind!r}")
    if not path.exists():
        raise FileNotFoundError(f"dataset {path} does not exist")
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except Exception as e:  # truncated, not a zip, a damaged member
        raise ValueError(f"{path}: cannot be read as npz ({type(e).__name__}: {e}); make it again") from None
    dims = {"s": obs_dim, "a": act_dim, "s_next": obs_dim}
    n = None
    for f in FIELDS[kind]:
        if f not in data:
            raise ValueError(f"{path}: field {f!r} is missing (has {sorted(data)})")
        x = data[f]
        if x.dtype != np.float32:
            raise ValueError(f"{path}: field {f!r} has dtype {x.dtype}, expected float32")
        if x.ndim != 2 or x.shape[1] != dims[f]:
            raise ValueError(f"{path}: field {f!r} has shape {x.shape}, expected (N, {dims[f]})")
        if not np.isfinite(x).all():
            raise ValueError(f"{path}: field {f!r} has NaN or infinite entries")
        if n is not None and len(x) != n:
            raise ValueError(f"{path}: field {f!r} has {len(x)} rows, others have {n}")
        n = len(x)
    if n == 0:
        raise ValueError(f"{path}: the dataset is empty")
    meta_path = path.with_suffix(".json")
    data["meta"] = read_json(meta_path, "dataset sidecar") if meta_path.exists() else {}
    return data
