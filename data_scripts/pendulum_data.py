"""Pendulum test bed: train the expert with our NPG, pick the behaviour policy, write datasets.

    python data_scripts/pendulum_data.py policies            # -> data/pendulum/policies.json + *.pt
    python data_scripts/pendulum_data.py datasets --preset smoke   # -> data/pendulum/*.npz (+ .json)
    python data_scripts/pendulum_data.py policies --task pendulum_nonknr   # the GP chapter's variant

The policies are small and committed; the datasets are regenerated deterministically
from them and a seed.
"""
from __future__ import annotations

import argparse
import time
from dataclasses import asdict
from pathlib import Path

import torch

from milo_lite import seed_everything
from milo_lite.data.datasets import save_dataset
from milo_lite.envs.pendulum import TASKS, Pendulum
from milo_lite.data.pendulum import (evaluate_policy, load_policies, make_datasets, new_policy, save_policy, train_expert)
from milo_lite.presets import PRESETS, get_preset
from milo_lite.utils import command_line, versions
from milo_lite.io import write_json_atomic

ROOT = Path(__file__).resolve().parents[1]

DATA = ROOT / "data"
SIZES = {"smoke": 20_000, "cpu": 100_000, "paper": 1_000_000}


def policies(args) -> None:
    torch.set_num_threads(2)
    seed_everything(args.seed)
    env, OUT = Pendulum(TASKS[args.task]), DATA / args.task
    t0 = time.time()
    expert, snaps, curve = train_expert(env, args.iterations, seed=args.seed, progress=not args.no_progress)
    wall = time.time() - t0
    rand = new_policy(torch.Generator().manual_seed(args.seed + 1))
    with torch.no_grad():                     # "random": zero-mean Gaussian actions of std 1
        for p in rand.net.parameters():
            p.zero_()
    scores = {it: evaluate_policy(env, p, deterministic=False)["mean"] for it, p in snaps.items()}
    r_exp = evaluate_policy(env, expert)["mean"]
    r_rand = evaluate_policy(env, rand, deterministic=False)["mean"]
    # behaviour: the snapshot whose sampled-action return is nearest 50% of the way from random to expert
    target = r_rand + 0.5 * (r_exp - r_rand)
    it_b = min(scores, key=lambda it: abs(scores[it] - target))
    entries = {}
    for name, pol, det, note in (("expert", expert, True, f"NPG, {args.iterations} iterations, mean action"),
                                 ("behaviour_50", snaps[it_b], False, f"NPG snapshot at iteration {it_b}, sampled actions"),
                                 ("random", rand, False, "zero-mean Gaussian actions, std 1")):
        save_policy(pol, OUT / f"{name}.pt")
        ev = evaluate_policy(env, pol, n=50, deterministic=det)
        entries[name] = {"file": f"{name}.pt", "return_mean": ev["mean"], "return_std": ev["std"],
                         "episodes": 50, "deterministic": det, "note": note}
    write_json_atomic(OUT / "policies.json", {
        "task": args.task, "config": asdict(env.cfg), "command": command_line(), "seed": args.seed, "wall_time_s": wall,
        "training_curve": curve, "snapshot_returns": scores, "policies": entries, "versions": versions()})
    print({k: round(v["return_mean"], 1) for k, v in entries.items()}, f"{wall:.0f} s")


def datasets(args) -> None:
    preset = get_preset(args.preset)
    env, OUT = Pendulum(TASKS[args.task]), DATA / args.task
    pols = load_policies(OUT)
    t0 = time.time()
    d = make_datasets(env, pols["expert"], pols["behaviour_50"], SIZES[preset], seed=args.seed)
    meta = {"task": args.task, "preset": preset, "seed": args.seed, "command": command_line(),
            "returns": d["returns"], "versions": versions(), "wall_time_s": time.time() - t0}
    save_dataset(OUT / f"offline_{preset}", d["offline"], meta | {"policy": "behaviour_50", "size": SIZES[preset]})
    save_dataset(OUT / f"expert_{preset}", d["expert"], meta | {"policy": "expert", "trajectories": 100})
    print(f"wrote {OUT}/offline_{preset}.npz and expert_{preset}.npz", d["returns"])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("policies")
    p.add_argument("--iterations", type=int, default=120)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--task", choices=sorted(TASKS), default="pendulum")
    p.add_argument("--no-progress", action="store_true")
    d = sub.add_parser("datasets")
    d.add_argument("--preset", choices=PRESETS, default=None)
    d.add_argument("--seed", type=int, default=0)
    d.add_argument("--task", choices=sorted(TASKS), default="pendulum")
    args = ap.parse_args(argv)
    (policies if args.cmd == "policies" else datasets)(args)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
