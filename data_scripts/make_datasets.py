"""Regenerate a task's expert pool and offline datasets from the committed policies and a seed.

    python data_scripts/make_datasets.py --task Hopper --preset smoke
    python data_scripts/make_datasets.py --task all --preset cpu --seed 0

Writes under data/<task>/<preset>/ (not committed), each as NAME.npz + NAME.json:
  expert_pool            whole trajectories of the expert (mean action): 100 in cpu and paper, 25 in smoke
  offline_behaviour_50   offline transitions of the ~50% behaviour policy (sampled actions)
  offline_behaviour_25   ... of the ~25% policy
  offline_random         ... of uniform random actions
Offline sizes: smoke 10 000 transitions, cpu and paper 1 000 000 (the paper's size).
The arrays depend only on (task, policy, seed): rerun with the same seed on the same machine, get
the same bytes (each sidecar holds the sha256 of every array; loading checks it). Another CPU may
round the policy's matrix products differently, and MuJoCo's contacts make that other trajectories:
a result file's ensemble key records the digests of the data it was fitted on. Files already made from the
same policy, seed and size are validated and kept (--no-reuse regenerates them).
"""
from __future__ import annotations

import argparse
from pathlib import Path

import torch

from milo_lite.data import mujoco as mujoco_data
from milo_lite.envs.mujoco import TASKS
from milo_lite.presets import PRESETS, get_preset

ROOT = Path(__file__).resolve().parents[1]


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", required=True, help=f"one of {', '.join(TASKS)}, or 'all'")
    p.add_argument("--preset", default=None, choices=PRESETS, help="default: $MILO_PRESET or smoke")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--data-dir", default=str(ROOT / "data"))
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--no-reuse", action="store_true", help="regenerate files that already exist")
    p.add_argument("--offline-size", type=int, default=None, help="override the preset's offline size")
    p.add_argument("--expert-episodes", type=int, default=None,
                   help="override the preset's expert trajectories in the pool (" + ", ".join(
                       f"{k}: {v}" for k, v in mujoco_data.EXPERT_EPISODES.items()) + ")")
    a = p.parse_args(argv)
    torch.set_num_threads(1)  # batch-16 policy forwards: threads only add overhead
    preset = get_preset(a.preset)
    out = {}
    for t in (list(TASKS) if a.task == "all" else [a.task]):
        try:
            files = mujoco_data.make_datasets(t, preset, a.seed, a.data_dir, offline_size=a.offline_size,
                                              expert_episodes=a.expert_episodes, reuse=not a.no_reuse,
                                              progress=not a.no_progress)
        except (ValueError, FileNotFoundError) as e:   # bad input: its message, not a traceback
            raise SystemExit(f"make_datasets.py --task {t}: {e}") from None
        for name, f in files.items():
            m = mujoco_data.load(f, t)["meta"]
            r = m["episode_return_mean"]
            print(f"{t} {name}: {m['n_transitions']} transitions, {m['episodes_complete']} whole episodes, "
                  f"return {'-' if r is None else round(r, 1)} ({m['wall_s']:.1f} s)")
        out[t] = files
    return out


if __name__ == "__main__":
    main()
