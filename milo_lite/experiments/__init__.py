"""The chapters' experiments, each a function of a config and a seed: ``pendulum`` (the practical
chapter's MILO against BC, the ensemble's calibration, the penalty study's ensemble row), ``kernel`` (the KNR and GP chapters,
and offline RL on the pendulum), ``mujoco`` (one run of a method on a MuJoCo task), and ``study``
(a study over a preset's seeds, as the data scripts run it)."""
