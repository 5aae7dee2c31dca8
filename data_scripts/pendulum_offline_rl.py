"""Offline RL on the non-KNR pendulum with and without the penalty, in the exact GP and in the
misspecified KNR (chapter "Offline RL", the continuous case), and one JSON result file.

    python data_scripts/pendulum_offline_rl.py --preset cpu --out results/offline_rl/pendulum_cpu.json

The data, seeds, models and loop are the GP chapter's (``milo_lite.experiments.kernel``), so MILO's and BC's
numbers of the same preset (results/kernel/<preset>.json, section gp) sit beside these.  Each
finished seed is saved to ``OUT.partial.json``; a rerun with the same arguments continues after it.
Progress lines go to ``OUT.log.jsonl``.  The file records the command, preset, seeds, configuration,
CPU, library versions and wall time.
"""
from __future__ import annotations

from milo_lite.experiments import kernel as kernel_exp
from milo_lite.experiments.study import seed_study, seed_study_main


def _note(r: dict) -> str:
    return ", ".join(f"{a} {r[a]['final']:.0f}" for a in kernel_exp.RL_ARMS)


def run(preset: str, out, workers: int | None = None, progress: bool = True) -> tuple:
    """(result, state) of the study over ``preset``'s seeds (:func:`milo_lite.experiments.study.seed_study`)."""
    return seed_study(preset, kernel_exp.config_for_preset(preset), out,
                      kernel_exp.offline_rl_runs, kernel_exp.offline_rl_summary, "offline_rl", _note, workers, progress)


def main(argv=None) -> int:
    return seed_study_main(__doc__, run, argv)


if __name__ == "__main__":
    raise SystemExit(main())
