"""Pick a task's expert and behaviour policies from an expert-training run; write data/<task>/.

    python data_scripts/select_policies.py --task Hopper            # run: runs/experts/Hopper_seed0

- expert: of the three snapshots with the best training-time evaluation, the one with the best
  mean-action return over 50 episodes (acting by its mean action, as the expert pool does), then
  reported on 50 other episodes;
- behaviour_25: the snapshot whose sampled-action return (10 screening episodes) is nearest 25% of
  the expert's; behaviour_50: of the snapshots that screened above it, the one nearest 50%; both
  then evaluated over 50 other episodes, sampling actions, as they make data;
- random: uniform actions.
Writes data/<task>/policies/<name>.npz and data/<task>/policies.json (returns of all 50 episodes,
the training command and wall time up to the snapshot, seeds, versions).
"""
from __future__ import annotations

import argparse
import json
import shutil
import time
from pathlib import Path

import numpy as np


from milo_lite.data.policies import DataPolicy, SquashedGaussianMLP
from milo_lite.envs.mujoco import action_bounds, get_task
from milo_lite.data.mujoco import collect
from milo_lite.utils import command_line, versions
from milo_lite.io import read_json, write_json_atomic

ROOT = Path(__file__).resolve().parents[1]

EVAL_SEED = 1_000_000       # evaluation episodes never share reset seeds with the datasets
SCREEN_SEED = 2_000_000     # choosing uses other episodes than reporting (no winner's curse)
SELECT_SEED = 4_000_000


def returns(task, pol: DataPolicy, n: int, seed: int) -> np.ndarray:
    return collect(task, pol, seed, n_episodes=n)["episode_returns"]


def main(argv=None) -> Path:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", required=True)
    p.add_argument("--run", default=None, help="training folder (default runs/experts/<task>_seed0)")
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--screen-episodes", type=int, default=10)
    p.add_argument("--data-dir", default=str(ROOT / "data"))
    a = p.parse_args(argv)
    t0 = time.time()
    spec = get_task(a.task)
    run = Path(a.run or ROOT / "runs" / "experts" / f"{spec.name}_seed0")
    log = []
    for k, line in enumerate((run / "log.jsonl").read_text().splitlines(), 1):
        try:
            log.append(json.loads(line)) if line.strip() else None
        except json.JSONDecodeError as e:
            raise SystemExit(f"{run / 'log.jsonl'} line {k} is not valid JSON ({e}): the training log is damaged")
    log = [r for r in log if (run / "snapshots" / f"step{r['step']}.npz").exists()]
    if not log:
        raise FileNotFoundError(f"{run}: no snapshots with log entries")
    run_info = read_json(run / "run.json", "training run record") if (run / "run.json").exists() else {}
    if not run_info and (run / "checkpoint.pt").exists():   # a run still going: its checkpoint's arguments
        import torch
        args = torch.load(run / "checkpoint.pt", weights_only=True)["args"]
        flags = " ".join(f"--{k.replace('_', '-')} {v}" for k, v in args.items() if not isinstance(v, bool) and v != "")
        run_info = {"args": args, "command": f"python data_scripts/train_expert.py {flags}"}
    low, high = action_bounds(spec)

    def policy(step, mode, name):
        net = None if step is None else SquashedGaussianMLP.load_npz(run / "snapshots" / f"step{step}.npz")
        return DataPolicy(name, mode, net, spec.act_dim, low, high)

    # expert
    top = sorted(log, key=lambda r: -r["return_mean"])[:3]
    picks = {r["step"]: returns(spec.name, policy(r["step"], "mean", "expert"), a.episodes, SELECT_SEED) for r in top}
    s_exp = max(picks, key=lambda s: picks[s].mean())
    exp_rets = returns(spec.name, policy(s_exp, "mean", "expert"), a.episodes, EVAL_SEED)
    r_exp = float(exp_rets.mean())
    # behaviour: screen every snapshot with sampled actions
    screen = {r["step"]: float(returns(spec.name, policy(r["step"], "sample", "screen"), a.screen_episodes,
                                       SCREEN_SEED).mean()) for r in log}
    chosen = {"expert": (s_exp, "mean")}
    # ~25% first, then ~50% among the snapshots that screened better than it, so the two stay
    # ordered even where no snapshot is near 25% (a weak expert: Humanoid's)
    s25 = min((s for s in screen if s != s_exp), key=lambda s: abs(screen[s] - 0.25 * r_exp))
    above = [s for s in screen if screen[s] > screen[s25] and s != s_exp] or [s for s in screen if s != s25]
    s50 = min(above, key=lambda s: abs(screen[s] - 0.5 * r_exp))
    chosen |= {"behaviour_50": (s50, "sample"), "behaviour_25": (s25, "sample")}
    chosen["random"] = (None, "uniform")

    out = Path(a.data_dir) / spec.name
    (out / "policies").mkdir(parents=True, exist_ok=True)
    wall_at = {r["step"]: r["wall_s"] for r in log}
    entries = {}
    for name, (step, mode) in chosen.items():
        rets = exp_rets if name == "expert" else returns(spec.name, policy(step, mode, name), a.episodes, EVAL_SEED)
        e = {"act": mode, "return_mean": float(rets.mean()), "return_std": float(rets.std()),
             "episodes": len(rets), "eval_seed": EVAL_SEED, "returns": rets.tolist(),
             "fraction_of_expert": float(rets.mean() / r_exp)}
        if step is not None:
            shutil.copyfile(run / "snapshots" / f"step{step}.npz", out / "policies" / f"{name}.npz")
            e |= {"file": f"policies/{name}.npz", "snapshot_step": step,
                  "training_wall_s": wall_at[step], "training_seed": run_info.get("args", {}).get("seed")}
        entries[name] = e
        print(f"{spec.name} {name}: {e['return_mean']:.0f} +- {e['return_std']:.0f} "
              f"({e['fraction_of_expert']:.2f} of expert){'' if step is None else f', step {step}'}")
    # Table 1 of the paper: Hopper's offline data comes from a ~25% policy, the others' from ~50%
    meta = {"task": spec.name, "policies": entries,
            "main_behaviour": "behaviour_25" if spec.name == "Hopper" else "behaviour_50",
            "training": {"algorithm": "SAC (data_scripts/train_expert.py)",
                         "command": run_info.get("command"), "args": run_info.get("args"),
                         # without run.json (a run still going) the last evaluation stands in
                         "steps": run_info.get("step", log[-1]["step"]),
                         "wall_s": run_info.get("wall_s", log[-1]["wall_s"]),
                         "curve": [{k: r[k] for k in ("step", "wall_s", "return_mean", "return_std")} for r in log]},
            "screen_sampled_returns": {str(k): v for k, v in screen.items()},
            "command": command_line(), "selection_wall_s": time.time() - t0, "versions": versions()}
    return write_json_atomic(out / "policies.json", meta)


if __name__ == "__main__":
    main()
