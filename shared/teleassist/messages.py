"""Messages exchanged over Zenoh, one dataclass each, encoded with msgpack.

Every message is a msgpack map. Its first four entries form the header:

========== ============ ===========================================================================
key        msgpack type meaning
========== ============ ===========================================================================
type       str          the message name (``"Reference"``); decode rejects any other
schema     int          schema version, :data:`SCHEMA_VERSION`; decode rejects a newer one
seq        int (uint64) sender-side sequence number, per stream, starting at 0, +1 per message
stamp_ns   int (int64)  sender's wall clock in ns since the Unix epoch (informative only)
========== ============ ===========================================================================

The message's own fields follow, under their attribute names. Arrays are float64, sent as a msgpack
``bin`` holding the little-endian IEEE 754 values in row-major (C) order; their shape is fixed by the message
definition and its size fields (the state space, the number of names, ...), never sent. Unknown keys are
ignored, so a newer sender may add fields without breaking older receivers. ``docs/protocol.md`` describes
the same schema for clients in other languages.

``decode`` validates everything (types, byte lengths, finiteness, shapes, unit quaternions, symmetric positive
definite covariances, ranges) and raises one error type, :class:`MessageError`, naming the message, the field,
what was expected and what arrived. ``encode`` only checks array shapes: the receiver is the one that must not
trust its input. Both are on the path of every command, state and reference (1 kHz each), so the checks are
vectorised and the text of an error is only built when a check fails: a message's arrays are decoded, checked for
finiteness and copied in one NumPy pass, an exactly symmetric covariance is recognised by its bytes and factorised
once by LAPACK, and each thread reuses one msgpack packer.

Examples
--------
>>> msg = ArmModeCommand("hold", seq=3)
>>> ArmModeCommand.decode(msg.encode()).mode
'hold'
"""

from __future__ import annotations

import functools
import hashlib
import math
import re
import sys
import threading
import time
from collections.abc import Hashable
from dataclasses import dataclass, field, fields
from enum import IntEnum
from typing import Any, NoReturn, Self

import msgpack
import numpy as np
from scipy.linalg import lapack

__all__ = [
    "ARM_MODES",
    "HEALTH_STATUSES",
    "MAX_BOOT_ID_LENGTH",
    "MAX_EUCLIDEAN_DIM",
    "MAX_SEQ_JUMP",
    "MESSAGE_TYPES",
    "SCHEMA_VERSION",
    "STATUS_TEXT",
    "ActiveModel",
    "ArmModeCommand",
    "ArmState",
    "FrameCommand",
    "FusionStatus",
    "Health",
    "Message",
    "MessageError",
    "OperatorCommand",
    "Reference",
    "SequenceGate",
    "StatusCode",
    "TaskFrames",
    "space_dims",
    "status_text",
]

#: Schema version written by :meth:`Message.encode`; :meth:`Message.decode` rejects larger ones.
SCHEMA_VERSION = 1

#: Largest ``n`` accepted in an ``"euclidean-<n>"`` state space.
MAX_EUCLIDEAN_DIM = 1024

#: Longest accepted ``ArmState.boot_id``.
MAX_BOOT_ID_LENGTH = 64

#: Arm modes: follow the reference (``track``), gravity-compensated and compliant (``free``), keep the current
#: pose (``hold``).
ARM_MODES: tuple[str, ...] = ("track", "free", "hold")

#: Values of :attr:`Health.status`.
HEALTH_STATUSES: tuple[str, ...] = ("ok", "degraded", "error")

# A pose-space quaternion whose norm is within this of 1 is kept bit for bit; within the second bound it is
# renormalised on decode; beyond it the message is rejected.
_QUATERNION_UNIT_TOL = 1e-6
_QUATERNION_NORMALISE_TOL = 1e-3
# Largest accepted asymmetry of an operator covariance, relative to its largest entry.
_SYMMETRY_RTOL = 1e-8

_UINT64_MAX = 2**64 - 1
_INT64_MIN = -(2**63)
_INT64_MAX = 2**63 - 1
_INT32_MAX = 2**31 - 1

# The wire's float64 arrays are little-endian: on a little-endian host a C-contiguous float64 array's own bytes are
# the wire bytes, and decoded arrays need no byte swap.
_F8 = np.dtype("<f8")
_NATIVE_IS_WIRE = sys.byteorder == "little"


class StatusCode(IntEnum):
    """Status of the assistance and of the arm.

    Codes 0 to 6 follow MoveIt Servo's ``StatusCode``; 100 and above are teleassist's own. A receiver that
    meets an unknown code keeps it as a plain ``int`` (see :func:`status_text`).
    """

    NO_WARNING = 0
    DECELERATE_FOR_APPROACHING_SINGULARITY = 1
    HALT_FOR_SINGULARITY = 2
    DECELERATE_FOR_COLLISION = 3
    HALT_FOR_COLLISION = 4
    JOINT_BOUND = 5
    DECELERATE_FOR_LEAVING_SINGULARITY = 6
    STALE_COMMAND = 100
    NO_MODEL = 101
    HOLDING = 102
    STALE_REFERENCE = 103
    EFFORT_LIMIT = 104
    OPERATOR_PAUSED = 105
    STALE_STATE = 106
    MODEL_ERROR = 107
    REFERENCE_REFUSED = 108
    STATE_DISCONTINUITY = 109


#: Short description of each :class:`StatusCode`.
STATUS_TEXT: dict[StatusCode, str] = {
    StatusCode.NO_WARNING: "ok",
    StatusCode.DECELERATE_FOR_APPROACHING_SINGULARITY: "slowing down: approaching a singularity",
    StatusCode.HALT_FOR_SINGULARITY: "halted: too close to a singularity",
    StatusCode.DECELERATE_FOR_COLLISION: "slowing down: close to a collision",
    StatusCode.HALT_FOR_COLLISION: "halted: collision imminent",
    StatusCode.JOINT_BOUND: "a joint is at its position or velocity limit",
    StatusCode.DECELERATE_FOR_LEAVING_SINGULARITY: "slowing down: leaving a singularity",
    StatusCode.STALE_COMMAND: "holding: no fresh operator command",
    StatusCode.NO_MODEL: "no task model loaded: operator input passed through",
    StatusCode.HOLDING: "holding the current pose",
    StatusCode.STALE_REFERENCE: "holding: no fresh reference",
    StatusCode.EFFORT_LIMIT: "joint efforts saturated",
    StatusCode.OPERATOR_PAUSED: "operator released the dead-man switch",
    StatusCode.STALE_STATE: "holding: no fresh arm state",
    StatusCode.MODEL_ERROR: "the task model failed: operator input passed through",
    StatusCode.REFERENCE_REFUSED: "holding: a reference was refused or its step undone",
    StatusCode.STATE_DISCONTINUITY: "holding: the arm's state jumped (a restarted arm?); re-engage to go on",
}

_STATUS_BY_VALUE: dict[int, StatusCode] = {int(code): code for code in StatusCode}


def status_text(status: int) -> str:
    """Short description of a status code, also for codes this version does not know.

    Parameters
    ----------
    status : int
        A :class:`StatusCode` value.

    Returns
    -------
    text : str
        ``STATUS_TEXT[status]``, or ``"unknown status <n>"``.
    """
    code = _STATUS_BY_VALUE.get(int(status))
    return STATUS_TEXT[code] if code is not None else f"unknown status {int(status)}"


class MessageError(ValueError):
    """A payload that is not a valid message.

    Parameters
    ----------
    text : str
        ``"<Message>.<field>: expected <what>, got <what arrived>"``.
    message : str or None
        The message name, e.g. ``"Reference"``.
    field : str or None
        The offending field, or None when the payload as a whole is wrong.
    """

    def __init__(self, text: str, *, message: str | None = None, field: str | None = None) -> None:
        super().__init__(text)
        self.message = message
        self.field = field


def _fail(message: str, field_name: str | None, expected: str, got: str) -> NoReturn:
    where = f"{message}.{field_name}" if field_name else message
    raise MessageError(f"{where}: expected {expected}, got {got}", message=message, field=field_name)


def _describe(value: Any) -> str:
    """Type and short value of something that arrived, for error messages."""
    if isinstance(value, bytes | bytearray | memoryview):
        return f"bin of {len(value)} bytes"
    if isinstance(value, list | tuple):
        return f"array of {len(value)} items"
    if isinstance(value, dict):
        return f"map of {len(value)} entries"
    text = repr(value)
    if len(text) > 100:
        text = text[:97] + "..."
    return f"{type(value).__name__} {text}"


# ----------------------------------------------------------------------------------------------------------
# State spaces
# ----------------------------------------------------------------------------------------------------------

_EUCLIDEAN = re.compile(r"euclidean-([1-9][0-9]{0,5})")
_SPACES_FIXED = {"planar": (3, 3), "pose": (7, 6)}
_SPACE_EXPECTED = f"'planar', 'pose' or 'euclidean-<n>' with 1 <= n <= {MAX_EUCLIDEAN_DIM}"


@functools.lru_cache(maxsize=128)
def _space_dims(space: str) -> tuple[int, int]:
    dims = _SPACES_FIXED.get(space)
    if dims is not None:
        return dims
    match = _EUCLIDEAN.fullmatch(space)
    if match is not None and int(match.group(1)) <= MAX_EUCLIDEAN_DIM:
        n = int(match.group(1))
        return n, n
    raise ValueError(f"state space: expected {_SPACE_EXPECTED}, got {space!r}")


def space_dims(space: str) -> tuple[int, int]:
    """Ambient and tangent sizes of a state space (see ``docs/conventions.md``).

    Parameters
    ----------
    space : str
        ``"planar"`` (x, y, angle), ``"pose"`` (p xyz, quaternion w x y z) or ``"euclidean-<n>"``.

    Returns
    -------
    n_ambient : int
        Length of a state vector: 3, 7 or n.
    n_tangent : int
        Length of a tangent vector (rows of a covariance): 3, 6 or n.

    Raises
    ------
    ValueError
        If ``space`` names no known state space.
    """
    if not isinstance(space, str):
        raise ValueError(f"state space: expected {_SPACE_EXPECTED}, got {_describe(space)}")
    return _space_dims(space)


# ----------------------------------------------------------------------------------------------------------
# Decoding helpers
# ----------------------------------------------------------------------------------------------------------

_MISSING = "nothing (missing field)"
_ABSENT = object()


class _Reader:
    """Typed access to the fields of one decoded msgpack map, failing with :class:`MessageError`.

    The expectation text of an error is only built when a check fails: decoding is on the hot path.
    """

    __slots__ = ("data", "message")

    def __init__(self, message: str, data: dict) -> None:
        self.message = message
        self.data = data

    def fail(self, name: str, expected: str, value: Any) -> NoReturn:
        got = _MISSING if value is _ABSENT else _describe(value)
        _fail(self.message, name, expected, got)

    def integer(self, name: str, low: int, high: int) -> int:
        value = self.data.get(name, _ABSENT)
        if type(value) is not int or not low <= value <= high:
            self.fail(name, f"int in [{low}, {high}]", value)
        return value

    def status(self, name: str) -> int:
        value = self.integer(name, 0, _INT32_MAX)
        return _STATUS_BY_VALUE.get(value, value)

    def number(self, name: str, low: float = -math.inf) -> float:
        value = self.data.get(name, _ABSENT)
        if type(value) not in (float, int) or not (math.isfinite(value) and value >= low):
            self.fail(name, f"finite float >= {low}" if low > -math.inf else "finite float", value)
        return float(value)

    def boolean(self, name: str) -> bool:
        value = self.data.get(name, _ABSENT)
        if type(value) is not bool:
            self.fail(name, "bool", value)
        return value

    def text(self, name: str, *, nonempty: bool = False) -> str:
        value = self.data.get(name, _ABSENT)
        if type(value) is not str or (nonempty and not value):
            self.fail(name, "non-empty str" if nonempty else "str", value)
        return value

    def short_text(self, name: str, max_length: int) -> str:
        value = self.data.get(name, _ABSENT)
        if type(value) is not str or len(value) > max_length:
            self.fail(name, f"str of at most {max_length} characters", value)
        return value

    def choice(self, name: str, choices: tuple[str, ...]) -> str:
        value = self.data.get(name, _ABSENT)
        if type(value) is not str or value not in choices:
            self.fail(name, "one of " + ", ".join(repr(c) for c in choices), value)
        return value

    def binary(self, name: str) -> bytes:
        value = self.data.get(name, _ABSENT)
        if type(value) is not bytes:
            self.fail(name, "bin", value)
        return value

    def counters(self, name: str) -> dict[str, int]:
        expected = "map of str to int"
        value = self.data.get(name, _ABSENT)
        if type(value) is not dict:
            self.fail(name, expected, value)
        for key, count in value.items():
            if type(key) is not str or type(count) is not int:
                _fail(self.message, name, expected, f"entry {_describe(key)}: {_describe(count)}")
        return value

    def names(self, name: str) -> list[str]:
        expected = "non-empty array of unique non-empty str"
        value = self.data.get(name, _ABSENT)
        if type(value) is not list or not value:
            self.fail(name, expected, value)
        for i, item in enumerate(value):
            if type(item) is not str or not item:
                _fail(self.message, name, expected, f"item {i}: {_describe(item)}")
        if len(set(value)) != len(value):
            duplicates = sorted({n for n in value if value.count(n) > 1})
            _fail(self.message, name, expected, f"duplicates {duplicates}")
        return value

    def space(self, name: str = "space") -> tuple[str, int, int]:
        value = self.data.get(name, _ABSENT)
        if type(value) is not str:
            self.fail(name, _SPACE_EXPECTED, value)
        try:
            n_ambient, n_tangent = _space_dims(value)
        except ValueError:
            self.fail(name, _SPACE_EXPECTED, value)
        return value, n_ambient, n_tangent

    def _bin_field(self, name: str, shape: tuple[int, ...] | None) -> tuple[bytes, tuple[int, ...]]:
        """The bytes of a float64 array field after the type and length checks, and the array's shape."""
        value = self.data.get(name, _ABSENT)
        if type(value) is not bytes:
            self.fail(name, f"bin of {_values_text(shape)}", value)
        n_bytes = len(value)
        if shape is None:
            if n_bytes % 8:
                _fail(self.message, name, _values_text(shape), f"{n_bytes} bytes")
            return value, (n_bytes // 8,)
        if n_bytes != 8 * math.prod(shape):
            got = f"{n_bytes // 8} float64 values" if n_bytes % 8 == 0 else f"{n_bytes} bytes"
            _fail(self.message, name, _values_text(shape), got)
        return value, shape

    def array(self, name: str, shape: tuple[int, ...] | None) -> np.ndarray:
        """A float64 array of a fixed ``shape``, or of any length when ``shape`` is None."""
        return self.arrays((name, shape))[0]

    def arrays(self, *specs: tuple[str, tuple[int, ...] | None]) -> list[np.ndarray]:
        """Float64 arrays ``(name, shape)`` (shape None: any length), checked and copied in one vectorised pass.

        The fields' bytes are joined and go through one ``frombuffer``, one count of the finite values and one
        copy, whatever the number and size of the arrays (per-call overhead dominates at these sizes); the field
        and index of a non-finite value are only looked for when there is one. The arrays are writable, native
        byte order views of that copy.
        """
        chunks, shapes = [], []
        for name, shape in specs:
            chunk, shape = self._bin_field(name, shape)
            chunks.append(chunk)
            shapes.append(shape)
        flat = np.frombuffer(chunks[0] if len(chunks) == 1 else b"".join(chunks), dtype=_F8)
        if np.count_nonzero(np.isfinite(flat)) != flat.shape[0]:
            self._fail_non_finite(specs, chunks, shapes)
        values = flat.astype(np.float64)  # a copy: writable, native byte order
        arrays, start = [], 0
        for chunk, shape in zip(chunks, shapes, strict=True):
            stop = start + len(chunk) // 8
            part = values[start:stop]
            arrays.append(part if len(shape) == 1 else part.reshape(shape))
            start = stop
        return arrays

    def _fail_non_finite(
        self, specs: tuple[tuple[str, Any], ...], chunks: list[bytes], shapes: list[tuple[int, ...]]
    ) -> NoReturn:
        for (name, _), chunk, shape in zip(specs, chunks, shapes, strict=True):
            array = np.frombuffer(chunk, dtype=_F8).reshape(shape)
            bad = np.argwhere(~np.isfinite(array))
            if len(bad):
                index = tuple(int(i) for i in bad[0])
                _fail(self.message, name, "finite values", f"{array[index]} at index {index}")
        raise AssertionError("unreachable: a non-finite value was counted but not found")


def _values_text(shape: tuple[int, ...] | None) -> str:
    if shape is None:
        return "a multiple of 8 bytes (float64 values)"
    return f"{math.prod(shape)} float64 values for shape {shape}"


def _check_quaternions(message: str, name: str, poses: np.ndarray) -> None:
    """Check and, if slightly off, renormalise in place the quaternions of pose-space state vectors.

    A plain Python loop: there are one to a few rows, where NumPy's per-call overhead dominates.

    Parameters
    ----------
    poses : ndarray of shape (7,) or (n_frames, 7)
        ``(x, y, z, qw, qx, qy, qz)`` rows.
    """
    rows = poses.reshape(-1, 7)
    for i, (_, _, _, w, x, y, z) in enumerate(rows.tolist()):
        norm = math.sqrt(w * w + x * x + y * y + z * z)
        deviation = abs(norm - 1.0)
        if deviation > _QUATERNION_NORMALISE_TOL:
            row = "" if poses.ndim == 1 else f" in row {i}"
            _fail(
                message,
                name,
                f"a unit quaternion (w, x, y, z) at indices 3:7 (|norm - 1| <= {_QUATERNION_NORMALISE_TOL})",
                f"norm {norm:.9g}{row}",
            )
        if deviation > _QUATERNION_UNIT_TOL:
            rows[i, 3:7] /= norm


def _check_spd(message: str, name: str, matrix: np.ndarray, wire: bytes) -> None:
    """Check that a covariance is symmetric positive definite; symmetrise it in place.

    Parameters
    ----------
    matrix : ndarray of shape (n, n)
        The decoded (finite) matrix.
    wire : bytes
        Its bytes as received: the matrix is exactly symmetric when its transpose has the same bytes, the common
        case, which then skips the tolerance check and the symmetrisation (both leave it unchanged).
    """
    if matrix.T.tobytes() != wire:
        asymmetry = np.abs(matrix - matrix.T)
        scale = float(np.abs(matrix).max())
        if asymmetry.max() > _SYMMETRY_RTOL * scale:
            index = tuple(int(i) for i in np.unravel_index(np.argmax(asymmetry), matrix.shape))
            _fail(
                message,
                name,
                f"a symmetric matrix (|C - C^T| <= {_SYMMETRY_RTOL:g} max|C|)",
                f"asymmetry {asymmetry[index]:.6g} at {index} with max|C| = {scale:.6g}",
            )
        # (C + C^T) / 2 leaves an exactly symmetric matrix bit for bit unchanged.
        matrix += matrix.T
        matrix *= 0.5
    # LAPACK's Cholesky factorisation (what np.linalg.cholesky calls, without its per-call overhead) succeeds
    # (info == 0) exactly when the symmetric matrix is positive definite; info > 0 names the first leading minor
    # that is not. The C-order matrix is passed as its Fortran-order transpose, the same symmetric matrix.
    _, info = lapack.dpotrf(matrix.T, lower=1, clean=0)
    if info != 0:
        smallest = float(np.linalg.eigvalsh(matrix)[0])
        _fail(message, name, "a positive definite matrix", f"smallest eigenvalue {smallest:.6g}")


def _check_unit_interval(message: str, name: str, values: np.ndarray) -> None:
    items = values.tolist()
    if items and (min(items) < 0.0 or max(items) > 1.0):
        for i, value in enumerate(items):
            if not 0.0 <= value <= 1.0:
                _fail(message, name, "values in [0, 1]", f"{value:.6g} at index {i}")


def _bin(message: str, name: str, value: Any, shape: tuple[int, ...] | None) -> bytes:
    """Little-endian float64 row-major bytes of ``value``, after checking its shape (None: any 1-D)."""
    if type(value) is np.ndarray and value.dtype == np.float64:
        array = value  # the usual case: no conversion
    else:
        array = np.asarray(value, dtype=np.float64)
    if (shape is None and array.ndim != 1) or (shape is not None and array.shape != shape):
        expected = "a 1-D array" if shape is None else f"shape {shape}"
        raise MessageError(
            f"{message}.{name}: expected {expected}, got shape {array.shape} (cannot encode)",
            message=message,
            field=name,
        )
    if _NATIVE_IS_WIRE:
        return array.tobytes()  # C order, whatever the array's layout
    return array.astype(_F8).tobytes()


_packers = threading.local()


def _pack(data: dict) -> bytes:
    """``msgpack.packb(data, use_bin_type=True)`` with one reused packer per thread (building one costs more
    than packing a small message)."""
    packer = getattr(_packers, "packer", None)
    if packer is None:
        packer = _packers.packer = msgpack.Packer(use_bin_type=True)
    return packer.pack(data)


def _unpack(message: str, payload: Any) -> dict:
    try:
        data = msgpack.unpackb(payload, raw=False)
    except (ValueError, TypeError) as exc:
        _fail(message, None, "a msgpack map", f"undecodable bytes ({type(exc).__name__}: {exc})")
    if type(data) is not dict:
        _fail(message, None, "a msgpack map", _describe(data))
    return data


# ----------------------------------------------------------------------------------------------------------
# Messages
# ----------------------------------------------------------------------------------------------------------


@dataclass(eq=False)
class Message:
    """Base of every message: the header fields and the msgpack round trip.

    Parameters
    ----------
    seq : int, default=0
        Sender-side sequence number (uint64), per stream: start at 0, add 1 per message.
    stamp_ns : int, default=time.time_ns()
        Sender's wall clock in ns since the Unix epoch. Informative only: watchdogs use the receiver's clock.
    schema : int, default=SCHEMA_VERSION
        Schema version.

    Notes
    -----
    Equality compares every field, arrays exactly (``np.array_equal``).
    """

    seq: int = field(default=0, kw_only=True)
    stamp_ns: int = field(default_factory=time.time_ns, kw_only=True)
    schema: int = field(default=SCHEMA_VERSION, kw_only=True)

    def encode(self) -> bytes:
        """Serialise to msgpack bytes (header first, then the fields in definition order).

        Returns
        -------
        payload : bytes

        Raises
        ------
        MessageError
            If an array does not have the shape the message definition gives it.
        """
        data = {
            "type": type(self).__name__,
            "schema": int(self.schema),
            "seq": int(self.seq),
            "stamp_ns": int(self.stamp_ns),
        }
        self._put_fields(data)
        return _pack(data)

    @classmethod
    def decode(cls, payload: bytes | bytearray | memoryview) -> Self:
        """Parse and validate msgpack bytes.

        Parameters
        ----------
        payload : bytes-like
            What :meth:`encode` produced, possibly from another language.

        Returns
        -------
        message : Message
            A new instance; its arrays are writable float64 copies.

        Raises
        ------
        MessageError
            If the payload is not msgpack, not a map, of a newer schema, another message type, or if a field
            is missing, of the wrong type, size or range.
        """
        name = cls.__name__
        reader = _Reader(name, _unpack(name, payload))
        schema = reader.data.get("schema", _ABSENT)
        if type(schema) is not int or schema < 1:
            reader.fail("schema", f"int in [1, {SCHEMA_VERSION}]", schema)
        if schema > SCHEMA_VERSION:
            _fail(
                name,
                "schema",
                f"schema version <= {SCHEMA_VERSION}",
                f"{schema} (the sender is newer: upgrade this receiver)",
            )
        kind = reader.data.get("type", _ABSENT)
        if kind != name:
            reader.fail("type", repr(name), kind)
        header = {
            "seq": reader.integer("seq", 0, _UINT64_MAX),
            "stamp_ns": reader.integer("stamp_ns", _INT64_MIN, _INT64_MAX),
            "schema": schema,
        }
        return cls._from_reader(reader, header)

    def _put_fields(self, data: dict) -> None:
        raise NotImplementedError

    @classmethod
    def _from_reader(cls, reader: _Reader, header: dict) -> Self:
        raise NotImplementedError

    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        for f in fields(self):
            a, b = getattr(self, f.name), getattr(other, f.name)
            if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
                if not np.array_equal(a, b):
                    return False
            elif a != b:
                return False
        return True

    __hash__ = None  # type: ignore[assignment]  # mutable, compared by value


def _empty() -> np.ndarray:
    return np.zeros(0)


@dataclass(eq=False)
class OperatorCommand(Message):
    """The operator's Gaussian: where the operator wants the tool, and how firmly.

    Parameters
    ----------
    space : str
        State space (``"planar"``, ``"pose"``, ``"euclidean-<n>"``).
    pose : ndarray of shape (n_ambient,)
        Commanded tool state in the world frame (pose: ``x y z qw qx qy qz``).
    covariance : ndarray of shape (n_tangent, n_tangent)
        Symmetric positive definite covariance of the operator's input in tangent coordinates at ``pose``
        (its inverse is the operator's weight in the product of Gaussians, paper eq. 8).
    enabled : bool, default=True
        Dead-man switch: False means the operator lets go.
    source : str, default=""
        Input device or client name (informative).
    """

    space: str
    pose: np.ndarray
    covariance: np.ndarray
    enabled: bool = True
    source: str = ""

    def _put_fields(self, data: dict) -> None:
        n_ambient, n_tangent = space_dims(self.space)
        name = type(self).__name__
        data["space"] = self.space
        data["pose"] = _bin(name, "pose", self.pose, (n_ambient,))
        data["covariance"] = _bin(name, "covariance", self.covariance, (n_tangent, n_tangent))
        data["enabled"] = bool(self.enabled)
        data["source"] = self.source

    @classmethod
    def _from_reader(cls, r: _Reader, header: dict) -> Self:
        space, n_ambient, n_tangent = r.space()
        pose, covariance = r.arrays(("pose", (n_ambient,)), ("covariance", (n_tangent, n_tangent)))
        if space == "pose":
            _check_quaternions(r.message, "pose", pose)
        _check_spd(r.message, "covariance", covariance, r.data["covariance"])
        return cls(space, pose, covariance, enabled=r.boolean("enabled"), source=r.text("source"), **header)


@dataclass(eq=False)
class ArmState(Message):
    """State of the arm's tool.

    Parameters
    ----------
    space : str
        State space.
    pose : ndarray of shape (n_ambient,)
        Tool state in the world frame.
    velocity : ndarray of shape (n_tangent,)
        Tool velocity in the world frame: linear (m/s) then angular (rad/s).
    mode : {"track", "free", "hold"}, default="track"
        Current arm mode.
    status : int, default=StatusCode.NO_WARNING
        A :class:`StatusCode`.
    status_text : str, default=""
        Human-readable detail.
    reference_seq : int, default=-1
        ``seq`` of the last ``Reference`` applied, -1 if none.
    joint_positions : ndarray of shape (n_q,), default=empty
        Joint positions in rad (may be empty); the joint names are not sent.
    boot_id : str, default=""
        Identifier of the arm's run, new at every start (at most :data:`MAX_BOOT_ID_LENGTH` characters; ""
        if unknown, and when the field is missing): a receiver that sees it change knows the arm restarted.
    """

    space: str
    pose: np.ndarray
    velocity: np.ndarray
    mode: str = "track"
    status: int = StatusCode.NO_WARNING
    status_text: str = ""
    reference_seq: int = -1
    joint_positions: np.ndarray = field(default_factory=_empty)
    boot_id: str = ""

    def _put_fields(self, data: dict) -> None:
        n_ambient, n_tangent = space_dims(self.space)
        name = type(self).__name__
        data["space"] = self.space
        data["pose"] = _bin(name, "pose", self.pose, (n_ambient,))
        data["velocity"] = _bin(name, "velocity", self.velocity, (n_tangent,))
        data["mode"] = self.mode
        data["status"] = int(self.status)
        data["status_text"] = self.status_text
        data["reference_seq"] = int(self.reference_seq)
        data["joint_positions"] = _bin(name, "joint_positions", self.joint_positions, None)
        data["boot_id"] = self.boot_id

    @classmethod
    def _from_reader(cls, r: _Reader, header: dict) -> Self:
        space, n_ambient, n_tangent = r.space()
        pose, velocity, joint_positions = r.arrays(
            ("pose", (n_ambient,)), ("velocity", (n_tangent,)), ("joint_positions", None)
        )
        if space == "pose":
            _check_quaternions(r.message, "pose", pose)
        return cls(
            space,
            pose,
            velocity,
            mode=r.choice("mode", ARM_MODES),
            status=r.status("status"),
            status_text=r.text("status_text"),
            reference_seq=r.integer("reference_seq", -1, _UINT64_MAX),
            joint_positions=joint_positions,
            boot_id=r.short_text("boot_id", MAX_BOOT_ID_LENGTH) if "boot_id" in r.data else "",
            **header,
        )


@dataclass(eq=False)
class TaskFrames(Message):
    """Current poses of the task frames (paper eq. 1), e.g. the start and the surface.

    Parameters
    ----------
    space : str
        State space of the frames (the same as the tool's).
    names : list of str
        Unique, non-empty frame names, ``n_frames`` of them.
    poses : ndarray of shape (n_frames, n_ambient)
        Frame ``j``'s pose in the world frame in row ``j``.
    """

    space: str
    names: list[str]
    poses: np.ndarray

    def _put_fields(self, data: dict) -> None:
        n_ambient, _ = space_dims(self.space)
        name = type(self).__name__
        data["space"] = self.space
        data["names"] = list(self.names)
        data["poses"] = _bin(name, "poses", self.poses, (len(self.names), n_ambient))

    @classmethod
    def _from_reader(cls, r: _Reader, header: dict) -> Self:
        space, n_ambient, _ = r.space()
        names = r.names("names")
        poses = r.array("poses", (len(names), n_ambient))
        if space == "pose":
            _check_quaternions(r.message, "poses", poses)
        return cls(space, names, poses, **header)


@dataclass(eq=False)
class FrameCommand(Message):
    """Request to move one task frame (e.g. the surface) in the simulation.

    Parameters
    ----------
    space : str
        State space.
    name : str
        Name of the frame, one of ``TaskFrames.names``.
    pose : ndarray of shape (n_ambient,)
        New pose of the frame in the world frame.
    """

    space: str
    name: str
    pose: np.ndarray

    def _put_fields(self, data: dict) -> None:
        n_ambient, _ = space_dims(self.space)
        data["space"] = self.space
        data["name"] = self.name
        data["pose"] = _bin(type(self).__name__, "pose", self.pose, (n_ambient,))

    @classmethod
    def _from_reader(cls, r: _Reader, header: dict) -> Self:
        space, n_ambient, _ = r.space()
        name = r.text("name", nonempty=True)
        pose = r.array("pose", (n_ambient,))
        if space == "pose":
            _check_quaternions(r.message, "pose", pose)
        return cls(space, name, pose, **header)


@dataclass(eq=False)
class ArmModeCommand(Message):
    """Switch the arm's mode.

    Parameters
    ----------
    mode : {"track", "free", "hold"}
    """

    mode: str

    def _put_fields(self, data: dict) -> None:
        data["mode"] = self.mode

    @classmethod
    def _from_reader(cls, r: _Reader, header: dict) -> Self:
        return cls(r.choice("mode", ARM_MODES), **header)


@dataclass(eq=False)
class Reference(Message):
    """The fused reference and its tracking gains, for the arm's controller.

    Parameters
    ----------
    space : str
        State space.
    pose : ndarray of shape (n_ambient,)
        Reference tool state in the world frame: the mean of the product of the operator's and the model's
        Gaussians (paper eqs. 8-9).
    stiffness : ndarray of shape (n_tangent, n_tangent)
        Position gain of the infinite-horizon LQR (paper eq. 10) for a unit-mass double integrator, in 1/s^2,
        world frame, acting on the tangent error ``log_world(pose, x)``.
    damping : ndarray of shape (n_tangent, n_tangent)
        Velocity gain, in 1/s, world frame.
    authority : ndarray of shape (n_tangent,)
        Share of the learned model versus the operator per tangent degree of freedom, each in [0, 1]
        (0: operator only).
    model_id : str, default=""
        Identifier of the task model used, "" if none.
    model_version : int, default=0
        Version of that model, 0 if none.
    status : int, default=StatusCode.NO_WARNING
        A :class:`StatusCode`.
    command_seq : int, default=-1
        ``seq`` of the ``OperatorCommand`` fused, -1 if none.
    state_seq : int, default=-1
        ``seq`` of the ``ArmState`` used, -1 if none.
    """

    space: str
    pose: np.ndarray
    stiffness: np.ndarray
    damping: np.ndarray
    authority: np.ndarray
    model_id: str = ""
    model_version: int = 0
    status: int = StatusCode.NO_WARNING
    command_seq: int = -1
    state_seq: int = -1

    def _put_fields(self, data: dict) -> None:
        n_ambient, n_tangent = space_dims(self.space)
        name = type(self).__name__
        data["space"] = self.space
        data["pose"] = _bin(name, "pose", self.pose, (n_ambient,))
        data["stiffness"] = _bin(name, "stiffness", self.stiffness, (n_tangent, n_tangent))
        data["damping"] = _bin(name, "damping", self.damping, (n_tangent, n_tangent))
        data["authority"] = _bin(name, "authority", self.authority, (n_tangent,))
        data["model_id"] = self.model_id
        data["model_version"] = int(self.model_version)
        data["status"] = int(self.status)
        data["command_seq"] = int(self.command_seq)
        data["state_seq"] = int(self.state_seq)

    @classmethod
    def _from_reader(cls, r: _Reader, header: dict) -> Self:
        space, n_ambient, n_tangent = r.space()
        pose, stiffness, damping, authority = r.arrays(
            ("pose", (n_ambient,)),
            ("stiffness", (n_tangent, n_tangent)),
            ("damping", (n_tangent, n_tangent)),
            ("authority", (n_tangent,)),
        )
        if space == "pose":
            _check_quaternions(r.message, "pose", pose)
        _check_unit_interval(r.message, "authority", authority)
        return cls(
            space,
            pose,
            stiffness,
            damping,
            authority,
            model_id=r.text("model_id"),
            model_version=r.integer("model_version", 0, _INT64_MAX),
            status=r.status("status"),
            command_seq=r.integer("command_seq", -1, _UINT64_MAX),
            state_seq=r.integer("state_seq", -1, _UINT64_MAX),
            **header,
        )


@dataclass(eq=False)
class FusionStatus(Message):
    """Status of the assistance-fusion loop.

    Parameters
    ----------
    status : int
        A :class:`StatusCode`.
    status_text : str, default=""
        Human-readable detail.
    model_id : str, default=""
        Task model in use, "" if none.
    model_version : int, default=0
        Its version, 0 if none.
    counters : dict of str to int, default={}
        Loop counters (ticks, stale commands, rejected messages, ...).
    """

    status: int
    status_text: str = ""
    model_id: str = ""
    model_version: int = 0
    counters: dict[str, int] = field(default_factory=dict)

    def _put_fields(self, data: dict) -> None:
        data["status"] = int(self.status)
        data["status_text"] = self.status_text
        data["model_id"] = self.model_id
        data["model_version"] = int(self.model_version)
        data["counters"] = {str(k): int(v) for k, v in self.counters.items()}

    @classmethod
    def _from_reader(cls, r: _Reader, header: dict) -> Self:
        return cls(
            r.status("status"),
            status_text=r.text("status_text"),
            model_id=r.text("model_id"),
            model_version=r.integer("model_version", 0, _INT64_MAX),
            counters=r.counters("counters"),
            **header,
        )


_SHA256_HEX = re.compile(r"[0-9a-fA-F]{64}")


@dataclass(eq=False)
class ActiveModel(Message):
    """Announcement of the active task model: which model, and the digest of its file.

    An announcement is a hint, not a trusted source: assistance-fusion takes only ``model_id``, ``model_version``,
    ``sha256`` and ``stamp_ns`` from it, checks them with model-training's REST API and fetches the file from there
    (whoever can put on the key could otherwise hand the arm a crafted model). ``document`` may still carry the
    file, for other listeners.

    Parameters
    ----------
    model_id : str, default=""
        Identifier of the model; "" means "no active model" (then ``sha256`` must be "").
    model_version : int, default=0
        Version, 0 if none.
    sha256 : str, default=""
        Hex SHA-256 of the model file's bytes (64 characters), as model-training gives it; or "".
    document : bytes, default=b""
        The model file's bytes, or empty. When both are given, decode verifies ``sha256`` against it.

    See Also
    --------
    ActiveModel.from_document : builds one with the hash filled in.
    """

    model_id: str = ""
    model_version: int = 0
    sha256: str = ""
    document: bytes = b""

    @classmethod
    def from_document(cls, model_id: str, model_version: int, document: bytes, **header: int) -> Self:
        """An announcement of ``document`` with its SHA-256 computed."""
        sha256 = hashlib.sha256(document).hexdigest() if document else ""
        return cls(model_id, model_version, sha256, bytes(document), **header)

    def _put_fields(self, data: dict) -> None:
        data["model_id"] = self.model_id
        data["model_version"] = int(self.model_version)
        data["sha256"] = self.sha256
        data["document"] = bytes(self.document)

    @classmethod
    def _from_reader(cls, r: _Reader, header: dict) -> Self:
        model_id = r.text("model_id")
        model_version = r.integer("model_version", 0, _INT64_MAX)
        sha256 = r.text("sha256")
        document = r.binary("document") if "document" in r.data else b""
        if sha256 and not _SHA256_HEX.fullmatch(sha256):
            _fail(r.message, "sha256", "'' or 64 hex digits", _describe(sha256))
        if sha256 and not model_id:
            _fail(r.message, "sha256", "'' when model_id is empty (no active model)", _describe(sha256))
        if sha256 and document and hashlib.sha256(document).hexdigest() != sha256.lower():
            _fail(
                r.message,
                "document",
                f"bytes whose SHA-256 is {sha256}",
                f"{len(document)} bytes with SHA-256 {hashlib.sha256(document).hexdigest()}",
            )
        return cls(model_id, model_version, sha256, document, **header)


@dataclass(eq=False)
class Health(Message):
    """A service's answer to a health query.

    Parameters
    ----------
    service : str
        Service name (one of ``teleassist.keys.SERVICES``).
    status : {"ok", "degraded", "error"}, default="ok"
    detail : str, default=""
        Human-readable detail.
    uptime_s : float, default=0.0
        Time since the service started, in s.
    counters : dict of str to int, default={}
        Service counters.
    """

    service: str
    status: str = "ok"
    detail: str = ""
    uptime_s: float = 0.0
    counters: dict[str, int] = field(default_factory=dict)

    def _put_fields(self, data: dict) -> None:
        data["service"] = self.service
        data["status"] = self.status
        data["detail"] = self.detail
        data["uptime_s"] = float(self.uptime_s)
        data["counters"] = {str(k): int(v) for k, v in self.counters.items()}

    @classmethod
    def _from_reader(cls, r: _Reader, header: dict) -> Self:
        return cls(
            r.text("service", nonempty=True),
            status=r.choice("status", HEALTH_STATUSES),
            detail=r.text("detail"),
            uptime_s=r.number("uptime_s", 0.0),
            counters=r.counters("counters"),
            **header,
        )


#: Every message class, in the order of ``docs/protocol.md``.
MESSAGE_TYPES: tuple[type[Message], ...] = (
    OperatorCommand,
    ArmState,
    TaskFrames,
    FrameCommand,
    ArmModeCommand,
    Reference,
    FusionStatus,
    ActiveModel,
    Health,
)


# ----------------------------------------------------------------------------------------------------------
# Sequence numbers
# ----------------------------------------------------------------------------------------------------------

#: Largest forward step of a stream's ``seq`` that :class:`SequenceGate` accepts: 100 s of lost messages at 1 kHz.
#: (A silence resets a stream in :class:`~teleassist.transport.LatestSlot` long before that.)
MAX_SEQ_JUMP = 100_000


class SequenceGate:
    """Keep messages in order per stream: pass new sequence numbers, drop old, repeated and absurd ones.

    A message is *new* when its ``seq`` is larger than the last one passed on its stream, by at most
    ``max_jump``. A duplicate (``seq == last``) or an out-of-order message (``last - restart_gap <= seq < last``) is
    dropped and counted. A much smaller ``seq`` (``seq < last - restart_gap``), or ``seq == 0``, means the sender
    restarted: it is passed and counted as a restart. A jump forward by more than ``max_jump`` (``1e12`` where the
    stream was at 100) is no sender's next message: it is dropped and counted, and the stream's last ``seq`` stays,
    so that such a message cannot make the sender's own next ones look late. Pure bookkeeping, no I/O, not
    thread-safe (guard it with the caller's lock).

    Parameters
    ----------
    restart_gap : int, default=1000
        How far back a ``seq`` must jump to count as a sender restart rather than a late message.
    max_jump : int, default=MAX_SEQ_JUMP
        Largest forward step of ``seq`` accepted on a stream (lost messages in between).

    Attributes
    ----------
    last_seq_ : dict
        Last passed ``seq`` per stream.
    n_accepted_, n_duplicates_, n_out_of_order_, n_restarts_, n_jumps_ : int
        Counts since construction (restarts are also counted as accepted).
    """

    def __init__(self, restart_gap: int = 1000, max_jump: int = MAX_SEQ_JUMP) -> None:
        if type(restart_gap) is not int or restart_gap < 0:
            raise ValueError(f"restart_gap must be a non-negative int, got {restart_gap!r}")
        if type(max_jump) is not int or max_jump < 1:
            raise ValueError(f"max_jump must be a positive int, got {max_jump!r}")
        self.restart_gap = restart_gap
        self.max_jump = max_jump
        self.last_seq_: dict[Hashable, int] = {}
        self.n_accepted_ = 0
        self.n_duplicates_ = 0
        self.n_out_of_order_ = 0
        self.n_restarts_ = 0
        self.n_jumps_ = 0

    def accept(self, seq: int, stream: Hashable = "") -> bool:
        """Whether a message with ``seq`` on ``stream`` is new; records it if so.

        Parameters
        ----------
        seq : int
            The message's sequence number.
        stream : hashable, default=""
            Which sender/stream it belongs to (e.g. its key expression).

        Returns
        -------
        new : bool
            True to use the message, False to drop it.
        """
        last = self.last_seq_.get(stream)
        if last is None:
            pass
        elif seq > last:
            if seq - last > self.max_jump:
                self.n_jumps_ += 1
                return False
        elif seq == last:
            self.n_duplicates_ += 1
            return False
        elif seq == 0 or seq < last - self.restart_gap:
            self.n_restarts_ += 1
        else:
            self.n_out_of_order_ += 1
            return False
        self.last_seq_[stream] = seq
        self.n_accepted_ += 1
        return True

    def reset(self, stream: Hashable | None = None) -> None:
        """Forget the last ``seq`` of ``stream`` (of every stream if None); counts are kept."""
        if stream is None:
            self.last_seq_.clear()
        else:
            self.last_seq_.pop(stream, None)

    def counts(self) -> dict[str, int]:
        """The counts as a dict: ``accepted``, ``duplicates``, ``out_of_order``, ``restarts``, ``jumps``."""
        return {
            "accepted": self.n_accepted_,
            "duplicates": self.n_duplicates_,
            "out_of_order": self.n_out_of_order_,
            "restarts": self.n_restarts_,
            "jumps": self.n_jumps_,
        }
