"""Run every tabular experiment of chapters 2 and 3 and write one JSON result file.

    python data_scripts/tabular_experiments.py --preset smoke --out results/tabular/smoke.json

The file records the exact command, preset, seeds, configuration, library
versions and wall time.  Suboptimality is V^pi - V^{pi_e} in the true MDP.
"""
from __future__ import annotations

import argparse
import time


from milo_lite import seed_everything
from milo_lite.presets import PRESETS, get_preset
from milo_lite.tabular import experiments as tabular_exp
from milo_lite.utils import command_line, versions
from milo_lite.io import write_json_atomic


def run(preset: str, progress: bool = True) -> dict:
    cfg = tabular_exp.config_for_preset(preset)
    seed_everything(0)  # library calls take explicit per-seed generators; this pins anything global
    t0 = time.time()
    steps = [("horizon_scaling", tabular_exp.horizon_scaling), ("partial_coverage", tabular_exp.partial_coverage),
             ("coverage_sweep", tabular_exp.coverage_sweep), ("n_o_sweep", tabular_exp.n_o_sweep),
             ("solver_agreement", tabular_exp.solver_agreement), ("calibration", tabular_exp.calibration)]
    out = {"preset": preset, "command": command_line(), "seeds": cfg.seeds}
    try:
        from tqdm.auto import tqdm
        bar = tqdm(steps, desc="tabular experiments", disable=not progress)
    except ImportError:  # pragma: no cover
        bar = steps
    for name, fn in bar:
        out[name] = fn(cfg)
    out["wall_time_s"] = time.time() - t0
    out["config"] = tabular_exp.config_dict(cfg)
    out["versions"] = versions()
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", choices=PRESETS, default=None,
                    help="budget (default: $MILO_PRESET or smoke)")
    ap.add_argument("--out", required=True, help="path of the JSON file to write")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = ap.parse_args(argv)
    res = run(get_preset(args.preset), progress=not args.no_progress)
    write_json_atomic(args.out, res)
    print(f"wrote {args.out} in {res['wall_time_s']:.1f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
