"""Run the KNR and GP chapters' experiments and write one JSON result file.

    python data_scripts/kernel_experiments.py --preset smoke --out results/kernel/smoke.json
    python data_scripts/kernel_experiments.py --preset cpu --out results/kernel/cpu.json   # ~1 h, 2 cores

Scores are true returns of MILO's last iterate (higher is better; the expert's is
recorded beside them).  The file records the command, preset, seeds, configuration,
library versions and wall time.  The run is split in three sections (KNR comparison,
KNR sweeps, GP); each finished section is saved to ``OUT.partial.json``, and a rerun
with the same arguments continues after the last finished one.  Progress lines go to
``OUT.log.jsonl``.
"""
from __future__ import annotations

import argparse
import time
from dataclasses import asdict
from pathlib import Path

import torch

from milo_lite.experiments import kernel as kernel_exp
from milo_lite import seed_everything
from milo_lite.presets import PRESETS, get_preset
from milo_lite.utils import command_line, versions
from milo_lite.io import ResumableRun


def run(preset: str, out: Path, progress: bool = True, threads: int = 2) -> tuple:
    cfg = kernel_exp.config_for_preset(preset)
    seed_everything(0)      # library calls take explicit generators; this pins anything global
    torch.set_num_threads(threads)
    state = ResumableRun(out, preset, asdict(cfg), progress)
    sections = [("knr", lambda: kernel_exp.knr_experiments(cfg, sweeps=False, progress=state.note)),
                ("knr_sweeps", lambda: kernel_exp.knr_sweeps(cfg, progress=state.note)),
                ("gp", lambda: kernel_exp.gp_experiments(cfg, progress=state.note))]
    for name, fn in sections:
        if state.done(name):
            state.note(f"section {name}: already done, skipped")
            continue
        t0 = time.time()
        state.record(name, fn(), time.time() - t0)
        state.note(f"section {name}: done in {time.time() - t0:.0f} s")
    s = state.parts
    knr = dict(s["knr"], sweeps=s["knr_sweeps"])
    res = {"preset": preset, "command": command_line(), "seeds": cfg.seeds, "wall_time_s": state.wall_time_s,
           "knr": knr, "gp": s["gp"], "config": state.config, "versions": versions()}
    return res, state


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", choices=PRESETS, default=None, help="budget (default: $MILO_PRESET or smoke)")
    ap.add_argument("--out", required=True, help="path of the JSON file to write")
    ap.add_argument("--no-progress", action="store_true", help="no progress lines on stdout")
    ap.add_argument("--threads", type=int, default=2, help="torch threads (1 when sharing the machine)")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    res, state = run(get_preset(args.preset), out, progress=not args.no_progress, threads=args.threads)
    state.finish(res)
    print(f"wrote {out} in {res['wall_time_s']:.1f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
