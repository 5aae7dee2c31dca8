"""How much the penalty weighs in MILO's cost: one result's final policy, rolled out in its own ensemble.

    python data_scripts/penalty_scale.py --task Hopper --method milo --seed 0 --preset cpu

The cost is c = (1 - lambda) clamp(f) + lambda b (the authors' clamped IPM term f = w^T phi in
[-1, 0], the penalty b in [0, 1]); the paper's lambda per task was set for the authors' uniform
random-feature frequencies, whose f has another size than the Gaussian ones' (the paper's RBF kernel).
This script rebuilds the run's loop exactly as ``reproduce.py`` built it (same data, expert pairs,
cached ensemble, start states, termination), puts the run's final policy in it, samples one
iteration's model rollouts, and measures on those same rollouts, for both kinds of features (each
drawn as a run of that kind and seed draws them): the mean of f and of clamp(f), the mean b,
lambda * mean b, and its share of the cost's size |(1 - lambda) mean clamp(f)| + lambda mean b.
Takes reproduce.py's variant options. Needs the run's cached ensemble (made by reproduce.py; the
same data digests and fit, checked). Writes results/<task>/<preset>[/<variant>]/diagnostics/
penalty_scale_<method>_seed<K>.json (atomically).
"""
from __future__ import annotations

import argparse
import time
from dataclasses import replace
from pathlib import Path


from milo_lite.engine import mmd
from milo_lite.experiments import mujoco as mujoco_exp
from milo_lite.engine.bc import BCConfig
from milo_lite.engine.npg import ValueFunction
from milo_lite.engine.penalties import penalty_share
from milo_lite.engine.rollouts import clip_action
from milo_lite.utils import command_line, versions
from milo_lite.io import write_json_atomic
from reproduce import add_result_arguments, load_result_run   # (this folder)


def cost_terms(loop, batch, lam: float, clip: str) -> dict:
    """f, clamp(f), b and the penalty's share of the cost on a batch, with ``loop``'s features."""
    m = batch.mask.bool()
    x = loop.cost_input(batch.s, clip_action(batch.a, loop.cfg.action_clip))
    phi = loop.rff(x)
    w = mmd.discriminator(phi[m], loop.phi_expert, loop.cfg.normalize_w)
    f = (phi @ w)[m]
    fc = f.clamp(-1.0, 0.0) if clip == "authors" else f
    b = batch.extra["penalty"][m]
    return {"f_mean": float(f.mean()), "f_abs_mean": float(f.abs().mean()), "f_clamped_mean": float(fc.mean()),
            "b_mean": float(b.mean()), "lambda_b": lam * float(b.mean()),
            "penalty_share": penalty_share(lam, float(b.mean()), float(fc.mean())),
            "mmd": mmd.mmd(phi[m], loop.phi_expert), "bandwidth": float(loop.rff.bandwidth)}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_result_arguments(p)
    a = p.parse_args(argv)
    t0 = time.time()
    run = load_result_run(a)
    preset, spec, cfg, variant, folder = run["preset"], run["spec"], run["cfg"], run["variant"], run["folder"]
    prep, policy, res_file, res = run["prep"], run["policy"], run["result_file"], run["result"]
    lam = mujoco_exp.penalty_weight(spec.name, cfg)
    value = ValueFunction(spec.obs_dim, cfg.value_hidden)   # never trained here
    loops = {}
    for kind in mmd.RFF_KINDS:   # each kind's features as a run of that kind draws them; no BC warm start
        mcfg = replace(mujoco_exp.milo_config(spec.name, replace(cfg, rff_kind=kind), a.seed, a.method == "milo"),
                       bc_warm_start=BCConfig(epochs=0), progress=False)
        loops[kind] = mujoco_exp.milo_loop(prep, cfg, mcfg, policy, value)
    batch = loops[cfg.rff_kind].sample()         # one iteration's rollouts of the final policy
    m = batch.mask.bool()
    terms = {kind: cost_terms(loop, batch, lam, cfg.cost_clip) for kind, loop in loops.items()}
    out = folder / "diagnostics" / f"penalty_scale_{a.method}_seed{a.seed}.json"
    write_json_atomic(out, {"task": spec.name, "method": a.method, "seed": a.seed, "preset": preset,
                            "variant": variant, "result_file": str(res_file.relative_to(Path(a.results).parent)),
                            "final_normalized": res["final"]["normalized"], "lambda_penalty": lam,
                            "cost_clip": cfg.cost_clip, "run_rff_kind": cfg.rff_kind,
                            "model_steps": int(m.sum()), "terms": terms, "command": command_line(),
                            "versions": versions(), "wall_s": time.time() - t0})
    for kind, t in terms.items():
        print(f"{spec.name} {a.method} seed {a.seed} {kind:8s}: mean f {t['f_mean']:+.4f}, clamp(f) "
              f"{t['f_clamped_mean']:+.4f}, b {t['b_mean']:.3f}, lambda b {t['lambda_b']:.2e} "
              f"({100 * t['penalty_share']:.2f}% of the cost)")
    print("->", out)


if __name__ == "__main__":
    main()
