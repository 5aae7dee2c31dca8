"""The penalty in practice (chapter "Neural MILO", section of that name): MILO's penalty against
its cost in the KNR and GP chapters' runs, and the GP's penalty ablation (MILO-GP with and
without b), one JSON result file.

    python data_scripts/penalty_in_practice.py --preset cpu --out results/penalty/cpu.json

The data, seeds, models and loops are the kernel chapters' (``milo_lite.experiments.kernel``): the
KNR arm and the GP arm with b are the runs of their comparisons (results/kernel/<preset>.json), here
with the loop's penalty and cost kept. Each finished seed is saved to ``OUT.partial.json``; a rerun
with the same arguments continues after it. Progress lines go to ``OUT.log.jsonl``. The file records
the command, preset, seeds, configuration, CPU, library versions and wall time.
"""
from __future__ import annotations

import argparse
import time
from dataclasses import asdict
from pathlib import Path

import torch

from milo_lite import seed_everything
from milo_lite.experiments import kernel as ke
from milo_lite.io import ResumableRun
from milo_lite.presets import PRESETS, get_preset
from milo_lite.utils import command_line, cpu_info, versions


def run(preset: str, out: Path, workers: int | None = None, progress: bool = True):
    cfg = ke.config_for_preset(preset)
    seed_everything(0)      # library calls take explicit generators; this pins anything global
    torch.set_num_threads(1)    # as each worker: the numbers do not depend on --workers
    state = ResumableRun(out, preset, asdict(cfg), progress)
    for seed in cfg.seeds:
        if state.done(seed):
            continue
        t0 = time.time()
        r = ke.penalty_runs(cfg, [seed], workers)[0]
        state.record(seed, r, time.time() - t0)
        state.note(f"seed {seed}: " + ", ".join(f"{a} {r[a]['final']:.0f} (share {r[a]['share']:.3f})"
                                                for a in ke.PENALTY_ARMS) + f" ({time.time() - t0:.0f} s)", seed=seed)
    runs = [state.parts[str(s)] for s in cfg.seeds]
    return {"preset": preset, "command": command_line(), "seeds": cfg.seeds, "wall_time_s": state.wall_time_s,
            "penalty": ke.penalty_summary(cfg, runs), "config": state.config, "cpu": cpu_info(),
            "threads_per_job": 1, "versions": versions()}, state


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", choices=PRESETS, default=None, help="budget (default: $MILO_PRESET or smoke)")
    ap.add_argument("--out", required=True, help="path of the JSON file to write")
    ap.add_argument("--workers", type=int, default=None, help="worker processes (default: one per core)")
    ap.add_argument("--no-progress", action="store_true", help="no progress lines on stdout")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    before = torch.get_num_threads()
    try:
        res, state = run(get_preset(args.preset), out, args.workers, progress=not args.no_progress)
    finally:
        torch.set_num_threads(before)
    state.finish(res)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
