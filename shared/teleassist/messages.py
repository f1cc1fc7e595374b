"""Messages exchanged over Zenoh: one declaration per message, msgpack maps on the wire.

Each class lists its fields once, typed with a wire kind (``Annotated``); its encoder, its msgspec decoder and its
error texts are built from that list. The wire format is ``docs/protocol.md``; how decoding validates (one compiled
pass over the arrays, errors explained by a slower second pass) is its section 10.
"""

import functools
import hashlib
import inspect
import math
import sys
import threading
import time
from collections.abc import Callable, Hashable
from dataclasses import dataclass, field, fields
from enum import IntEnum
from typing import Annotated, Any, ClassVar, Literal, NoReturn, Self, dataclass_transform

import msgpack
import msgspec
import numpy as np
from msgspec import Meta

from teleassist.spaces import MAX_EUCLIDEAN_DIM, UNIT_TOLERANCE, space_from_name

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
    "load_checks",
    "space_dims",
    "status_text",
]

#: Schema version written by :meth:`Message.encode`; :meth:`Message.decode` rejects larger ones.
SCHEMA_VERSION = 1

#: Longest accepted ``ArmState.boot_id``.
MAX_BOOT_ID_LENGTH = 64

#: Arm modes: follow the reference (``track``), gravity-compensated and compliant (``free``), keep the current
#: pose (``hold``).
ARM_MODES: tuple[str, ...] = ("track", "free", "hold")

#: Values of :attr:`Health.status`.
HEALTH_STATUSES: tuple[str, ...] = ("ok", "degraded", "error")

# A pose-space quaternion whose norm is within UNIT_TOLERANCE of 1 is kept bit for bit; within this bound it is
# renormalised on decode; beyond it the message is rejected.
_QUATERNION_NORMALISE_TOL = 1e-3
# Largest accepted asymmetry of an operator covariance, relative to its largest entry.
_SYMMETRY_RTOL = 1e-8

_UINT64_MAX = 2**64 - 1
_INT64_MIN = -(2**63)
_INT64_MAX = 2**63 - 1
_INT32_MAX = 2**31 - 1

# The wire's float64 arrays are little-endian: on a little-endian host decoded arrays need no byte swap.
_F8 = np.dtype("<f8")
_FLOAT64 = np.dtype(np.float64)  # the native one, a singleton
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


_MISSING = "nothing (missing field)"
_ABSENT = object()


def _fail(message: str, field_name: str | None, expected: str, got: str) -> NoReturn:
    where = f"{message}.{field_name}" if field_name else message
    raise MessageError(f"{where}: expected {expected}, got {got}", message=message, field=field_name)


def _describe(value: Any) -> str:
    """Type and short value of something that arrived, for error messages."""
    if value is _ABSENT:
        return _MISSING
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
# State spaces: the sizes and the quaternion's place come from teleassist.spaces
# ----------------------------------------------------------------------------------------------------------

_SPACE_EXPECTED = f"'planar', 'pose' or 'euclidean-<n>' with 1 <= n <= {MAX_EUCLIDEAN_DIM}"


@functools.lru_cache(maxsize=128)
def _space_info(name: str) -> tuple[int, int, int]:
    """``(n_ambient, n_tangent, start of the S^3 part or -1)`` of a canonically named space."""
    space = space_from_name(name)
    if space.name != name:  # "euclidean-07"
        raise ValueError(name)
    quaternions = [space.ambient_slice(p.name).start for p in space.parts if p.kind == "S3"]
    return space.n_ambient, space.n_tangent, quaternions[0] if quaternions else -1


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
    return _space_info_of(space)[:2]


def _space_info_of(space: Any) -> tuple[int, int, int]:
    try:
        if type(space) is str:
            return _space_info(space)
    except ValueError:
        pass
    got = repr(space) if isinstance(space, str) else _describe(space)
    raise ValueError(f"state space: expected {_SPACE_EXPECTED}, got {got}")


# ----------------------------------------------------------------------------------------------------------
# The array checks, compiled: one pass over all of a message's float64 values
# ----------------------------------------------------------------------------------------------------------

_OK, _NON_FINITE, _NOT_UNIT, _ASYMMETRIC, _INDEFINITE, _OUTSIDE_01 = range(6)


def _check_values_kernel(x: np.ndarray, args: np.ndarray) -> int:
    """Check (and repair in place) the values of a message's arrays; the first failed check's code, or 0.

    ``args`` is ``(q_start, n_rows, row_len, c_start, n, u_start, u_stop)``, one array (a call with fewer
    arguments costs less). All values finite; the quaternions at ``x[q_start + r row_len:][:4]`` (``r < n_rows``)
    of unit norm, renormalised within :data:`_QUATERNION_NORMALISE_TOL`; the ``n x n`` row-major matrix at ``c_start``
    (``n > 0``) symmetric within :data:`_SYMMETRY_RTOL` (then symmetrised) and positive definite (its Cholesky
    factorisation exists, the test LAPACK's ``dpotrf`` makes); ``x[u_start:u_stop]`` in [0, 1].
    """
    q_start, n_rows, row_len, c_start, n, u_start, u_stop = (
        args[0], args[1], args[2], args[3], args[4], args[5], args[6]
    )
    for i in range(x.shape[0]):
        if not math.isfinite(x[i]):
            return _NON_FINITE
    for r in range(n_rows):
        i = q_start + r * row_len
        norm = math.sqrt(x[i] * x[i] + x[i + 1] * x[i + 1] + x[i + 2] * x[i + 2] + x[i + 3] * x[i + 3])
        deviation = abs(norm - 1.0)
        if deviation > _QUATERNION_NORMALISE_TOL:
            return _NOT_UNIT
        if deviation > UNIT_TOLERANCE:
            for k in range(i, i + 4):
                x[k] /= norm
    if n > 0:
        scale = 0.0
        for k in range(c_start, c_start + n * n):
            scale = max(scale, abs(x[k]))
        for i in range(n):
            for j in range(i + 1, n):
                a, b = x[c_start + i * n + j], x[c_start + j * n + i]
                if abs(a - b) > _SYMMETRY_RTOL * scale:
                    return _ASYMMETRIC
                if a != b or a == 0.0:  # (C + C^T) / 2, which leaves C bit for bit unchanged if C = C^T
                    x[c_start + i * n + j] = x[c_start + j * n + i] = (a + b) * 0.5
        lower = np.empty((n, n))
        for j in range(n):
            s = x[c_start + j * n + j]
            for k in range(j):
                s -= lower[j, k] * lower[j, k]
            if not s > 0.0:
                return _INDEFINITE
            lower[j, j] = math.sqrt(s)
            for i in range(j + 1, n):
                s = x[c_start + i * n + j]
                for k in range(j):
                    s -= lower[i, k] * lower[j, k]
                lower[i, j] = s / lower[j, j]
    for i in range(u_start, u_stop):
        if not 0.0 <= x[i] <= 1.0:
            return _OUTSIDE_01
    return _OK


def _explain_values(code: int, array: np.ndarray, q_start: int) -> tuple[str, str]:
    """What was expected and what arrived, for a failed :func:`_check_values` code on one array."""
    if code == _NON_FINITE:
        index = tuple(int(i) for i in np.argwhere(~np.isfinite(array))[0])
        return "finite values", f"{array[index]} at index {index}"
    if code == _NOT_UNIT:
        rows = array.reshape(-1, array.shape[-1])[:, q_start:q_start + 4].tolist()
        norms = [math.sqrt(sum(v * v for v in row)) for row in rows]  # as the kernel adds them
        i = next(i for i, norm in enumerate(norms) if abs(norm - 1.0) > _QUATERNION_NORMALISE_TOL)
        return (
            f"a unit quaternion (w, x, y, z) at indices {q_start}:{q_start + 4} "
            f"(|norm - 1| <= {_QUATERNION_NORMALISE_TOL})",
            f"norm {norms[i]:.9g}" + ("" if array.ndim == 1 else f" in row {i}"),
        )
    if code == _ASYMMETRIC:
        asymmetry, scale = np.abs(array - array.T), float(np.abs(array).max())
        index = tuple(int(i) for i in np.unravel_index(np.argmax(asymmetry), array.shape))
        return (
            f"a symmetric matrix (|C - C^T| <= {_SYMMETRY_RTOL:g} max|C|)",
            f"asymmetry {asymmetry[index]:.6g} at {index} with max|C| = {scale:.6g}",
        )
    if code == _INDEFINITE:
        return "a positive definite matrix", f"smallest eigenvalue {float(np.linalg.eigvalsh(array)[0]):.6g}"
    i = int(np.argmax((array < 0.0) | (array > 1.0)))
    return "values in [0, 1]", f"{array[i]:.6g} at index {i}"


# ----------------------------------------------------------------------------------------------------------
# Wire kinds: how one field travels
# ----------------------------------------------------------------------------------------------------------


class _Kind:
    """One field's wire kind: its msgspec type, what decode expects (error text), how encode converts it.

    ``wire`` is what msgspec checks in C on the fast path; :meth:`check` is the same test in Python, run only to
    say what is wrong once msgspec refused a payload. ``optional`` fields (added after schema 1) may be missing.
    """

    wire: Any = Any
    expected = ""
    optional = False
    put: Callable[[Any], Any] | None = None  # conversion on encode (None: the value as it is)

    def valid(self, value: Any) -> bool:
        return True

    def post(self, message: str, name: str, value: Any) -> Any:
        """The decoded value the message holds (after msgspec's checks)."""
        return value

    def check(self, message: str, name: str, value: Any) -> Any:
        if value is _ABSENT or not self.valid(value):
            _fail(message, name, self.expected, self.got(value))
        return self.post(message, name, value)

    def got(self, value: Any) -> str:
        return _describe(value)


class _Int(_Kind):
    put = int

    def __init__(self, low: int, high: int) -> None:
        self.low, self.high, self.expected = low, high, f"int in [{low}, {high}]"
        # msgspec takes int64 bounds only; msgpack ints stop at 2**64 - 1 anyway.
        self.wire = Annotated[int, Meta(ge=low, **({"le": high} if high <= _INT64_MAX else {}))]

    def valid(self, value: Any) -> bool:
        return type(value) is int and self.low <= value <= self.high


class _Status(_Int):
    """A :class:`StatusCode`, kept as a plain ``int`` when this version does not know it."""

    def __init__(self) -> None:
        super().__init__(0, _INT32_MAX)

    def post(self, message: str, name: str, value: Any) -> Any:
        return _STATUS_BY_VALUE.get(value, value)


class _Float(_Kind):
    wire, put = float, float

    def __init__(self, low: float) -> None:
        self.low, self.expected = low, f"finite float >= {low}"

    def valid(self, value: Any) -> bool:
        return type(value) in (float, int) and math.isfinite(value) and value >= self.low

    def post(self, message: str, name: str, value: Any) -> Any:
        if not self.valid(value):  # msgspec lets inf through
            _fail(message, name, self.expected, self.got(value))
        return float(value)


class _Type(_Kind):
    """A value of one msgpack type: bool, str, bin; str bounded in length."""

    def __init__(self, kind: type, expected: str, *, min_length: int = 0, max_length: int | None = None,
                 optional: bool = False) -> None:
        self.kind, self.expected, self.optional = kind, expected, optional
        self.min_length, self.max_length = min_length, max_length
        self.wire = Annotated[kind, Meta(min_length=min_length, max_length=max_length)] if kind is str else kind
        self.put = {bool: bool, bytes: bytes}.get(kind)

    def valid(self, value: Any) -> bool:
        if type(value) is not self.kind:
            return False
        return self.kind is not str or self.min_length <= len(value) <= (self.max_length or len(value))


class _Choice(_Kind):
    def __init__(self, choices: tuple[str, ...]) -> None:
        self.choices, self.wire = choices, Literal[choices]
        self.expected = "one of " + ", ".join(repr(c) for c in choices)

    def valid(self, value: Any) -> bool:
        return type(value) is str and value in self.choices


class _Counters(_Kind):
    wire, expected = dict[str, int], "map of str to int"

    @staticmethod
    def put(value: dict) -> dict[str, int]:
        return {str(k): int(v) for k, v in value.items()}

    def valid(self, value: Any) -> bool:
        return type(value) is dict and all(type(k) is str and type(v) is int for k, v in value.items())

    def got(self, value: Any) -> str:
        if type(value) is dict:
            key, count = next((k, v) for k, v in value.items() if type(k) is not str or type(v) is not int)
            return f"entry {_describe(key)}: {_describe(count)}"
        return _describe(value)


class _Names(_Kind):
    wire = Annotated[list[Annotated[str, Meta(min_length=1)]], Meta(min_length=1)]
    expected, put = "non-empty array of unique non-empty str", list

    def valid(self, value: Any) -> bool:
        return type(value) is list and bool(value) and all(type(n) is str and n for n in value)

    def got(self, value: Any) -> str:
        if type(value) is list and value:
            i = next(i for i, n in enumerate(value) if type(n) is not str or not n)
            return f"item {i}: {_describe(value[i])}"
        return _describe(value)

    def post(self, message: str, name: str, value: Any) -> Any:
        if len(set(value)) != len(value):
            _fail(message, name, self.expected, f"duplicates {sorted({n for n in value if value.count(n) > 1})}")
        return value


class _Space(_Kind):
    wire, expected = str, _SPACE_EXPECTED

    def valid(self, value: Any) -> bool:
        try:
            return type(value) is str and _space_info(value) is not None
        except ValueError:
            return False


class _Array(_Kind):
    """Float64 values, sent as a bin; the shape comes from the space (``"A"``, ``"T"``) and the frame names
    (``"names"``), or is any length (``shape=None``, last among the arrays). ``check``: what :func:`_check_values`
    tests besides finiteness: ``"state"`` (unit quaternions in the pose space), ``"spd"``, ``"unit"``."""

    wire = bytes

    def __init__(self, *shape: str, check: str = "") -> None:
        self.shape, self.check_kind = (shape or None), check

    def shape_in(self, info: tuple[int, int, int], n_names: int) -> tuple[int, ...] | None:
        if self.shape is None:
            return None
        sizes = {"A": info[0], "T": info[1], "names": n_names}
        return tuple(sizes[s] for s in self.shape)

    def kernel_args(self, info: tuple[int, int, int], shape: tuple[int, ...], offset: int) -> dict[str, int]:
        """The arguments of :func:`_check_values` for this array at ``offset`` of the values."""
        if self.check_kind == "state" and info[2] >= 0:
            n_rows = 1 if len(shape) == 1 else shape[0]
            return {"q_start": offset + info[2], "n_rows": n_rows, "row_len": info[0]}
        if self.check_kind == "spd":
            return {"c_start": offset, "n": shape[0]}
        if self.check_kind == "unit":
            return {"u_start": offset, "u_stop": offset + math.prod(shape)}
        return {}



def _to_bytes(message: str, name: str, value: Any, shape: tuple[int, ...] | None) -> bytes:
    """Little-endian float64 row-major bytes of ``value``, after checking its shape (None: any 1-D)."""
    array = value if type(value) is np.ndarray and value.dtype is _FLOAT64 else np.asarray(value, np.float64)
    if (shape is None and array.ndim != 1) or (shape is not None and array.shape != shape):
        expected = "a 1-D array" if shape is None else f"shape {shape}"
        raise MessageError(
            f"{message}.{name}: expected {expected}, got shape {array.shape} (cannot encode)",
            message=message,
            field=name,
        )
    return array.tobytes() if _NATIVE_IS_WIRE else array.astype(_F8).tobytes()  # C order, whatever the layout


def _values_text(shape: tuple[int, ...] | None) -> str:
    if shape is None:
        return "a multiple of 8 bytes (float64 values)"
    return f"{math.prod(shape)} float64 values for shape {shape}"


def _length_error(n_bytes: int, shape: tuple[int, ...] | None) -> str | None:
    """What arrived, if ``n_bytes`` do not hold an array of ``shape``; None if they do."""
    if shape is None:
        return f"{n_bytes} bytes" if n_bytes % 8 else None
    if n_bytes == 8 * math.prod(shape):
        return None
    return f"{n_bytes // 8} float64 values" if n_bytes % 8 == 0 else f"{n_bytes} bytes"


_NO_CHECKS = {"q_start": 0, "n_rows": 0, "row_len": 0, "c_start": 0, "n": 0, "u_start": 0, "u_stop": 0}


def _kernel_args(args: dict[str, int]) -> np.ndarray:
    return np.array(list((_NO_CHECKS | args).values()), dtype=np.int64)


_codec_namespaces: list[dict[str, Any]] = []  # the generated codecs' globals, each holding its _check_values
_load_lock = threading.Lock()


def load_checks() -> Callable[[np.ndarray, np.ndarray], int]:
    """Compile :func:`_check_values_kernel` with numba (or load it from numba's cache), once; return it.

    Decoding calls it on its first message; a service that decodes calls it at start-up (:class:`LatestSlot
    <teleassist.transport.LatestSlot>` does), so that no message waits for it. Importing numba and loading the
    kernel takes about a second: a process that only encodes never pays it.
    """
    with _load_lock:
        kernel = globals()["_check_values"]
        if kernel is _check_values_first:
            from numba import njit

            kernel = njit(cache=True)(_check_values_kernel)
            kernel(np.zeros(1), _kernel_args({}))
            for ns in (globals(), *_codec_namespaces):
                ns["_check_values"] = kernel
        return kernel


def _check_values_first(x: np.ndarray, args: np.ndarray) -> int:
    """:func:`_check_values_kernel` compiled by :func:`load_checks`, which then takes this function's place."""
    return load_checks()(x, args)


_check_values = _check_values_first

# The kinds the messages are declared with.
Space = Annotated[str, _Space()]
State = Annotated[np.ndarray, _Array("A", check="state")]  # a tool state or frame pose, (n_ambient,)
Tangent = Annotated[np.ndarray, _Array("T")]  # a tangent vector, (n_tangent,)
Gain = Annotated[np.ndarray, _Array("T", "T")]  # (n_tangent, n_tangent)
Covariance = Annotated[np.ndarray, _Array("T", "T", check="spd")]
Authority = Annotated[np.ndarray, _Array("T", check="unit")]
Floats = Annotated[np.ndarray, _Array()]  # any length
FramePoses = Annotated[np.ndarray, _Array("names", "A", check="state")]
Names = Annotated[list[str], _Names()]
Text = Annotated[str, _Type(str, "str")]
Name = Annotated[str, _Type(str, "non-empty str", min_length=1)]
Flag = Annotated[bool, _Type(bool, "bool")]
Document = Annotated[bytes, _Type(bytes, "bin", optional=True)]
BootId = Annotated[
    str, _Type(str, f"str of at most {MAX_BOOT_ID_LENGTH} characters", max_length=MAX_BOOT_ID_LENGTH, optional=True)
]
Version = Annotated[int, _Int(0, _INT64_MAX)]
SeqOrNone = Annotated[int, _Int(-1, _UINT64_MAX)]  # the seq of another message, -1 if none
Status = Annotated[int, _Status()]
Counters = Annotated[dict[str, int], _Counters()]
Mode = Annotated[str, _Choice(ARM_MODES)]
HealthStatus = Annotated[str, _Choice(HEALTH_STATUSES)]
Uptime = Annotated[float, _Float(0.0)]

_HEADER: tuple[tuple[str, _Kind], ...] = (("seq", _Int(0, _UINT64_MAX)), ("stamp_ns", _Int(_INT64_MIN, _INT64_MAX)))
_SCHEMA = Annotated[int, Meta(ge=1, le=SCHEMA_VERSION)]
_encoder = msgspec.msgpack.Encoder()
_decode_errors = (msgspec.DecodeError, msgspec.ValidationError, TypeError)


# ----------------------------------------------------------------------------------------------------------
# Messages
# ----------------------------------------------------------------------------------------------------------


@dataclass_transform(eq_default=False, field_specifiers=(field,))
@dataclass(eq=False)
class Message:
    """Base of every message: the header fields and the msgpack round trip.

    A subclass declares its fields with the wire kinds of this module; it becomes a dataclass and gets its
    msgspec decoder.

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

    _fields: ClassVar[tuple[tuple[str, _Kind], ...]] = ()
    _arrays: ClassVar[tuple[tuple[str, _Array], ...]] = ()
    _decoder: ClassVar[msgspec.msgpack.Decoder]

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        dataclass(eq=False)(cls)
        own = inspect.get_annotations(cls)
        cls._fields = tuple((name, hint.__metadata__[0]) for name, hint in own.items())
        cls._arrays = tuple((name, kind) for name, kind in cls._fields if isinstance(kind, _Array))
        # The type is a required field, not a msgspec tag: a tag may be missing when one type is decoded.
        wire = [("type", Literal[cls.__name__]), ("schema", _SCHEMA), *((n, kind.wire) for n, kind in _HEADER)]
        for f in fields(cls):
            kind = dict(cls._fields).get(f.name)
            if kind is not None:
                wire.append((f.name, kind.wire, f.default) if kind.optional else (f.name, kind.wire))
        struct = msgspec.defstruct(f"_{cls.__name__}Wire", wire, kw_only=True)
        cls._decoder = msgspec.msgpack.Decoder(struct)
        _generate_codec(cls)

    def encode(self) -> bytes:
        """Serialise to msgpack bytes (header first, then the fields in definition order).

        Returns
        -------
        payload : bytes

        Raises
        ------
        MessageError
            If an array does not have the shape the message definition gives it.
        ValueError
            If ``space`` names no state space.
        """
        raise NotImplementedError  # each message class has its own, made by _generate_codec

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
        raise NotImplementedError  # each message class has its own, made by _generate_codec

    @classmethod
    def _explain(cls, payload: Any, reason: Exception | None) -> NoReturn:
        """Raise the :class:`MessageError` that says what is wrong with a payload the fast path refused.

        The checks of the fast path, one field at a time, in Python, on the payload unpacked by msgpack.
        """
        name = cls.__name__
        try:
            data = msgpack.unpackb(payload, raw=False)
        except (ValueError, TypeError) as exc:
            _fail(name, None, "a msgpack map", f"undecodable bytes ({type(exc).__name__}: {exc})")
        if type(data) is not dict:
            _fail(name, None, "a msgpack map", _describe(data))
        schema = data.get("schema", _ABSENT)
        if type(schema) is not int or schema < 1:
            _fail(name, "schema", f"int in [1, {SCHEMA_VERSION}]", _describe(schema))
        if schema > SCHEMA_VERSION:
            _fail(name, "schema", f"schema version <= {SCHEMA_VERSION}",
                  f"{schema} (the sender is newer: upgrade this receiver)")
        if data.get("type", _ABSENT) != name:
            _fail(name, "type", repr(name), _describe(data.get("type", _ABSENT)))
        info = (0, 0, -1)
        for key, kind in (*_HEADER, *cls._fields):
            value = data.get(key, _ABSENT)
            if value is _ABSENT and kind.optional:
                continue
            if isinstance(kind, _Array):
                shape = kind.shape_in(info, len(data.get("names", ())))
                if type(value) is not bytes:
                    _fail(name, key, f"bin of {_values_text(shape)}", _describe(value))
                got = _length_error(len(value), shape)
                if got is not None:
                    _fail(name, key, _values_text(shape), got)
                array = np.frombuffer(value, _F8).astype(np.float64)
                code = _check_values(array, _kernel_args(kind.kernel_args(info, shape or array.shape, 0)))
                if code:
                    _fail(name, key, *_explain_values(code, array.reshape(shape or (-1,)), info[2]))
            else:
                kind.check(name, key, value)
                if isinstance(kind, _Space):
                    info = _space_info(value)
        cls._validate(data)
        raise MessageError(f"{name}: expected a valid message, got {reason}", message=name)

    @classmethod
    def _validate(cls, values: dict) -> None:
        """Checks across fields, after those of each field."""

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


@functools.lru_cache(maxsize=256)
def _layout(cls: type[Message], space: str, n_names: int) -> tuple:
    """A message's arrays in one space, ``(n_bytes, args, starts, stops, shapes)``: the byte length of each
    fixed-size array, the arguments of :func:`_check_values` on all arrays joined, where each array starts and
    stops in the joined values, and each array's shape (None: any length, the last array)."""
    info = _space_info_of(space)
    n_bytes, args, starts, stops, shapes, offset = [], {}, [], [], [], 0
    for _, kind in cls._arrays:
        shape = kind.shape_in(info, n_names)
        starts.append(offset)
        shapes.append(shape)
        if shape is not None:
            args |= kind.kernel_args(info, shape, offset)
            n_bytes.append(8 * math.prod(shape))
            offset += math.prod(shape)
        stops.append(offset)
    return tuple(n_bytes), _kernel_args(args), tuple(starts), tuple(stops), tuple(shapes)


def _generate_codec(cls: type[Message]) -> None:
    """Give a message class its ``encode`` and ``decode``, generated from its fields as dataclasses generates
    ``__init__``: straight-line code, where a loop over the fields would cost most of the time of a message.

    ``encode`` builds the map, header first, and lets msgspec pack it. ``decode`` lets msgspec check every type
    and range, then checks the array lengths, joins the arrays, checks their values in one :func:`_check_values`
    call and cuts them apart; anything refused goes to :meth:`Message._explain` for the error text.
    """
    ns = {"cls": cls, "NAME": cls.__name__, "np": np, "_ndarray": np.ndarray, "_F8": _F8, "_FLOAT64": _FLOAT64}
    ns |= {"_layout": _layout, "_to_bytes": _to_bytes}
    ns |= {"_encode": _encoder.encode, "_wire": cls._decoder.decode, "_asdict": msgspec.structs.asdict}
    ns |= {"_decode_errors": _decode_errors, "_check_values": _check_values, "_status": _STATUS_BY_VALUE}
    ns |= {"_fail": _fail, "_describe": _describe, "_SPACE_EXPECTED": _SPACE_EXPECTED}
    keys = dict(cls._fields)
    n_names, n_rows = ("len(m.names)", "len(values['names'])") if "names" in keys else ("0", "0")
    items = ["'type': NAME", "'schema': int(m.schema)", "'seq': int(m.seq)", "'stamp_ns': int(m.stamp_ns)"]
    post, arrays = [], [key for key, _ in cls._arrays]
    for key, kind in cls._fields:
        if key in arrays:
            j, fixed = arrays.index(key), kind.shape is not None
            call = f"_to_bytes(NAME, {key!r}, m.{key}, shapes[{j}])"
            if fixed and _NATIVE_IS_WIRE:  # the usual case inline: a float64 array of the right shape
                call = (f"(v.tobytes() if type(v := m.{key}) is _ndarray and v.dtype is _FLOAT64 "
                        f"and v.shape == shapes[{j}] else {call})")
            items.append(f"{key!r}: {call}")
        else:
            items.append(f"{key!r}: m.{key}" if kind.put is None else f"{key!r}: put_{key}(m.{key})")
            ns[f"put_{key}"] = kind.put
        if isinstance(kind, _Status):
            post.append(f"    values[{key!r}] = _status.get(values[{key!r}], values[{key!r}])")
        elif type(kind).post is not _Kind.post:
            ns[f"post_{key}"] = kind.post
            post.append(f"    values[{key!r}] = post_{key}(NAME, {key!r}, values[{key!r}])")
    shapes = f"    shapes = _layout(cls, m.space, {n_names})[4]\n" if arrays else ""
    encode = f"def encode(m):\n{shapes}    return _encode({{{', '.join(items)}}})\n"
    lines = [
        "def decode(cls, payload):",
        "    try:",
        "        values = _asdict(_wire(payload))",
        "    except _decode_errors as exc:",
        "        cls._explain(payload, exc)",
        "    del values['type']",
        *post,
    ]
    if arrays:
        chunks = [f"a{j}" for j in range(len(arrays))]
        fixed = [f"len(a{j}) != n_bytes[{j}]" for j, (_, kind) in enumerate(cls._arrays) if kind.shape is not None]
        if cls._arrays[-1][1].shape is None:
            fixed.append(f"len(a{len(arrays) - 1}) % 8")
        joined = " + ".join(chunks) if len(chunks) <= 2 else f"b''.join(({', '.join(chunks)}))"
        flat = f"np.frombuffer(bytearray({joined}), _F8)" if _NATIVE_IS_WIRE else f"np.frombuffer({joined}, _F8) + 0.0"
        lines += [
            "    try:",
            f"        n_bytes, args, starts, stops, shapes = _layout(cls, values['space'], {n_rows})",
            "    except ValueError:",
            "        _fail(NAME, 'space', _SPACE_EXPECTED, _describe(values['space']))",
            *(f"    a{j} = values[{key!r}]" for j, key in enumerate(arrays)),
            f"    if {' or '.join(fixed)}:",
            "        cls._explain(payload, None)",
            f"    flat = {flat}",
            "    if _check_values(flat, args):",
            "        cls._explain(payload, None)",
        ]
        for j, (key, kind) in enumerate(cls._arrays):
            cut_ = f"flat[starts[{j}]:]" if kind.shape is None else f"flat[starts[{j}]:stops[{j}]]"
            reshape = f".reshape(shapes[{j}])" if len(kind.shape or ()) > 1 else ""
            lines.append(f"    values[{key!r}] = {cut_}{reshape}")
    if cls._validate.__func__ is not Message._validate.__func__:
        lines.append("    cls._validate(values)")
    lines += ["    message = object.__new__(cls)", "    message.__dict__ = values", "    return message"]
    exec(encode + "\n".join(lines) + "\n", ns)
    _codec_namespaces.append(ns)
    ns["encode"].__doc__, ns["decode"].__doc__ = Message.encode.__doc__, Message.decode.__doc__
    cls.encode, cls.decode = ns["encode"], classmethod(ns["decode"])
    cls._source = encode + "\n".join(lines)  # for reading: print(Reference._source)


def _empty() -> np.ndarray:
    return np.zeros(0)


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

    space: Space
    pose: State
    covariance: Covariance
    enabled: Flag = True
    source: Text = ""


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

    space: Space
    pose: State
    velocity: Tangent
    mode: Mode = "track"
    status: Status = StatusCode.NO_WARNING
    status_text: Text = ""
    reference_seq: SeqOrNone = -1
    joint_positions: Floats = field(default_factory=_empty)
    boot_id: BootId = ""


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

    space: Space
    names: Names
    poses: FramePoses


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

    space: Space
    name: Name
    pose: State


class ArmModeCommand(Message):
    """Switch the arm's mode.

    Parameters
    ----------
    mode : {"track", "free", "hold"}
    """

    mode: Mode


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

    space: Space
    pose: State
    stiffness: Gain
    damping: Gain
    authority: Authority
    model_id: Text = ""
    model_version: Version = 0
    status: Status = StatusCode.NO_WARNING
    command_seq: SeqOrNone = -1
    state_seq: SeqOrNone = -1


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

    status: Status
    status_text: Text = ""
    model_id: Text = ""
    model_version: Version = 0
    counters: Counters = field(default_factory=dict)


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
        The model file's bytes, or empty (also when the field is missing). When both are given, decode verifies
        ``sha256`` against it.

    See Also
    --------
    ActiveModel.from_document : builds one with the hash filled in.
    """

    model_id: Text = ""
    model_version: Version = 0
    sha256: Text = ""
    document: Document = b""

    @classmethod
    def from_document(cls, model_id: str, model_version: int, document: bytes, **header: int) -> Self:
        """An announcement of ``document`` with its SHA-256 computed."""
        sha256 = hashlib.sha256(document).hexdigest() if document else ""
        return cls(model_id, model_version, sha256, bytes(document), **header)

    @classmethod
    def _validate(cls, values: dict) -> None:
        model_id, sha256, document = values["model_id"], values["sha256"], values.get("document", b"")
        if not sha256:
            return
        if len(sha256) != 64 or not all(c in "0123456789abcdefABCDEF" for c in sha256):
            _fail(cls.__name__, "sha256", "'' or 64 hex digits", _describe(sha256))
        if not model_id:
            _fail(cls.__name__, "sha256", "'' when model_id is empty (no active model)", _describe(sha256))
        digest = hashlib.sha256(document).hexdigest()
        if document and digest != sha256.lower():
            _fail(cls.__name__, "document", f"bytes whose SHA-256 is {sha256}",
                  f"{len(document)} bytes with SHA-256 {digest}")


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

    service: Name
    status: HealthStatus = "ok"
    detail: Text = ""
    uptime_s: Uptime = 0.0
    counters: Counters = field(default_factory=dict)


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
