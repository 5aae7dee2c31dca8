"""The penalty in practice, the pendulum ensemble's row (chapter "Neural MILO", section of that
name): the practical chapter's MILO runs with their penalty and MMD kept, one JSON result file.

    python data_scripts/penalty_ensemble.py --preset cpu --out results/penalty/ensemble_cpu.json

The data, seeds, ensemble and loop are the practical chapter's (``milo_lite.experiments.pendulum``):
each seed is that chapter's MILO run with the penalty, one job on one core (``--workers`` changes
nothing here: the seeds run in turn, so that each is saved as it ends). Each finished seed is saved to
``OUT.partial.json``; a rerun with the same arguments continues after it. Progress lines go to
``OUT.log.jsonl``. The file records the command, preset, seeds, configuration, CPU, library
versions and wall time.
"""
from __future__ import annotations

from milo_lite.experiments import pendulum as pendulum_exp
from milo_lite.experiments.study import seed_study, seed_study_main


def _note(r: dict) -> str:
    e = r["ensemble"]
    return f"ensemble {e['final']:.0f} (share {e['share']:.3f})"


def run(preset: str, out, workers: int | None = None, progress: bool = True) -> tuple:
    """(result, state) of the study over ``preset``'s seeds (:func:`milo_lite.experiments.study.seed_study`)."""
    return seed_study(preset, pendulum_exp.config_for_preset(preset), out,
                      pendulum_exp.penalty_runs, pendulum_exp.penalty_summary, "penalty", _note, workers, progress)


def main(argv=None) -> int:
    return seed_study_main(__doc__, run, argv)


if __name__ == "__main__":
    raise SystemExit(main())
