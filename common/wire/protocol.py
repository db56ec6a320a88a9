"""The DisasterVC wire protocol: how one message is laid out on a ZeroMQ multipart message.

Frame layout (every frame is one ZeroMQ message part)::

    frame 0        msgpack header (a map, exactly these keys):
                     "v"      int   PROTOCOL_VERSION; a receiver rejects any other value
                     "kind"   str   one of KINDS ("trajectory", "weights", "batch_request", ...)
                     "seq"    int   >= 0, per sender, strictly increasing (see SequenceGuard)
                     "sender" str   who sent it; unique per process incarnation (see sender_id)
                     "meta"   map   small kind-specific values (str keys, msgpack scalars, lists, maps)
                     "arrays" list  one map per array frame, in frame order:
                                    {"name": str, "dtype": str, "shape": [int, ...], "nbytes": int}
                     "sig"    str   only on signed messages: "hmac-sha256" (names the scheme, holds
                                    nothing secret)
    frame 1..n     the raw bytes of each array, C-contiguous, little-endian, in header order
    frame n+1      only on signed messages: HMAC-SHA256 over frames 0..n (each frame prefixed with its
                   8-byte length, so moving bytes across a frame boundary changes the digest)

There is no pickle anywhere: the header is msgpack unpacked with ``raw=False, strict_map_key=True``,
extension types refused, and container lengths capped, and arrays are rebuilt with
``np.frombuffer`` from a dtype on an allow-list. :func:`decode` validates everything against a
:class:`MessageSchema` and raises :class:`ProtocolError` (never anything else) with a short
``reason`` label meant for a Prometheus ``reason`` label: see REASONS.

:func:`encode` does not copy array data: its frames are memoryviews of the caller's arrays, so a
caller that sends with ``copy=False`` must not write to those arrays until ZeroMQ has sent them
(allocate fresh arrays per batch). Decoded arrays are read-only views over the received frames.
The per-kind schemas live in :mod:`disastervc.common.wire.schemas`.
"""

from __future__ import annotations

import hashlib
import hmac
import math
import os
import uuid
from collections import OrderedDict
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import msgpack
import numpy as np

from disastervc.common.wire.schemas import (
    ALLOWED_DTYPES,
    KINDS,
    ArraySpec,
    DecodeLimits,
    MessageSchema,
    parse_symbol,
)

PROTOCOL_VERSION = 1
SIGNATURE_SCHEME = "hmac-sha256"
_HEADER_KEYS = frozenset({"v", "kind", "seq", "sender", "meta", "arrays"})
_ARRAY_KEYS = frozenset({"name", "dtype", "shape", "nbytes"})
_MAX_NDIM = 16
_MAX_DIM = 2**40
"""Longest axis a descriptor may give (numpy refuses 2^63 and up, even with another axis of 0)."""
_DEFAULT_LIMITS = DecodeLimits()

REASONS = (
    "truncated", "extra_frames", "frame", "too_large", "signature", "header", "version", "kind",
    "dtype", "shape", "nbytes", "nonfinite", "unexpected_array", "missing_array", "meta", "duplicate",
)
"""Every ``ProtocolError.reason`` decode and SequenceGuard can produce (a bounded label set)."""
SERVICE_REASONS = ("range", "flood")
"""Reasons of the services' own checks: "range", a value outside what an honest sender can produce
(:mod:`.bounds`); "flood", more requests outstanding than the replay allows one connection."""


class ProtocolError(ValueError):
    """A message that must be dropped. ``reason`` is one of REASONS or SERVICE_REASONS; ``detail`` is for the log."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


@dataclass
class Message:
    """One decoded message. ``arrays`` are read-only views over the received frames."""

    kind: str
    seq: int
    sender: str
    meta: dict[str, Any]
    arrays: dict[str, np.ndarray] = field(default_factory=dict)


class Signer:
    """HMAC-SHA256 over all frames with a shared key (a jupyter_client Session-style signature)."""

    def __init__(self, key: bytes) -> None:
        if not isinstance(key, bytes) or len(key) < 16:
            raise ValueError("the signing key must be at least 16 bytes (use secrets.token_bytes(32))")
        self._key = key

    def sign(self, frames: Sequence[Any]) -> bytes:
        digest = hmac.new(self._key, digestmod=hashlib.sha256)
        for frame in frames:
            view = memoryview(frame)
            digest.update(view.nbytes.to_bytes(8, "little"))
            digest.update(view)
        return digest.digest()

    def verify(self, frames: Sequence[Any], signature: bytes | memoryview) -> bool:
        return hmac.compare_digest(self.sign(frames), bytes(signature))


def sender_id(role: str) -> str:
    """A sender name unique to this process incarnation, so a restarted process may start at seq 0."""
    return f"{role}/{os.getpid()}/{uuid.uuid4().hex[:8]}"


def encode(kind: str, arrays: Mapping[str, np.ndarray], meta: Mapping[str, Any], seq: int, sender: str,
           *, signer: Signer | None = None) -> list[bytes | memoryview]:
    """Frames for one message; array frames alias the caller's arrays (see the module docstring)."""
    if kind not in KINDS:
        raise ProtocolError("kind", f"unknown message kind {kind!r}; known: {', '.join(KINDS)}")
    if isinstance(seq, bool) or not isinstance(seq, int) or seq < 0:
        raise ProtocolError("header", f"seq must be a non-negative int, got {seq!r}")
    descriptors: list[dict[str, Any]] = []
    frames: list[bytes | memoryview] = []
    for name, array in arrays.items():
        array = np.asarray(array)
        dtype = array.dtype.newbyteorder("<") if array.dtype.byteorder == ">" else array.dtype
        if dtype.str not in ALLOWED_DTYPES:
            raise ProtocolError("dtype", f"array {name!r} has dtype {array.dtype}, not on the allow-list")
        # np.ascontiguousarray would turn a 0-d array into shape (1,)
        contiguous = array if array.flags.c_contiguous and array.dtype == dtype else np.array(
            array, dtype=dtype, order="C")
        descriptors.append({"name": name, "dtype": dtype.str, "shape": list(contiguous.shape),
                            "nbytes": int(contiguous.nbytes)})
        frames.append(contiguous.reshape(-1).view(np.uint8).data)
    header: dict[str, Any] = {"v": PROTOCOL_VERSION, "kind": kind, "seq": seq, "sender": sender,
                              "meta": dict(meta), "arrays": descriptors}
    if signer is not None:
        header["sig"] = SIGNATURE_SCHEME
    packed = msgpack.packb(header, use_bin_type=True, default=_plain_meta_value)
    all_frames: list[bytes | memoryview] = [packed, *frames]
    if signer is not None:
        all_frames.append(signer.sign(all_frames))
    return all_frames


def _plain_meta_value(value: Any) -> Any:
    """msgpack's fallback: numpy scalars (episode metrics often are) become Python numbers."""
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"meta value of type {type(value).__name__} cannot go on the wire; "
                    "use numbers, strings, bytes, lists and str-keyed maps, or send it as an array")


def decode(frames: Sequence[Any], expect: MessageSchema | Mapping[str, MessageSchema] | None = None,
           *, signer: Signer | None = None, limits: DecodeLimits | None = None) -> Message:
    """Validate and decode one message; raises ProtocolError and nothing else.

    ``expect`` is one schema, a kind -> schema map (a socket that carries several kinds), or None
    (any known kind, any allowed dtype, finite floats). ``limits`` defaults to the schema's.
    ``frames`` may hold bytes, memoryviews or zmq.Frame objects (``recv_multipart(copy=False)``).
    """
    views = _frame_views(frames)
    given_limits = limits
    first_schema = expect if isinstance(expect, MessageSchema) else None
    limits = limits or (expect.limits if isinstance(expect, MessageSchema) else _widest_limits(expect))
    total_bytes = sum(view.nbytes for view in views)
    _check_size(total_bytes, limits)
    if signer is not None:
        if len(views) < 2 or not signer.verify(views[:-1], views[-1]):
            raise ProtocolError("signature", "missing or invalid HMAC-SHA256 signature")
        views = views[:-1]
    header = _unpack_header(views[0], limits)
    signed = _check_header(header, signer is not None)
    if signed and signer is None:
        views = views[:-1]  # we were given no key: accept the message, ignore its signature frame
    schema = _schema_for(header["kind"], expect)
    if schema is not None and given_limits is None and schema is not first_schema:
        limits = schema.limits  # a socket of several kinds: each kind within its own limits
        _check_size(total_bytes, limits)
    descriptors = header["arrays"]
    if len(views) - 1 < len(descriptors):
        raise ProtocolError("truncated", f"header lists {len(descriptors)} arrays, got {len(views) - 1}")
    if len(views) - 1 > len(descriptors):
        raise ProtocolError("extra_frames", f"header lists {len(descriptors)} arrays, got {len(views) - 1}")
    if len(descriptors) > limits.max_arrays:
        raise ProtocolError("too_large", f"{len(descriptors)} arrays > limit {limits.max_arrays}")
    decoded = [_array_from(desc, view) for desc, view in zip(descriptors, views[1:], strict=True)]
    arrays = {desc["name"]: array for desc, array in zip(descriptors, decoded, strict=True)}
    if len(arrays) != len(descriptors):
        raise ProtocolError("header", "two arrays share a name")
    if schema is not None:
        _check_against_schema(schema, arrays, header["meta"])
    else:
        for name, array in arrays.items():
            _check_finite(name, array)
    return Message(kind=header["kind"], seq=header["seq"], sender=header["sender"], meta=header["meta"],
                   arrays=arrays)


def _widest_limits(expect: Mapping[str, MessageSchema] | None) -> DecodeLimits:
    """Before the kind is known: what the most generous of ``expect``'s schemas allows (the default's
    without schemas); the kind's own limits apply once the header names it."""
    if not expect:
        return _DEFAULT_LIMITS
    fields = ("max_message_bytes", "max_header_bytes", "max_container_len", "max_arrays")
    return DecodeLimits(**{name: max(getattr(schema.limits, name) for schema in expect.values()) for name in fields})


def _check_size(total_bytes: int, limits: DecodeLimits) -> None:
    if total_bytes > limits.max_message_bytes:
        raise ProtocolError("too_large", f"{total_bytes} bytes > limit {limits.max_message_bytes}")


def _frame_views(frames: Sequence[Any]) -> list[memoryview]:
    if isinstance(frames, (bytes, bytearray, memoryview, str)) or not isinstance(frames, Sequence):
        raise ProtocolError("frame", "expected a list of frames")
    if len(frames) == 0:
        raise ProtocolError("truncated", "no frames")
    views = []
    for frame in frames:
        buffer = getattr(frame, "buffer", frame)  # zmq.Frame exposes its bytes as .buffer
        try:
            view = memoryview(buffer)
            views.append(view if view.ndim == 1 and view.format == "B" else view.cast("B"))
        except TypeError as exc:  # not a buffer, or a non-contiguous one
            raise ProtocolError("frame", f"frame of type {type(frame).__name__} is not bytes") from exc
    return views


def _unpack_header(view: memoryview, limits: DecodeLimits) -> dict[str, Any]:
    if view.nbytes > limits.max_header_bytes:
        raise ProtocolError("too_large", f"header of {view.nbytes} bytes > limit {limits.max_header_bytes}")
    n = limits.max_container_len
    try:
        header = msgpack.unpackb(view, raw=False, strict_map_key=True, max_str_len=limits.max_header_bytes,
                                 max_bin_len=limits.max_header_bytes, max_array_len=n, max_map_len=n,
                                 max_ext_len=0)
    except ValueError as exc:  # msgpack's FormatError, StackError, ExtraData and limits are ValueErrors
        raise ProtocolError("header", f"bad msgpack header: {exc or type(exc).__name__}") from exc
    if not isinstance(header, dict):
        raise ProtocolError("header", f"header is a {type(header).__name__}, not a map")
    return header


def _check_header(header: dict[str, Any], have_signer: bool) -> bool:
    """Checks field presence and types; returns whether the message says it is signed."""
    keys = set(header)
    if "v" in header and (isinstance(header["v"], bool) or header["v"] != PROTOCOL_VERSION):
        raise ProtocolError("version", f"protocol version {header['v']!r}, we speak {PROTOCOL_VERSION}")
    signed = header.get("sig") == SIGNATURE_SCHEME
    if keys - {"sig"} != _HEADER_KEYS or ("sig" in header and not signed):
        raise ProtocolError("header", f"header keys {sorted(keys)}, expected {sorted(_HEADER_KEYS)}")
    if have_signer and not signed:
        raise ProtocolError("signature", "unsigned message on a signed channel")
    if not isinstance(header["kind"], str) or header["kind"] not in KINDS:
        raise ProtocolError("kind", f"unknown message kind {header['kind']!r}")
    seq = header["seq"]
    if isinstance(seq, bool) or not isinstance(seq, int) or seq < 0:
        raise ProtocolError("header", f"seq must be a non-negative int, got {seq!r}")
    if not isinstance(header["sender"], str):
        raise ProtocolError("header", "sender must be a string")
    if not isinstance(header["meta"], dict):
        raise ProtocolError("header", "meta must be a map")
    if not isinstance(header["arrays"], list):
        raise ProtocolError("header", "arrays must be a list")
    return signed


def _schema_for(kind: str, expect: MessageSchema | Mapping[str, MessageSchema] | None
                ) -> MessageSchema | None:
    if expect is None:
        return None
    if isinstance(expect, MessageSchema):
        if kind != expect.kind:
            raise ProtocolError("kind", f"expected a {expect.kind!r} message, got {kind!r}")
        return expect
    if kind not in expect:
        raise ProtocolError("kind", f"a {kind!r} message is not accepted here; accepted: {sorted(expect)}")
    return expect[kind]


def _array_from(desc: Any, view: memoryview) -> np.ndarray:
    if not isinstance(desc, dict) or set(desc) != _ARRAY_KEYS or not isinstance(desc["name"], str):
        raise ProtocolError("header", f"bad array descriptor {desc!r:.200}")
    name, dtype_str, shape = desc["name"], desc["dtype"], desc["shape"]
    if not isinstance(dtype_str, str) or dtype_str not in ALLOWED_DTYPES:
        raise ProtocolError("dtype", f"array {name!r} has dtype {dtype_str!r:.40}, not on the allow-list")
    if (not isinstance(shape, list) or len(shape) > _MAX_NDIM
            or not all(isinstance(d, int) and not isinstance(d, bool) and 0 <= d <= _MAX_DIM for d in shape)):
        raise ProtocolError("shape", f"array {name!r} has an invalid shape {shape!r:.200}")
    dtype = np.dtype(dtype_str)
    expected_nbytes = math.prod(shape) * dtype.itemsize
    if desc["nbytes"] != expected_nbytes or view.nbytes != expected_nbytes:
        raise ProtocolError("nbytes", f"array {name!r}: shape {shape} x {dtype_str} is {expected_nbytes} "
                                      f"bytes, header says {desc['nbytes']!r:.40}, frame has {view.nbytes}")
    array = np.frombuffer(view, dtype=dtype).reshape(shape)
    array.flags.writeable = False  # it may alias the sender's array (inproc) or zmq's frame
    if dtype.kind == "b" and array.size and array.view(np.uint8).max() > 1:
        raise ProtocolError("dtype", f"bool array {name!r} holds bytes other than 0 and 1")
    return array


def _check_finite(name: str, array: np.ndarray) -> None:
    if array.dtype.kind == "f" and array.size and not _all_finite(array):
        raise ProtocolError("nonfinite", f"array {name!r} holds NaN or infinite values")


_BLAS_FLOATS = (np.dtype(np.float32), np.dtype(np.float64))


def _all_finite(array: np.ndarray) -> bool:
    """Whether no element is NaN or +-inf, in one allocation-free pass in the common case.

    The sum of squares (one BLAS dot, half the time of min and max, 1.6x faster than
    ``isfinite().all()`` on a 32 MB batch) is finite whenever every element is: NaN propagates,
    +-inf squares to +inf, and squares cannot cancel. It can also overflow on large finite values, so
    a non-finite sum is only a verdict after the exact check of min and max (NaN propagates there too),
    which is also the only check of other float widths (no BLAS dot for float16).
    """
    flat = array.reshape(-1)
    if flat.dtype in _BLAS_FLOATS:
        with np.errstate(over="ignore", invalid="ignore"):
            if np.isfinite(np.dot(flat, flat)):
                return True
    return bool(np.isfinite(flat.min()) and np.isfinite(flat.max()))


def _check_against_schema(schema: MessageSchema, arrays: dict[str, np.ndarray], meta: dict[str, Any]) -> None:
    bound: dict[str, int] = {}  # shape symbol -> size, shared by all arrays of this message
    for name, array in arrays.items():
        spec = schema.arrays.get(name, schema.other_arrays)
        if spec is None:
            raise ProtocolError("unexpected_array", f"{schema.kind} carries no array {name!r:.80}; "
                                                    f"allowed: {sorted(schema.arrays)}")
        if array.dtype.str not in spec.dtypes:
            raise ProtocolError("dtype", f"array {name!r} is {array.dtype.str}, allowed: {spec.dtypes}")
        if spec.shape is not None:
            _check_shape(name, array.shape, spec.shape, bound)
        if spec.finite:
            _check_finite(name, array)
    missing = [name for name, spec in schema.arrays.items() if spec.required and name not in arrays]
    if missing:
        raise ProtocolError("missing_array", f"{schema.kind} lacks arrays {missing}")
    for key, types in schema.meta_fields.items():
        value = meta.get(key)
        if not isinstance(value, types) or (isinstance(value, bool) and bool not in types):
            raise ProtocolError("meta", f"{schema.kind} meta {key!r} must be {[t.__name__ for t in types]}, "
                                        f"got {type(value).__name__}")


def _check_shape(name: str, shape: tuple[int, ...], spec: tuple[int | str | None, ...],
                 bound: dict[str, int]) -> None:
    if len(shape) != len(spec):
        raise ProtocolError("shape", f"array {name!r} has {len(shape)} dims {shape}, expected {len(spec)}")
    for axis, (size, want) in enumerate(zip(shape, spec, strict=True)):
        if isinstance(want, int) and size != want:
            raise ProtocolError("shape", f"array {name!r} axis {axis} is {size}, expected {want}")
        if isinstance(want, str):
            symbol, offset = parse_symbol(want)
            value = bound.setdefault(symbol, size - offset)
            if value < 0 or value + offset != size:
                raise ProtocolError("shape", f"array {name!r} axis {axis} is {size}, but {want} = "
                                             f"{value + offset} from the other arrays")


class SequenceGuard:
    """Rejects duplicated or replayed messages: per sender, ``seq`` must strictly increase.

    Gaps are fine (a sender may skip a send under back-pressure). Remembers at most ``max_senders``
    senders, forgetting the least recently seen, so a stream of forged sender names cannot grow it.
    """

    def __init__(self, max_senders: int = 4096) -> None:
        if max_senders < 1:
            raise ValueError(f"max_senders must be at least 1, got {max_senders}")
        self._max_senders = max_senders
        self._last_seq: OrderedDict[str, int] = OrderedDict()

    def check(self, sender: str, seq: int) -> None:
        """Raises ProtocolError("duplicate") if ``seq`` is not above the last seen from ``sender``."""
        last = self._last_seq.get(sender)
        if last is not None and seq <= last:
            raise ProtocolError("duplicate", f"sender {sender!r:.80} sent seq {seq} after {last}")
        self._last_seq[sender] = seq
        self._last_seq.move_to_end(sender)
        if len(self._last_seq) > self._max_senders:
            self._last_seq.popitem(last=False)

    def accept(self, message: Message) -> Message:
        self.check(message.sender, message.seq)
        return message


__all__ = [
    "PROTOCOL_VERSION", "REASONS", "SERVICE_REASONS", "SIGNATURE_SCHEME", "ArraySpec", "DecodeLimits", "Message",
    "MessageSchema", "ProtocolError", "SequenceGuard", "Signer", "decode", "encode", "sender_id",
]
