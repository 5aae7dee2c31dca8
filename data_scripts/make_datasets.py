"""Regenerate a task's expert pool and offline datasets from the committed policies and a seed.

    python data_scripts/make_datasets.py --task Hopper --preset smoke
    python data_scripts/make_datasets.py --task all --preset cpu --seed 0

Writes under data/<task>/<preset>/ (not committed), each as NAME.npz + NAME.json:
  expert_pool            100 whole trajectories of the expert (mean action), all presets
  offline_behaviour_50   offline transitions of the ~50% behaviour policy (sampled actions)
  offline_behaviour_25   ... of the ~25% policy
  offline_random         ... of uniform random actions
Offline sizes: smoke 10 000 transitions, cpu and paper 1 000 000 (the paper's size).
The arrays depend only on (task, policy, seed): rerun with the same seed, get the same bytes
(each sidecar holds the sha256 of every array; loading checks it).
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from milo_lite import mujoco_data  # noqa: E402
from milo_lite.data_policies import load_policies, load_policy  # noqa: E402
from milo_lite.envs import TASKS, get_task  # noqa: E402
from milo_lite.presets import PRESETS, get_preset  # noqa: E402
from milo_lite.utils import command_line, versions  # noqa: E402

OFFLINE_SIZE = {"smoke": 10_000, "cpu": 1_000_000, "paper": 1_000_000}
EXPERT_EPISODES = 100
# distinct seed streams per file, so no two files share an episode
STREAM = {"expert_pool": 0, "offline_behaviour_50": 1, "offline_behaviour_25": 2, "offline_random": 3}


def make_task(task: str, preset: str, seed: int, data_dir: Path, progress: bool,
              offline_size: int | None = None, expert_episodes: int | None = None) -> list[Path]:
    spec = get_task(task)
    meta_pol = load_policies(spec.name, data_dir)
    out = data_dir / spec.name / preset
    written = []
    jobs = [("expert_pool", "expert", {"n_episodes": expert_episodes or EXPERT_EPISODES})]
    jobs += [(f"offline_{p}", p, {"n_transitions": offline_size or OFFLINE_SIZE[preset]})
             for p in ("behaviour_50", "behaviour_25", "random")]
    for fname, pname, size in jobs:
        t0 = time.time()
        pol = load_policy(spec.name, pname, data_dir)
        file_seed = seed * 10 + STREAM[fname]
        data = mujoco_data.collect(spec.name, pol, file_seed, progress=progress, **size)
        entry = meta_pol["policies"][pname]
        meta = {"task": spec.name, "kind": "expert" if fname == "expert_pool" else "offline",
                "policy": pname, "act": entry["act"], "policy_return_mean": entry["return_mean"],
                "preset": preset, "seed": seed, "file_seed": file_seed, **size,
                "episodes_complete": int(len(data["episode_returns"])),
                "episode_return_mean": float(np.mean(data["episode_returns"])) if len(data["episode_returns"]) else None,
                "episode_return_std": float(np.std(data["episode_returns"])) if len(data["episode_returns"]) else None,
                "episode_returns": data["episode_returns"].tolist() if fname == "expert_pool" else None,
                "command": command_line(), "wall_s": time.time() - t0, "versions": versions()}
        written.append(mujoco_data.save(out / fname, data, meta))
        r = meta["episode_return_mean"]
        print(f"{spec.name} {fname}: {len(data['s'])} transitions, {meta['episodes_complete']} whole episodes, "
              f"return {r if r is None else round(r, 1)}, {meta['wall_s']:.1f} s")
    return written


def main(argv=None) -> list[Path]:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", required=True, help=f"one of {', '.join(TASKS)}, or 'all'")
    p.add_argument("--preset", default=None, choices=PRESETS, help="default: $MILO_PRESET or smoke")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--data-dir", default=str(ROOT / "data"))
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--offline-size", type=int, default=None, help="override the preset's offline size")
    p.add_argument("--expert-episodes", type=int, default=None, help=f"override {EXPERT_EPISODES}")
    a = p.parse_args(argv)
    torch.set_num_threads(1)  # batch-16 policy forwards: threads only add overhead
    preset = get_preset(a.preset)
    tasks = list(TASKS) if a.task == "all" else [a.task]
    out = []
    for t in tasks:
        out += make_task(t, preset, a.seed, Path(a.data_dir), progress=not a.no_progress,
                         offline_size=a.offline_size, expert_episodes=a.expert_episodes)
    return out


if __name__ == "__main__":
    main()
