"""The test beds: ``pendulum`` (the KNR and GP chapters' pendulum and its features) and ``mujoco``
(the five MuJoCo tasks as the paper defines them, their torch reward and termination, rendering)."""
