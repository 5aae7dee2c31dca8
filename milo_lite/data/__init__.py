"""Datasets and the policies that make them: ``datasets`` (checked npz + JSON files), ``pendulum``
(the pendulum's committed policies and regenerated datasets), ``policies`` (MuJoCo SAC actors as
npz) and ``mujoco`` (collection, validated storage, coverage MMD, Minari export and import)."""
