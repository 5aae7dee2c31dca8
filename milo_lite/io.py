"""Reading and writing the project's files: checked readers, saves that commit whole, locks.

Every reader names the file, what is wrong and what to do about it; every writer goes through a
uniquely named temporary file in the target folder and a rename, so a kill or a second process
never leaves a torn or missing file. Concurrent fits of one cached object take an advisory lock.
"""
from __future__ import annotations

import json
import math
import os
import tempfile
from contextlib import contextmanager
from pathlib import Path

import numpy as np

# bounds on declared sizes, checked before anything is allocated
MAX_DIM = 10_000          # an observation, action or hidden layer width
MAX_LAYERS = 16
MAX_ROWS = 20_000_000     # transitions in one dataset (the paper's are 1e6)
MAX_SEED = 2**32 - 1


class FileCheckError(ValueError):
    """A file that cannot be used as it is: the message names the file, the problem and the fix."""


# ---- writing -------------------------------------------------------------------------------

def to_builtin(x):
    """Dicts, lists, numpy arrays and scalars as plain Python values (for JSON and weights_only loads)."""
    if isinstance(x, dict):
        return {str(k): to_builtin(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [to_builtin(v) for v in x]
    if isinstance(x, np.ndarray):
        return to_builtin(x.tolist())
    if isinstance(x, np.generic):
        return x.item()
    return x


@contextmanager
def atomic_path(path: Path, suffix: str):
    """Yield a unique temporary path beside ``path`` (same folder, so the rename is atomic); when the
    block ends without an error it replaces ``path``, otherwise it is removed."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=suffix)
    os.close(fd)
    try:
        yield Path(tmp)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_json_atomic(path, data: dict) -> Path:
    """Write JSON to ``path`` via a temporary file and a rename: never a half-written file."""
    path = Path(path)
    with atomic_path(path, ".tmp") as tmp:
        with open(tmp, "w") as fh:
            json.dump(to_builtin(data), fh, indent=2, allow_nan=True)
            fh.write("\n")
    return path


def write_text_atomic(path, text: str) -> Path:
    path = Path(path)
    with atomic_path(path, ".tmp") as tmp:
        tmp.write_text(text)
    return path


def atomic_torch_save(obj, path) -> Path:
    """torch.save via a temporary file and a rename (tensors and dicts only: load with weights_only=True)."""
    import torch
    path = Path(path)
    with atomic_path(path, ".tmp") as tmp:
        torch.save(obj, tmp)
    return path


def save_npz_atomic(path, arrays: dict) -> Path:
    """np.savez via a temporary file and a rename (no pickle: plain arrays only)."""
    path = Path(path)
    with atomic_path(path, ".tmp.npz") as tmp:
        np.savez(tmp, **arrays)
    return path


@contextmanager
def file_lock(path):
    """An advisory lock (``fcntl.flock``) on PATH.lock for the block: a second process that asks for
    the same lock waits. Used around a shared cache entry or a data folder being (re)made."""
    import fcntl
    lock = Path(str(path) + ".lock")
    lock.parent.mkdir(parents=True, exist_ok=True)
    with open(lock, "a") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


# ---- reading -------------------------------------------------------------------------------

def read_json(path, what: str = "file", fix: str = "") -> dict:
    """A JSON object from ``path``; every failure names the file (missing, not UTF-8, not JSON,
    not an object)."""
    path = Path(path)
    hint = f"; {fix}" if fix else ""
    try:
        text = path.read_bytes().decode("utf-8")
    except FileNotFoundError:
        raise FileNotFoundError(f"{what} {path} does not exist{hint}") from None
    except UnicodeDecodeError as e:
        raise FileCheckError(f"{what} {path} is damaged: not UTF-8 text ({e.reason} at byte {e.start}){hint}") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as e:
        raise FileCheckError(f"{what} {path} is not valid JSON: {e}{hint}") from None
    if not isinstance(data, dict):
        raise FileCheckError(f"{what} {path}: expected a JSON object, got {type(data).__name__}{hint}")
    return data


def field(data: dict, name: str, kind, path, what: str = "file"):
    """``data[name]`` checked to be of ``kind`` ('number' = finite int/float, 'count' = int >= 1,
    or a Python type); the error names the file and the field."""
    if name not in data:
        raise FileCheckError(f"{what} {path}: field {name!r} is missing (has {sorted(data)})")
    v = data[name]
    if kind in ("number", "count"):
        ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
        if kind == "count":
            ok = ok and isinstance(v, int) and v >= 1
        if not ok:
            want = "a finite number" if kind == "number" else "an integer >= 1"
            raise FileCheckError(f"{what} {path}: field {name!r} is {v!r}, expected {want}")
    elif not isinstance(v, kind):
        raise FileCheckError(f"{what} {path}: field {name!r} is {type(v).__name__} {v!r:.60}, "
                             f"expected {kind.__name__}")
    return v


def config_from_dict(cls, data: dict, where: str = "config"):
    """A config dataclass ``cls`` rebuilt from its ``asdict`` form as a result file stores it (nested
    configs too, JSON lists back to tuples where the field is a tuple); a key that names no field of
    ``cls`` is refused by name."""
    import dataclasses
    import typing

    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    unknown = sorted(set(data) - set(names))
    if unknown:
        raise ValueError(f"{where}: {cls.__name__} has no field {', '.join(map(repr, unknown))} "
                         f"(its fields: {', '.join(names)})")
    kw = {}
    for k, v in data.items():
        t = hints[k]
        if dataclasses.is_dataclass(t):
            if not isinstance(v, dict):
                raise ValueError(f"{where}.{k} must be a {t.__name__} as a dict, got {v!r}")
            v = config_from_dict(t, v, f"{where}.{k}")
        elif (t is tuple or typing.get_origin(t) is tuple) and isinstance(v, list):
            v = tuple(v)
        kw[k] = v
    return cls(**kw)


def load_torch(path, what: str = "file", fix: str = "delete it to make it again") -> dict:
    """``torch.load(path, weights_only=True)`` with errors that name the file: missing, empty,
    truncated or not a torch file, or holding anything but tensors and plain values."""
    import pickle
    import zipfile
    import torch
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{what} {path} does not exist")
    if path.stat().st_size == 0:
        raise FileCheckError(f"{what} {path} is damaged: the file is empty; {fix}")
    try:
        obj = torch.load(path, weights_only=True, map_location="cpu")
    except pickle.UnpicklingError as e:   # garbage bytes, or an object weights_only=True will not build
        detail = [ln.strip() for ln in str(e).splitlines() if ln.strip().startswith(("Unsupported", "Trying"))]
        raise FileCheckError(f"{what} {path} is damaged or not a file of tensors and plain values "
                             f"(the safe loader refused it: {(detail or ['unreadable'])[0][:200]}); {fix}") from None
    except (EOFError, OSError, RuntimeError, zipfile.BadZipFile, ValueError, KeyError, IndexError, TypeError,
            AttributeError, UnicodeDecodeError, OverflowError, MemoryError) as e:
        # (random bytes read as a legacy pickle can fail in the unpickler with any of these)
        raise FileCheckError(f"{what} {path} is damaged or not a torch file "
                             f"({type(e).__name__}: {str(e)[:200] or 'ends early'}); {fix}") from None
    if not isinstance(obj, dict):
        raise FileCheckError(f"{what} {path}: expected a dict of tensors, got {type(obj).__name__}; {fix}")
    return obj


def check_finite_state(state: dict, path, what: str = "file", fix: str = "delete it to make it again") -> dict:
    """Refuse a state dict with a non-tensor entry or a NaN or infinite weight."""
    import torch
    for k, v in state.items():
        if not isinstance(v, torch.Tensor):
            raise FileCheckError(f"{what} {path}: entry {k!r} is {type(v).__name__}, expected a tensor; {fix}")
        if v.is_floating_point() and not torch.isfinite(v).all():
            raise FileCheckError(f"{what} {path}: weight {k!r} has NaN or infinite entries; {fix}")
    return state


def load_state_checked(module, state: dict, path, what: str = "file") -> None:
    """``module.load_state_dict(state)`` with finite weights and, on a mismatch, a message that
    names the file and the shapes it has against those expected."""
    check_finite_state(state, path, what)
    want = module.state_dict()
    missing, extra = sorted(set(want) - set(state)), sorted(set(state) - set(want))
    bad = [f"{k}: {tuple(state[k].shape)} (expected {tuple(want[k].shape)})"
           for k in sorted(set(want) & set(state)) if tuple(state[k].shape) != tuple(want[k].shape)]
    if missing or extra or bad:
        parts = ([f"missing {missing}"] if missing else []) + ([f"unexpected {extra}"] if extra else []) + bad
        raise FileCheckError(f"{what} {path} does not fit this network ({'; '.join(parts)[:400]}): "
                             f"is it from another task or configuration?")
    module.load_state_dict(state)


def check_sizes(sizes, path, what: str = "file", name: str = "shape") -> list[int]:
    """Declared sizes (dims, hidden widths) as ints in [1, MAX_DIM], at most MAX_LAYERS + 2 of them."""
    try:
        sizes = [int(x) for x in sizes]
    except (TypeError, ValueError):
        raise FileCheckError(f"{what} {path}: {name} {sizes!r} is not a list of integers") from None
    if len(sizes) > MAX_LAYERS + 2 or any(not 1 <= s <= MAX_DIM for s in sizes):
        raise FileCheckError(f"{what} {path}: {name} {sizes} is out of range (each in [1, {MAX_DIM}], "
                             f"at most {MAX_LAYERS} hidden layers)")
    return sizes


# ---- folders ------------------------------------------------------------------------------

def check_writable(folder) -> Path:
    """Create ``folder`` and write a probe file there: an unwritable results folder is found before a
    fit starts, not after it."""
    folder = Path(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(dir=folder, prefix=".write_probe.")
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        raise PermissionError(f"cannot write results to {folder}: {e.strerror or e}") from None
    return folder


# ---- long scripts ---------------------------------------------------------------------------

class ResumableRun:
    """The state of a long script that writes one result file ``out``, kept between its parts:
    ``OUT.partial.json`` holds the parts finished so far (saved whole after each one) and ``OUT.log.jsonl``
    one progress line per event. A rerun with the same preset and configuration skips the finished
    parts; another preset or configuration is refused, not mixed in."""

    def __init__(self, out, preset: str, config: dict, progress: bool = True):
        self.out = Path(out)
        self.partial = self.out.with_name(self.out.name + ".partial.json")
        self.log = self.out.with_name(self.out.name + ".log.jsonl")
        self.progress = progress
        config = json.loads(json.dumps(to_builtin(config)))
        state = read_json(self.partial, "partial result", "delete it to start over") if self.partial.exists() else {}
        if state and (state.get("preset") != preset or state.get("config") != config):
            raise SystemExit(f"{self.partial} belongs to another preset or configuration: delete it to start over")
        self.state = {"preset": preset, "config": config, "parts": {}, "wall_time_s": 0.0} | state

    @property
    def parts(self) -> dict:
        """{name: value} of the finished parts, in the order they finished."""
        return self.state["parts"]

    @property
    def config(self) -> dict:
        return self.state["config"]

    @property
    def wall_time_s(self) -> float:
        """Seconds spent in the finished parts, over every run that made them."""
        return self.state["wall_time_s"]

    def done(self, name: str) -> bool:
        return str(name) in self.parts

    def record(self, name: str, value, wall_s: float) -> None:
        """Keep a finished part and its time (the partial file is replaced whole)."""
        self.parts[str(name)] = value
        self.state["wall_time_s"] += wall_s
        write_json_atomic(self.partial, self.state)

    def note(self, message: str, **fields) -> None:
        """One progress line: appended to the log (with the time and ``fields``), printed with ``progress``."""
        import time
        with open(self.log, "a") as fh:
            fh.write(json.dumps({"time": time.time(), **fields, "message": message}) + "\n")
        if self.progress:
            print(message, flush=True)

    def finish(self, result: dict) -> Path:
        """Write the result file (atomically), then drop the partial state."""
        path = write_json_atomic(self.out, result)
        self.partial.unlink(missing_ok=True)
        return path
