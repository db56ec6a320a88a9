"""What each message kind may carry: array names, dtypes, shapes, meta fields and size limits.

Declarative only; :func:`disastervc.common.wire.protocol.decode` enforces them. A shape is a tuple
of dimensions, each an ``int`` (that exact size), ``None`` (any size) or a symbol ``"T"`` /
``"T+1"``: a symbol takes the same value in every array of one message, so ``obs`` of shape
``("T+1", "B", ...)`` and ``rewards`` of shape ``("T", "B")`` must agree on T and B.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from enum import StrEnum
from types import MappingProxyType

import numpy as np


class Kind(StrEnum):
    """Message kinds; the value is what goes on the wire."""

    TRAJECTORY = "trajectory"
    """actor -> replay: one TrajectoryBatch (see :func:`trajectory_schema`)."""
    WEIGHTS = "weights"
    """learner -> actors (PUB): model state tensors, meta ``version``."""
    BATCH_REQUEST = "batch_request"
    """learner -> replay: meta ``batch_size`` (the learner's batch in transitions; the replay does not read
    it, it serves the batches it stores as they are) and optional ``held``, the ``batch_id`` s of this
    replay's batches that the learner keeps (at most MAX_HELD_BATCHES ints)."""
    BATCH = "batch"
    """replay -> learner: trajectories concatenated along B, optional ``uses`` per sequence, and
    (meta ``batch_id``) the replay's number for the batch."""
    BATCH_REPEAT = "batch_repeat"
    """replay -> learner: serve again the batch ``batch_id`` that the learner said it holds; ``uses`` only."""


KINDS: tuple[str, ...] = tuple(kind.value for kind in Kind)

ALLOWED_DTYPES: frozenset[str] = frozenset(
    np.dtype(name).newbyteorder("<").str if np.dtype(name).itemsize > 1 else np.dtype(name).str
    for name in ("bool", "int8", "uint8", "int16", "uint16", "int32", "uint32", "int64", "uint64",
                 "float16", "float32", "float64")
)
"""Canonical little-endian dtype strings (``"<f4"``, ``"|b1"``) that may appear on the wire."""

_SYMBOL = re.compile(r"^([A-Za-z_]\w*)(?:\+(\d+))?$")

Dim = int | str | None


def canonical_dtype(name: str) -> str:
    """``"float32"`` -> ``"<f4"``: the spelling the header uses."""
    dtype = np.dtype(name)
    return dtype.newbyteorder("<").str if dtype.itemsize > 1 else dtype.str


def parse_symbol(dim: str) -> tuple[str, int]:
    """``"T+1"`` -> ``("T", 1)``; ``"B"`` -> ``("B", 0)``."""
    match = _SYMBOL.match(dim)
    if match is None:
        raise ValueError(f"shape symbol {dim!r} is not NAME or NAME+INT")
    return match.group(1), int(match.group(2) or 0)


@dataclass(frozen=True)
class DecodeLimits:
    """Caps that bound the memory and time one hostile message can cost a receiver."""

    max_message_bytes: int = 256 * 2**20
    """Sum of all frame lengths. A 10-sequence city-earthquake trajectory is about 32 MB."""
    max_header_bytes: int = 2**20
    """Length of frame 0 (also caps any one msgpack string or bin inside it)."""
    max_container_len: int = 4096
    """Longest msgpack array or map in the header (msgpack's max_array_len / max_map_len)."""
    max_arrays: int = 512
    """Array frames per message (a model's state dict has a few dozen tensors)."""

    def __post_init__(self) -> None:
        for name in ("max_message_bytes", "max_header_bytes", "max_container_len", "max_arrays"):
            if getattr(self, name) < 1:
                raise ValueError(f"DecodeLimits.{name} must be at least 1, got {getattr(self, name)}")


@dataclass(frozen=True)
class ArraySpec:
    """One allowed array: dtypes (any spelling numpy accepts), shape (None = any), checks."""

    dtypes: tuple[str, ...]
    shape: tuple[Dim, ...] | None = None
    required: bool = True
    finite: bool = True
    """Reject NaN and +-inf (floats only)."""

    def __post_init__(self) -> None:
        canonical = tuple(canonical_dtype(name) for name in self.dtypes)
        unknown = [name for name in canonical if name not in ALLOWED_DTYPES]
        if not canonical or unknown:
            raise ValueError(f"ArraySpec dtypes must be a non-empty subset of {sorted(ALLOWED_DTYPES)}")
        object.__setattr__(self, "dtypes", canonical)
        for dim in self.shape or ():
            if isinstance(dim, str):
                parse_symbol(dim)
            elif dim is not None and (isinstance(dim, bool) or not isinstance(dim, int) or dim < 0):
                raise ValueError(f"ArraySpec shape entries must be int >= 0, a symbol or None, got {dim!r}")


@dataclass(frozen=True)
class MessageSchema:
    """What a receiver accepts for one kind.

    ``other_arrays`` is the spec for names not in ``arrays`` (None: such names are rejected as
    ``unexpected_array``). ``meta_fields`` maps a required meta key to its allowed Python types
    (bool is never accepted as int).
    """

    kind: str
    arrays: Mapping[str, ArraySpec] = field(default_factory=dict)
    other_arrays: ArraySpec | None = None
    meta_fields: Mapping[str, tuple[type, ...]] = field(default_factory=dict)
    limits: DecodeLimits = field(default_factory=DecodeLimits)

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"MessageSchema.kind must be one of {KINDS}, got {self.kind!r}")
        object.__setattr__(self, "kind", str(self.kind))
        object.__setattr__(self, "arrays", MappingProxyType(dict(self.arrays)))
        object.__setattr__(self, "meta_fields", MappingProxyType(dict(self.meta_fields)))


def _trajectory_arrays(obs_shape: tuple[int, int, int, int] | None,
                       n_action_components: int | None) -> dict[str, ArraySpec]:
    obs_tail: tuple[Dim, ...] = tuple(obs_shape) if obs_shape is not None else ("C", "Z", "X", "Y")
    return {
        "obs": ArraySpec(("float32",), ("T+1", "B", *obs_tail)),
        "actions": ArraySpec(("int64",), ("T", "B", n_action_components if n_action_components is not None else "A")),
        "rewards": ArraySpec(("float32",), ("T", "B")),
        "behaviour_logp": ArraySpec(("float32",), ("T", "B")),
        "dones": ArraySpec(("bool",), ("T", "B")),
        "weight_version": ArraySpec(("int64",), ("B",)),
    }


def trajectory_schema(obs_shape: tuple[int, int, int, int] | None = None, n_action_components: int | None = None,
                      limits: DecodeLimits | None = None) -> MessageSchema:
    """An actor's TrajectoryBatch: T steps of B sequences (T+1 observations, to bootstrap).

    obs float32 (T+1, B, 2, Z, X, Y); actions int64 (T, B, A); rewards, behaviour_logp float32
    (T, B); dones bool (T, B); weight_version int64 (B,). ``obs_shape`` = (2, Z, X, Y) and
    ``n_action_components`` = A (3 per UV) pin those dimensions. Meta: ``actor_id`` int and
    ``episodes``, a list with one map of metrics (zeta, sigma, kappa, xi, ...) per finished episode.
    """
    return MessageSchema(kind=Kind.TRAJECTORY, arrays=_trajectory_arrays(obs_shape, n_action_components),
                         meta_fields={"actor_id": (int,), "episodes": (list,)},
                         limits=limits or DecodeLimits())


def batch_schema(obs_shape: tuple[int, int, int, int] | None = None, n_action_components: int | None = None,
                 limits: DecodeLimits | None = None) -> MessageSchema:
    """Replay -> learner: the trajectory arrays plus optional ``uses`` int64 (B,), times replayed."""
    arrays = _trajectory_arrays(obs_shape, n_action_components)
    arrays["uses"] = ArraySpec(("int64",), ("B",), required=False)
    return MessageSchema(kind=Kind.BATCH, arrays=arrays, limits=limits or DecodeLimits())


def batch_repeat_schema() -> MessageSchema:
    """Replay -> learner: another use of a batch the learner holds; ``uses`` int64 (B,) and meta
    ``batch_id`` int, nothing else (a few hundred bytes where the batch itself is megabytes)."""
    return MessageSchema(kind=Kind.BATCH_REPEAT, arrays={"uses": ArraySpec(("int64",), ("B",))},
                         meta_fields={"batch_id": (int,)},
                         limits=DecodeLimits(max_message_bytes=2**16, max_header_bytes=2**16, max_arrays=1))


def weights_schema(limits: DecodeLimits | None = None) -> MessageSchema:
    """Learner -> actors: any tensor names, float32, finite; meta ``version`` int."""
    return MessageSchema(kind=Kind.WEIGHTS, other_arrays=ArraySpec(("float32",)),
                         meta_fields={"version": (int,)}, limits=limits or DecodeLimits())


MAX_HELD_BATCHES = 256
"""Most batch ids a batch_request may list as ``held``."""


def batch_request_schema() -> MessageSchema:
    return MessageSchema(kind=Kind.BATCH_REQUEST, meta_fields={"batch_size": (int,)},
                         limits=DecodeLimits(max_message_bytes=2**16, max_header_bytes=2**16, max_arrays=1))


def default_schemas(obs_shape: tuple[int, int, int, int] | None = None,
                    n_action_components: int | None = None) -> dict[str, MessageSchema]:
    """kind -> schema for every kind, for a socket that may carry several."""
    schemas = [trajectory_schema(obs_shape, n_action_components), batch_schema(obs_shape, n_action_components),
               batch_repeat_schema(), weights_schema(), batch_request_schema()]
    return {schema.kind: schema for schema in schemas}
