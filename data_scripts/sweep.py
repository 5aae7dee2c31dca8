"""A grid of `reproduce.py run` cells, on this machine or on a Ray cluster.

    python data_scripts/sweep.py data_scripts/sweeps/figure2_cpu.toml                  # a process per core
    python data_scripts/sweep.py data_scripts/sweeps/figure2_cpu.toml --workers 2
    python data_scripts/sweep.py SWEEP.toml --backend ray                               # a local Ray instance
    python data_scripts/sweep.py SWEEP.toml --backend ray --address auto                # a running cluster

A sweep file (TOML) names the grid; every combination is one cell:

    preset = "cpu"
    tasks = ["Hopper", "Walker2d"]
    methods = ["milo", "milo_no_penalty", "bc_expert"]
    seeds = [0, 1, 2, 3, 4]
    variants = [[], ["--clip-actions", "--reset-starts", "0.8"]]   # reproduce.py flags; [] is the main runs

Each cell is the command `python data_scripts/reproduce.py run --task T --method M --seed K
--preset P --threads 1 --no-progress FLAGS`, run in a subprocess from the repository root, so
its result file, resume and ensemble cache are those of the same command typed by hand, and the
command stored in the file is that command. A cell whose result file exists is skipped: a killed
sweep, run again, finishes only the missing cells (a killed cell resumes from its checkpoint).
MILO cells that fit the same ensemble (task, seed, data, ensemble settings) wait for the first of
them, which fits it once. A failed cell is reported with its command and the end of its output,
and the others go on; the sweep exits 1 if any failed.

On a cluster every node must see the repository, its data/ and results/ at the same path (a
shared file system): the cells write there. Each cell asks Ray for one CPU (``--gpus-per-cell F``
adds a GPU fraction, for the paper preset).
Progress: a bar (done / running / failed / skipped, with an ETA); events go, one JSON object per
line, to --log (default results/sweeps/<sweep name>.jsonl).
"""
from __future__ import annotations

import argparse
import ctypes
import itertools
import json
import os
import signal
import subprocess
import sys
import time
import tomllib
from concurrent.futures import FIRST_COMPLETED, ThreadPoolExecutor, wait
from pathlib import Path

from tqdm.auto import tqdm

from milo_lite.presets import get_preset

import reproduce   # beside this file: the cells' own parser, result paths and ensemble keys

ROOT = Path(__file__).resolve().parents[1]
FIELDS = {"preset": str, "tasks": list, "methods": list, "seeds": list, "variants": list}


def read_sweep(path) -> dict:
    """The sweep file, checked: preset, tasks, methods, seeds, and variants (lists of flags)."""
    path = Path(path)
    try:
        spec = tomllib.loads(path.read_text())
    except (OSError, tomllib.TOMLDecodeError) as e:
        raise ValueError(f"{path}: not a readable TOML sweep file ({e})") from None
    spec.setdefault("variants", [[]])
    unknown = set(spec) - set(FIELDS)
    if unknown:
        raise ValueError(f"{path}: unknown field(s) {sorted(unknown)}; expected {sorted(FIELDS)}")
    for name, typ in FIELDS.items():
        if name not in spec:
            raise ValueError(f"{path}: field {name!r} is missing")
        if not isinstance(spec[name], typ) or (typ is list and not spec[name]):
            raise ValueError(f"{path}: field {name!r} must be a non-empty {typ.__name__}, got {spec[name]!r}")
    if not all(isinstance(s, int) and not isinstance(s, bool) for s in spec["seeds"]):
        raise ValueError(f"{path}: seeds must be integers, got {spec['seeds']!r}")
    if not all(isinstance(v, list) and all(isinstance(f, str) for f in v) for v in spec["variants"]):
        raise ValueError(f"{path}: variants must be lists of reproduce.py flags (strings), got {spec['variants']!r}")
    return spec


def cells(spec: dict, results: str | None = None, data_dir: str | None = None) -> list[dict]:
    """One dict per cell: its reproduce.py arguments, the command, its result file and ensemble key,
    and ``after``: the index of the cell that fits its ensemble (None if it fits its own or has none)."""
    out, leader = [], {}
    extra = (["--results", results] if results else []) + (["--data-dir", data_dir] if data_dir else [])
    for task, flags, seed, method in itertools.product(spec["tasks"], spec["variants"], spec["seeds"], spec["methods"]):
        argv = ["--task", task, "--method", method, "--seed", str(seed), "--preset", spec["preset"],
                "--threads", "1", "--no-progress", *flags, *extra]
        plan = reproduce.plan_run(argv)
        key = plan["ensemble_key"]
        cell = {"index": len(out), "task": plan["task"], "method": method, "seed": seed, "variant": plan["variant"],
                "argv": argv, "command": " ".join(["python", "data_scripts/reproduce.py", "run", *argv]),
                "result": str(plan["result"]), "after": leader.get(key) if key is not None else None}
        if key is not None:
            leader.setdefault(key, cell["index"])
        out.append(cell)
    results_seen = {}
    for c in out:     # two cells writing one file would be one cell twice
        if c["result"] in results_seen:
            raise ValueError(f"cells {results_seen[c['result']]} and {c['index']} write the same file {c['result']}")
        results_seen[c["result"]] = c["index"]
    return out


def _die_with_parent():
    # a cell's process ends when the worker that started it ends (Linux): no orphan writes a file
    # after its sweep was killed
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)   # PR_SET_PDEATHSIG
    except OSError:
        pass


LIVE: set = set()   # this process's running cells (the local backend kills them when stopped)


def run_cell(argv: list, root: str) -> dict:
    """Run one reproduce.py cell in a subprocess; its return code, wall time and output's end."""
    t0 = time.time()
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    p = subprocess.Popen([sys.executable, "data_scripts/reproduce.py", "run", *argv], cwd=root, env=env,
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, preexec_fn=_die_with_parent)
    LIVE.add(p)
    try:
        out, _ = p.communicate()
    finally:
        LIVE.discard(p)
    return {"rc": p.returncode, "wall_s": time.time() - t0, "tail": out[-2000:]}


class LocalBackend:
    """A pool of ``workers`` threads, each waiting on one cell's subprocess."""

    def __init__(self, workers: int):
        self.pool, self.capacity = ThreadPoolExecutor(workers), workers

    def submit(self, cell):
        return self.pool.submit(run_cell, cell["argv"], str(ROOT))

    def wait_any(self, handles):
        done, _ = wait(handles, return_when=FIRST_COMPLETED)
        return [(h, h.result()) for h in done]

    def close(self, cancel=False):
        if cancel:
            for proc in list(LIVE):
                proc.kill()
        self.pool.shutdown(wait=True, cancel_futures=cancel)


class RayBackend:
    """Ray tasks of one CPU each (and a GPU fraction), on a local instance or a cluster at ``address``."""

    def __init__(self, workers: int | None, address: str | None, gpus_per_cell: float):
        import ray
        self.ray = ray
        kw = {"address": address} if address else {"num_cpus": workers}
        ray.init(include_dashboard=False, log_to_driver=False, **kw)
        self.capacity = max(1, int(ray.cluster_resources().get("CPU", 1)))   # cells at once: one CPU each
        self.task = ray.remote(num_cpus=1, num_gpus=gpus_per_cell)(run_cell)

    def submit(self, cell):
        return self.task.remote(cell["argv"], str(ROOT))

    def wait_any(self, handles):
        done, _ = self.ray.wait(list(handles), num_returns=1)
        return [(h, self.ray.get(h)) for h in done]

    def close(self, cancel=False):
        self.ray.shutdown()


def run_sweep(cs: list[dict], backend, log_path: Path, progress: bool = True) -> dict:
    """Run the cells not yet done, leaders before the cells that share their ensemble; returns counts."""
    log_path.parent.mkdir(parents=True, exist_ok=True)
    log = open(log_path, "a")

    def event(kind, c, **kw):
        log.write(json.dumps({"time": time.time(), "event": kind, "cell": c["index"], "task": c["task"],
                              "method": c["method"], "seed": c["seed"], "variant": c["variant"],
                              "command": c["command"], **kw}) + "\n")
        log.flush()

    counts = {"done": 0, "running": 0, "failed": 0, "skipped": 0}
    todo = []
    for c in cs:
        if Path(c["result"]).is_file():
            counts["skipped"] += 1
            event("skipped", c, result=c["result"])
        else:
            todo.append(c)
    finished = {c["index"] for c in cs if Path(c["result"]).is_file()}
    waiting = {c["index"]: c for c in todo}
    running = {}
    bar = tqdm(total=len(todo), desc="cells", disable=not progress)

    def show():
        bar.set_postfix(done=counts["done"], running=len(running), failed=counts["failed"], skipped=counts["skipped"])

    try:
        while waiting or running:
            for i in sorted(waiting):
                c = waiting[i]
                if len(running) >= backend.capacity:
                    break
                if c["after"] is None or c["after"] in finished:
                    del waiting[i]
                    running[backend.submit(c)] = c
                    event("start", c)
            show()
            for h, out in backend.wait_any(running):
                c = running.pop(h)
                finished.add(c["index"])   # a failed leader releases its followers: they fit it themselves
                ok = out["rc"] == 0 and Path(c["result"]).is_file()
                counts["done" if ok else "failed"] += 1
                event("done" if ok else "failed", c, rc=out["rc"], wall_s=out["wall_s"],
                      **({} if ok else {"tail": out["tail"]}))
                if not ok:
                    tqdm.write(f"FAILED (rc {out['rc']}): {c['command']}\n{out['tail'][-800:]}")
                bar.update(1)
            show()
    finally:
        bar.close()
        backend.close(cancel=bool(waiting or running))
        log.close()
    counts["running"] = 0
    return counts


def _stop(*_):
    raise KeyboardInterrupt   # SIGTERM stops the sweep as Ctrl-C does: running cells killed, log closed


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("sweep", nargs="?", default=None, help="the sweep file (TOML); or the grid's options below")
    g = p.add_argument_group("a grid without a file (what a sweep file's fields say)")
    g.add_argument("--preset", default=None, help="default: MILO_PRESET, else smoke")
    g.add_argument("--tasks", nargs="+", default=None)
    g.add_argument("--methods", nargs="+", default=None)
    g.add_argument("--seeds", nargs="+", type=int, default=None)
    g.add_argument("--name", default="grid", help="the log's name (results/sweeps/<name>.jsonl)")
    g.add_argument("--flags", nargs=argparse.REMAINDER, default=[],
                   help="reproduce.py flags of the one variant (last on the line: everything after it)")
    p.add_argument("--backend", default="local", choices=("local", "ray"))
    p.add_argument("--workers", type=int, default=None,
                   help="cells at once on this machine (default: one per core); with --address, unused")
    p.add_argument("--address", default=None, help="a running Ray cluster ('auto', or host:port); default: a local instance")
    p.add_argument("--gpus-per-cell", type=float, default=0.0, help="GPU fraction each Ray cell asks for")
    p.add_argument("--results", default=None, help="reproduce.py's --results (default: its own, results/)")
    p.add_argument("--data-dir", default=None, help="reproduce.py's --data-dir (default: its own, data/)")
    p.add_argument("--log", default=None, help="events, one JSON object per line (default: results/sweeps/<name>.jsonl)")
    p.add_argument("--dry-run", action="store_true", help="list the cells and their state; run nothing")
    p.add_argument("--no-progress", action="store_true")
    a = p.parse_args(argv)
    try:
        if a.sweep is not None:
            if a.tasks or a.methods or a.seeds or a.flags:
                raise ValueError("give a sweep file or --tasks/--methods/--seeds/--flags, not both")
            spec, name = read_sweep(a.sweep), Path(a.sweep).stem
        else:
            if not (a.tasks and a.methods and a.seeds):
                raise ValueError("without a sweep file, --tasks, --methods and --seeds are needed")
            spec = {"preset": get_preset(a.preset), "tasks": a.tasks, "methods": a.methods, "seeds": a.seeds,
                    "variants": [a.flags]}
            name = a.name
        cs = cells(spec, a.results, a.data_dir)
        if a.workers is not None and a.workers < 1:
            raise ValueError(f"--workers must be at least 1, got {a.workers}")
        if not 0 <= a.gpus_per_cell <= 1:
            raise ValueError(f"--gpus-per-cell must lie in [0, 1], got {a.gpus_per_cell}")
    except ValueError as e:
        raise SystemExit(f"sweep.py: {e}") from None
    if a.dry_run:
        for c in cs:
            state = "done" if Path(c["result"]).is_file() else "todo"
            after = "" if c["after"] is None else f" (after cell {c['after']})"
            print(f"{c['index']:4d} {state:4s} {c['command']}{after}")
        return 0
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    workers = a.workers or cores
    log = Path(a.log) if a.log else Path(a.results or ROOT / "results") / "sweeps" / f"{name}.jsonl"
    backend = RayBackend(workers, a.address, a.gpus_per_cell) if a.backend == "ray" else LocalBackend(workers)
    signal.signal(signal.SIGTERM, _stop)
    t0 = time.time()
    try:
        counts = run_sweep(cs, backend, log, progress=not a.no_progress)
    except KeyboardInterrupt:
        print(f"sweep.py: stopped; run it again to finish the missing cells (log: {log})", file=sys.stderr)
        return 130
    print(f"sweep {name}: {len(cs)} cells, {counts['done']} run, {counts['skipped']} already done, "
          f"{counts['failed']} failed, {time.time() - t0:.0f} s (log: {log})")
    return 1 if counts["failed"] else 0


if __name__ == "__main__":
    sys.exit(main())
