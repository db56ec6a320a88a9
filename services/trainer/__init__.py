"""`dvc-train`: actors and learner in one process, on the same code paths as the services."""
