"""Figures: ``style`` (the one plotting style), ``diagrams`` (the pipeline and MDP drawings),
``kernel``, ``data`` and ``repro`` (the KNR/GP, data and MuJoCo results chapters' figures)."""
