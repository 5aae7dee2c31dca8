"""How long a reader waits on each chapter: every notebook of the book executed in a fresh kernel,
each cell timed, one JSON result file written.

    python data_scripts/chapter_times.py --out results/chapter_times.json

The file records the command, preset, CPU, library versions and wall time, and per chapter the
whole run's wall time (the kernel's start included), its slowest cell and the cells over 60 s.  Times depend on the machine and on what else runs on it: the file says
which machine; run it with nothing else running.
"""
from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import nbformat
from nbclient import NotebookClient

from milo_lite.io import write_json_atomic
from milo_lite.presets import PRESETS, get_preset
from milo_lite.utils import command_line, cpu_info, versions

ROOT = Path(__file__).resolve().parents[1]


def chapters() -> list[str]:
    """The book's chapter notebooks in the table of contents' order (the landing page, which shows
    this script's table, aside)."""
    names = [line.split(":", 1)[1].strip() for line in (ROOT / "_toc.yml").read_text().splitlines()
             if line.strip().startswith("- file:")]
    return [n for n in names if (ROOT / f"{n}.ipynb").exists()]


def time_notebook(path: Path, timeout: int = 900) -> dict:
    nb = nbformat.read(path, as_version=4)
    times, start = [], {}
    client = NotebookClient(nb, timeout=timeout, kernel_name="python3",
                            resources={"metadata": {"path": str(path.parent)}},
                            on_cell_execute=lambda cell, cell_index: start.__setitem__(cell_index, time.time()),
                            on_cell_executed=lambda cell, cell_index, execute_reply:
                            times.append((cell_index, time.time() - start[cell_index])))
    t0 = time.time()
    client.execute()
    wall = time.time() - t0
    slowest = max(times, key=lambda x: x[1])
    return {"wall_s": wall, "cells": len(times), "slowest_cell": slowest[0], "slowest_cell_s": slowest[1],
            "cells_over_60s": [[i, t] for i, t in times if t > 60]}


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default=str(ROOT / "results" / "chapter_times.json"))
    p.add_argument("--preset", default=None, choices=PRESETS, help="default: $MILO_PRESET or smoke")
    p.add_argument("--only", nargs="+", default=None, help="these chapters only (names as in the toc, e.g. knr)")
    a = p.parse_args(argv)
    names = chapters()
    if a.only and Path(a.out).resolve() == (ROOT / "results" / "chapter_times.json").resolve():
        raise SystemExit("chapter_times.py: --only writes a partial table; give it an --out other than "
                         "results/chapter_times.json")
    if a.only:
        unknown = set(a.only) - {n.split("/")[-1] for n in names}
        if unknown:
            raise SystemExit(f"chapter_times.py: no chapter named {sorted(unknown)} in _toc.yml")
        names = [n for n in names if n.split("/")[-1] in a.only]
    preset = get_preset(a.preset)
    t0 = time.time()
    out = {"command": command_line(), "preset": preset, "cpu": cpu_info(), "cores": os.cpu_count(),
           "load_before": list(os.getloadavg()), "chapters": {}}
    before = os.environ.get("MILO_PRESET")
    os.environ["MILO_PRESET"] = preset      # the kernels inherit it
    try:
        for name in names:
            out["chapters"][name.split("/")[-1]] = time_notebook(ROOT / f"{name}.ipynb")
            print(f"{name}: {out['chapters'][name.split('/')[-1]]['wall_s']:.0f} s", flush=True)
    finally:
        if before is None:
            os.environ.pop("MILO_PRESET")
        else:
            os.environ["MILO_PRESET"] = before
    out["versions"], out["wall_s"] = versions(), time.time() - t0
    write_json_atomic(a.out, out)
    return out


if __name__ == "__main__":
    main()
