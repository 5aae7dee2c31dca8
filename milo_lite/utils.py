"""Seeding, provenance and thread counts (files are read and written through :mod:`milo_lite.io`)."""
from __future__ import annotations

import os
import platform
import random
import sys
from contextlib import contextmanager
from importlib import metadata
from pathlib import Path

import numpy as np


def seed_everything(seed: int) -> np.random.Generator:
    """Seed Python, NumPy and (if installed) torch; return a fresh ``np.random.Generator``.

    Library functions never touch global state: they take the returned
    generator (or one derived from it) as an explicit ``rng`` argument.
    """
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    seed = int(seed)
    random.seed(seed)
    np.random.seed(seed % 2**32)
    try:
        import torch
    except ImportError:  # torch is only needed by the neural chapters
        pass
    else:
        torch.manual_seed(seed)
    return np.random.default_rng(seed)


def versions() -> dict:
    """Versions of Python and the libraries a result depends on."""
    out = {"python": platform.python_version(), "platform": platform.platform()}
    for pkg in ("milo_lite", "numpy", "scipy", "torch", "mujoco", "gymnasium"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            pass
    out["cpu"] = cpu_info()
    return out


# the environment variables that change which vector paths the numerical libraries take
_CPU_PATH_ENV = ("MILO_PRECISION", "ATEN_CPU_CAPABILITY", "ONEDNN_MAX_CPU_ISA", "MKL_ENABLE_INSTRUCTIONS",
                 "OPENBLAS_CORETYPE", "NPY_DISABLE_CPU_FEATURES")


def cpu_info() -> dict:
    """The CPU a result ran on and the features that change its numbers (AVX-512, AMX, bf16)."""
    model, flags, ident = platform.processor() or platform.machine(), set(), {}
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, val = line.partition(":")
            key = key.strip()
            if key == "model name":
                model = val.strip()
            elif key in ("vendor_id", "cpu family", "model"):   # (a VM's model name can be generic)
                ident[{"model": "model_number"}.get(key, key.replace(" ", "_"))] = val.strip()
            elif key == "flags":
                flags = set(val.split())
                break
    except OSError:
        pass
    info = {"model": model, **ident,
            "features": sorted(flags & {"avx2", "fma", "avx512f", "avx512_bf16", "amx_tile", "amx_bf16"})}
    try:
        import torch
        from .models.precision import fast_bf16_cpu
        info["torch_capability"] = torch.backends.cpu.get_cpu_capability()
        info["fast_bf16"] = fast_bf16_cpu()
    except ImportError:
        pass
    env = {k: os.environ[k] for k in _CPU_PATH_ENV if k in os.environ}
    if env:
        info["env"] = env
    return info


def command_line() -> str:
    """The command that started this process, as it could be typed again."""
    argv = [Path(sys.argv[0]).as_posix()] + sys.argv[1:]
    return " ".join(["python"] + argv)


@contextmanager
def torch_threads(n: int | None):
    """Run the block with torch on ``n`` intra-op threads (None: unchanged), then restore the count.

    A batched forward may round differently on another thread count, so a run re-evaluated
    bit for bit needs the count it ran with."""
    import torch
    before = torch.get_num_threads()
    if n is not None:
        if n < 1:
            raise ValueError(f"thread count must be >= 1, got {n}")
        torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)
