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
import json
import time
from dataclasses import asdict
from pathlib import Path


import torch

from milo_lite import kernel_experiments as ke
from milo_lite import seed_everything
from milo_lite.presets import PRESETS, get_preset
from milo_lite.utils import command_line, versions
from milo_lite.io import read_json, write_json_atomic


def run(preset: str, out: Path, progress: bool = True, threads: int = 2) -> dict:
    cfg = ke.config_for_preset(preset)
    seed_everything(0)      # library calls take explicit generators; this pins anything global
    torch.set_num_threads(threads)
    partial = out.with_name(out.name + ".partial.json")
    log = out.with_name(out.name + ".log.jsonl")
    state = read_json(partial, "partial result", "delete it to start over") if partial.exists() else {}
    if state and (state.get("preset") != preset or state.get("config") != json.loads(json.dumps(asdict(cfg)))):
        raise SystemExit(f"{partial} belongs to another preset or configuration: delete it to start over")
    state.setdefault("preset", preset)
    state.setdefault("config", asdict(cfg))
    state.setdefault("sections", {})
    state.setdefault("wall_time_s", 0.0)

    def note(msg: str) -> None:
        with open(log, "a") as fh:
            fh.write(json.dumps({"time": time.time(), "message": msg}) + "\n")
        if progress:
            print(msg, flush=True)

    sections = [("knr", lambda: ke.knr_experiments(cfg, sweeps=False, progress=note)),
                ("knr_sweeps", lambda: ke.knr_sweeps(cfg, progress=note)),
                ("gp", lambda: ke.gp_experiments(cfg, progress=note))]
    for name, fn in sections:
        if name in state["sections"]:
            note(f"section {name}: already done, skipped")
            continue
        t0 = time.time()
        state["sections"][name] = fn()
        state["wall_time_s"] += time.time() - t0
        write_json_atomic(partial, state)
        note(f"section {name}: done in {time.time() - t0:.0f} s")
    s = state["sections"]
    knr = dict(s["knr"], sweeps=s["knr_sweeps"])
    res = {"preset": preset, "command": command_line(), "seeds": cfg.seeds, "wall_time_s": state["wall_time_s"],
           "knr": knr, "gp": s["gp"], "config": state["config"], "versions": versions()}
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", choices=PRESETS, default=None, help="budget (default: $MILO_PRESET or smoke)")
    ap.add_argument("--out", required=True, help="path of the JSON file to write")
    ap.add_argument("--no-progress", action="store_true", help="no progress lines on stdout")
    ap.add_argument("--threads", type=int, default=2, help="torch threads (1 when sharing the machine)")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    res = run(get_preset(args.preset), out, progress=not args.no_progress, threads=args.threads)
    write_json_atomic(out, res)
    out.with_name(out.name + ".partial.json").unlink(missing_ok=True)
    print(f"wrote {out} in {res['wall_time_s']:.1f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
