"""`dvc-actor`: steps a batch of DisasterSim envs and pushes trajectory batches to the replay."""
