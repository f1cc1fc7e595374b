"""Messages: exact round trips, the byte layout other languages rely on, and every malformed case."""

import hashlib
import math
import re
import struct
import threading

import msgpack
import numpy as np
import pytest

from teleassist.messages import (
    ARM_MODES,
    HEALTH_STATUSES,
    MAX_SEQ_JUMP,
    MESSAGE_TYPES,
    SCHEMA_VERSION,
    STATUS_TEXT,
    ActiveModel,
    ArmModeCommand,
    ArmState,
    FrameCommand,
    FusionStatus,
    Health,
    MessageError,
    OperatorCommand,
    Reference,
    SequenceGate,
    StatusCode,
    TaskFrames,
    space_dims,
    status_text,
)

SPACES = ("planar", "pose", "euclidean-2")


# ------------------------------------------------------------------------------------------------------------
# Builders of valid messages
# ------------------------------------------------------------------------------------------------------------


def random_state(space, rng, n_rows=None):
    n_ambient, _ = space_dims(space)
    x = rng.normal(size=(n_ambient,) if n_rows is None else (n_rows, n_ambient))
    if space == "pose":
        x[..., 3:7] /= np.linalg.norm(x[..., 3:7], axis=-1, keepdims=True)
    return x


def random_spd(n, rng):
    A = rng.normal(size=(n, n))
    C = A @ A.T + n * np.eye(n)
    return 0.5 * (C + C.T)  # exactly symmetric


def build(name, space, rng):
    """A valid message of class ``name`` with random content in ``space``."""
    n_tangent = space_dims(space)[1] if space != "-" else 0
    header = {"seq": int(rng.integers(0, 2**63)), "stamp_ns": int(rng.integers(0, 2**62))}
    if name == "OperatorCommand":
        return OperatorCommand(
            space, random_state(space, rng), random_spd(n_tangent, rng), enabled=False, source="spacemouse", **header
        )
    if name == "ArmState":
        return ArmState(
            space,
            random_state(space, rng),
            rng.normal(size=n_tangent),
            mode="free",
            status=StatusCode.JOINT_BOUND,
            status_text="joint 3 at its limit",
            reference_seq=41,
            joint_positions=rng.normal(size=7),
            boot_id="3f2a9c1e",
            **header,
        )
    if name == "TaskFrames":
        return TaskFrames(space, ["start", "surface", "tool"], random_state(space, rng, n_rows=3), **header)
    if name == "FrameCommand":
        return FrameCommand(space, "surface", random_state(space, rng), **header)
    if name == "ArmModeCommand":
        return ArmModeCommand("hold", **header)
    if name == "Reference":
        return Reference(
            space,
            random_state(space, rng),
            rng.normal(size=(n_tangent, n_tangent)),  # gains need not be symmetric
            rng.normal(size=(n_tangent, n_tangent)),
            np.r_[0.0, 1.0, rng.uniform(size=n_tangent - 2)],
            model_id="wipe-surface",
            model_version=3,
            status=StatusCode.HOLDING,
            command_seq=17,
            state_seq=2**64 - 1,
            **header,
        )
    if name == "FusionStatus":
        return FusionStatus(
            StatusCode.STALE_COMMAND,
            status_text="no command for 0.2 s",
            model_id="m",
            model_version=2,
            counters={"ticks": 1000, "stale": 3, "negative": -1},
            **header,
        )
    if name == "ActiveModel":
        return ActiveModel.from_document("wipe-surface", 4, b'{"format": 1}' + bytes(range(256)), **header)
    if name == "Health":
        return Health("arm-simulation", "degraded", "slow loop", 12.5, {"ticks": 5, "overruns": 2}, **header)
    raise AssertionError(name)


ALL_CASES = [
    (cls.__name__, space)
    for cls in MESSAGE_TYPES
    for space in (SPACES if "space" in cls.__dataclass_fields__ else ("-",))
]


def payload_map(message):
    """The message as a plain msgpack map, to be broken by a test."""
    return msgpack.unpackb(message.encode(), raw=False)


def repack(data):
    return msgpack.packb(data, use_bin_type=True)


# ------------------------------------------------------------------------------------------------------------
# Round trips
# ------------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(("name", "space"), ALL_CASES)
def test_round_trip_is_exact(name, space, rng):
    message = build(name, space, rng)
    decoded = type(message).decode(message.encode())
    assert type(decoded) is type(message)
    assert decoded == message
    assert decoded.schema == SCHEMA_VERSION
    for field_name, value in vars(message).items():
        got = getattr(decoded, field_name)
        if isinstance(value, np.ndarray):
            assert got.dtype == np.float64
            assert got.flags.writeable and got.flags.c_contiguous
            assert np.array_equal(got, value) and got.shape == value.shape
        else:
            assert got == value and type(got) is type(value), field_name
    # Encoding is deterministic, so a decoded message re-encodes to the same bytes.
    assert decoded.encode() == message.encode()


def test_round_trip_extreme_header_values():
    message = ArmModeCommand("track", seq=2**64 - 1, stamp_ns=-(2**63))
    decoded = ArmModeCommand.decode(message.encode())
    assert (decoded.seq, decoded.stamp_ns) == (2**64 - 1, -(2**63))


def test_defaults_round_trip():
    state = ArmState("planar", [0.1, 0.2, 0.3], [0.0, 0.0, 0.0])
    decoded = ArmState.decode(state.encode())
    assert decoded.joint_positions.shape == (0,)
    assert decoded.reference_seq == -1 and decoded.mode == "track" and decoded.status == StatusCode.NO_WARNING
    none = ActiveModel()
    assert ActiveModel.decode(none.encode()) == none
    assert none.document == b"" and none.sha256 == ""


def test_encode_accepts_numpy_scalars_and_lists():
    message = Reference(
        "euclidean-1",
        [0.5],
        [[2.0]],
        [[1.0]],
        [0.25],
        model_version=np.int64(3),
        status=np.int32(101),
        seq=np.uint64(9),
    )
    decoded = Reference.decode(message.encode())
    assert decoded.model_version == 3 and decoded.seq == 9 and decoded.status is StatusCode.NO_MODEL


def test_decoded_arrays_are_independent_of_the_payload(rng):
    message = build("Reference", "pose", rng)
    payload = bytearray(message.encode())
    decoded = Reference.decode(payload)
    decoded.stiffness[0, 0] = 1e9  # writable
    payload[:] = bytes(len(payload))
    assert np.array_equal(decoded.pose, message.pose)


def test_decoded_arrays_do_not_overlap(rng):
    # The arrays of one message are decoded in one pass: writing one must leave the others as they were.
    message = build("Reference", "pose", rng)
    decoded = Reference.decode(message.encode())
    arrays = [decoded.pose, decoded.stiffness, decoded.damping, decoded.authority]
    for i, array in enumerate(arrays):
        assert array.flags.writeable and array.flags.c_contiguous and array.dtype == np.dtype("=f8")
        for other in arrays[i + 1:]:
            assert not np.shares_memory(array, other)
    for array in arrays:
        array[...] = -7.0
    assert np.all(decoded.pose == -7.0) and np.all(decoded.authority == -7.0)
    assert np.all(decoded.stiffness == -7.0) and np.all(decoded.damping == -7.0)


@pytest.mark.parametrize(
    "value",
    [math.nan, math.inf, -math.inf],  # every kind of non-finite value
)
def test_a_non_finite_value_is_found_in_any_array_at_any_index(value, rng):
    # Reference decodes four arrays in one pass; the error must still name the field and the index.
    message = build("Reference", "pose", rng)
    for key, shape in (("pose", (7,)), ("stiffness", (6, 6)), ("damping", (6, 6)), ("authority", (6,))):
        for flat_index in range(math.prod(shape)):
            data = payload_map(message)
            values = np.frombuffer(data[key], dtype="<f8").copy()
            values[flat_index] = value
            data[key] = values.astype("<f8").tobytes()
            index = tuple(int(i) for i in np.unravel_index(flat_index, shape))
            expected = f"Reference.{key}: expected finite values, got {np.float64(value)} at index {index}"
            with pytest.raises(MessageError, match=re.escape(expected) + "$"):
                Reference.decode(repack(data))


def test_unknown_keys_are_ignored(rng):
    message = build("Reference", "pose", rng)
    data = payload_map(message)
    data["future_field"] = {"nested": [1, 2, 3]}
    data["another"] = b"\x00\x01"
    assert Reference.decode(repack(data)) == message


def test_equality_compares_arrays_exactly(rng):
    a = build("OperatorCommand", "planar", rng)
    b = OperatorCommand.decode(a.encode())
    assert a == b
    b.pose[0] = np.nextafter(b.pose[0], np.inf)
    assert a != b
    assert a != ArmModeCommand("hold")


# ------------------------------------------------------------------------------------------------------------
# Byte layout, built independently of the encoder
# ------------------------------------------------------------------------------------------------------------


def fixstr(text):
    raw = text.encode()
    assert len(raw) < 32
    return bytes([0xA0 | len(raw)]) + raw


def test_arm_mode_command_bytes_assembled_by_hand():
    # msgpack spec: fixmap 0x8N, fixstr 0xaN, positive fixint, uint16 0xcd, uint64 0xcf (big-endian).
    expected = (
        b"\x85"
        + fixstr("type")
        + fixstr("ArmModeCommand")
        + fixstr("schema")
        + b"\x01"
        + fixstr("seq")
        + b"\xcd\x01\x2c"
        + fixstr("stamp_ns")
        + b"\xcf"
        + (2**40).to_bytes(8, "big")
        + fixstr("mode")
        + fixstr("hold")
    )
    assert ArmModeCommand("hold", seq=300, stamp_ns=2**40).encode() == expected
    decoded = ArmModeCommand.decode(expected)
    assert (decoded.mode, decoded.seq, decoded.stamp_ns) == ("hold", 300, 2**40)


def test_reference_layout_is_little_endian_float64_row_major():
    stiffness = np.arange(9.0).reshape(3, 3) + 0.5  # not symmetric: the order shows
    damping = -np.arange(9.0).reshape(3, 3)
    message = Reference(
        "planar",
        [1.0, -2.0, 0.25],
        stiffness,
        damping,
        [0.0, 0.5, 1.0],
        model_id="m",
        model_version=2,
        status=0,
        command_seq=5,
        state_seq=-1,
        seq=7,
        stamp_ns=123,
    )

    def f64(values):
        return struct.pack(f"<{len(values)}d", *values)

    expected = msgpack.packb(
        {
            "type": "Reference",
            "schema": 1,
            "seq": 7,
            "stamp_ns": 123,
            "space": "planar",
            "pose": f64([1.0, -2.0, 0.25]),
            "stiffness": f64([0.5, 1.5, 2.5, 3.5, 4.5, 5.5, 6.5, 7.5, 8.5]),  # row after row
            "damping": f64([-0.0, -1.0, -2.0, -3.0, -4.0, -5.0, -6.0, -7.0, -8.0]),
            "authority": f64([0.0, 0.5, 1.0]),
            "model_id": "m",
            "model_version": 2,
            "status": 0,
            "command_seq": 5,
            "state_seq": -1,
        },
        use_bin_type=True,
    )
    assert message.encode() == expected
    # bin 8 (0xc4) with a one-byte length: 9 doubles = 72 bytes.
    assert b"\xa9stiffness\xc4\x48" + f64(stiffness.ravel().tolist()) in expected


def test_decode_a_payload_written_another_way():
    # Keys in another order, a uint64 seq where a fixint would do, float64 via struct, a big-endian-safe path.
    pose = [0.1, 0.2, 0.3, 0.5, 0.5, 0.5, 0.5]
    payload = (
        b"\x86"
        + fixstr("pose")
        + b"\xc4\x38"
        + struct.pack("<7d", *pose)
        + fixstr("name")
        + fixstr("surface")
        + fixstr("space")
        + fixstr("pose")
        + fixstr("stamp_ns")
        + b"\x00"
        + fixstr("seq")
        + b"\xcf"
        + (5).to_bytes(8, "big")
        + fixstr("schema")
        + b"\x01"
    )
    data = msgpack.unpackb(payload)
    data["type"] = "FrameCommand"
    decoded = FrameCommand.decode(msgpack.packb(data))
    assert decoded.name == "surface" and decoded.seq == 5 and decoded.stamp_ns == 0
    assert np.array_equal(decoded.pose, pose)
    # Without the type tag the same bytes are refused.
    with pytest.raises(MessageError, match=r"FrameCommand\.type: expected 'FrameCommand', got nothing"):
        FrameCommand.decode(payload)


# ------------------------------------------------------------------------------------------------------------
# Malformed payloads
# ------------------------------------------------------------------------------------------------------------


def _set(key, value):
    def mutate(data):
        data[key] = value

    return mutate


def _delete(key):
    def mutate(data):
        del data[key]

    return mutate


def _array_entry(key, index, value):
    """Overwrite one float64 of the bin field ``key``."""

    def mutate(data):
        values = np.frombuffer(data[key], dtype="<f8").copy()
        values.flat[index] = value
        data[key] = values.astype("<f8").tobytes()

    return mutate


def _quaternion_norm(key, norm, row=None):
    def mutate(data):
        values = np.frombuffer(data[key], dtype="<f8").copy().reshape(-1, 7)
        r = 0 if row is None else row
        values[r, 3:7] *= norm / np.linalg.norm(values[r, 3:7])
        data[key] = values.tobytes()

    return mutate


def _covariance(matrix):
    return _set("covariance", np.asarray(matrix, dtype="<f8").tobytes())


U64 = 2**64 - 1
MALFORMED = [
    # --- header ---
    (
        "Reference",
        "pose",
        _delete("seq"),
        r"Reference\.seq: expected int in \[0, 18446744073709551615\], got nothing \(missing field\)",
    ),  # missing seq
    ("Reference", "pose", _delete("stamp_ns"), r"Reference\.stamp_ns: expected int .*, got nothing"),  # missing stamp
    (
        "Reference",
        "pose",
        _delete("schema"),
        r"Reference\.schema: expected int in \[1, 1\], got nothing",
    ),  # missing schema
    ("Reference", "pose", _delete("type"), r"Reference\.type: expected 'Reference', got nothing"),  # missing type
    (
        "Reference",
        "pose",
        _set("schema", 2),
        r"Reference\.schema: expected schema version <= 1, got 2 \(the sender is newer",
    ),  # newer schema
    ("Reference", "pose", _set("schema", 0), r"Reference\.schema: expected int in \[1, 1\], got int 0"),  # schema 0
    (
        "Reference",
        "pose",
        _set("schema", "1"),
        r"Reference\.schema: expected int in \[1, 1\], got str '1'",
    ),  # schema as str
    (
        "Reference",
        "pose",
        _set("type", "ArmState"),
        r"Reference\.type: expected 'Reference', got str 'ArmState'",
    ),  # other message
    (
        "Reference",
        "pose",
        _set("seq", -1),
        r"Reference\.seq: expected int in \[0, 18446744073709551615\], got int -1",
    ),  # negative seq
    ("Reference", "pose", _set("seq", True), r"Reference\.seq: expected int .*, got bool True"),  # bool is not an int
    ("Reference", "pose", _set("seq", 1.0), r"Reference\.seq: expected int .*, got float 1\.0"),  # float seq
    (
        "Reference",
        "pose",
        _set("stamp_ns", 2**63),
        r"Reference\.stamp_ns: expected int in \[-9223372036854775808, 9223372036854775807\], "
        r"got int 9223372036854775808",
    ),  # stamp beyond int64
    # --- missing and mistyped fields ---
    (
        "Reference",
        "pose",
        _delete("stiffness"),
        r"Reference\.stiffness: expected bin of 36 float64 values for shape \(6, 6\), got nothing \(missing field\)",
    ),  # missing array
    (
        "OperatorCommand",
        "pose",
        _delete("enabled"),
        r"OperatorCommand\.enabled: expected bool, got nothing",
    ),  # missing bool
    ("Health", "-", _delete("counters"), r"Health\.counters: expected map of str to int, got nothing"),  # missing map
    (
        "OperatorCommand",
        "pose",
        _set("enabled", 1),
        r"OperatorCommand\.enabled: expected bool, got int 1",
    ),  # int for bool
    (
        "OperatorCommand",
        "pose",
        _set("source", b"pad"),
        r"OperatorCommand\.source: expected str, got bin of 3 bytes",
    ),  # bin for str
    (
        "OperatorCommand",
        "pose",
        _set("pose", [0.0] * 7),
        r"OperatorCommand\.pose: expected bin of 7 float64 values for shape \(7,\), got array of 7 items",
    ),  # array for bin
    (
        "ArmState",
        "planar",
        _set("mode", "fly"),
        r"ArmState\.mode: expected one of 'track', 'free', 'hold', got str 'fly'",
    ),  # unknown mode
    (
        "ArmModeCommand",
        "-",
        _set("mode", None),
        r"ArmModeCommand\.mode: expected one of 'track', 'free', 'hold', got NoneType None",
    ),  # nil mode
    (
        "ArmState",
        "planar",
        _set("reference_seq", -2),
        r"ArmState\.reference_seq: expected int in \[-1, 18446744073709551615\], got int -2",
    ),  # below -1
    (
        "ArmState",
        "planar",
        _set("status", -1),
        r"ArmState\.status: expected int in \[0, 2147483647\], got int -1",
    ),  # negative status
    (
        "Reference",
        "pose",
        _set("model_version", -1),
        r"Reference\.model_version: expected int in \[0, 9223372036854775807\], got int -1",
    ),  # negative version
    (
        "FrameCommand",
        "planar",
        _set("name", ""),
        r"FrameCommand\.name: expected non-empty str, got str ''",
    ),  # empty frame name
    (
        "Health",
        "-",
        _set("status", "fine"),
        r"Health\.status: expected one of 'ok', 'degraded', 'error', got str 'fine'",
    ),  # unknown health
    (
        "Health",
        "-",
        _set("uptime_s", -1.0),
        r"Health\.uptime_s: expected finite float >= 0\.0, got float -1\.0",
    ),  # negative uptime
    (
        "Health",
        "-",
        _set("uptime_s", math.nan),
        r"Health\.uptime_s: expected finite float >= 0\.0, got float nan",
    ),  # NaN uptime
    (
        "Health",
        "-",
        _set("uptime_s", False),
        r"Health\.uptime_s: expected finite float >= 0\.0, got bool False",
    ),  # bool uptime
    ("Health", "-", _set("service", ""), r"Health\.service: expected non-empty str, got str ''"),  # empty service
    (
        "Health",
        "-",
        _set("counters", {"ticks": 1.5}),
        r"Health\.counters: expected map of str to int, got entry str 'ticks': float 1\.5",
    ),  # float count
    (
        "FusionStatus",
        "-",
        _set("counters", {b"k": 1}),
        r"FusionStatus\.counters: expected map of str to int, got entry bin of 1 bytes: int 1",
    ),  # bin key
    (
        "FusionStatus",
        "-",
        _set("counters", [1, 2]),
        r"FusionStatus\.counters: expected map of str to int, got array of 2 items",
    ),  # array for map
    # --- state space ---
    (
        "OperatorCommand",
        "pose",
        _set("space", "sphere"),
        r"OperatorCommand\.space: expected 'planar', 'pose' or 'euclidean-<n>' with 1 <= n <= 32, got str 'sphere'",
    ),  # unknown space
    (
        "OperatorCommand",
        "pose",
        _set("space", "euclidean-0"),
        r"OperatorCommand\.space: expected .*, got str 'euclidean-0'",
    ),  # zero dimensions
    (
        "OperatorCommand",
        "pose",
        _set("space", "euclidean-33"),
        r"OperatorCommand\.space: expected .*, got str 'euclidean-33'",
    ),  # too many dimensions
    (
        "OperatorCommand",
        "pose",
        _set("space", "euclidean-07"),
        r"OperatorCommand\.space: expected .*, got str 'euclidean-07'",
    ),  # not canonical
    ("OperatorCommand", "pose", _set("space", 7), r"OperatorCommand\.space: expected .*, got int 7"),  # not a str
    (
        "OperatorCommand",
        "pose",
        _set("space", "planar"),
        r"OperatorCommand\.pose: expected 3 float64 values for shape \(3,\), got 7 float64 values",
    ),  # arrays of another space
    # --- byte lengths ---
    (
        "Reference",
        "pose",
        _set("stiffness", bytes(8 * 35)),
        r"Reference\.stiffness: expected 36 float64 values for shape \(6, 6\), got 35 float64 values",
    ),  # one value short
    (
        "Reference",
        "pose",
        _set("stiffness", bytes(8 * 36 + 3)),
        r"Reference\.stiffness: expected 36 float64 values for shape \(6, 6\), got 291 bytes",
    ),  # not whole float64s
    (
        "Reference",
        "pose",
        _set("authority", b""),
        r"Reference\.authority: expected 6 float64 values for shape \(6,\), got 0 float64 values",
    ),  # empty
    (
        "ArmState",
        "pose",
        _set("joint_positions", bytes(12)),
        r"ArmState\.joint_positions: expected a multiple of 8 bytes \(float64 values\), got 12 bytes",
    ),  # partial float64
    (
        "TaskFrames",
        "planar",
        _set("names", ["start", "surface"]),
        r"TaskFrames\.poses: expected 6 float64 values for shape \(2, 3\), got 9 float64 values",
    ),  # rows do not match the names
    # --- non-finite values ---
    (
        "OperatorCommand",
        "pose",
        _array_entry("pose", 1, math.nan),
        r"OperatorCommand\.pose: expected finite values, got nan at index \(1,\)",
    ),  # NaN
    (
        "Reference",
        "pose",
        _array_entry("damping", 15, math.inf),
        r"Reference\.damping: expected finite values, got inf at index \(2, 3\)",
    ),  # inf
    (
        "ArmState",
        "planar",
        _array_entry("velocity", 0, -math.inf),
        r"ArmState\.velocity: expected finite values, got -inf at index \(0,\)",
    ),  # -inf
    (
        "ArmState",
        "planar",
        _array_entry("joint_positions", 6, math.nan),
        r"ArmState\.joint_positions: expected finite values, got nan at index \(6,\)",
    ),  # NaN joint
    # --- quaternions ---
    (
        "OperatorCommand",
        "pose",
        _quaternion_norm("pose", 1.01),
        r"OperatorCommand\.pose: expected a unit quaternion \(w, x, y, z\) at indices 3:7 "
        r"\(\|norm - 1\| <= 0\.001\), got norm 1\.01$",
    ),  # too long
    (
        "ArmState",
        "pose",
        _quaternion_norm("pose", 0.0),
        r"ArmState\.pose: expected a unit quaternion .*, got norm 0$",
    ),  # zero quaternion
    (
        "FrameCommand",
        "pose",
        _quaternion_norm("pose", 0.998),
        r"FrameCommand\.pose: expected a unit quaternion .*, got norm 0\.998",
    ),  # too short
    (
        "Reference",
        "pose",
        _quaternion_norm("pose", 2.0),
        r"Reference\.pose: expected a unit quaternion .*, got norm 2$",
    ),  # reference quaternion
    (
        "TaskFrames",
        "pose",
        _quaternion_norm("poses", 1.5, row=2),
        r"TaskFrames\.poses: expected a unit quaternion .*, got norm 1\.5 in row 2",
    ),  # one frame
    # --- operator covariance ---
    (
        "OperatorCommand",
        "planar",
        _covariance([[1, 0.5, 0], [0, 1, 0], [0, 0, 1]]),
        r"OperatorCommand\.covariance: expected a symmetric matrix \(\|C - C\^T\| <= 1e-08 max\|C\|\), "
        r"got asymmetry 0\.5 at \(0, 1\) with max\|C\| = 1",
    ),  # not symmetric
    (
        "OperatorCommand",
        "planar",
        _covariance(np.diag([1.0, -2.0, 3.0])),
        r"OperatorCommand\.covariance: expected a positive definite matrix, got smallest eigenvalue -2$",
    ),  # indefinite
    (
        "OperatorCommand",
        "planar",
        _covariance(np.diag([1.0, 0.0, 3.0])),
        r"OperatorCommand\.covariance: expected a positive definite matrix, got smallest eigenvalue 0$",
    ),  # singular
    (
        "OperatorCommand",
        "planar",
        _covariance(np.zeros((3, 3))),
        r"OperatorCommand\.covariance: expected a positive definite matrix, got smallest eigenvalue 0$",
    ),  # zero
    (
        "OperatorCommand",
        "planar",
        _covariance([[1, 2, 0], [2, 1, 0], [0, 0, 1]]),
        r"OperatorCommand\.covariance: expected a positive definite matrix, got smallest eigenvalue -1$",
    ),  # symmetric, eigenvalues 3, -1, 1
    # --- authority ---
    (
        "Reference",
        "pose",
        _array_entry("authority", 2, 1.5),
        r"Reference\.authority: expected values in \[0, 1\], got 1\.5 at index 2",
    ),  # above 1
    (
        "Reference",
        "pose",
        _array_entry("authority", 0, -0.01),
        r"Reference\.authority: expected values in \[0, 1\], got -0\.01 at index 0",
    ),  # below 0
    # --- task frame names ---
    (
        "TaskFrames",
        "planar",
        _set("names", ["a", "b", "a"]),
        r"TaskFrames\.names: expected non-empty array of unique non-empty str, got duplicates \['a'\]",
    ),  # duplicate
    (
        "TaskFrames",
        "planar",
        _set("names", []),
        r"TaskFrames\.names: expected non-empty array .*, got array of 0 items",
    ),  # no frames
    (
        "TaskFrames",
        "planar",
        _set("names", ["a", "", "c"]),
        r"TaskFrames\.names: expected .*, got item 1: str ''",
    ),  # empty name
    (
        "TaskFrames",
        "planar",
        _set("names", ["a", 2, "c"]),
        r"TaskFrames\.names: expected .*, got item 1: int 2",
    ),  # not a str
    ("TaskFrames", "planar", _set("names", "abc"), r"TaskFrames\.names: expected .*, got str 'abc'"),  # str, not array
    # --- active model ---
    (
        "ActiveModel",
        "-",
        _set("sha256", "0" * 64),
        r"ActiveModel\.document: expected bytes whose SHA-256 is 0{64}, got 269 bytes with SHA-256 [0-9a-f]{64}",
    ),  # hash mismatch
    (
        "ActiveModel",
        "-",
        _set("sha256", "xyz"),
        r"ActiveModel\.sha256: expected '' or 64 hex digits, got str 'xyz'",
    ),  # not a hash
    (
        "ActiveModel",
        "-",
        _set("model_id", ""),
        r"ActiveModel\.sha256: expected '' when model_id is empty \(no active model\), got str '[0-9a-f]{64}'",
    ),  # hash without a model
    (
        "ActiveModel",
        "-",
        _set("document", "text"),
        r"ActiveModel\.document: expected bin, got str 'text'",
    ),  # str document
]


@pytest.mark.parametrize(
    ("name", "space", "mutate", "match"), MALFORMED, ids=[f"{row[0]}-{i}" for i, row in enumerate(MALFORMED)]
)
def test_malformed_field_is_rejected(name, space, mutate, match, rng):
    message = build(name, space, rng)
    data = payload_map(message)
    mutate(data)
    with pytest.raises(MessageError, match=match) as info:
        type(message).decode(repack(data))
    assert info.value.message == name
    assert info.value.field == match.split(r"\.")[1].split(":")[0]


@pytest.mark.parametrize(
    ("payload", "match"),
    [
        (b"", r"Reference: expected a msgpack map, got undecodable bytes \(ValueError: Unpack failed"),  # empty
        (b"\xc1", r"Reference: expected a msgpack map, got undecodable bytes \(FormatError"),  # reserved byte
        (b"\x85\xa4ty", r"Reference: expected a msgpack map, got undecodable bytes \(ValueError"),  # truncated
        (bytes(range(256)), r"Reference: expected a msgpack map, got undecodable bytes \(ExtraData"),  # noise
        (
            b"\x81\x01\x02",
            r"Reference: expected a msgpack map, got undecodable bytes \(ValueError: int is not allowed for map key",
        ),  # int key
        (msgpack.packb([1, 2]), r"Reference: expected a msgpack map, got array of 2 items"),  # array
        (msgpack.packb(3), r"Reference: expected a msgpack map, got int 3"),  # scalar
        (msgpack.packb("Reference"), r"Reference: expected a msgpack map, got str 'Reference'"),  # string
        (msgpack.packb(None), r"Reference: expected a msgpack map, got NoneType None"),  # nil
        (msgpack.packb({}), r"Reference\.schema: expected int in \[1, 1\], got nothing"),  # empty map
        ("not bytes", r"Reference: expected a msgpack map, got undecodable bytes \(TypeError"),  # a str object
    ],
)
def test_garbage_is_rejected(payload, match):
    with pytest.raises(MessageError, match=match) as info:
        Reference.decode(payload)
    assert isinstance(info.value, ValueError)


def test_trailing_bytes_are_rejected(rng):
    payload = build("Reference", "pose", rng).encode()
    with pytest.raises(MessageError, match=r"Reference: expected a msgpack map, got undecodable bytes \(ExtraData"):
        Reference.decode(payload + b"\x00")


def test_invalid_utf8_is_rejected(rng):
    payload = OperatorCommand("planar", [0, 0, 0], np.eye(3), source="ab").encode()
    assert payload.count(b"\xa2ab") == 1
    broken = payload.replace(b"\xa2ab", b"\xa2\xff\xfe")
    with pytest.raises(
        MessageError, match=r"OperatorCommand: expected a msgpack map, got undecodable bytes \(UnicodeDecodeError"
    ):
        OperatorCommand.decode(broken)


def test_a_message_of_another_type_is_rejected(rng):
    # ArmState carries a "mode" too: without the type tag it would decode as an ArmModeCommand.
    payload = build("ArmState", "planar", rng).encode()
    with pytest.raises(MessageError, match=r"ArmModeCommand\.type: expected 'ArmModeCommand', got str 'ArmState'"):
        ArmModeCommand.decode(payload)


def test_encode_writes_row_major_little_endian_whatever_the_layout(rng):
    C = rng.normal(size=(6, 6))
    big = rng.normal(size=(12, 12))
    authority = rng.uniform(size=6)
    message = Reference(
        "pose",
        [0.1, 0.2, 0.3, 1.0, 0.0, 0.0, 0.0],  # a list
        np.asfortranarray(C),  # column-major
        big[::2, ::2],  # not contiguous
        authority.astype(">f8"),  # big-endian
    )
    data = payload_map(message)
    assert data["pose"] == struct.pack("<7d", 0.1, 0.2, 0.3, 1.0, 0.0, 0.0, 0.0)
    assert data["stiffness"] == struct.pack("<36d", *C.ravel(order="C").tolist())
    assert data["damping"] == struct.pack("<36d", *big[::2, ::2].ravel(order="C").tolist())
    assert data["authority"] == struct.pack("<6d", *authority.tolist())


def test_encode_from_several_threads_gives_the_same_bytes(rng):
    messages = [build(name, space, rng) for name, space in ALL_CASES]
    expected = [message.encode() for message in messages]
    mismatches: list[int] = []

    def encode_all() -> None:
        for _ in range(50):
            for i, message in enumerate(messages):
                if message.encode() != expected[i]:
                    mismatches.append(i)

    threads = [threading.Thread(target=encode_all) for _ in range(4)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert mismatches == []


def test_a_failed_encode_leaves_the_next_one_intact(rng):
    message = build("OperatorCommand", "planar", rng)
    expected = msgpack.packb(payload_map(message), use_bin_type=True)
    broken = OperatorCommand("planar", message.pose, message.covariance, source=object())  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="Encoding objects of type object is unsupported"):
        broken.encode()
    assert message.encode() == expected


def test_encode_checks_shapes():
    with pytest.raises(
        MessageError, match=r"Reference\.stiffness: expected shape \(6, 6\), got shape \(5, 5\) \(cannot encode\)"
    ):
        Reference("pose", np.r_[0, 0, 0, 1, 0, 0, 0], np.eye(5), np.eye(6), np.zeros(6)).encode()
    with pytest.raises(MessageError, match=r"TaskFrames\.poses: expected shape \(2, 3\), got shape \(3, 3\)"):
        TaskFrames("planar", ["a", "b"], np.zeros((3, 3))).encode()
    with pytest.raises(MessageError, match=r"ArmState\.joint_positions: expected a 1-D array, got shape \(2, 2\)"):
        ArmState("planar", np.zeros(3), np.zeros(3), joint_positions=np.zeros((2, 2))).encode()
    with pytest.raises(ValueError, match=r"state space: expected 'planar', 'pose' or 'euclidean-<n>'.*got 'SE3'"):
        ArmState("SE3", np.zeros(3), np.zeros(3)).encode()


# ------------------------------------------------------------------------------------------------------------
# Repairs within tolerance
# ------------------------------------------------------------------------------------------------------------


def test_nearly_unit_quaternion_is_normalised(rng):
    message = build("OperatorCommand", "pose", rng)
    q = message.pose[3:7]
    for norm in (1.0 + 5e-4, 1.0 - 9e-4, 1.0 + 2e-6):
        data = payload_map(message)
        _quaternion_norm("pose", norm)(data)
        decoded = OperatorCommand.decode(repack(data))
        assert abs(np.linalg.norm(decoded.pose[3:7]) - 1.0) < 1e-15
        np.testing.assert_allclose(decoded.pose[3:7], q, rtol=0, atol=1e-15)
        assert np.array_equal(decoded.pose[:3], message.pose[:3])


def test_quaternion_within_unit_tolerance_is_kept_bit_for_bit(rng):
    message = build("TaskFrames", "pose", rng)
    message.poses[1, 3:7] *= 1.0 + 5e-7
    decoded = TaskFrames.decode(message.encode())
    assert np.array_equal(decoded.poses, message.poses)


def test_nearly_symmetric_covariance_is_symmetrised(rng):
    C = random_spd(6, rng)
    C[0, 1] += 1e-12 * np.abs(C).max()
    message = OperatorCommand("pose", np.r_[0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0], C)
    decoded = OperatorCommand.decode(message.encode())
    assert np.array_equal(decoded.covariance, decoded.covariance.T)
    assert np.array_equal(decoded.covariance, 0.5 * (C + C.T))


def test_covariance_check_agrees_with_the_eigenvalues(rng):
    # Accepted exactly when every eigenvalue (numpy's eigvalsh, the independent reference) is positive; the
    # eigenvalues are kept at least 0.05 away from 0 so that rounding cannot decide.
    n_accepted = n_rejected = 0
    for _ in range(300):
        n = int(rng.integers(1, 8))
        Q, _ = np.linalg.qr(rng.normal(size=(n, n)))
        eigenvalues = rng.uniform(0.05, 2.0, size=n) * rng.choice([1.0, 1.0, -1.0], size=n)
        C = Q @ np.diag(eigenvalues) @ Q.T
        C = 0.5 * (C + C.T)
        payload = OperatorCommand(f"euclidean-{n}", np.zeros(n), C).encode()
        smallest = float(np.linalg.eigvalsh(C)[0])
        if smallest > 0:
            assert np.array_equal(OperatorCommand.decode(payload).covariance, C)
            n_accepted += 1
        else:
            with pytest.raises(MessageError, match=r"expected a positive definite matrix, got smallest eigenvalue"):
                OperatorCommand.decode(payload)
            n_rejected += 1
    assert n_accepted > 50 and n_rejected > 50


def test_signed_zeros_are_symmetric():
    # 0.0 and -0.0 have different bytes but are equal numbers: the matrix is symmetric and passes.
    C = np.diag([1.0, 2.0, 3.0])
    C[0, 1], C[1, 0] = 0.0, -0.0
    decoded = OperatorCommand.decode(OperatorCommand("planar", np.zeros(3), C).encode())
    np.testing.assert_array_equal(decoded.covariance, np.diag([1.0, 2.0, 3.0]))


def test_scale_of_the_covariance_does_not_matter():
    # Millimetre-scale variances (1e-6 m^2) pass; the symmetry tolerance is relative.
    C = np.diag([1e-6, 2e-6, 3e-6])
    C[0, 1] = C[1, 0] = 1e-7
    decoded = OperatorCommand.decode(OperatorCommand("planar", np.zeros(3), C).encode())
    assert np.array_equal(decoded.covariance, C)


# ------------------------------------------------------------------------------------------------------------
# Spaces, status codes, active model
# ------------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("space", "dims"),
    [
        ("planar", (3, 3)),  # x, y, angle
        ("pose", (7, 6)),  # p, quaternion
        ("euclidean-1", (1, 1)),  # smallest
        ("euclidean-19", (19, 19)),  # Baxter's joint space
        ("euclidean-32", (32, 32)),  # largest (MAX_EUCLIDEAN_DIM)
    ],
)
def test_space_dims(space, dims):
    assert space_dims(space) == dims


@pytest.mark.parametrize(
    ("space", "got"),
    [
        ("euclidean-0", "'euclidean-0'"),  # no dimension
        ("euclidean-33", "'euclidean-33'"),  # above the limit
        ("euclidean--3", "'euclidean--3'"),  # negative
        ("euclidean-", "'euclidean-'"),  # no number
        ("Pose", "'Pose'"),  # case matters
        ("", "''"),  # empty
        (None, "NoneType None"),  # not a str
    ],
)
def test_space_dims_rejects(space, got):
    with pytest.raises(
        ValueError, match=rf"state space: expected 'planar', 'pose' or 'euclidean-<n>' with 1 <= n <= 32, got {got}"
    ):
        space_dims(space)


def test_status_codes():
    moveit = {
        "NO_WARNING": 0,
        "DECELERATE_FOR_APPROACHING_SINGULARITY": 1,
        "HALT_FOR_SINGULARITY": 2,
        "DECELERATE_FOR_COLLISION": 3,
        "HALT_FOR_COLLISION": 4,
        "JOINT_BOUND": 5,
        "DECELERATE_FOR_LEAVING_SINGULARITY": 6,
    }
    ours = {
        "STALE_COMMAND": 100,
        "NO_MODEL": 101,
        "HOLDING": 102,
        "STALE_REFERENCE": 103,
        "EFFORT_LIMIT": 104,
        "OPERATOR_PAUSED": 105,
        "STALE_STATE": 106,
        "MODEL_ERROR": 107,
        "REFERENCE_REFUSED": 108,
        "STATE_DISCONTINUITY": 109,
    }
    assert {code.name: int(code) for code in StatusCode} == moveit | ours
    assert set(STATUS_TEXT) == set(StatusCode)
    assert all(STATUS_TEXT[code] for code in StatusCode)
    assert status_text(102) == STATUS_TEXT[StatusCode.HOLDING]
    assert status_text(4242) == "unknown status 4242"


def test_unknown_status_code_is_kept_as_int():
    decoded = FusionStatus.decode(FusionStatus(4242).encode())
    assert decoded.status == 4242 and type(decoded.status) is int
    known = FusionStatus.decode(FusionStatus(103).encode())
    assert known.status is StatusCode.STALE_REFERENCE


def test_active_model_hash_is_sha256_of_the_document():
    document = b"model file bytes"
    message = ActiveModel.from_document("m", 1, document)
    assert message.sha256 == hashlib.sha256(document).hexdigest()
    assert ActiveModel.decode(message.encode()).document == document
    assert ActiveModel.from_document("", 0, b"").sha256 == ""
    # Upper-case hex from another language is accepted; no hash means no check.
    upper = ActiveModel("m", 1, message.sha256.upper(), document)
    assert ActiveModel.decode(upper.encode()).sha256 == message.sha256.upper()
    assert ActiveModel.decode(ActiveModel("m", 1, "", document).encode()).document == document


def test_message_error_is_a_value_error_with_fields():
    with pytest.raises(ValueError, match=r"Health\.status") as info:
        Health.decode(Health("arm-simulation", "bad").encode())
    assert isinstance(info.value, MessageError)
    assert (info.value.message, info.value.field) == ("Health", "status")


# ------------------------------------------------------------------------------------------------------------
# Sequence gate
# ------------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("seqs", "accepted", "counts"),
    [
        ([0, 1, 2, 3], [1, 1, 1, 1], (4, 0, 0, 0)),  # in order
        ([5, 9, 20], [1, 1, 1], (3, 0, 0, 0)),  # gaps are fine (losses)
        ([0, 1, 1, 2], [1, 1, 0, 1], (3, 1, 0, 0)),  # duplicate
        ([0, 2, 1, 3], [1, 1, 0, 1], (3, 0, 1, 0)),  # late message
        ([5000, 4000, 3999, 5001], [1, 0, 1, 1], (3, 0, 1, 1)),  # 1000 back is late, 1001 back a restart
        ([5000, 0, 1, 2], [1, 1, 1, 1], (4, 0, 0, 1)),  # sender restarted at 0
        ([7, 0, 0], [1, 1, 0], (2, 1, 0, 1)),  # restart, then a duplicate of 0
        ([0, 0], [1, 0], (1, 1, 0, 0)),  # repeated 0 is a duplicate, not a restart
        ([2**64 - 1, 0], [1, 1], (2, 0, 0, 1)),  # wrap-around counts as a restart
    ],
)
def test_sequence_gate(seqs, accepted, counts):
    gate = SequenceGate(restart_gap=1000)
    assert [int(gate.accept(seq)) for seq in seqs] == accepted
    assert gate.counts() == {**dict(zip(("accepted", "duplicates", "out_of_order", "restarts"), counts, strict=True)),
                             "jumps": 0}


def test_sequence_gate_streams_are_independent():
    gate = SequenceGate()
    assert gate.accept(10, "a") and gate.accept(3, "b")
    assert not gate.accept(9, "a")
    assert gate.accept(4, "b")
    assert gate.last_seq_ == {"a": 10, "b": 4}
    gate.reset("a")
    assert gate.accept(1, "a")
    gate.reset()
    assert gate.last_seq_ == {}


def test_sequence_gate_matches_brute_force(rng):
    # Compare with a direct transcription of the rules on a random stream with repeats, reorders and restarts.
    seqs = list(range(300))
    for i in rng.choice(300, size=40, replace=False):
        j = int(min(299, i + rng.integers(1, 5)))
        seqs[i], seqs[j] = seqs[j], seqs[i]
    seqs = [*seqs[:150], 0, 1, 2, *seqs[150:], *seqs[::37]]
    gate, last, expected = SequenceGate(restart_gap=50), None, []
    for seq in seqs:
        new = last is None or seq > last or (seq != last and (seq == 0 or seq < last - 50))
        expected.append(new)
        if new:
            last = seq
    assert [gate.accept(seq) for seq in seqs] == expected


def test_sequence_gate_refuses_absurd_jumps():
    gate = SequenceGate(max_jump=100)
    assert gate.accept(5) and not gate.accept(10**12) and not gate.accept(106)
    assert gate.last_seq_ == {"": 5}  # the refused jumps left the stream where it was
    assert gate.accept(105) and gate.accept(6, "other") and not gate.accept(2**64 - 1, "other")
    assert gate.counts()["jumps"] == 3 and gate.counts()["accepted"] == 3
    assert SequenceGate().max_jump == MAX_SEQ_JUMP
    with pytest.raises(ValueError, match=r"max_jump must be a positive int, got 0"):
        SequenceGate(max_jump=0)


def test_sequence_gate_validates_restart_gap():
    with pytest.raises(ValueError, match=r"restart_gap must be a non-negative int, got -1"):
        SequenceGate(restart_gap=-1)


def test_arm_state_boot_id_is_optional_and_bounded():
    state = ArmState("planar", [0.1, 0.2, 0.3], [0.0, 0.0, 0.0], boot_id="a" * 64)
    assert ArmState.decode(state.encode()).boot_id == "a" * 64
    data = msgpack.unpackb(state.encode())
    del data["boot_id"]  # an older sender
    assert ArmState.decode(msgpack.packb(data)).boot_id == ""
    data["boot_id"] = "a" * 65
    with pytest.raises(MessageError, match=r"ArmState\.boot_id: expected str of at most 64 characters"):
        ArmState.decode(msgpack.packb(data))


# ------------------------------------------------------------------------------------------------------------
# Properties over random messages: round trips, msgpack's own bytes, every invalid field refused by name
# ------------------------------------------------------------------------------------------------------------

TEXTS = ("", "a", "spacemouse", "é" * 40, "x" * 300, "日本語", "\x00")
INTS = (0, 1, 127, 128, 255, 256, 2**16, 2**32, 2**63 - 1)


def pick(rng, values):
    return values[int(rng.integers(len(values)))]  # not rng.choice, which would make 2**64 - 1 a float


def random_message(cls, rng):
    """A valid ``cls`` with random content: a random space (up to the largest), texts, ints at the range edges."""
    space = pick(rng, ["planar", "pose", f"euclidean-{int(rng.integers(1, 33))}"])
    n_tangent = space_dims(space)[1]
    text = lambda: pick(rng, TEXTS)  # noqa: E731
    count = lambda: pick(rng, INTS) * pick(rng, [1, -1])  # noqa: E731
    seq_or_none = lambda: pick(rng, [-1, 2**64 - 1, *INTS])  # noqa: E731
    header = {"seq": pick(rng, [2**64 - 1, *INTS]), "stamp_ns": pick(rng, [-(2**63), 2**63 - 1, *INTS])}
    status = pick(rng, [*StatusCode, 4242])
    counters = {f"c{i}": count() for i in range(int(rng.integers(0, 5)))}
    if cls is OperatorCommand:
        return cls(space, random_state(space, rng), random_spd(n_tangent, rng), enabled=bool(rng.integers(2)),
                   source=text(), **header)
    if cls is ArmState:
        return cls(space, random_state(space, rng), rng.normal(size=n_tangent), mode=pick(rng, ARM_MODES),
                   status=status, status_text=text(), reference_seq=seq_or_none(),
                   joint_positions=rng.normal(size=int(rng.integers(0, 20))), boot_id=text()[:64], **header)
    if cls is TaskFrames:
        n_frames = int(rng.integers(1, 5))
        return cls(space, [f"frame-{i}" for i in range(n_frames)], random_state(space, rng, n_rows=n_frames),
                   **header)
    if cls is FrameCommand:
        return cls(space, text() or "surface", random_state(space, rng), **header)
    if cls is ArmModeCommand:
        return cls(pick(rng, ARM_MODES), **header)
    if cls is Reference:
        return cls(space, random_state(space, rng), rng.normal(size=(n_tangent, n_tangent)),
                   rng.normal(size=(n_tangent, n_tangent)), rng.uniform(size=n_tangent), model_id=text(),
                   model_version=pick(rng, INTS), status=status, command_seq=seq_or_none(),
                   state_seq=seq_or_none(), **header)
    if cls is FusionStatus:
        return cls(status, text(), text(), pick(rng, INTS), counters, **header)
    if cls is ActiveModel:
        return cls.from_document(text() or "m", pick(rng, INTS), rng.bytes(int(rng.integers(0, 300))), **header)
    if cls is Health:
        return cls(text() or "arm-simulation", pick(rng, HEALTH_STATUSES), text(), float(rng.uniform(0, 1e6)),
                   counters, **header)
    raise AssertionError(cls)


@pytest.mark.parametrize("cls", MESSAGE_TYPES, ids=lambda cls: cls.__name__)
def test_random_messages_round_trip_in_msgpacks_own_bytes(cls, rng):
    for _ in range(200):
        message = random_message(cls, rng)
        payload = message.encode()
        decoded = cls.decode(payload)
        assert decoded == message
        assert decoded.encode() == payload
        # The bytes are those msgpack-python writes for the same map (the encoder before msgspec, and the format
        # of docs/protocol.md): integers in their smallest width, floats as float64, bin for bytes.
        assert msgpack.packb(msgpack.unpackb(payload, raw=False), use_bin_type=True) == payload


# Wire values of every msgpack type; a field refuses all those not of its own type, and every bin field refuses
# 12 bytes (no whole number of float64 values; not the document its hash names).
WRONG_VALUES = (None, True, 7, -1, 1.5, "text", b"\x00" * 12, [1.0], {"k": 1})


def _accepts_type(original, value):
    """Whether ``value`` is of the wire type of the field that holds ``original`` (a float field takes ints)."""
    if type(original) is float:
        return type(value) in (float, int)
    return type(value) is type(original)


@pytest.mark.parametrize(("name", "space"), ALL_CASES)
def test_every_field_refuses_every_other_type_by_name(name, space, rng):
    message = build(name, space, rng)
    for key, original in payload_map(message).items():
        for value in WRONG_VALUES:
            if _accepts_type(original, value) and type(value) is not bytes:
                continue
            data = payload_map(message)
            data[key] = value
            with pytest.raises(MessageError) as info:
                type(message).decode(repack(data))
            assert (info.value.message, info.value.field) == (name, key), (key, value, str(info.value))
            assert re.fullmatch(rf"{name}\.{key}: expected .+, got .+", str(info.value)), str(info.value)


@pytest.mark.parametrize(("name", "space"), ALL_CASES)
def test_every_required_field_is_named_when_missing(name, space, rng):
    message = build(name, space, rng)
    optional = {"boot_id", "document"}  # added after schema 1: a missing one takes its default
    for key in payload_map(message):
        data = payload_map(message)
        del data[key]
        if key in optional:
            assert type(message).decode(repack(data)) is not None
            continue
        with pytest.raises(MessageError, match=rf"^{name}\.{key}: expected .+, got nothing \(missing field\)$"):
            type(message).decode(repack(data))


def test_fuzzed_payloads_are_decoded_or_refused_with_a_field(rng):
    # Random corruptions of valid payloads: each is either a valid message or refused by a MessageError that names
    # the message, and a field unless the payload as a whole is broken; never the fast path's bare refusal.
    for _ in range(3000):
        message = build(str(rng.choice([n for n, _ in ALL_CASES])), str(rng.choice(SPACES)), rng)
        payload = bytearray(message.encode())
        for _ in range(int(rng.integers(1, 4))):
            payload[int(rng.integers(len(payload)))] = int(rng.integers(256))
        try:
            type(message).decode(bytes(payload))
        except MessageError as exc:
            assert exc.message == type(message).__name__
            assert "expected a valid message" not in str(exc), str(exc)
