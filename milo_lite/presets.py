"""The one budget switch: the environment variable ``MILO_PRESET``.

* ``smoke`` (default): what CI and the book build run; every notebook in minutes.
* ``cpu``: a real run on a 2-core laptop.
* ``paper``: the paper's sizes, for a GPU where it matters.
"""
from __future__ import annotations

import os

PRESETS = ("smoke", "cpu", "paper")


def get_preset(name: str | None = None) -> str:
    """``name`` if given, else ``$MILO_PRESET``, else ``"smoke"``; validated."""
    name = name if name is not None else os.environ.get("MILO_PRESET", "smoke")
    name = name.strip().lower()
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r} (from MILO_PRESET or argument); expected one of {PRESETS}")
    return name
