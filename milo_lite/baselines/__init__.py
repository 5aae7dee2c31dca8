"""Imitation baselines beyond behaviour cloning: ``valuedice`` (offline ValueDICE)."""
