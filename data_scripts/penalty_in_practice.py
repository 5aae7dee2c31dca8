"""The penalty in practice (chapter "Neural MILO", section of that name): MILO's penalty against
its cost in the KNR and GP chapters' runs, and the GP's penalty ablation (MILO-GP with and
without b), one JSON result file.

    python data_scripts/penalty_in_practice.py --preset cpu --out results/penalty/cpu.json

The data, seeds, models and loops are the kernel chapters' (``milo_lite.experiments.kernel``): the
KNR arm and the GP arm with b are the runs of their comparisons (results/kernel/<preset>.json), here
with the loop's penalty and cost kept. Each finished seed is saved to ``OUT.partial.json``; a rerun
with the same arguments continues after it. Progress lines go to ``OUT.log.jsonl``. The file records
the command, preset, seeds, configuration, CPU, library versions and wall time.
"""
from __future__ import annotations

from milo_lite.experiments import kernel as kernel_exp
from milo_lite.experiments.study import seed_study, seed_study_main


def _note(r: dict) -> str:
    return ", ".join(f"{a} {r[a]['final']:.0f} (share {r[a]['share']:.3f})" for a in kernel_exp.PENALTY_ARMS)


def run(preset: str, out, workers: int | None = None, progress: bool = True) -> tuple:
    """(result, state) of the study over ``preset``'s seeds (:func:`milo_lite.experiments.study.seed_study`)."""
    return seed_study(preset, kernel_exp.config_for_preset(preset), out,
                      kernel_exp.penalty_runs, kernel_exp.penalty_summary, "penalty", _note, workers, progress)


def main(argv=None) -> int:
    return seed_study_main(__doc__, run, argv)


if __name__ == "__main__":
    raise SystemExit(main())
