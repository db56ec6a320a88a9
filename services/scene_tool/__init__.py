"""``dvc-scene``: generate, draw and check DisasterSim scene files (see :mod:`.cli`)."""
