"""The chapters' experiments, each a function of a config and a seed: ``pendulum`` (the practical
chapter's MILO against BC and the ensemble's calibration), ``kernel`` (the KNR and GP chapters,
and offline RL on the pendulum) and ``mujoco`` (one run of a method on a MuJoCo task)."""
