"""The evaluator process: ``dvc-eval`` (see :mod:`disastervc.services.evaluator.cli`)."""
