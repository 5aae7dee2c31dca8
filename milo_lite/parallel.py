"""Independent jobs (one seed, one task) in worker processes, results in job order.

A job's result must depend on its arguments only (its own seeds and generators, no global RNG),
so the list equals the serial one computed with the same number of torch threads: the workers
share nothing but the file system.  Workers are spawned, not forked: a forked child inherits the
parent's torch and OpenMP state mid-flight.
"""
from __future__ import annotations

import os
import sys
import threading
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from multiprocessing import get_context

import torch
from tqdm.auto import tqdm

from .checks import integer


def available_cores() -> int:
    """The cores this process may use."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def _call(threads: int, fn, *args):
    # set on every job, not once per worker: a worker outlives the call that started it
    torch.set_num_threads(threads)
    return fn(*args)


def _exit_with_parent(parent: int) -> None:
    # a kept worker waits for jobs between calls; if its parent is killed it would wait for ever
    def watch():
        while os.getppid() == parent:
            time.sleep(1.0)
        os._exit(0)

    threading.Thread(target=watch, daemon=True).start()


_POOL: dict = {}   # at most one live pool, {key: pool}, kept across calls


def _pool(workers: int) -> ProcessPoolExecutor:
    """A pool of ``workers`` spawned processes, started once and reused: starting one costs each
    worker its imports (torch, seconds), which a chapter would otherwise pay in every cell.  A
    worker holds what it was started with, so a changed environment, directory or path starts anew."""
    key = (workers, os.getcwd(), tuple(sorted(os.environ.items())), tuple(sys.path))
    if key not in _POOL:
        shutdown_workers()
        _POOL[key] = ProcessPoolExecutor(workers, mp_context=get_context("spawn"), initializer=_exit_with_parent,
                                         initargs=(os.getpid(),))
    return _POOL[key]


def shutdown_workers(wait: bool = True) -> None:
    """Stop the worker processes that :func:`map_jobs` keeps (they also stop when this process exits)."""
    while _POOL:
        _POOL.popitem()[1].shutdown(wait=wait, cancel_futures=True)


def map_jobs(fn, jobs, workers: int | None = 1, threads: int = 1, progress: bool = False, desc: str | None = None) -> list:
    """``[fn(*job) for job in jobs]``, each call with ``threads`` torch threads, in at most ``workers``
    processes (None: one per core, at most one per job; 1: in this process).  ``fn`` must be a
    module-level function (workers import it); ``progress`` shows a bar over finished jobs.  The
    worker processes are kept for the next call (:func:`shutdown_workers` stops them); a job must
    not rely on state another job leaves in its process."""
    jobs = [tuple(j) for j in jobs]
    integer(threads, "threads", 1, 1024)
    workers = min(len(jobs), available_cores()) if workers is None else integer(workers, "workers", 1, 1024)
    if workers <= 1 or len(jobs) <= 1:
        before = torch.get_num_threads()
        try:
            torch.set_num_threads(threads)
            return [fn(*j) for j in tqdm(jobs, desc=desc, disable=not progress)]
        finally:
            torch.set_num_threads(before)
    out = [None] * len(jobs)
    pool = _pool(workers)   # spawned on demand: a call with fewer jobs starts no more processes than it uses
    futures = {pool.submit(_call, threads, fn, *j): i for i, j in enumerate(jobs)}
    try:
        for f in tqdm(as_completed(futures), total=len(jobs), desc=desc, disable=not progress):
            out[futures[f]] = f.result()
    except BaseException:   # a failed job or an interrupt: drop the pool, its running jobs end on their own
        shutdown_workers(wait=False)
        raise
    return out


def in_arm(arm: str | None, key: str) -> bool:
    """Whether a job of :func:`per_seed` computes ``key``: its arm is ``key``, or None (the whole seed)."""
    return arm is None or arm == key


def per_seed(fn, cfg, workers: int | None = 1, desc: str | None = None, arms=None, shared=None, seeds=None) -> list:
    """``[fn(cfg, seed) for seed in cfg.seeds]``.  ``workers`` 1: a loop in this process with its torch
    threads as they are; otherwise :func:`map_jobs` (one torch thread per worker, the numbers of a
    one-thread serial loop), with a progress bar named ``desc``.

    With ``arms``, each seed is one job per arm, ``fn(cfg, seed, arm)``, and a seed's result is the
    union of its arms' dicts: jobs of half the size keep both cores busy to the end.  ``shared``, one
    value per seed of ``cfg`` (what its arms would each compute, such as the fitted model), is passed
    to every job of that seed as one more argument.  ``seeds``, some of ``cfg.seeds`` (None: all),
    runs only those: a job depends on its seed alone, so parts run apart and concatenated in the
    config's order equal the whole (a chapter keeps each cell short so)."""
    if shared is not None and len(shared) != len(cfg.seeds):
        raise ValueError(f"shared holds {len(shared)} values for {len(cfg.seeds)} seeds")
    all_seeds = list(cfg.seeds)
    seeds = all_seeds if seeds is None else list(seeds)
    unknown = [s for s in seeds if s not in all_seeds]
    if unknown or len(set(seeds)) != len(seeds):
        raise ValueError(f"seeds must be distinct seeds of the config {all_seeds}, got {seeds}")
    at = [all_seeds.index(s) for s in seeds]
    extra = [() if shared is None else (shared[i],) for i in at]
    jobs = [(cfg, seed, *extra[k]) for k, seed in enumerate(seeds)] if arms is None else \
        [(cfg, seed, arm, *extra[k]) for k, seed in enumerate(seeds) for arm in arms]
    if workers == 1:
        out = [fn(*j) for j in jobs]
    else:
        out = map_jobs(fn, jobs, workers, progress=desc is not None, desc=desc)
    if arms is None:
        return out
    return join_arms(*(out[k::len(arms)] for k in range(len(arms))))   # jobs run seed by seed, arms within


def join_arms(*halves: list) -> list:
    """Per seed, the union of the dicts of runs made apart (``per_seed(..., arms=...)`` called once
    per group of arms, on the same seeds): what one call with every arm returns."""
    if not halves or len({len(h) for h in halves}) != 1:
        raise ValueError(f"join_arms needs runs of one length per group, got lengths {[len(h) for h in halves]}")
    out = []
    for parts in zip(*halves):
        r = {}
        for part in parts:
            clash = r.keys() & part.keys()
            if clash:
                raise ValueError(f"arms of one seed return the same keys {sorted(clash)}: one would overwrite another")
            r.update(part)
        out.append(r)
    return out


def check_runs(runs: list, cfg, arms) -> list:
    """``runs`` as an experiment's summary reads them: one per seed of ``cfg``, each holding every arm."""
    if len(runs) != len(cfg.seeds):
        raise ValueError(f"got runs of {len(runs)} seeds for the config's {len(cfg.seeds)} seeds {list(cfg.seeds)}")
    missing = [a for a in arms if any(a not in r for r in runs)]
    if missing:
        raise ValueError(f"the runs lack the arms {missing}: join the runs of every arm (parallel.join_arms)")
    return runs

