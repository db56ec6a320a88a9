"""The unit of experience an actor sends and the learner consumes: T steps of B sequences.

Time-major numpy arrays (T = unroll length, B = sequences). ``obs[t]`` is the state an action
``actions[t]`` was taken in; ``obs[T]`` is the state after the last step, used to bootstrap.
Where ``dones[t]`` is True the episode ended after step t (terminated or truncated) and the actor
reset its env, so ``obs[t + 1]`` is the first state of the next episode: the learner never treats
it as the successor of step t (no bootstrapping, and no pixel-control reward, across the end).
The pixel-control intrinsic reward is not stored; the learner computes it from ``obs``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

_DTYPES = {"obs": np.float32, "actions": np.int64, "rewards": np.float32, "behaviour_logp": np.float32,
           "dones": np.bool_, "weight_version": np.int64}


@dataclass
class TrajectoryBatch:
    """B sequences of T steps (see the module docstring for the time convention)."""

    obs: np.ndarray
    """float32 (T + 1, B, 2, Z, X, Y): states s_0 .. s_T."""
    actions: np.ndarray
    """int64 (T, B, U * 3): per UV (polar, azimuth, distance) indices, UV-major (the env's layout)."""
    rewards: np.ndarray
    """float32 (T, B): the raw env reward r_t of eq 9 received after actions[t]; where the episode was
    truncated after step t, plus gamma V(s_final) of its final state (see RolloutWorker.collect)."""
    behaviour_logp: np.ndarray
    """float32 (T, B): log pi_act(a_t | s_t) of the acting policy, summed over UVs and components."""
    dones: np.ndarray
    """bool (T, B): the episode ended after step t (terminated or truncated)."""
    weight_version: np.ndarray
    """int64 (B,): version of the weights that chose each sequence's actions."""

    @property
    def unroll_length(self) -> int:
        return int(self.actions.shape[0])

    @property
    def n_sequences(self) -> int:
        return int(self.actions.shape[1])

    @property
    def n_transitions(self) -> int:
        """T * B."""
        return self.unroll_length * self.n_sequences

    def validate(self, obs_shape: Sequence[int], n_action_components: int,
                 action_dims: Sequence[int] | None = None, *, check_finite: bool = True) -> None:
        """Raise ValueError naming the first field whose dtype or shape is wrong or whose values are
        not finite. ``obs_shape`` is (2, Z, X, Y); ``n_action_components`` is U * 3; with
        ``action_dims`` (n_polar, n_azimuth, n_distance) every action index must be below its dim.
        ``check_finite=False`` skips the NaN/inf pass (1.8 ms on a 32 MB batch) where the wire's
        ``decode`` against a trajectory or batch schema has just made it."""
        for name, dtype in _DTYPES.items():
            value = getattr(self, name)
            if not isinstance(value, np.ndarray):
                raise ValueError(f"TrajectoryBatch.{name} must be a numpy array, got {type(value).__name__}")
            if value.dtype != dtype:
                raise ValueError(f"TrajectoryBatch.{name} must have dtype {np.dtype(dtype)}, "
                                 f"got {value.dtype}")
        T, B = self.actions.shape[:2] if self.actions.ndim >= 2 else (-1, -1)
        expected = {"obs": (T + 1, B, *obs_shape), "actions": (T, B, n_action_components), "rewards": (T, B),
                    "behaviour_logp": (T, B), "dones": (T, B), "weight_version": (B,)}
        for name, shape in expected.items():
            got = tuple(getattr(self, name).shape)
            if got != tuple(shape) or T < 1 or B < 1:
                raise ValueError(f"TrajectoryBatch.{name} has shape {got}, expected {tuple(shape)} "
                                 f"(T={T} steps, B={B} sequences, obs {tuple(obs_shape)})")
        for name in ("obs", "rewards", "behaviour_logp") if check_finite else ():
            if not np.isfinite(getattr(self, name)).all():
                raise ValueError(f"TrajectoryBatch.{name} holds non-finite values")
        if (self.actions < 0).any():
            raise ValueError("TrajectoryBatch.actions holds negative indices")
        if action_dims is not None:
            limits = np.tile(np.asarray(action_dims, dtype=np.int64), n_action_components // len(action_dims))
            if (self.actions >= limits).any():
                raise ValueError(f"TrajectoryBatch.actions holds indices beyond the action dims {tuple(action_dims)}")
        if (self.behaviour_logp > 1e-4).any():
            raise ValueError("TrajectoryBatch.behaviour_logp holds log-probabilities > 0")

    @classmethod
    def concat(cls, batches: Sequence[TrajectoryBatch]) -> TrajectoryBatch:
        """Join batches of equal T along the sequence axis B."""
        if not batches:
            raise ValueError("TrajectoryBatch.concat needs at least one batch")
        lengths = {b.unroll_length for b in batches}
        if len(lengths) != 1:
            raise ValueError(f"TrajectoryBatch.concat needs equal unroll lengths, got {sorted(lengths)}")
        joined = {name: np.concatenate([getattr(b, name) for b in batches], axis=0 if name == "weight_version"
                                       else 1) for name in _DTYPES}
        return cls(**joined)

    def arrays(self) -> dict[str, np.ndarray]:
        """Field name -> array, for a wire codec (the names are those of ``from_arrays``)."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray]) -> TrajectoryBatch:
        """Inverse of :meth:`arrays`; missing or unknown names raise ValueError. Shapes are checked by
        :meth:`validate`, which the receiver should call with its obs shape."""
        expected = set(_DTYPES)
        got = set(arrays)
        if got != expected:
            raise ValueError(f"TrajectoryBatch arrays: missing {sorted(expected - got)}, "
                             f"unknown {sorted(got - expected)}")
        return cls(**{name: np.asarray(arrays[name]) for name in _DTYPES})
