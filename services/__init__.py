"""One package per process a person can start (actor, replay, learner, coordinator, evaluator, tools)."""
