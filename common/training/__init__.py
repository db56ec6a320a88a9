"""Training loops and what they share with the services: rollouts, checkpoints, episode statistics,
TensorBoard scalars and progress. No sockets here: the distributed services wrap these pieces."""
