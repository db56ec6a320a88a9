"""The wire protocol: round trips, every rejection reason, and fuzzing (decode only raises ProtocolError)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from disastervc.common.wire.protocol import (
    PROTOCOL_VERSION,
    REASONS,
    DecodeLimits,
    ProtocolError,
    SequenceGuard,
    Signer,
    decode,
    encode,
    sender_id,
)
from disastervc.common.wire.schemas import (
    ArraySpec,
    MessageSchema,
    batch_repeat_schema,
    batch_schema,
    default_schemas,
    trajectory_schema,
    weights_schema,
)

KEY = b"0123456789abcdef-shared-key"
OBS_SHAPE = (2, 5, 15, 15)


def trajectory_arrays(T: int = 4, B: int = 3, n_action_components: int = 6) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(0)
    return {
        "obs": rng.random((T + 1, B, *OBS_SHAPE), dtype=np.float32),
        "actions": rng.integers(0, 5, size=(T, B, n_action_components), dtype=np.int64),
        "rewards": rng.standard_normal((T, B)).astype(np.float32),
        "behaviour_logp": -rng.random((T, B), dtype=np.float32),
        "dones": rng.random((T, B)) < 0.2,
        "weight_version": np.arange(B, dtype=np.int64),
    }


TRAJ_META = {"actor_id": 3, "episodes": [{"zeta": 0.5, "sigma": 0.8, "kappa": 0.3, "xi": 1.2}]}
SCHEMA = trajectory_schema(OBS_SHAPE, 6)


def reheader(frames: list[Any], mutate: Callable[[dict[str, Any]], Any]) -> list[Any]:
    """The same frames with frame 0 replaced by the header after ``mutate`` changed it in place."""
    header = msgpack.unpackb(frames[0], raw=False)
    mutate(header)
    return [msgpack.packb(header, use_bin_type=True), *frames[1:]]


def reason_of(frames: Any, expect: Any = SCHEMA, **kwargs: Any) -> str:
    with pytest.raises(ProtocolError) as info:
        decode(frames, expect, **kwargs)
    assert info.value.detail
    return info.value.reason


# --- round trips ------------------------------------------------------------------------------------

def test_trajectory_round_trip_keeps_every_array_and_the_meta() -> None:
    arrays = trajectory_arrays()
    frames = encode("trajectory", arrays, TRAJ_META, seq=7, sender="actor-3")
    assert len(frames) == 1 + len(arrays)
    message = decode(frames, SCHEMA)
    assert (message.kind, message.seq, message.sender, message.meta) == ("trajectory", 7, "actor-3", TRAJ_META)
    for name, array in arrays.items():
        assert message.arrays[name].dtype == array.dtype
        np.testing.assert_array_equal(message.arrays[name], array)


def test_signed_round_trip_and_a_keyless_receiver_ignores_the_signature() -> None:
    signer = Signer(KEY)
    frames = encode("trajectory", trajectory_arrays(), TRAJ_META, 1, "a", signer=signer)
    assert len(frames) == 2 + 6
    assert decode(frames, SCHEMA, signer=signer).meta == TRAJ_META
    assert decode(frames, SCHEMA).meta == TRAJ_META


def test_encode_does_not_copy_contiguous_arrays_and_fixes_layout_of_others() -> None:
    obs = np.arange(24, dtype=np.float32).reshape(2, 3, 4)
    frames = encode("weights", {"w": obs, "t": obs.transpose(2, 0, 1), "be": obs.astype(">f4")},
                    {"version": 1}, 0, "learner")
    assert np.shares_memory(np.asarray(frames[1]), obs)
    message = decode(frames, weights_schema())
    np.testing.assert_array_equal(message.arrays["t"], obs.transpose(2, 0, 1))
    assert message.arrays["be"].dtype == np.dtype("<f4")
    np.testing.assert_array_equal(message.arrays["be"], obs)
    assert not message.arrays["w"].flags.writeable


array_strategy = hnp.arrays(
    dtype=st.sampled_from([np.bool_, np.int8, np.uint16, np.int32, np.int64, np.float16, np.float32, np.float64]),
    shape=hnp.array_shapes(min_dims=0, max_dims=4, min_side=0, max_side=5),
    elements={"allow_nan": False, "allow_infinity": False},
)
meta_values = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**63), 2**64 - 1) | st.floats(allow_nan=False)
    | st.text(max_size=20) | st.binary(max_size=20),
    lambda children: st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=8), children, max_size=4),
    max_leaves=20,
)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(arrays=st.dictionaries(st.text(min_size=1, max_size=10), array_strategy, max_size=5),
       meta=st.dictionaries(st.text(max_size=10), meta_values, max_size=5),
       seq=st.integers(0, 2**63 - 1), sender=st.text(max_size=30), signed=st.booleans())
def test_round_trip_of_random_arrays_and_meta(arrays: dict[str, np.ndarray], meta: dict[str, Any], seq: int,
                                              sender: str, signed: bool) -> None:
    signer = Signer(KEY) if signed else None
    frames = encode("weights", arrays, meta, seq, sender, signer=signer)
    message = decode([bytes(memoryview(f)) for f in frames], signer=signer)
    assert (message.kind, message.seq, message.sender, message.meta) == ("weights", seq, sender, meta)
    assert set(message.arrays) == set(arrays)
    for name, array in arrays.items():
        assert message.arrays[name].dtype == array.dtype and message.arrays[name].shape == array.shape
        np.testing.assert_array_equal(message.arrays[name], array)


# --- fuzzing: anything at all is a ProtocolError or a valid message --------------------------------

def decode_or_reject(frames: Any, **kwargs: Any) -> None:
    try:
        decode(frames, **kwargs)
    except ProtocolError as exc:
        assert exc.reason in REASONS


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=2000))
def test_random_bytes_are_rejected_cleanly(data: bytes) -> None:
    decode_or_reject([data])
    decode_or_reject([data], expect=SCHEMA, signer=Signer(KEY))
    decode_or_reject(data)


@settings(max_examples=300, deadline=None)
@given(st.lists(st.binary(max_size=300), max_size=8))
def test_random_frame_lists_are_rejected_cleanly(frames: list[bytes]) -> None:
    decode_or_reject(frames)
    decode_or_reject(frames, expect=default_schemas())


@settings(max_examples=200, deadline=None)
@given(header=st.dictionaries(st.sampled_from(["v", "kind", "seq", "sender", "meta", "arrays", "sig", "x"]),
                              meta_values, max_size=7),
       extra=st.lists(st.binary(max_size=64), max_size=3))
def test_random_msgpack_headers_are_rejected_cleanly(header: dict[str, Any], extra: list[bytes]) -> None:
    decode_or_reject([msgpack.packb(header), *extra])


@settings(max_examples=200, deadline=None)
@given(descriptor=st.dictionaries(st.sampled_from(["name", "dtype", "shape", "nbytes"]), meta_values),
       frame=st.binary(max_size=64))
def test_random_array_descriptors_are_rejected_cleanly(descriptor: dict[str, Any], frame: bytes) -> None:
    header = {"v": PROTOCOL_VERSION, "kind": "weights", "seq": 0, "sender": "s", "meta": {},
              "arrays": [descriptor]}
    decode_or_reject([msgpack.packb(header), frame])


@settings(max_examples=200, deadline=None)
@given(position=st.integers(0, 10_000), value=st.integers(0, 255), frame_index=st.integers(0, 6))
def test_corrupted_valid_messages_are_rejected_or_decoded(position: int, value: int, frame_index: int) -> None:
    frames = [bytearray(memoryview(f)) for f in encode("trajectory", trajectory_arrays(2, 1), TRAJ_META, 0, "a")]
    target = frames[frame_index]
    target[position % len(target)] = value
    decode_or_reject(frames, expect=SCHEMA)


# --- one test per rejection reason ----------------------------------------------------------------

def valid_frames(**kwargs: Any) -> list[Any]:
    return encode("trajectory", trajectory_arrays(), TRAJ_META, 5, "actor-3", **kwargs)


def test_missing_or_truncated_frames() -> None:
    assert reason_of([]) == "truncated"
    assert reason_of(valid_frames()[:-1]) == "truncated"
    assert reason_of([*valid_frames(), b"extra"]) == "extra_frames"


def test_non_bytes_frames() -> None:
    assert reason_of("not a frame list") == "frame"
    assert reason_of([valid_frames()[0], 12345]) == "frame"
    assert reason_of([np.zeros((4, 4), np.uint8)[:, ::2].data]) == "frame"  # a non-contiguous buffer


def test_oversized_messages_and_headers() -> None:
    frames = valid_frames()
    assert reason_of(frames, limits=DecodeLimits(max_message_bytes=10_000)) == "too_large"
    assert reason_of(frames, limits=DecodeLimits(max_header_bytes=100)) == "too_large"
    many = encode("weights", {f"w{i}": np.zeros(1, np.float32) for i in range(20)}, {"version": 0}, 0, "l")
    assert reason_of(many, weights_schema(DecodeLimits(max_arrays=10))) == "too_large"


def test_huge_msgpack_containers_are_refused_by_the_unpacker() -> None:
    limits = DecodeLimits(max_container_len=100)
    big_list = encode("weights", {}, {"xs": list(range(101))}, 0, "s")
    big_map = encode("weights", {}, {str(i): i for i in range(101)}, 0, "s")
    assert reason_of(big_list, None, limits=limits) == "header"
    assert reason_of(big_map, None, limits=limits) == "header"
    assert reason_of(encode("weights", {}, {"s": "x" * 200}, 0, "s"), None,
                     limits=DecodeLimits(max_header_bytes=150)) == "too_large"


def test_bad_signatures() -> None:
    signer = Signer(KEY)
    signed = valid_frames(signer=signer)
    tampered = [bytes(memoryview(f)) for f in signed]
    tampered[3] = bytes([tampered[3][0] ^ 1]) + tampered[3][1:]
    assert reason_of(tampered, signer=signer) == "signature"
    assert reason_of(valid_frames(signer=Signer(b"another-key-of-16-bytes")), signer=signer) == "signature"
    assert reason_of(valid_frames(), signer=signer) == "signature"
    # a valid signature over a header that claims no signature is still refused
    unsigned_claim = reheader(signed[:-1], lambda h: h.pop("sig"))
    assert reason_of([*unsigned_claim, signer.sign(unsigned_claim)], signer=signer) == "signature"
    with pytest.raises(ValueError, match="16 bytes"):
        Signer(b"short")


@pytest.mark.parametrize("mutate", [
    lambda h: h.pop("sender"),
    lambda h: h.update(extra=1),
    lambda h: h.update(seq=-1),
    lambda h: h.update(seq=True),
    lambda h: h.update(sender=5),
    lambda h: h.update(meta=[1]),
    lambda h: h.update(arrays={}),
    lambda h: h.update(sig="md5"),
    lambda h: h["arrays"].__setitem__(0, {"name": "obs"}),
    lambda h: h["arrays"][1].__setitem__("name", "obs"),
], ids=["missing-key", "extra-key", "negative-seq", "bool-seq", "sender-type", "meta-type",
        "arrays-type", "unknown-sig-scheme", "bad-descriptor", "duplicate-name"])
def test_malformed_headers(mutate: Callable[[dict[str, Any]], Any]) -> None:
    assert reason_of(reheader(valid_frames(), mutate)) == "header"


def test_header_msgpack_tricks() -> None:
    non_str_key = msgpack.packb({1: 2, "v": 1})
    extension = msgpack.packb({"v": 1, "meta": msgpack.ExtType(5, b"x")})
    assert reason_of([msgpack.packb([1, 2, 3])]) == "header"
    assert reason_of([non_str_key]) == "header"
    assert reason_of([extension]) == "header"
    assert reason_of([msgpack.packb({"v": 1}) + b"trailing"]) == "header"


def test_wrong_protocol_version() -> None:
    assert reason_of(reheader(valid_frames(), lambda h: h.update(v=PROTOCOL_VERSION + 1))) == "version"


def test_unknown_or_unexpected_kind() -> None:
    assert reason_of(reheader(valid_frames(), lambda h: h.update(kind="pickle"))) == "kind"
    assert reason_of(valid_frames(), weights_schema()) == "kind"
    assert reason_of(valid_frames(), {"weights": weights_schema()}) == "kind"
    with pytest.raises(ProtocolError, match="kind"):
        encode("nonsense", {}, {}, 0, "s")


def test_dtypes_off_the_allow_list() -> None:
    assert reason_of(reheader(valid_frames(), lambda h: h["arrays"][0].update(dtype="|O"))) == "dtype"
    assert reason_of(reheader(valid_frames(), lambda h: h["arrays"][0].update(dtype=">f4"))) == "dtype"
    wrong_dtype = trajectory_arrays()
    wrong_dtype["rewards"] = wrong_dtype["rewards"].astype(np.float64)
    assert reason_of(encode("trajectory", wrong_dtype, TRAJ_META, 0, "a")) == "dtype"
    frames = [bytes(memoryview(f)) for f in valid_frames()]
    frames[5] = bytes([2]) + frames[5][1:]  # dones: a bool byte that is neither 0 nor 1
    assert reason_of(frames) == "dtype"
    with pytest.raises(ProtocolError, match="dtype"):
        encode("weights", {"o": np.array([object()])}, {}, 0, "s")


def test_shapes_disagreeing_with_the_schema() -> None:
    assert reason_of(reheader(valid_frames(), lambda h: h["arrays"][0].update(shape=[-1]))) == "shape"
    bad_ndim, bad_obs, bad_T, bad_B = (trajectory_arrays() for _ in range(4))
    bad_ndim["rewards"] = bad_ndim["rewards"][:, :, None]
    bad_obs["obs"] = np.zeros((5, 3, 2, 5, 15, 14), np.float32)
    bad_T["obs"] = bad_T["obs"][:-1]  # T observations for T actions: the bootstrap one is missing
    bad_B["weight_version"] = np.zeros(4, np.int64)
    for arrays in (bad_ndim, bad_obs, bad_T, bad_B):
        assert reason_of(encode("trajectory", arrays, TRAJ_META, 0, "a")) == "shape"


def test_byte_lengths_disagreeing_with_the_shape() -> None:
    assert reason_of(reheader(valid_frames(), lambda h: h["arrays"][2].update(nbytes=7))) == "nbytes"
    frames = list(valid_frames())
    frames[3] = bytes(memoryview(frames[3]))[:-4]
    assert reason_of(frames) == "nbytes"


@pytest.mark.parametrize("bad_value", [np.nan, np.inf, -np.inf])
def test_non_finite_floats(bad_value: float) -> None:
    arrays = trajectory_arrays()
    arrays["obs"][2, 1, 0, 0, 3, 3] = bad_value
    assert reason_of(encode("trajectory", arrays, TRAJ_META, 0, "a")) == "nonfinite"
    weights = {"layer.weight": np.array([1.0, bad_value], np.float32)}
    assert reason_of(encode("weights", weights, {"version": 1}, 0, "l"), weights_schema()) == "nonfinite"
    assert reason_of(encode("weights", weights, {}, 0, "l"), None) == "nonfinite"


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("size", [1, 7, 4099, 300_001])
@pytest.mark.parametrize("bad_value", [np.nan, np.inf, -np.inf])
def test_a_non_finite_float_is_found_wherever_it_sits(bad_value: float, size: int, dtype: type) -> None:
    # first, middle and last element: a vectorised or blocked pass must not skip a head or a tail
    rng = np.random.default_rng(size)
    for position in sorted({0, size // 2, size - 1}):
        values = rng.standard_normal(size).astype(dtype)
        values[position] = bad_value
        assert reason_of(encode("weights", {"v": values}, {}, 0, "l"), None) == "nonfinite", position
    clean = rng.standard_normal(size).astype(dtype)
    np.testing.assert_array_equal(decode(encode("weights", {"v": clean}, {}, 0, "l"), None).arrays["v"], clean)


def test_large_finite_floats_whose_sum_overflows_are_accepted() -> None:
    huge = np.full(8, np.finfo(np.float32).max, np.float32)
    huge[::2] *= -1  # mixed signs too: the partial sums may hit +inf and -inf
    message = decode(encode("weights", {"w": huge, "h": np.abs(huge)}, {"version": 1}, 0, "l"), weights_schema())
    np.testing.assert_array_equal(message.arrays["w"], huge)


def test_unexpected_and_missing_arrays() -> None:
    extra = {**trajectory_arrays(), "secret": np.zeros(1, np.int64)}
    assert reason_of(encode("trajectory", extra, TRAJ_META, 0, "a")) == "unexpected_array"
    missing = trajectory_arrays()
    del missing["behaviour_logp"]
    assert reason_of(encode("trajectory", missing, TRAJ_META, 0, "a")) == "missing_array"


def test_meta_fields_required_by_the_schema() -> None:
    assert reason_of(encode("weights", {}, {}, 0, "l"), weights_schema()) == "meta"
    assert reason_of(encode("weights", {}, {"version": True}, 0, "l"), weights_schema()) == "meta"
    assert reason_of(encode("trajectory", trajectory_arrays(), {"actor_id": "3", "episodes": []}, 0, "a")) == "meta"


def test_optional_arrays_and_symbol_free_schemas() -> None:
    schema = MessageSchema(kind="weights", arrays={"x": ArraySpec(("float64",), (None, 2), required=False)})
    assert decode(encode("weights", {}, {}, 0, "s"), schema).arrays == {}
    assert decode(encode("weights", {"x": np.zeros((7, 2))}, {}, 0, "s"), schema).arrays["x"].shape == (7, 2)
    assert reason_of(encode("weights", {"x": np.zeros((7, 3))}, {}, 0, "s"), schema) == "shape"
    with pytest.raises(ValueError):
        ArraySpec(("object",))
    with pytest.raises(ValueError):
        ArraySpec(("float32",), ("T-1",))


def test_sequence_guard_rejects_duplicates_and_replays() -> None:
    guard = SequenceGuard(max_senders=2)
    guard.check("a", 0)
    guard.check("a", 5)  # gaps are fine
    guard.check("b", 0)
    for seq in (5, 3):
        with pytest.raises(ProtocolError) as info:
            guard.check("a", seq)
        assert info.value.reason == "duplicate"
    guard.check("c", 0)  # evicts "a", the least recently seen (a failed check does not refresh it)
    guard.check("a", 0)
    message = decode(valid_frames())
    assert guard.accept(message) is message
    with pytest.raises(ProtocolError):
        guard.accept(message)


def test_numpy_scalars_in_meta_become_plain_numbers_and_objects_are_refused() -> None:
    meta = {"episodes": [{"zeta": np.float32(0.25), "steps": np.int64(60)}], "actor_id": np.int64(2)}
    decoded = decode(encode("trajectory", trajectory_arrays(), meta, 0, "a"), SCHEMA).meta
    assert decoded == {"episodes": [{"zeta": 0.25, "steps": 60}], "actor_id": 2}
    assert type(decoded["actor_id"]) is int
    with pytest.raises(TypeError, match="cannot go on the wire"):
        encode("weights", {}, {"x": object()}, 0, "s")


def test_sender_ids_are_unique_per_incarnation() -> None:
    first, second = sender_id("actor-0"), sender_id("actor-0")
    assert first != second and first.startswith("actor-0/")


def test_every_reason_label_is_produced_somewhere() -> None:
    """REASONS is the bounded label set for metrics: each one is reachable (and tested above)."""
    produced = {
        reason_of([]), reason_of([*valid_frames(), b""]), reason_of([1]),
        reason_of(valid_frames(), limits=DecodeLimits(max_message_bytes=10)),
        reason_of(valid_frames(), signer=Signer(KEY)), reason_of([b"\xc1"]),
        reason_of(reheader(valid_frames(), lambda h: h.update(v=99))),
        reason_of(valid_frames(), weights_schema()),
        reason_of(reheader(valid_frames(), lambda h: h["arrays"][0].update(dtype="<c8"))),
        reason_of(reheader(valid_frames(), lambda h: h["arrays"][0].update(shape=[-1]))),
        reason_of(reheader(valid_frames(), lambda h: h["arrays"][0].update(nbytes=1))),
        reason_of(encode("weights", {"x": np.array([np.nan])}, {}, 0, "s"), None),
        reason_of(encode("trajectory", {**trajectory_arrays(), "z": np.zeros(1)}, TRAJ_META, 0, "a")),
        reason_of(encode("trajectory", {"obs": trajectory_arrays()["obs"]}, TRAJ_META, 0, "a")),
        reason_of(encode("weights", {}, {}, 0, "l"), weights_schema()),
    }
    guard = SequenceGuard()
    guard.check("s", 1)
    with pytest.raises(ProtocolError) as info:
        guard.check("s", 1)
    produced.add(info.value.reason)
    assert produced == set(REASONS)


def test_each_kind_of_a_socket_of_several_is_held_to_its_own_limits():
    """A batch_repeat is a few hundred bytes: 64 KiB at most, even where batches of megabytes arrive."""
    schemas = {"batch": batch_schema(), "batch_repeat": batch_repeat_schema()}
    fat_repeat = encode("batch_repeat", {"uses": np.ones(20_000, np.int64)}, {"batch_id": 1}, 0, "replay")
    assert reason_of(fat_repeat, schemas) == "too_large"
    small = decode(encode("batch_repeat", {"uses": np.ones(2, np.int64)}, {"batch_id": 1}, 1, "replay"), schemas)
    assert small.kind == "batch_repeat"
    big_batch = encode("batch", trajectory_arrays(T=400, B=4), {}, 2, "replay")  # over 64 KiB, within its limits
    assert decode(big_batch, schemas).kind == "batch"


def test_a_boolean_version_and_an_axis_numpy_cannot_hold_are_protocol_errors():
    header = msgpack.unpackb(bytes(encode("batch_request", {}, {}, 0, "a")[0]), raw=False)
    assert reason_of([msgpack.packb({**header, "v": True})], None) == "version"
    descriptor = {"name": "x", "dtype": "|u1", "shape": [0, 2**64 - 1], "nbytes": 0}
    frames = [msgpack.packb({**header, "arrays": [descriptor]}), b""]
    assert reason_of(frames, None) == "shape"
