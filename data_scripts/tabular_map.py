"""The map of MILO's suboptimality minus BC's over random tabular MDPs (chapter "When does
pessimistic imitation beat behaviour cloning?"), written as one JSON result file.

    python data_scripts/tabular_map.py --preset cpu --out results/tabular/map_cpu.json

The file records the exact command, preset, configuration, library versions and wall time; each
finished cell is also appended to ``<out>.log.jsonl``.  Every cell draws its MDPs from seeds
0 .. n_mdps - 1, so a rerun gives the same numbers on the same machine.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from milo_lite import seed_everything
from milo_lite.io import write_json_atomic
from milo_lite.presets import PRESETS, get_preset
from milo_lite.tabular import random_mdps as random_mdps
from milo_lite.utils import command_line, versions


def run(preset: str, progress: bool = True, log_path: Path | None = None) -> dict:
    cfg = random_mdps.config_for_preset(preset)
    seed_everything(0)      # every draw has its own generator; this pins anything global
    t0 = time.time()
    log_file = open(log_path, "w", encoding="utf-8") if log_path else None

    def log(row):
        if log_file:
            log_file.write(json.dumps({**row, "elapsed_s": round(time.time() - t0, 2)}) + "\n")
            log_file.flush()
    try:
        res = random_mdps.knob_map(cfg, progress=progress, log=log)
    finally:
        if log_file:
            log_file.close()
    return {"preset": preset, "command": command_line(), "seeds": list(range(cfg.n_mdps)), **res,
            "wall_time_s": time.time() - t0, "versions": versions()}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", choices=PRESETS, default=None, help="budget (default: $MILO_PRESET or smoke)")
    ap.add_argument("--out", required=True, help="path of the JSON file to write")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = ap.parse_args(argv)
    out = Path(args.out)
    res = run(get_preset(args.preset), progress=not args.no_progress, log_path=out.with_name(out.name + ".log.jsonl"))
    write_json_atomic(out, res)
    print(f"wrote {out} in {res['wall_time_s']:.1f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
