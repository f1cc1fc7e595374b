"""Demonstration formats accepted over REST and in files: JSON, msgpack and CSV.

Pure functions, bytes / str / dict in and :class:`~teleassist.demonstrations.Demonstration` out; every parser
enforces :class:`Limits` and raises :class:`DemonstrationFormatError` naming the field. The formats are described
in docs/design/demonstrations.md.
"""

from __future__ import annotations

import csv
import io
import itertools
import json
import math
import re
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import msgpack
import numpy as np
from numpy.typing import NDArray

from teleassist.demonstrations import Demonstration, make_demonstration
from teleassist.spaces import MAX_EUCLIDEAN_DIM, StateSpace, space_from_name

__all__ = [
    "DEFAULT_LIMITS",
    "FORMAT",
    "FORMAT_VERSION",
    "DemonstrationFormatError",
    "Limits",
    "demonstration_from_csv",
    "demonstration_from_dict",
    "demonstration_from_json",
    "demonstration_from_msgpack",
    "demonstration_to_csv",
    "demonstration_to_dict",
    "demonstration_to_json",
    "demonstration_to_msgpack",
    "parse_space_name",
    "state_columns",
    "strict_json_loads",
]

Array = NDArray[np.float64]

FORMAT = "teleassist-demonstration"
FORMAT_VERSION = 1

_FIELDS_REQUIRED = ("format", "format_version", "space", "t", "X", "frames")
_FIELDS_OPTIONAL = ("name", "metadata")
_NUMBER_TYPES = frozenset((int, float))  # bool is a subclass of int and is refused separately
_EUCLIDEAN = re.compile(r"euclidean-([1-9][0-9]{0,8})")
_CSV_CHARS = re.compile(r"[0-9+\-.eE \t]*")
_CSV_NUMBER = re.compile(r"[+-]?(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)(?:[eE][+-]?[0-9]+)?")


class DemonstrationFormatError(ValueError):
    """A demonstration document, message or file is malformed; the message names the field."""


@dataclass(frozen=True)
class Limits:
    """Bounds every parser enforces before it allocates anything large.

    Attributes
    ----------
    max_samples : int
        Samples per demonstration (200 000 is 33 min at 100 Hz).
    max_frames : int
        Task frames per demonstration.
    max_name_length : int
        Characters in a demonstration name.
    max_dimension : int
        ``n`` of an ``euclidean-<n>`` space.
    max_bytes : int
        Size of an encoded document (JSON text, msgpack or CSV), in bytes.
    max_metadata_bytes : int
        Size of the metadata once encoded as JSON, in bytes.
    max_duration_s : float
        ``t[-1] - t[0]``, in s (1 day).
    max_abs_time_s : float
        ``|t|`` of every time stamp, in s (1e10 s: seconds since 1970 fit, nanoseconds do not).
    max_abs_position : float
        ``|x|`` of every coordinate of a real-valued part (positions, in m; each feature of ``euclidean-<n>``),
        in the states and in the frame poses.
    max_abs_angle : float
        ``|angle|`` of every angle before it is wrapped, in rad (159 turns).

    Quaternions must be unit within 1e-3 (:meth:`~teleassist.spaces.StateSpace.check_states`); time stamps must be
    finite and strictly increasing, every value finite (:func:`~teleassist.demonstrations.make_demonstration`).
    """

    max_samples: int = 200_000
    max_frames: int = 8
    max_name_length: int = 256
    max_dimension: int = MAX_EUCLIDEAN_DIM
    max_bytes: int = 256 * 2**20
    max_metadata_bytes: int = 64 * 2**10
    max_duration_s: float = 86_400.0
    max_abs_time_s: float = 1e10
    max_abs_position: float = 1e3
    max_abs_angle: float = 1e3


DEFAULT_LIMITS = Limits()


# ---- shared parsing helpers -------------------------------------------------------------------------------------
def parse_space_name(value: object, what: str = "space", limits: Limits = DEFAULT_LIMITS,
                     error: type[ValueError] = DemonstrationFormatError) -> StateSpace:
    """The :class:`StateSpace` named ``"planar"``, ``"pose"`` or ``"euclidean-<n>"`` (``1 <= n <= max_dimension``)."""
    if not isinstance(value, str):
        raise error(f"{what}: expected a state-space name (str), got {type(value).__name__}")
    m = _EUCLIDEAN.fullmatch(value)
    if m and int(m.group(1)) > limits.max_dimension:
        raise error(f"{what}: {value!r} has more than {limits.max_dimension} dimensions (the limit)")
    if value not in ("planar", "pose") and not m:
        raise error(f"{what}: unknown state space {value!r}; expected 'planar', 'pose' or 'euclidean-<n>'")
    return space_from_name(value)


def state_columns(space: StateSpace) -> tuple[str, ...]:
    """CSV column names of a state: planar ``x1, x2, angle``; pose ``px, py, pz, qw, qx, qy, qz``;
    euclidean-n ``x0 .. x{n-1}``."""
    if space.name == "planar":
        return ("x1", "x2", "angle")
    if space.name == "pose":
        return ("px", "py", "pz", "qw", "qx", "qy", "qz")
    if _EUCLIDEAN.fullmatch(space.name):
        return tuple(f"x{i}" for i in range(space.n_ambient))
    raise ValueError(f"space: no CSV columns are defined for state space {space.name!r}")


def strict_json_loads(data: bytes | str, what: str, max_bytes: int,
                      error: type[ValueError] = DemonstrationFormatError) -> Any:
    """``json.loads`` that refuses NaN / Infinity literals, duplicate keys, non-UTF-8 text and oversized input."""
    if not isinstance(data, bytes | bytearray | memoryview | str):
        raise error(f"{what}: expected bytes or str, got {type(data).__name__}")
    size = len(data.encode("utf-8")) if isinstance(data, str) else len(data)
    if size > max_bytes:
        raise error(f"{what}: {size} bytes, more than the limit of {max_bytes}")
    if not isinstance(data, str):
        try:
            data = bytes(data).decode("utf-8")
        except UnicodeDecodeError as exc:
            raise error(f"{what}: not valid UTF-8 ({exc})") from None

    def no_constants(name: str) -> Any:
        raise error(f"{what}: {name} is not allowed; every number must be finite")

    def no_duplicates(pairs: list[tuple[str, Any]]) -> dict:
        out: dict = {}
        for k, v in pairs:
            if k in out:
                raise error(f"{what}: the key {k!r} appears more than once in one object")
            out[k] = v
        return out

    try:
        return json.loads(data, parse_constant=no_constants, object_pairs_hook=no_duplicates)
    except json.JSONDecodeError as exc:
        raise error(f"{what}: not valid JSON ({exc})") from None
    except RecursionError:
        raise error(f"{what}: nested too deeply") from None


def float_array(value: object, what: str, ndim: int, max_elements: int,
                error: type[ValueError] = DemonstrationFormatError, allow_binary: bool = True) -> Array:
    """A float64 array of ``ndim`` dimensions from nested lists of numbers, or from the binary form
    ``{"shape": [...], "dtype": "<f8", "data": bytes}`` (little-endian float64, row-major).

    Booleans, strings and ragged nesting are refused (``numpy`` would silently convert the first two). The
    element count is checked against ``max_elements`` before any array is built.
    """
    if isinstance(value, Mapping):
        if not allow_binary:
            raise error(f"{what}: expected nested lists of numbers, got an object")
        return _binary_array(value, what, ndim, max_elements, error)
    if not isinstance(value, list):
        raise error(f"{what}: expected nested lists of numbers (depth {ndim}), got {type(value).__name__}")
    # Walk the nesting level by level: every level must be lists of one length, the last level numbers.
    level = [value]
    shape = []
    for depth in range(ndim):
        lengths = {len(v) for v in level}
        if len(lengths) > 1:
            raise error(f"{what}: ragged nesting at depth {depth + 1}: lengths {sorted(lengths)[:5]} differ")
        n = lengths.pop() if lengths else 0
        shape.append(n)
        if int(np.prod(shape)) > max_elements:
            raise error(f"{what}: more than {max_elements} numbers (the limit)")
        if depth + 1 < ndim:
            nxt = []
            for v in level:
                for item in v:
                    if not isinstance(item, list):
                        raise error(f"{what}: expected a list at depth {depth + 2}, got {type(item).__name__}")
                nxt.extend(v)
            level = nxt
    # type() and not isinstance(): bool is an int subclass, and numpy would take "1.5" or True as a number.
    if not set(map(type, itertools.chain.from_iterable(level))) <= _NUMBER_TYPES:
        item = next(x for x in itertools.chain.from_iterable(level) if type(x) not in _NUMBER_TYPES)
        raise error(f"{what}: expected numbers, found {item!r} ({type(item).__name__})")
    try:
        arr = np.array(value, dtype=float)
    except OverflowError:
        raise error(f"{what}: an integer is too large for float64") from None
    return arr.reshape(shape)


def _binary_array(value: Mapping, what: str, ndim: int, max_elements: int,
                  error: type[ValueError]) -> Array:
    if set(value) != {"shape", "dtype", "data"}:
        raise error(f"{what}: a binary array has exactly the keys 'shape', 'dtype' and 'data', got {sorted(value)}")
    shape, dtype, data = value["shape"], value["dtype"], value["data"]
    if dtype != "<f8":
        raise error(f"{what}: dtype must be '<f8' (little-endian float64), got {dtype!r}")
    if not (isinstance(shape, list) and len(shape) == ndim
            and all(type(s) is int and 0 <= s <= max_elements for s in shape)):
        raise error(f"{what}: shape must be a list of {ndim} non-negative ints, got {shape!r}")
    n = int(np.prod(shape, dtype=np.int64))
    if n > max_elements:
        raise error(f"{what}: more than {max_elements} numbers (the limit)")
    if not isinstance(data, bytes):
        raise error(f"{what}: data must be bytes (msgpack bin), got {type(data).__name__}")
    if len(data) != 8 * n:
        raise error(f"{what}: data holds {len(data)} bytes, shape {shape} needs {8 * n}")
    return np.frombuffer(data, dtype="<f8").astype(np.float64).reshape(shape)


# ---- dict / JSON / msgpack ----------------------------------------------------------------------------------------
def demonstration_from_dict(doc: object, limits: Limits = DEFAULT_LIMITS) -> Demonstration:
    """Validate a decoded document (docs/design/demonstrations.md) and build the demonstration.

    Parameters
    ----------
    doc : dict
        Arrays as nested lists, or in the binary form (as msgpack delivers it).
    limits : Limits

    Returns
    -------
    Demonstration
        States and poses canonical (wrapped angles, quaternions with ``w >= 0``).

    Raises
    ------
    DemonstrationFormatError
    """
    if not isinstance(doc, Mapping):
        raise DemonstrationFormatError(f"document: expected an object, got {type(doc).__name__}")
    missing = [k for k in _FIELDS_REQUIRED if k not in doc]
    if missing:
        raise DemonstrationFormatError(f"{missing[0]}: missing; a demonstration needs {list(_FIELDS_REQUIRED)}")
    unknown = sorted(str(k) for k in doc if k not in _FIELDS_REQUIRED + _FIELDS_OPTIONAL)
    if unknown:
        raise DemonstrationFormatError(
            f"{unknown[0]}: unknown field; format_version {FORMAT_VERSION} has "
            f"{list(_FIELDS_REQUIRED + _FIELDS_OPTIONAL)}"
        )
    if doc["format"] != FORMAT:
        raise DemonstrationFormatError(f"format: expected {FORMAT!r}, got {doc['format']!r}")
    version = doc["format_version"]
    if type(version) is not int or version < 1:
        raise DemonstrationFormatError(f"format_version: expected a positive int, got {version!r}")
    if version > FORMAT_VERSION:
        raise DemonstrationFormatError(
            f"format_version: {version} is newer than this reader supports ({FORMAT_VERSION}); upgrade teleassist"
        )
    name = doc.get("name", "")
    _check_name(name, limits)
    space = parse_space_name(doc["space"], "space", limits)
    n_max = limits.max_samples
    t = float_array(doc["t"], "t", 1, n_max)
    X = float_array(doc["X"], "X", 2, n_max * space.n_ambient)
    frames_doc = doc["frames"]
    if not isinstance(frames_doc, Mapping):
        raise DemonstrationFormatError(
            f"frames: expected an object of frame name to poses, got {type(frames_doc).__name__}"
        )
    if len(frames_doc) > limits.max_frames:
        raise DemonstrationFormatError(f"frames: {len(frames_doc)} frames, more than the limit of {limits.max_frames}")
    frames = {}
    for frame_name, poses in frames_doc.items():
        frames[frame_name] = float_array(poses, f"frames[{frame_name!r}]", 2, n_max * space.n_ambient)
    metadata = doc.get("metadata", {})
    return _make(space, t, X, frames, name, metadata, limits)


def demonstration_to_dict(demo: Demonstration) -> dict:
    """The JSON document of a demonstration (arrays as nested lists); inverse of :func:`demonstration_from_dict`."""
    return {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "name": demo.name,
        "space": _space_name(demo.space),
        "t": demo.t.tolist(),
        "X": demo.X.tolist(),
        "frames": {k: v.tolist() for k, v in demo.frames.items()},
        "metadata": demo.metadata,
    }


def demonstration_from_json(data: bytes | str, limits: Limits = DEFAULT_LIMITS) -> Demonstration:
    """Parse a JSON document (UTF-8); see :func:`demonstration_from_dict`. Raises DemonstrationFormatError."""
    doc = strict_json_loads(data, "document", limits.max_bytes)
    return demonstration_from_dict(doc, limits)


def demonstration_to_json(demo: Demonstration) -> bytes:
    """UTF-8 JSON text of :func:`demonstration_to_dict`; floats are written so that they read back exactly."""
    return json.dumps(demonstration_to_dict(demo), allow_nan=False, separators=(",", ":")).encode("utf-8")


def demonstration_from_msgpack(data: bytes, limits: Limits = DEFAULT_LIMITS) -> Demonstration:
    """Parse a msgpack map; arrays as nested lists or in the binary form. Raises DemonstrationFormatError."""
    if not isinstance(data, bytes | bytearray | memoryview):
        raise DemonstrationFormatError(f"document: expected bytes, got {type(data).__name__}")
    if len(data) > limits.max_bytes:
        raise DemonstrationFormatError(f"document: {len(data)} bytes, more than the limit of {limits.max_bytes}")
    try:
        doc = msgpack.unpackb(bytes(data), raw=False, strict_map_key=True, use_list=True, timestamp=0)
    except msgpack.ExtraData:
        raise DemonstrationFormatError("document: extra bytes after the msgpack map") from None
    except (ValueError, TypeError, msgpack.UnpackException) as exc:
        raise DemonstrationFormatError(f"document: not valid msgpack ({type(exc).__name__}: {exc})") from None
    return demonstration_from_dict(doc, limits)


def demonstration_to_msgpack(demo: Demonstration) -> bytes:
    """msgpack map of the document with arrays in the binary form (little-endian float64, row-major)."""
    doc = demonstration_to_dict(demo)
    doc["t"] = _binary(demo.t)
    doc["X"] = _binary(demo.X)
    doc["frames"] = {k: _binary(v) for k, v in demo.frames.items()}
    return msgpack.packb(doc, use_bin_type=True)


def _binary(a: Array) -> dict:
    return {"shape": list(a.shape), "dtype": "<f8", "data": np.ascontiguousarray(a, dtype="<f8").tobytes()}


# ---- CSV ----------------------------------------------------------------------------------------------------------
def demonstration_from_csv(text: str | bytes, space_name: str, name: str = "",
                           limits: Limits = DEFAULT_LIMITS) -> Demonstration:
    """Parse a CSV table with a header row (docs/design/demonstrations.md).

    Parameters
    ----------
    text : str or bytes
        UTF-8; cells may be quoted and may have surrounding spaces; blank lines are skipped.
    space_name : str
        ``"planar"``, ``"pose"`` or ``"euclidean-<n>"``.
    name : str
    limits : Limits

    Returns
    -------
    Demonstration
        Frames in the order their first column appears in the header.

    Raises
    ------
    DemonstrationFormatError
        For unknown, duplicate or missing columns, non-numeric cells and ragged rows, naming the line and column.
    """
    space = parse_space_name(space_name, "space_name", limits)
    _check_name(name, limits)
    if isinstance(text, bytes | bytearray):
        if len(text) > limits.max_bytes:
            raise DemonstrationFormatError(f"csv: {len(text)} bytes, more than the limit of {limits.max_bytes}")
        try:
            text = bytes(text).decode("utf-8-sig")
        except UnicodeDecodeError as exc:
            raise DemonstrationFormatError(f"csv: not valid UTF-8 ({exc})") from None
    if not isinstance(text, str):
        raise DemonstrationFormatError(f"csv: expected str or bytes, got {type(text).__name__}")
    if len(text) > limits.max_bytes:
        raise DemonstrationFormatError(f"csv: {len(text)} characters, more than the limit of {limits.max_bytes}")
    text = text.removeprefix("\ufeff")
    reader = csv.reader(io.StringIO(text, newline=""), strict=True)
    try:
        header = None
        for row in reader:
            if any(c.strip() for c in row):
                header = [c.strip() for c in row]
                header_line = reader.line_num
                break
        if header is None:
            raise DemonstrationFormatError("csv: no header row; the first line must name the columns")
        columns = _csv_columns(header, space, limits)
        n_cols = len(header)
        rows: list[list[str]] = []
        lines: list[int] = []
        for row in reader:
            if not any(c.strip() for c in row):
                continue
            if len(row) != n_cols:
                raise DemonstrationFormatError(
                    f"csv: line {reader.line_num} has {len(row)} cells, the header (line {header_line}) has {n_cols}"
                )
            if len(rows) >= limits.max_samples:
                raise DemonstrationFormatError(f"csv: more than {limits.max_samples} rows (the limit)")
            rows.append(row)
            lines.append(reader.line_num)
    except csv.Error as exc:
        raise DemonstrationFormatError(f"csv: line {reader.line_num}: {exc}") from None
    values = _csv_values(rows, lines, header)
    t = values[:, columns["t"]]
    X = values[:, columns[""]]
    frames = {f: values[:, idx] for f, idx in columns.items() if f not in ("t", "")}
    return _make(space, t, X, frames, name, {}, limits, prefix="csv: ")


def _csv_values(rows: list[list[str]], lines: list[int], header: list[str]) -> Array:
    """The cells as floats; every cell must be a finite decimal number (:data:`_CSV_NUMBER`)."""
    # Fast path, all in C: a character check refuses what float() would accept beyond decimal numbers
    # ("nan", "inf", "1_000", non-ASCII digits); numpy's conversion then refuses malformed numbers.
    values = None
    if _CSV_CHARS.fullmatch("".join(itertools.chain.from_iterable(rows))):
        try:
            values = np.array(rows, dtype=float).reshape(len(rows), len(header))
        except ValueError:
            values = None
    if values is not None and np.all(np.isfinite(values)):
        return values
    # Slow path, only to name the first bad cell.
    for i, row in enumerate(rows):
        for c, cell in enumerate(row):
            cell = cell.strip()
            if not _CSV_NUMBER.fullmatch(cell):
                raise DemonstrationFormatError(
                    f"csv: line {lines[i]}, column {header[c]!r}: {cell!r} is not a finite decimal number"
                )
            if not math.isfinite(float(cell)):
                raise DemonstrationFormatError(
                    f"csv: line {lines[i]}, column {header[c]!r}: {cell!r} overflows float64"
                )
    raise DemonstrationFormatError("csv: a cell is not a finite decimal number")  # not reached


def _csv_columns(header: list[str], space: StateSpace, limits: Limits) -> dict[str, Any]:
    """Map ``"t"`` to its column index, ``""`` (the tool state) and each frame name to their column indices."""
    state = state_columns(space)
    seen: dict[str, int] = {}
    for i, col in enumerate(header):
        if col in seen:
            raise DemonstrationFormatError(f"csv: header column {col!r} appears twice (columns {seen[col] + 1} "
                                           f"and {i + 1})")
        seen[col] = i
    frames: dict[str, dict[str, int]] = {}
    for col, i in seen.items():
        if col == "t" or col in state:
            continue
        frame, dot, sub = col.partition(".")
        if not dot or sub not in state or not frame:
            raise DemonstrationFormatError(
                f"csv: unknown header column {col!r} (column {i + 1}); expected 't', {list(state)} and "
                f"'<frame>.<column>' for the {space.name!r} space"
            )
        frames.setdefault(frame, {})[sub] = i
    missing = [c for c in ("t", *state) if c not in seen]
    if missing:
        raise DemonstrationFormatError(f"csv: missing header column {missing[0]!r}; the {space.name!r} space needs "
                                       f"'t' and {list(state)}")
    if not frames:
        raise DemonstrationFormatError(f"csv: no frame columns; add '<frame>.{state[0]}', ... for each task frame")
    if len(frames) > limits.max_frames:
        raise DemonstrationFormatError(f"csv: {len(frames)} frames, more than the limit of {limits.max_frames}")
    out: dict[str, Any] = {"t": seen["t"], "": [seen[c] for c in state]}
    for frame, cols in frames.items():
        lacking = [c for c in state if c not in cols]
        if lacking:
            raise DemonstrationFormatError(f"csv: missing header column {frame + '.' + lacking[0]!r} of frame "
                                           f"{frame!r}")
        out[frame] = [cols[c] for c in state]
    return out


def demonstration_to_csv(demo: Demonstration) -> str:
    """CSV text of a demonstration (header and one row per sample); floats read back exactly."""
    cols = state_columns(demo.space)
    header = ["t", *cols] + [f"{f}.{c}" for f in demo.frames for c in cols]
    table = np.column_stack([demo.t, demo.X, *demo.frames.values()])
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(header)
    writer.writerows([repr(float(v)) for v in row] for row in table)
    return buf.getvalue()


# ---- common -------------------------------------------------------------------------------------------------------
def _check_name(name: object, limits: Limits) -> None:
    if not isinstance(name, str):
        raise DemonstrationFormatError(f"name: expected a str, got {type(name).__name__}")
    if len(name) > limits.max_name_length:
        raise DemonstrationFormatError(f"name: {len(name)} characters, more than the limit of "
                                       f"{limits.max_name_length}")
    if any(not c.isprintable() for c in name):
        raise DemonstrationFormatError("name: must not contain control characters")


def _space_name(space: StateSpace) -> str:
    try:
        if space_from_name(space.name) == space:
            return space.name
    except ValueError:
        pass
    raise DemonstrationFormatError(
        f"space: {space.name!r} cannot be written; a document's space is 'planar', 'pose' or 'euclidean-<n>'"
    )


def _make(space: StateSpace, t: Array, X: Array, frames: dict, name: str, metadata: object,
          limits: Limits, prefix: str = "") -> Demonstration:
    if not isinstance(metadata, Mapping):
        raise DemonstrationFormatError(f"metadata: expected an object, got {type(metadata).__name__}")
    try:
        meta_bytes = len(json.dumps(metadata, allow_nan=False))
    except (TypeError, ValueError) as exc:
        raise DemonstrationFormatError(f"metadata: not JSON-serialisable ({exc})") from None
    if meta_bytes > limits.max_metadata_bytes:
        raise DemonstrationFormatError(
            f"metadata: {meta_bytes} bytes once encoded, more than the limit of {limits.max_metadata_bytes}"
        )
    t = np.asarray(t, dtype=float)
    # First: stamps this large lose the resolution of their steps (1.7e18 ns read as s are all "equal").
    big = np.isfinite(t) & (np.abs(t) > limits.max_abs_time_s)
    if np.any(big):
        i = int(np.argmax(big))
        raise DemonstrationFormatError(
            f"{prefix}t: t[{i}] = {t[i]:.6g} s is beyond ±{limits.max_abs_time_s:g} s (the limit)")
    try:
        demo = make_demonstration(space, t, X, frames, name, metadata)
    except ValueError as exc:
        raise DemonstrationFormatError(f"{prefix}{exc}") from None
    # The given values (angles not yet wrapped), of shapes make_demonstration has checked.
    _check_magnitudes(space, t, {"X": X, **{f"frames[{k!r}]": v for k, v in frames.items()}}, limits, prefix)
    return demo


def _check_magnitudes(space: StateSpace, t: Array, states: dict[str, Any], limits: Limits, prefix: str) -> None:
    """Refuse durations, positions and angles beyond ``limits`` (finite, well-shaped input)."""
    duration = float(t[-1] - t[0])
    if duration > limits.max_duration_s:
        raise DemonstrationFormatError(
            f"{prefix}t: the demonstration lasts {duration:.6g} s, more than the limit of {limits.max_duration_s:g} s")
    for what, value in states.items():
        arr = np.asarray(value, dtype=float).reshape(-1, space.n_ambient)
        for part in space.parts:
            if part.kind == "S3":
                continue
            bound, unit = (limits.max_abs_angle, " rad") if part.kind == "S1" else (limits.max_abs_position, "")
            if space.name in ("planar", "pose") and part.kind == "R":
                unit = " m"
            values = arr[:, space.ambient_slice(part.name)]
            big = np.abs(values) > bound
            if np.any(big):
                i, j = np.unravel_index(int(np.argmax(big)), big.shape)
                raise DemonstrationFormatError(
                    f"{prefix}{what}: {part.name} of sample {i} is {values[i, j]:.6g}{unit}, beyond ±{bound:g}{unit} "
                    "(the limit)")
