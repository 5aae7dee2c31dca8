"""MILO and its baselines on the MuJoCo tasks, from the regenerated data.

    python data_scripts/make_datasets.py --task Hopper --preset smoke          # the data first
    python data_scripts/reproduce.py run --task Hopper --method milo --seed 0 --preset smoke
    python data_scripts/reproduce.py summary --task Hopper --preset smoke

`run` writes results/<task>/<preset>/<method>_seed<K>.json (atomically): the curve (iteration,
real-simulator return mean/std over the evaluation episodes, model MMD, mean penalty, wall
time), the final score of the LAST iterate (raw and normalised), config, preset, command,
versions; the final policy beside it as <method>_seed<K>.policy.pt (a state dict, loaded with
weights_only=True by milo_lite.experiments.mujoco.load_result_policy). Checkpoints live in results/<task>/scratch/ (not committed): a killed run resumes.
Variants (`--offline LEVEL`, `--n-expert N`, `--expert-trajectories N`, `--max-kl X`, `--lambda-penalty X`,
`--reset-starts X`, `--ensemble-epochs N`, `--iterations N`, `--samples-per-iter N`, `--clip-actions`,
`--state-norm expert`, `--rff uniform`) go to a subfolder results/<task>/<preset>/<variant>/
(offline_random, expert_pairs2000, expert_traj1, max_kl0.01, lambda0.0025, reset_starts0.8,
ensemble_epochs40, ensemble_epochs40_iterations300_samples40000, ...). `--tag NAME` files a rerun of the same configuration (on regenerated data, say)
under <preset>[/<variant>]/<NAME>/, so that the command stored in each result names its own folder.
`summary` writes results/<task>/<preset>[/<variant>]/summary.json: per method the mean and std of the final
normalised scores over the seeds found, with the paper's number beside ours where it gives one.
"""
from __future__ import annotations

import argparse
import json
from dataclasses import fields
import re
import time
from pathlib import Path

import numpy as np
import torch

from milo_lite import seed_everything
from milo_lite.experiments import mujoco as mujoco_exp
from milo_lite.envs.mujoco import get_task
from milo_lite.presets import PRESETS, get_preset
from milo_lite.utils import command_line, versions
from milo_lite.checks import integer
from milo_lite.io import MAX_SEED, atomic_torch_save, check_writable, write_json_atomic

ROOT = Path(__file__).resolve().parents[1]


def add_variant_arguments(q) -> None:
    """The options that make a variant (one experiment's change to the preset): one per field of
    ``mujoco_exp.Variant``, its help the field's docstring."""
    docs = mujoco_exp.field_docs(mujoco_exp.Variant)
    kinds = {"int | None": int, "int": int, "float | None": float, "float": float, "str": str, "str | None": str}
    for f in fields(mujoco_exp.Variant):
        flag = f.metadata.get("flag", "--" + f.name.replace("_", "-"))
        if f.name not in docs:
            raise TypeError(f"mujoco_exp.Variant.{f.name} has no docstring below it: it would be an option without help")
        if f.type == "bool":
            q.add_argument(flag, dest=f.name, action="store_true", help=docs[f.name])
        elif f.type in kinds:
            q.add_argument(flag, dest=f.name, type=kinds[f.type], default=f.default,
                           choices=f.metadata.get("choices"), help=docs[f.name])
        else:
            raise TypeError(f"mujoco_exp.Variant.{f.name} has type {f.type!r}; an option needs one of "
                            f"{['bool', *kinds]}")
    q.add_argument("--tag", default=None,
                   help="not a variant but a rerun of one (e.g. on regenerated data): results go to "
                        "<preset>[/<variant>]/<TAG>/")


def add_result_arguments(p) -> None:
    """The options that name one committed MILO result (for the scripts that diagnose a run)."""
    p.add_argument("--task", required=True)
    p.add_argument("--method", default="milo", choices=mujoco_exp.LOOP_METHODS)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--preset", default=None, choices=PRESETS)
    add_variant_arguments(p)
    p.add_argument("--results", default=str(ROOT / "results"))
    p.add_argument("--data-dir", default=str(ROOT / "data"))


def load_result_run(a) -> dict:
    """The result named by ``add_result_arguments``' options, its final policy, and its seed's data and
    cached ensemble (refused unless the cache holds the very ensemble the run used)."""
    integer(a.seed, "--seed", 0, MAX_SEED)
    torch.set_num_threads(1)
    preset, spec = get_preset(a.preset), get_task(a.task)
    seed_everything(a.seed)
    cfg, variant = variant_of(a, spec.name, preset)
    folder = result_folder(a, spec.name, preset, variant)
    res_file = folder / f"{a.method}_seed{a.seed}.json"
    res = mujoco_exp.read_result(res_file)
    policy = mujoco_exp.load_result_policy(res_file, res)
    prep = mujoco_exp.prepare(spec.name, cfg, a.seed, preset, a.data_dir,
                              cache_dir=mujoco_exp.ensemble_cache_dir(a.results, spec.name, preset))
    if prep.fit["key"] != res["ensemble_fit"]["key"]:
        raise ValueError(f"the cached ensemble is not the one of {res_file}")
    return {"preset": preset, "spec": spec, "cfg": cfg, "variant": variant, "folder": folder,
            "result_file": res_file, "result": res, "policy": policy, "prep": prep}


def variant_of(a, task: str, preset: str) -> tuple:
    """(config, variant folder name) of parsed variant options."""
    return mujoco_exp.Variant(**{f.name: getattr(a, f.name) for f in fields(mujoco_exp.Variant)}).apply(task, preset)


def result_folder(a, task: str, preset: str, variant: str) -> Path:
    folder = Path(a.results) / task / preset
    folder = folder if variant == "main" else folder / variant
    check_tag(a.tag)
    return folder / a.tag if a.tag else folder


def check_tag(tag: str | None) -> None:
    if tag is not None and not re.fullmatch(r"[A-Za-z][A-Za-z0-9_.-]*", tag):
        raise SystemExit(f"--tag must be a folder name of letters, digits, '_', '.', '-' starting with a letter, "
                         f"got {tag!r}")


def check_common(a) -> None:
    """What the options of every command must be, checked before any data is read."""
    integer(a.seed, "--seed", 0, MAX_SEED)
    integer(getattr(a, "threads", 1), "--threads", 1, 1024)


def cmd_run(a) -> Path:
    check_common(a)
    torch.set_num_threads(a.threads)
    preset = get_preset(a.preset)
    spec = get_task(a.task)
    seed_everything(a.seed)
    cfg, variant = variant_of(a, spec.name, preset)
    out = result_folder(a, spec.name, preset, variant) / f"{a.method}_seed{a.seed}.json"
    scratch = Path(a.results) / spec.name / "scratch" / preset / variant / (a.tag or "")
    check_writable(out.parent), check_writable(scratch)     # now, not after a 15-minute ensemble fit
    t0 = time.time()
    res = mujoco_exp.run(spec.name, a.method, a.seed, preset, data_dir=a.data_dir, scratch=scratch, cfg=cfg,
                         progress=not a.no_progress, ensemble_cache=mujoco_exp.ensemble_cache_dir(a.results, spec.name, preset))
    policy = res.pop("policy")
    f = res["final"]
    if not all(np.isfinite([f["return_mean"], f["normalized"]])) or \
            not all(torch.isfinite(p).all() for p in policy.parameters()):
        raise SystemExit(f"{spec.name} {a.method} seed {a.seed}: the final policy or its return is not finite "
                         f"(return {f['return_mean']}); nothing written to {out}")
    if a.method in mujoco_exp.LOOP_METHODS and len(res["curve"]) != cfg.iterations:
        raise SystemExit(f"{spec.name} {a.method} seed {a.seed}: the curve has {len(res['curve'])} rows, expected "
                         f"{cfg.iterations}; nothing written to {out}")
    res |= {"command": command_line(), "versions": versions(), "wall_s": time.time() - t0,
            "threads": a.threads}
    atomic_torch_save(policy.state_dict(), mujoco_exp.policy_file(out))
    write_json_atomic(out, res)
    print(f"{spec.name} {a.method} seed {a.seed}: return {f['return_mean']:.0f} ± {f['return_std']:.0f} "
          f"(normalised {f['normalized']:.2f}) -> {out}")
    return out


def cmd_summary(a) -> Path:
    preset = get_preset(a.preset)
    spec = get_task(a.task)
    _, variant = variant_of(a, spec.name, preset)
    folder = result_folder(a, spec.name, preset, variant)
    if not any(folder.glob("*_seed*.json")):
        raise SystemExit(f"no result files (<method>_seed<K>.json) in {folder}: check --results, --preset "
                         f"and the variant options")
    results, files = {}, {}
    for m in mujoco_exp.METHODS:
        fs = sorted(folder.glob(f"{m}_seed*.json"))
        if fs:
            results[m], files[m] = [mujoco_exp.read_result(f) for f in fs], [f.name for f in fs]
    stats = mujoco_exp.summarize(results)
    rows = stats["methods"]
    for m, row in rows.items():
        row["files"] = files[m]
        paper = mujoco_exp.paper_score(spec.name, m, variant)
        if paper is not None:
            row["paper_normalized"] = paper
    out = write_json_atomic(folder / "summary.json", {"task": spec.name, "preset": preset, "variant": variant,
                                                      "methods": rows, "paired": stats.get("paired"),
                                                      "std": "sample standard deviation over seeds (ddof=1)",
                                                      "command": command_line(), "versions": versions()})
    for m, r in rows.items():
        sd = "-" if r["normalized_std"] is None else f"{r['normalized_std']:.2f}"
        print(f"{spec.name} {m}: {r['normalized_mean']:.2f} ± {sd} over seeds {r['seeds']} "
              f"(late half {r['late_half_mean']:.2f}, fall rate {r['fall_rate']:.2f})")
    return out


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run")
    r.add_argument("--task", required=True)
    r.add_argument("--method", required=True, choices=mujoco_exp.METHODS)
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--threads", type=int, default=2)
    r.add_argument("--no-progress", action="store_true")
    s = sub.add_parser("summary")
    s.add_argument("--task", required=True)
    for q in (r, s):
        q.add_argument("--preset", default=None, choices=PRESETS)
        add_variant_arguments(q)
        q.add_argument("--results", default=str(ROOT / "results"))
        q.add_argument("--data-dir", default=str(ROOT / "data"))
    return p


def plan_run(argv) -> dict:
    """What ``reproduce.py run ARGV`` would write, without running it: the result file, and the key
    of the cached ensemble it fits or reuses (None for the methods without a model). Cells of a
    sweep with the same key share one fit. Raises ValueError on options ``run`` would refuse."""
    try:
        a = build_parser().parse_args(["run", *argv])
    except SystemExit:
        raise ValueError(f"reproduce.py run refuses the options {' '.join(argv)!r}") from None
    check_common(a)
    preset, spec = get_preset(a.preset), get_task(a.task)
    cfg, variant = variant_of(a, spec.name, preset)
    out = result_folder(a, spec.name, preset, variant) / f"{a.method}_seed{a.seed}.json"
    key = None
    if a.method in mujoco_exp.LOOP_METHODS:   # the data's place and mujoco_exp.prepare's ensemble cache fields
        key = (preset, str(Path(a.data_dir).resolve()), str(Path(a.results).resolve()), cfg.n_offline,
               json.dumps(mujoco_exp.ensemble_identity(spec.name, cfg, a.seed), sort_keys=True))
    return {"result": out, "ensemble_key": key, "task": spec.name, "method": a.method, "seed": a.seed,
            "preset": preset, "variant": variant}


def main(argv=None):
    p = build_parser()
    a = p.parse_args(argv)
    try:
        return cmd_run(a) if a.cmd == "run" else cmd_summary(a)
    except (ValueError, FileNotFoundError, PermissionError) as e:   # bad input: its message, not a traceback
        raise SystemExit(f"reproduce.py {a.cmd}: {e}") from None


if __name__ == "__main__":
    main()
