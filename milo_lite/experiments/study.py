"""A study over a preset's seeds, as the data scripts run it: resumable seed by seed, one result
file with everything needed to say how it was made, and the command line those scripts share."""
from __future__ import annotations

import argparse
import time
from dataclasses import asdict
from pathlib import Path

from ..io import ResumableRun
from ..presets import PRESETS, get_preset
from ..utils import command_line, cpu_info, seed_everything, torch_threads, versions


def seed_study(preset: str, cfg, out, runs, summary, key: str, note, workers: int | None = None,
               progress: bool = True) -> tuple:
    """A study over ``cfg.seeds`` (``cfg``: ``preset``'s config dataclass) that survives a kill: for
    each seed not yet saved in ``OUT.partial.json`` (:class:`milo_lite.io.ResumableRun`),
    ``runs(cfg, [seed], workers)[0]`` is kept and ``note(run)`` logged; then ``summary(cfg, runs)``
    goes under ``key`` beside the command, preset, seeds, configuration, CPU, versions and wall time.
    Every job has one torch thread, so the numbers do not depend on ``workers``. Returns (result,
    state); ``state.finish(result)`` writes the file."""
    seed_everything(0)      # library calls take explicit generators; this pins anything global
    with torch_threads(1):
        state = ResumableRun(out, preset, asdict(cfg), progress)
        for seed in cfg.seeds:
            if state.done(seed):
                continue
            t0 = time.time()
            r = runs(cfg, [seed], workers)[0]
            state.record(seed, r, time.time() - t0)
            state.note(f"seed {seed}: {note(r)} ({time.time() - t0:.0f} s)", seed=seed)
    done = [state.parts[str(s)] for s in cfg.seeds]
    return {"preset": preset, "command": command_line(), "seeds": cfg.seeds, "wall_time_s": state.wall_time_s,
            key: summary(cfg, done), "config": state.config, "cpu": cpu_info(), "threads_per_job": 1,
            "versions": versions()}, state


def seed_study_main(doc: str, study, argv=None) -> int:
    """The command line of a :func:`seed_study` script: ``--preset``, ``--out``, ``--workers``,
    ``--no-progress``; ``study(preset, out, workers, progress)`` returns (result, state)."""
    ap = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", choices=PRESETS, default=None, help="budget (default: $MILO_PRESET or smoke)")
    ap.add_argument("--out", required=True, help="path of the JSON file to write")
    ap.add_argument("--workers", type=int, default=None, help="worker processes (default: one per core)")
    ap.add_argument("--no-progress", action="store_true", help="no progress lines on stdout")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    res, state = study(get_preset(args.preset), out, args.workers, not args.no_progress)
    state.finish(res)
    print(f"wrote {out}")
    return 0
