"""`dvc-experiment`: the paper's experiments from the command line."""
