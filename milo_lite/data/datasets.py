"""Datasets on disk, one format for every test bed: arrays in PATH.npz (no pickle) and a JSON
sidecar PATH.json that holds the row count and the sha256 of every array, each written atomically
and checked on load. :mod:`milo_lite.data.mujoco` adds the MuJoCo fields and their checks; the
pendulum's offline and expert pairs use :func:`save_dataset` / :func:`load_dataset` as they are."""
from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np

from ..checks import one_of
from ..io import FileCheckError, read_json, save_npz_atomic, write_json_atomic

FIELDS = {"offline": ("s", "a", "s_next"), "expert": ("s", "a")}


class DatasetError(ValueError):
    """A dataset file that does not match what its task and sidecar say."""


def array_digest(arrays: dict) -> dict:
    """sha256 of each array's bytes (with dtype and shape): what 'byte-identical' is checked on."""
    out = {}
    for k in sorted(arrays):
        x = np.ascontiguousarray(arrays[k])
        h = hashlib.sha256(f"{x.dtype.str}{x.shape}".encode())
        h.update(x.tobytes())
        out[k] = h.hexdigest()
    return out


def write_arrays(path, arrays: dict, meta: dict) -> Path:
    """PATH.npz and PATH.json (``meta`` with the row count of the first array and every array's
    digest), the npz first: a kill between the two leaves a sidecar that does not vouch for the
    arrays, which :func:`read_arrays` refuses."""
    path = Path(path).with_suffix("")
    path.parent.mkdir(parents=True, exist_ok=True)
    save_npz_atomic(path.with_suffix(".npz"), arrays)
    n = len(next(iter(arrays.values()))) if arrays else 0
    write_json_atomic(path.with_suffix(".json"), {**meta, "n_transitions": int(n), "sha256": array_digest(arrays)})
    return path.with_suffix(".npz")


def read_arrays(path, fix: str, validate=None, check_digest: bool = True) -> dict:
    """The arrays of PATH.npz (read without pickle) with the sidecar as ``"meta"``, or a
    :class:`DatasetError` that names the file and what is wrong (``fix`` says how to repair it).
    ``validate(arrays, where)`` checks the fields and returns the row count; the sidecar's
    ``n_transitions`` and digests must then match. ``check_digest=False`` is the explicit opt-out
    (a file edited on purpose) and skips only the digests."""
    npz = Path(path).with_suffix(".npz")
    if not npz.exists():
        raise FileNotFoundError(f"dataset {npz} does not exist ({fix})")
    try:
        with np.load(npz, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except (ValueError, OSError, EOFError) as e:  # truncated or not a zip
        raise DatasetError(f"{npz}: cannot be read as npz ({type(e).__name__}: {e}); {fix}") from None
    except Exception as e:  # zipfile.BadZipFile, CRC errors in a damaged member
        raise DatasetError(f"{npz}: damaged file ({type(e).__name__}: {e}); {fix}") from None
    n = validate(data, str(npz)) if validate is not None else None
    side = npz.with_suffix(".json")
    try:
        meta = read_json(side, "dataset sidecar", fix)
    except FileNotFoundError:
        raise DatasetError(f"{npz}: its sidecar {side.name} is missing, so nothing vouches for the arrays; "
                           f"{fix}") from None
    except FileCheckError as e:
        raise DatasetError(str(e)) from None
    if n is not None and "n_transitions" in meta and meta["n_transitions"] != n:
        raise DatasetError(f"{side}: n_transitions is {meta['n_transitions']!r}, but {npz.name} has {n} rows")
    if check_digest:
        digests = meta.get("sha256")
        if not isinstance(digests, dict):
            raise DatasetError(f"{side}: no sha256 digests (field 'sha256'), so the arrays cannot be checked; "
                               f"{fix}, or load with check_digest=False")
        got = array_digest(data)
        for f in sorted(set(got) | set(digests)):
            if digests.get(f) != got.get(f):
                raise DatasetError(f"{npz}: field {f!r} does not match the sha256 in {side.name}")
    data["meta"] = meta
    return data


def save_dataset(path, arrays: dict, meta: dict) -> Path:
    """Write an offline (s, a, s_next) or expert (s, a) dataset as float32 arrays (:func:`write_arrays`)."""
    return write_arrays(path, {k: np.ascontiguousarray(v, dtype=np.float32) for k, v in arrays.items()}, meta)


def load_dataset(path, kind: str, obs_dim: int, act_dim: int, check_digest: bool = True) -> dict:
    """Load and validate an ``offline`` (s, a, s_next) or ``expert`` (s, a) dataset."""
    one_of(kind, "kind", list(FIELDS))
    dims = {"s": obs_dim, "a": act_dim, "s_next": obs_dim}

    def validate(data, where):
        n = None
        for f in FIELDS[kind]:
            if f not in data:
                raise DatasetError(f"{where}: field {f!r} is missing (has {sorted(data)})")
            x = data[f]
            if x.dtype != np.float32:
                raise DatasetError(f"{where}: field {f!r} has dtype {x.dtype}, expected float32")
            if x.ndim != 2 or x.shape[1] != dims[f]:
                raise DatasetError(f"{where}: field {f!r} has shape {x.shape}, expected (N, {dims[f]})")
            if not np.isfinite(x).all():
                raise DatasetError(f"{where}: field {f!r} has NaN or infinite entries")
            if n is not None and len(x) != n:
                raise DatasetError(f"{where}: field {f!r} has {len(x)} rows, others have {n}")
            n = len(x)
        if n == 0:
            raise DatasetError(f"{where}: the dataset is empty")
        return n
    return read_arrays(path, "make it again with data_scripts/pendulum_data.py datasets", validate, check_digest)
