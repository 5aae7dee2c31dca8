"""Speed of the practical engine, measured side by side with a reference in one run.

    python benchmarks/run.py --out benchmarks/results.json

The reference follows the structure of the authors' code: a Python list of
members trained one after another in float32, and model rollouts one
trajectory and one step at a time with batch-1 forwards of each member and a
Python loop over member pairs for the penalty.  Sizes are the paper's: 4 members
of (1024, 1024), Hopper dimensions 12 + 3, batch 256, 40 000 samples per NPG
step.  Each row is {"name", "ours", "reference", "ratio", "unit"}; machine rates
(matmul in both precisions, copy bandwidth) are measured in the same run.
Not part of CI: run it on an otherwise idle machine.
"""
from __future__ import annotations

import argparse
import time


import torch
from torch import nn

from milo_lite.engine.milo import Milo, MiloConfig
from milo_lite.models.ensemble import (DynamicsEnsemble, EnsembleFitConfig, fit_ensemble, holdout_mse, train_step)
from milo_lite.models.precision import (MasterWeightAdamW, ensemble_optimizer, fast_bf16_cpu, make_optimizer, resolve_precision)
from milo_lite.engine.npg import GaussianPolicy, NPGConfig, PGConfig, ValueFunction
from milo_lite.engine.penalties import EnsembleDiscrepancy
from milo_lite.engine.rollouts import ModelEnv, rollout
from milo_lite.utils import command_line, versions
from milo_lite.io import write_json_atomic

DS, DA, E, HIDDEN, BATCH, NPG_SAMPLES = 12, 3, 4, (1024, 1024), 256, 40_000


def timeit(fn, repeat: int, warmup: int = 2) -> float:
    for _ in range(warmup):
        fn()
    t = time.perf_counter()
    for _ in range(repeat):
        fn()
    return (time.perf_counter() - t) / repeat


def interleaved(fns: dict, rounds: int = 7, repeat: int = 5, warmup: int = 2) -> dict:
    """Median seconds per call of each function, timed in alternating rounds.

    Alternating the contenders spreads slow phases of a noisy machine (frequency
    changes, neighbours) over all of them instead of penalising whichever ran then.
    """
    import statistics
    for f in fns.values():
        for _ in range(warmup):
            f()
    samples = {k: [] for k in fns}
    for _ in range(rounds):
        for k, f in fns.items():
            t = time.perf_counter()
            for _ in range(repeat):
                f()
            samples[k].append((time.perf_counter() - t) / repeat)
    return {k: statistics.median(v) for k, v in samples.items()}


def machine_rates() -> dict:
    out = {}
    for name, dt in (("float32", torch.float32), ("bfloat16", torch.bfloat16)):
        n = 2048
        if dt == torch.bfloat16 and not fast_bf16_cpu():
            # about 1 GFLOP/s without AMX against ~130 in float32: ten 2048^3 products would take minutes
            n = 256
            if resolve_precision("auto", "cpu") == torch.bfloat16:
                print("MILO_PRECISION=bfloat16 on a CPU without fast bfloat16 (no AMX): the bfloat16 rows "
                      "run at about 1/100 of float32's speed and take several minutes")
            else:
                print("no fast bfloat16 matmuls on this CPU (no AMX): the library trains in float32, "
                      "so the bfloat16 rows are skipped; the float32 rows are measured")
        a, b = torch.randn(n, n, dtype=dt), torch.randn(n, n, dtype=dt)
        out[f"matmul_{name}_flops"] = 2 * n**3 / timeit(lambda: a @ b, 10)
    x = torch.randn(64_000_000)
    y = torch.empty_like(x)
    out["copy_bytes_per_s"] = 2 * x.numel() * 4 / timeit(lambda: y.copy_(x), 10)
    return out


def synthetic(n: int, seed: int = 0):
    """Transitions of a fixed random smooth dynamics with Hopper's dimensions."""
    g = torch.Generator().manual_seed(seed)
    s, a = torch.randn(n, DS, generator=g), torch.randn(n, DA, generator=g)
    W1, W2 = torch.randn(DS + DA, 64, generator=g) / 4, torch.randn(64, DS, generator=g) / 8
    return s, a, s + torch.tanh(torch.cat([s, a], 1) @ W1) @ W2


def reference_members():
    return [nn.Sequential(nn.Linear(DS + DA, HIDDEN[0]), nn.ReLU(), nn.Linear(HIDDEN[0], HIDDEN[1]), nn.ReLU(),
                          nn.Linear(HIDDEN[1], DS)) for _ in range(E)]


def training_batch():
    """One minibatch per member, x (E, BATCH, in) and y (E, BATCH, ds), all members active."""
    g = torch.Generator().manual_seed(0)
    return (torch.randn(E, BATCH, DS + DA, generator=g), torch.randn(E, BATCH, DS, generator=g),
            torch.ones(E, dtype=torch.bool))


def bench_training(rates: dict) -> list:
    x, y, active = training_batch()
    ours, ours32 = DynamicsEnsemble(DS, DA, E, HIDDEN), DynamicsEnsemble(DS, DA, E, HIDDEN)
    dtype = resolve_precision("auto", "cpu")
    opt = ensemble_optimizer(ours, 5e-5, 0.0, dtype)        # what fit_ensemble uses at this size
    master = isinstance(opt, MasterWeightAdamW)
    opt32 = make_optimizer(ours32, 5e-5)
    members = reference_members()
    opts = [torch.optim.Adam(m.parameters(), lr=5e-5) for m in members]

    def ref_step():
        for k, (m, o) in enumerate(zip(members, opts)):   # one member after another, float32
            loss = ((m(x[k]) - y[k]) ** 2).mean()
            o.zero_grad()
            loss.backward()
            o.step()
    t = interleaved({"ours": lambda: train_step(ours, opt, x, y, active, dtype),
                     "ours32": lambda: train_step(ours32, opt32, x, y, active, torch.float32),
                     "ref": ref_step})
    t_ours, t_ours32, t_ref = t["ours"], t["ours32"], t["ref"]
    rows = [{"name": "ensemble_training_throughput", "ours": E * BATCH / t_ours, "reference": E * BATCH / t_ref,
             "ratio": t_ref / t_ours, "unit": "samples/s", "precision": str(dtype).replace("torch.", ""),
             "master_weights": master},
            {"name": "ensemble_training_throughput_float32", "ours": E * BATCH / t_ours32,
             "reference": E * BATCH / t_ref, "ratio": t_ref / t_ours32, "unit": "samples/s",
             "precision": "float32", "note": "vectorisation alone, both sides in float32"}]
    # roofline: FLOPs (forward + backward = 3x forward) and the bytes per weight that any step with
    # float32 master weights and AdamW moments must move: the weight read in forward and backward,
    # the gradient written, then the update reads gradient, master, m, v and writes master, m, v
    # (and, in bfloat16, the next working copy).  Autocast moves 46 in bfloat16 (two casts more);
    # MasterWeightAdamW moves exactly these 34.
    sizes = [DS + DA, *HIDDEN, DS]
    macs = E * BATCH * sum(i * o for i, o in zip(sizes[:-1], sizes[1:]))
    flops = 3 * 2 * macs
    n_params = sum(p.numel() for p in ours.parameters())
    per_weight32 = 2 * 4 + 4 + (4 + 3 * 4) + 3 * 4
    per_weight = 2 * 2 + 2 + (2 + 3 * 4) + (3 * 4 + 2) if dtype == torch.bfloat16 else per_weight32
    bytes_moved = n_params * per_weight
    rate = rates["matmul_bfloat16_flops" if dtype == torch.bfloat16 else "matmul_float32_flops"]
    bound = max(flops / rate, bytes_moved / rates["copy_bytes_per_s"])
    bound32 = max(flops / rates["matmul_float32_flops"], n_params * per_weight32 / rates["copy_bytes_per_s"])
    rows.append({"name": "ensemble_step_over_roofline", "ours": t_ours / bound, "reference": t_ref / bound32,
                 "ratio": t_ours / bound, "unit": "x bound", "bound_s": bound, "flops": flops,
                 "bytes": bytes_moved, "bytes_per_weight": per_weight, "step_s": t_ours,
                 "note": "each side against the bound of its own precision"})
    return rows


def bench_master_weights() -> list:
    """Step time with MasterWeightAdamW against autocast + fused AdamW, at the cpu preset's and the paper's width."""
    if resolve_precision("auto", "cpu") != torch.bfloat16:
        return []       # without fast bfloat16 matmuls the library trains in float32: nothing to compare
    x, y, active = training_batch()
    rows = []
    for width in (512, 1024):
        a, b = DynamicsEnsemble(DS, DA, E, (width, width)), DynamicsEnsemble(DS, DA, E, (width, width))
        opt_a, opt_b = make_optimizer(a, 5e-5), MasterWeightAdamW(b, 5e-5)
        t = interleaved({"autocast": lambda: train_step(a, opt_a, x, y, active, torch.bfloat16),
                         "master": lambda: train_step(b, opt_b, x, y, active, torch.bfloat16)})
        rows.append({"name": f"master_weights_step_{E}x{width}x{width}", "ours": t["master"],
                     "reference": t["autocast"], "ratio": t["autocast"] / t["master"], "unit": "s per step",
                     "note": "ours: MasterWeightAdamW; reference: autocast + fused AdamW; both bfloat16"})
    return rows


def bench_bf16_emulation() -> list:
    """Training step of emulated bfloat16 (bf16 operands, float32 sums: what a CPU without AMX runs when
    bfloat16 is asked for) against float32, and against native bfloat16 where this CPU has AMX."""
    import os
    x, y, active = training_batch()
    width = 512                                         # the cpu preset's ensemble
    fns, saved = {}, os.environ.get("MILO_BF16")
    modes = ["emulate", "float32"] + (["native"] if fast_bf16_cpu() else [])
    models_ = {m: DynamicsEnsemble(DS, DA, E, (width, width)) for m in modes}
    opts = {m: make_optimizer(models_[m], 5e-5) for m in modes}

    def step(mode):
        os.environ["MILO_BF16"] = "emulate" if mode == "emulate" else "native"
        dt = torch.float32 if mode == "float32" else torch.bfloat16
        return train_step(models_[mode], opts[mode], x, y, active, dt)
    for m in modes:
        fns[m] = (lambda m=m: step(m))
    try:
        t = interleaved(fns)
    finally:
        os.environ.pop("MILO_BF16", None) if saved is None else os.environ.__setitem__("MILO_BF16", saved)
    rows = [{"name": f"bf16_emulated_step_{E}x{width}x{width}", "ours": t["emulate"], "reference": t["float32"],
             "ratio": t["emulate"] / t["float32"], "unit": "s per step",
             "note": "ours: emulated bfloat16; reference: float32 (ratio = emulation's cost factor)"}]
    if "native" in t:
        rows.append({"name": f"bf16_native_step_{E}x{width}x{width}", "ours": t["native"], "reference": t["float32"],
                     "ratio": t["native"] / t["float32"], "unit": "s per step",
                     "note": "native bfloat16 (AMX) against float32"})
    return rows


def bench_accuracy() -> list:
    """Holdout error of the default precision, with and without master weights, against float32."""
    s, a, s2 = synthetic(25_000)
    tr, te = slice(0, 20_000), slice(20_000, None)     # same dynamics, unseen rows
    out = {}
    for key, prec, mw in (("float32", "float32", "off"), ("auto", "auto", "off"), ("master", "auto", "on")):
        m = DynamicsEnsemble(DS, DA, E, (256, 256), member_seeds=[0, 1, 2, 3])
        fit_ensemble(m, s[tr], a[tr], s2[tr],
                     EnsembleFitConfig(epochs=8, lr=1e-3, precision=prec, master_weights=mw, patience=100))
        out[key] = float(holdout_mse(m, s[te], a[te], s2[te]).mean())
    prec = str(resolve_precision("auto", "cpu")).replace("torch.", "")
    return [{"name": name, "ours": out[key], "reference": out["float32"], "ratio": out[key] / out["float32"],
             "unit": "normalised MSE", "target": "ratio within 1 +- 0.02", "precision": prec, "master_weights": mw}
            for name, key, mw in (("holdout_mse_default_vs_float32", "auto", False),
                                  ("holdout_mse_master_weights_vs_float32", "master", prec == "bfloat16"))]


def fitted_ensemble():
    s, a, s2 = synthetic(5_000)
    ens = DynamicsEnsemble(DS, DA, E, HIDDEN)
    fit_ensemble(ens, s, a, s2, EnsembleFitConfig(epochs=1, lr=1e-4))
    return ens, s, a


def bench_rollouts(ens, s, a) -> dict:
    pen = EnsembleDiscrepancy.fit(ens, s, a)
    env = ModelEnv(ens, pen, horizon=100)
    pol = GaussianPolicy(DS, DA)
    g = torch.Generator().manual_seed(0)
    n_traj = NPG_SAMPLES // 100

    def ours():
        s0 = env.start(s[:n_traj], g)
        rollout(env, lambda x: pol.sample(x, g), s0, g)
    t_ours = timeit(ours, 2, warmup=1)
    prec, ens.precision = ens.precision, "float32"
    t_ours32 = timeit(ours, 2, warmup=1)
    ens.precision = prec
    # reference: a list of members, one trajectory and one step at a time, pair loop for the penalty
    members = []
    with torch.no_grad():   # the same weights, one float32 network per member
        for k in range(E):
            m = nn.Sequential(*[nn.Linear(l.weight.shape[1], l.weight.shape[2]) for l in ens.layers])
            for lin, l in zip(m, ens.layers):
                lin.weight.copy_(l.weight[k].T)
                lin.bias.copy_(l.bias[k, 0])
            members.append(m)
    acts = [nn.ReLU()] * (len(ens.layers) - 1)

    @torch.no_grad()
    def member_forward(k, x):
        for i, lin in enumerate(members[k]):
            x = lin(x)
            if i < len(acts):
                x = torch.relu(x)
        return x

    n_ref = 12   # trajectories measured for the reference (a rate: transitions per second)

    @torch.no_grad()
    def reference(n=n_ref):
        for j in range(n):
            x, member = s[j:j + 1], j % E
            for t in range(100):
                u = pol.sample(x, g)
                inp = ens.inputs(x, u)
                preds = [member_forward(k, inp) * ens.d_scale + ens.d_mean for k in range(E)]
                b = 0.0
                for i in range(E):
                    for k in range(i + 1, E):
                        b = max(b, float((preds[i] - preds[k]).norm()))
                b = min(b / pen.threshold, 1.0)
                x = x + preds[member]
    reference(1)                                   # warm-up
    t_ref = timeit(reference, 1, warmup=0)
    ours_rate, ref_rate = NPG_SAMPLES / t_ours, n_ref * 100 / t_ref
    # agreement of the default-precision penalty with float32 on the same inputs
    d_def = pen(s[:4000], a[:4000])
    prec, ens.precision = ens.precision, "float32"
    d_32 = pen(s[:4000], a[:4000])
    ens.precision = prec
    return [{"name": "model_rollout_throughput", "ours": ours_rate, "reference": ref_rate,
             "ratio": ours_rate / ref_rate, "unit": "transitions/s",
             "precision": str(resolve_precision(ens.precision, "cpu")).replace("torch.", ""),
             "penalty_max_abs_diff_vs_float32": float((d_def - d_32).abs().max())},
            {"name": "model_rollout_throughput_float32", "ours": NPG_SAMPLES / t_ours32, "reference": ref_rate,
             "ratio": NPG_SAMPLES / t_ours32 / ref_rate, "unit": "transitions/s", "precision": "float32",
             "note": "batching alone, both sides in float32"}]


def bench_milo_iteration(ens, s, a) -> dict:
    pol = GaussianPolicy(DS, DA, generator=torch.Generator().manual_seed(0))
    val = ValueFunction(DS, hidden=(128, 128), generator=torch.Generator().manual_seed(1))
    cfg = MiloConfig(iterations=3, rollouts_per_iter=NPG_SAMPLES // 100, horizon=100, progress=False,
                     npg=NPGConfig(cg_iters=25), pg=PGConfig(value_epochs=2, value_batch=64))
    m = Milo(ens, {"s": s, "a": a}, {"s": s[:500], "a": a[:500]}, pol, val, cfg)
    m.step()
    t = time.perf_counter()
    n = 2
    for _ in range(n):
        m.step()
    sec = (time.perf_counter() - t) / n
    return {"name": "milo_iteration_seconds", "ours": sec, "reference": None, "ratio": None, "unit": "s",
            "target": "<= 5 s", "samples": NPG_SAMPLES}


def bench_worker_pool(calls: int = 4) -> list:
    """Seconds per ``map_jobs`` call of two small pendulum jobs in two workers, as a chapter's cells
    make them: the kept pool (started once) against a pool started for every call (before the pool
    was kept).  The jobs are cheap, so the difference is the workers' start (spawn, torch's import)."""
    from milo_lite.experiments import pendulum as pe
    from milo_lite.parallel import map_jobs, shutdown_workers

    jobs = [("smoke",), ("smoke",)]

    def run(fresh: bool) -> float:
        shutdown_workers()
        t = time.perf_counter()
        for _ in range(calls):
            if fresh:
                shutdown_workers()
            map_jobs(pe.config_for_preset, jobs, workers=2)
        shutdown_workers()
        return (time.perf_counter() - t) / calls

    fresh, kept = run(True), run(False)
    return [{"name": "worker_pool_call_seconds", "ours": kept, "reference": fresh, "ratio": fresh / kept,
             "unit": "s", "calls": calls}]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--only", choices=["bf16_emulation", "workers"], help="run one group of rows (and the machine rates)")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    t0 = time.time()
    rates = machine_rates()
    if args.only == "bf16_emulation":
        rows = bench_bf16_emulation()
    elif args.only == "workers":
        rows = bench_worker_pool()
    else:
        rows = bench_training(rates)
        rows += bench_accuracy()
        rows += bench_master_weights()
        rows += bench_bf16_emulation()
        ens, s, a = fitted_ensemble()
        rows += bench_rollouts(ens, s, a)
        rows.append(bench_milo_iteration(ens, s, a))
        rows += bench_worker_pool()
    out = {"command": command_line(), "threads": args.threads, "machine_rates": rates, "rows": rows,
           "wall_time_s": time.time() - t0, "versions": versions()}
    write_json_atomic(args.out, out)
    for r in rows:
        print(f"{r['name']:34s} ours {r['ours']:.4g}  reference {r['reference'] if r['reference'] is None else format(r['reference'], '.4g')}"
              f"  ratio {r['ratio'] if r['ratio'] is None else format(r['ratio'], '.3g')} {r['unit']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
