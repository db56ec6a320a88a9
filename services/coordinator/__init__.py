"""`dvc-cluster`: launches, supervises and stops the replay, learner and actors of a run."""
