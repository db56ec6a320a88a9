"""`dvc-learner`: takes batches from the replay, updates, publishes versioned weights, checkpoints."""
