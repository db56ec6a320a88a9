"""`dvc-replay`: the repetitive experience replay (RER) service between actors and the learner."""
