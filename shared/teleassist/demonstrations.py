"""Demonstrations: time-stamped tool states with the poses of the task frames, and their local view (eq. 1).

:class:`Demonstration` is one recording, :func:`make_demonstration` builds one (``ValueError`` naming the field) and
:func:`local_data` gives the frame-local data a TP-GMM is fitted on; see docs/design/demonstrations.md.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from teleassist import quaternion as quat
from teleassist.spaces import StateSpace, wrap_angle

__all__ = [
    "FRAME_NAME_PATTERN",
    "Demonstration",
    "canonical_states",
    "check_frame_name",
    "check_json_object",
    "local_data",
    "make_demonstration",
]

Array = NDArray[np.float64]

#: Frame names: 1 to 64 letters, digits, ``_`` or ``-`` (no ``.``, which separates a frame from its column in CSV).
FRAME_NAME_PATTERN = re.compile(r"[A-Za-z0-9_-]{1,64}")

# Largest | |q| - 1 | kept as it is by canonical_states; beyond it a quaternion is renormalised. Far below any
# accepted error (1e-3 for demonstrations, 1e-6 for model files), far above the rounding of q / |q| (~1e-16).
_RENORMALISE_ABOVE = 1e-12


@dataclass(frozen=True, eq=False)
class Demonstration:
    """One recorded demonstration of a task (use :func:`make_demonstration` to build a validated one).

    Attributes
    ----------
    space : StateSpace
        The state space of the tool states and of the frame poses.
    t : ndarray of shape (n_samples,)
        Time stamps in s, strictly increasing.
    X : ndarray of shape (n_samples, n_ambient)
        Tool states in the world frame.
    frames : dict of str to ndarray of shape (n_samples, n_ambient)
        Task-frame poses in the world frame, one per sample, as states of ``space`` (``planar``: ``x, y, angle``;
        ``pose``: ``p, q``; ``euclidean-n``: a translation).
    name : str
        Free-form label.
    metadata : dict
        JSON-serialisable information about the recording (operator, device, task, ...).

    The arrays are read-only.
    """

    space: StateSpace
    t: Array
    X: Array
    frames: dict[str, Array]
    name: str = ""
    metadata: dict = field(default_factory=dict)

    @property
    def n_samples(self) -> int:
        return int(self.t.shape[0])

    @property
    def frame_names(self) -> tuple[str, ...]:
        return tuple(self.frames)

    @property
    def duration(self) -> float:
        """``t[-1] - t[0]`` in s."""
        return float(self.t[-1] - self.t[0])


def check_frame_name(name: object, what: str = "frame name") -> str:
    """Return ``name`` if it is a valid frame name (:data:`FRAME_NAME_PATTERN`), else raise ``ValueError``."""
    if not isinstance(name, str) or not FRAME_NAME_PATTERN.fullmatch(name):
        raise ValueError(
            f"{what}: {name!r} is not a valid frame name; use 1 to 64 letters, digits, '_' or '-'"
        )
    return name


def check_json_object(value: object, what: str, max_bytes: int | None = None) -> dict:
    """Validate a JSON object (string keys, finite numbers, no other types) and return a normalised deep copy.

    Tuples become lists, exactly as they would after a trip through JSON, so that a value compares equal to what
    a file or message returns for it. Raises ``ValueError`` naming ``what``.
    """
    if not isinstance(value, Mapping):
        raise ValueError(f"{what}: expected a JSON object (dict), got {type(value).__name__}")
    _check_json_keys(value, what)
    try:
        text = json.dumps(value, allow_nan=False, ensure_ascii=True)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{what}: not JSON-serialisable ({exc}); use str, int, finite float, bool, None, "
                         "lists and dicts with str keys") from exc
    if max_bytes is not None and len(text) > max_bytes:
        raise ValueError(f"{what}: {len(text)} bytes once encoded, more than the limit of {max_bytes}")
    return json.loads(text)


def _check_json_keys(value: object, what: str) -> None:
    # json.dumps turns int or float keys into strings silently; refuse them so that a round trip is exact.
    stack = [(value, what)]
    while stack:
        node, path = stack.pop()
        if isinstance(node, Mapping):
            for k, v in node.items():
                if not isinstance(k, str):
                    raise ValueError(f"{path}: keys must be str, got {k!r} ({type(k).__name__})")
                stack.append((v, f"{path}[{k!r}]"))
        elif isinstance(node, list | tuple):
            stack.extend((v, f"{path}[{i}]") for i, v in enumerate(node))


def canonical_states(space: StateSpace, X: ArrayLike, what: str = "X", *, flip_signs: bool = True) -> Array:
    """Validate states with :meth:`StateSpace.check_states` and return a canonical copy, exactly idempotent.

    Angles are wrapped into ``[-pi, pi)`` and quaternions get a non-negative scalar part, as
    ``space.check_states`` does, but values that are canonical already are returned bit for bit: a wrapped angle
    is not wrapped again and a quaternion with ``| |q| - 1 | <= 1e-12`` is not renormalised. Applying it twice
    therefore gives the same bits as applying it once, which makes file and message round trips exact.

    Parameters
    ----------
    space : StateSpace
    X : array-like of shape (n_samples, n_ambient)
    what : str
        Field name used in error messages.
    flip_signs : bool, default=True
        Give quaternions a non-negative scalar part. With ``False`` each keeps its sign (it is still
        renormalised if needed), so that ``q`` and ``-q`` can both be present, as in raw recordings.

    Returns
    -------
    X : ndarray of shape (n_samples, n_ambient)
    """
    raw = np.array(X, dtype=float)
    space.check_states(raw, what)  # validates shape, finiteness and unit quaternions; raises ValueError
    out = raw
    for part in space.parts:
        sa = space.ambient_slice(part.name)
        if part.kind == "S1":
            a = out[:, sa]
            bad = (a < -math.pi) | (a >= math.pi)
            a[bad] = wrap_angle(a[bad])
        elif part.kind == "S3":
            q = out[:, sa]
            off = np.abs(np.linalg.norm(q, axis=1) - 1.0) > _RENORMALISE_ABOVE
            if np.any(off):
                q[off] = quat.normalize(q[off])
            if flip_signs:
                q[:] = quat.canonical(q)  # exact: negation only
    return out


def make_demonstration(
    space: StateSpace,
    t: ArrayLike,
    X: ArrayLike,
    frames: Mapping[str, ArrayLike] | Sequence[tuple[str, ArrayLike]],
    name: str = "",
    metadata: Mapping | None = None,
    *,
    canonical_signs: bool = True,
) -> Demonstration:
    """Validate the fields of a demonstration and build it.

    Parameters
    ----------
    space : StateSpace
    t : array-like of shape (n_samples,)
        Time stamps in s: finite, strictly increasing, at least 2 samples.
    X : array-like of shape (n_samples, n_ambient)
        Tool states in the world frame; quaternion parts must be unit (within 1e-3).
    frames : mapping or sequence of (name, poses) pairs
        At least one frame. ``poses`` has shape ``(n_samples, n_ambient)``, or ``(n_ambient,)`` for a frame that
        does not move (repeated for every sample). Names follow :data:`FRAME_NAME_PATTERN` and are unique.
    name : str
    metadata : mapping, optional
        JSON-serialisable (see :func:`check_json_object`); stored as a normalised copy.
    canonical_signs : bool, default=True
        States and poses are stored in canonical form (:func:`canonical_states`: wrapped angles, unit
        quaternions). With ``True`` quaternions also get ``w >= 0``; with ``False`` each keeps the sign it was
        given, so that ``q`` and ``-q`` can both be present, as they are in raw recordings.

    Returns
    -------
    Demonstration
        With read-only arrays.

    Raises
    ------
    ValueError
        With a message naming the field and what was expected.
    """
    if not isinstance(space, StateSpace):
        raise ValueError(f"space: expected a StateSpace, got {type(space).__name__}")
    if not isinstance(name, str):
        raise ValueError(f"name: expected a str, got {type(name).__name__}")
    t = _time_stamps(t)
    n_samples = t.shape[0]

    def states(value: ArrayLike, what: str) -> Array:
        arr = np.asarray(value, dtype=float)
        if arr.ndim != 2 or arr.shape[0] != n_samples:
            raise ValueError(
                f"{what}: expected shape ({n_samples}, {space.n_ambient}) (one state per time stamp), got {arr.shape}"
            )
        return canonical_states(space, arr, what, flip_signs=canonical_signs)

    X = states(X, "X")
    pairs = list(frames.items()) if isinstance(frames, Mapping) else list(frames)
    if not pairs:
        raise ValueError("frames: at least one task frame is required")
    checked_frames: dict[str, Array] = {}
    for item in pairs:
        if not (isinstance(item, tuple | list) and len(item) == 2):
            raise ValueError("frames: expected a mapping of frame name to poses, or (name, poses) pairs")
        frame_name, poses = item
        check_frame_name(frame_name, "frames")
        if frame_name in checked_frames:
            raise ValueError(f"frames: the frame name {frame_name!r} appears more than once")
        what = f"frames[{frame_name!r}]"
        poses = np.asarray(poses, dtype=float)
        if poses.shape == (space.n_ambient,):
            poses = np.broadcast_to(poses, (n_samples, space.n_ambient))
        checked_frames[frame_name] = states(poses, what)
    meta = check_json_object({} if metadata is None else metadata, "metadata")
    for arr in (t, X, *checked_frames.values()):
        arr.setflags(write=False)
    return Demonstration(space, t, X, checked_frames, name, meta)


def _time_stamps(t: ArrayLike) -> Array:
    t = np.array(t, dtype=float)
    if t.ndim != 1:
        raise ValueError(f"t: expected shape (n_samples,), got {t.shape}")
    if t.shape[0] < 2:
        raise ValueError(f"t: a demonstration needs at least 2 samples, got {t.shape[0]}")
    if not np.all(np.isfinite(t)):
        raise ValueError("t: contains NaN or infinite values")
    steps = np.diff(t)
    if np.any(steps <= 0.0):
        i = int(np.argmax(steps <= 0.0)) + 1
        raise ValueError(
            f"t: time stamps (s) must be strictly increasing; t[{i}] = {float(t[i])!r} follows t[{i - 1}] = "
            f"{float(t[i - 1])!r}"
        )
    return t


def local_data(
    demos: Sequence[Demonstration], frame_names: Sequence[str]
) -> tuple[Array, Array, NDArray[np.int64]]:
    """The demonstrations seen from each task frame, eq. (1), stacked over demonstrations.

    For every sample ``n`` and frame ``j`` with pose ``(A_j, b_j)`` at that sample
    (:meth:`StateSpace.frame_from_pose`),

    .. math:: X_n^{(j)} = A_{j,n}^{-1} (\\xi_n - b_{j,n}),

    computed by :meth:`StateSpace.to_local` (planar: rotated position and wrapped angle offset; pose: rotated
    position and ``conj(q_j) * q``, canonical). The result does not depend on the sign of any quaternion, in the
    states or in the poses, and is unchanged when the states and all frames are moved by one rigid transform.

    Parameters
    ----------
    demos : sequence of Demonstration
        All in the same state space.
    frame_names : sequence of str
        The frames to use, in this order; every demonstration must have each of them.

    Returns
    -------
    X_local : ndarray of shape (n_frames, n_samples_total, n_ambient)
        Canonical local states; ``n_samples_total`` is the sum of the demonstrations' sample counts.
    phase : ndarray of shape (n_samples_total,)
        Time normalised to ``[0, 1]`` within each demonstration, ``(t - t[0]) / (t[-1] - t[0])``.
    groups : ndarray of shape (n_samples_total,)
        Index of the demonstration each sample comes from (for cross-validation by demonstration).
    """
    demos = list(demos)
    frame_names = list(frame_names)
    if not demos:
        raise ValueError("demos: at least one demonstration is required")
    if not frame_names:
        raise ValueError("frame_names: at least one frame is required")
    if len(set(frame_names)) != len(frame_names):
        raise ValueError(f"frame_names: names must be unique, got {frame_names}")
    space = demos[0].space
    for i, demo in enumerate(demos):
        if demo.space != space:
            raise ValueError(
                f"demos[{i}] ({demo.name!r}) is in state space {demo.space.name!r}, demos[0] in {space.name!r}; "
                "all demonstrations must share one state space"
            )
        missing = [f for f in frame_names if f not in demo.frames]
        if missing:
            raise ValueError(
                f"demos[{i}] ({demo.name!r}) has no frame {missing[0]!r}; its frames are {list(demo.frames)}"
            )
    n_total = sum(d.n_samples for d in demos)
    X_local = np.empty((len(frame_names), n_total, space.n_ambient))
    phase = np.empty(n_total)
    groups = np.empty(n_total, dtype=np.int64)
    start = 0
    for i, demo in enumerate(demos):
        rows = slice(start, start + demo.n_samples)
        for j, frame_name in enumerate(frame_names):
            A, b = space.frame_from_pose(demo.frames[frame_name])
            X_local[j, rows] = space.to_local(demo.X, A, b)
        phase[rows] = (demo.t - demo.t[0]) / (demo.t[-1] - demo.t[0])
        groups[rows] = i
        start = rows.stop
    return X_local, phase, groups
