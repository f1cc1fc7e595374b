"""Freshness of operator commands across a slow link, and their interpolation at the robot's rate.

Two rules (docs/freshness.md): a command *silent* for longer than ``T_rx`` (receiver's clock) and a command *late*,
older than ``T_age`` at its source (its ``stamp_ns``, the operator site's wall clock, plus a bound of the clock
skew), both hold the arm. :class:`LatencyEstimate` filters the transit times; :class:`CommandInterpolator` plays
the newest command in over its source interval, along the space's geodesic. Pure state, no I/O.
"""

from __future__ import annotations

import enum
import math

import numpy as np
from numba import njit
from numpy.typing import NDArray

from teleassist import _rotation_kernels as _rot
from teleassist.spaces import StateSpace

__all__ = [
    "CommandInterpolator",
    "Freshness",
    "LatencyEstimate",
    "command_age_s",
    "judge",
    "transit_s",
]

Array = NDArray[np.float64]
KNOT_TOLERANCE = 1e-9  # a step this close to a command (a fraction of its interval) is at the command


class Freshness(enum.IntEnum):
    """The verdict on the newest command."""

    FRESH = 0
    SILENT = 1  # nothing arrived for longer than T_rx (receiver's clock)
    LATE = 2  # it left its source longer than T_age ago (source stamp, skew bound included)
    FUTURE = 3  # stamped further ahead of the receiver's clock than the skew bound: the clocks disagree


def transit_s(stamp_ns: int, received_wall_ns: int) -> float:
    """Time from a command's source stamp to its reception, on the two sites' wall clocks, in s.

    It is the link's latency plus the clock skew ``receiver - sender``: negative when the sender's clock runs
    ahead by more than the latency.
    """
    return 1e-9 * (received_wall_ns - stamp_ns)


def command_age_s(transit: float, received_t: float, now: float, skew_bound_s: float) -> float:
    """The age of a command at ``now``, as old as the clocks allow it to be.

    .. math:: a = \\tau + (t_{now} - t_{rx}) + \\epsilon

    with :math:`\\tau` the transit (:func:`transit_s`), :math:`t_{rx}` its arrival and :math:`t_{now}` on the
    receiver's monotonic clock, and :math:`\\epsilon` the bound of the clock skew: if the sites' clocks agree to
    within :math:`\\epsilon`, the true age is at most ``a``, so a skewed clock never makes a command look fresher
    than it is (it can only make it look older, by up to :math:`2 \\epsilon`).
    """
    return transit + (now - received_t) + skew_bound_s


def judge(
    transit: float, received_t: float, now: float, *, timeout_s: float, max_age_s: float, skew_bound_s: float,
) -> Freshness:
    """The two rules on the newest command (T_rx first, then the skew check, then T_age).

    Parameters
    ----------
    transit : float
        Its :func:`transit_s`, in s.
    received_t, now : float
        Its arrival and the current time, receiver's monotonic clock, in s.
    timeout_s : float
        T_rx: the longest silence, in s.
    max_age_s : float
        T_age: the oldest command executed, in s (``inf`` disables the rule).
    skew_bound_s : float
        The bound of the clock skew between the sites, in s. A transit below ``-skew_bound_s`` means the sender's
        clock is ahead by more than the bound: the age cannot be trusted (``FUTURE``).
    """
    if now - received_t > timeout_s:
        return Freshness.SILENT
    if transit < -skew_bound_s:
        return Freshness.FUTURE
    if command_age_s(transit, received_t, now, skew_bound_s) > max_age_s:
        return Freshness.LATE
    return Freshness.FRESH


class LatencyEstimate:
    """The link's latency as seen by the commands: an exponential filter of their transit times.

    .. math:: \\hat\\tau_k = \\hat\\tau_{k-1} + \\alpha (\\tau_k - \\hat\\tau_{k-1}),
              \\quad \\alpha = 1 - e^{-\\Delta t / T}

    with :math:`\\Delta t` the time between the arrivals (the filter's time constant ``T`` is in time, not in
    samples, so a 20 Hz and a 100 Hz stream settle alike). The first transit sets it. It includes the clock skew
    (:func:`transit_s`): it is the figure to show and to set ``T_age`` from, not a check of freshness.

    Parameters
    ----------
    time_constant_s : float, default=1.0
    """

    def __init__(self, time_constant_s: float = 1.0) -> None:
        if not (time_constant_s > 0.0 and math.isfinite(time_constant_s)):
            raise ValueError(f"time_constant_s must be a positive number of seconds, got {time_constant_s!r}")
        self.time_constant_s = time_constant_s
        self.latency_s_: float | None = None
        self.last_transit_s_: float | None = None
        self._last_t: float | None = None

    def update(self, transit: float, received_t: float) -> float:
        """Fold in one command's transit (s) received at ``received_t`` (monotonic, s); the new estimate."""
        if self.latency_s_ is None or self._last_t is None:
            self.latency_s_ = transit
        else:
            alpha = 1.0 - math.exp(-max(0.0, received_t - self._last_t) / self.time_constant_s)
            self.latency_s_ += alpha * (transit - self.latency_s_)
        self._last_t = received_t
        self.last_transit_s_ = transit
        return self.latency_s_


class CommandInterpolator:
    """The operator's commanded pose at the robot's rate, from commands that arrive at the link's rate.

    Each new command starts a segment from the pose given so far to the command, covered in the command's source
    interval (its ``stamp_ns`` minus the previous one's) along the geodesic of the space:

    .. math:: x(t) = \\mathrm{Exp}_{x_0}\\left(s \\, \\mathrm{Log}_{x_0}(c_k)\\right),
              \\quad s = \\min\\left(\\frac{t - t_k}{\\Delta_k}, 1 + \\frac{e}{\\Delta_k}\\right)

    (straight lines for positions, slerp for quaternions, the short way round for angles). A steady stream is
    thus played one interval late, passing through every command (``s = 1`` when the next one arrives); past the
    command it extrapolates along the segment for at most ``extrapolation_s`` (``e``), then stays. A first command,
    one after :meth:`reset`, one in another space, or one whose interval is longer than ``max_interval_s`` (a gap:
    the stream restarted) is taken as it is.

    Parameters
    ----------
    max_interval_s : float
        The longest source interval interpolated, in s (0 disables the interpolation).
    extrapolation_s : float, default=0.0
        How long past a command its segment goes on, in s.
    """

    def __init__(self, max_interval_s: float, extrapolation_s: float = 0.0) -> None:
        for name, value in (("max_interval_s", max_interval_s), ("extrapolation_s", extrapolation_s)):
            if not (value >= 0.0 and math.isfinite(value)):
                raise ValueError(f"{name} must be a non-negative number of seconds, got {value!r}")
        self.max_interval_s = max_interval_s
        self.extrapolation_s = extrapolation_s
        self.space_: StateSpace | None = None
        self.pose_: Array | None = None  # the pose given by the last step
        self._start: Array | None = None
        self._tangent: Array | None = None  # Log_start(command), shape (n_tangent,)
        self._t0 = 0.0
        self._interval = 0.0
        self._s_max = 1.0
        self._target: Array | None = None  # the command of the segment
        self._stamp_ns: int | None = None
        self._s = 1.0
        self._layout = np.zeros((0, 4), dtype=np.int64)  # the space's parts, for _exp_into

    def reset(self) -> None:
        """Forget the stream: the next command is taken as it is."""
        self.space_ = None
        self.pose_ = None
        self._stamp_ns = None

    def command(self, space: StateSpace, pose: Array, stamp_ns: int, received_t: float) -> None:
        """Start the segment toward a new command ``pose`` (shape (n_ambient,)) received at ``received_t`` (s)."""
        previous_ns, self._stamp_ns = self._stamp_ns, stamp_ns
        interval = 1e-9 * (stamp_ns - previous_ns) if previous_ns is not None else math.inf
        if (self.pose_ is None or self.space_ is None or self.space_.name != space.name
                or not 0.0 < interval <= self.max_interval_s):
            if self.space_ is None or self.space_.name != space.name:
                self._layout = _layout(space)
            self.space_ = space
            self.pose_ = np.array(pose, dtype=float)
            self._start, self._tangent = self.pose_.copy(), np.zeros(space.n_tangent)
            self._target = self.pose_.copy()
            self._interval, self._s_max, self._s = 1.0, 0.0, 0.0
            self._t0 = received_t
            return
        self._start = self.pose_.copy()
        self._target = np.array(pose, dtype=float)
        self._tangent = np.empty(space.n_tangent)
        _log_into(self._layout, self._start, self._target, self._tangent)
        self._t0 = received_t
        self._interval = interval
        self._s_max = 1.0 + self.extrapolation_s / interval
        self._s = -1.0

    def step(self, now: float) -> bool:
        """Move :attr:`pose_` to ``now`` (s, the clock of :meth:`command`); whether it changed."""
        if self.space_ is None or self._start is None or self._tangent is None:
            return False
        s = min(max(0.0, (now - self._t0) / self._interval), self._s_max)
        if abs(s - 1.0) < KNOT_TOLERANCE:
            s = 1.0  # the knot, up to the rounding of the clock's times
        if s == self._s:
            return False
        self._s = s
        if s == 1.0 and self._target is not None:
            self.pose_ = self._target.copy()  # exactly the command at its knot
        elif s > 0.0:  # a new array (a consumer may keep the last), filled by a compiled exp: no numpy per tick
            pose = np.empty(self._start.shape[0])
            _exp_into(self._layout, self._start, self._tangent, s, pose)
            self.pose_ = pose
        else:
            self.pose_ = self._start.copy()
        return True


_KINDS = {"R": 0, "S1": 1, "S3": 2}


def _layout(space: StateSpace) -> NDArray[np.int64]:
    """Each part of ``space`` as ``(kind, ambient start, tangent start, n_tangent)`` for :func:`_exp_into`."""
    rows, a, t = [], 0, 0
    for part in space.parts:
        rows.append((_KINDS[part.kind], a, t, part.n_tangent))
        a, t = a + part.n_ambient, t + part.n_tangent
    return np.array(rows, dtype=np.int64).reshape(-1, 4)


@njit(cache=True)
def _log_into(layout, base, x, out) -> None:
    """``out = space.log(base, x)`` (:meth:`teleassist.spaces.StateSpace.log`)."""
    for row in range(layout.shape[0]):
        kind, a, t, n = layout[row, 0], layout[row, 1], layout[row, 2], layout[row, 3]
        if kind == 0:
            for k in range(n):
                out[t + k] = x[a + k] - base[a + k]
        elif kind == 1:
            out[t] = _rot.wrap(x[a] - base[a])
        else:
            _rot.log_into(base[a:a + 4], x[a:a + 4], out[t:t + 3])


@njit(cache=True)
def _exp_into(layout, base, tangent, s, out) -> None:
    """``out = space.exp(base, s * tangent)`` (:meth:`teleassist.spaces.StateSpace.exp`, canonical quaternions)."""
    v = np.empty(3)
    q = np.empty(4)
    for row in range(layout.shape[0]):
        kind, a, t, n = layout[row, 0], layout[row, 1], layout[row, 2], layout[row, 3]
        if kind == 0:
            for k in range(n):
                out[a + k] = base[a + k] + s * tangent[t + k]
        elif kind == 1:
            out[a] = _rot.wrap(base[a] + s * tangent[t])
        else:
            for k in range(3):
                v[k] = s * tangent[t + k]
            _rot.exp_into(v, q)
            _rot.multiply(base[a:a + 4], q, out[a:a + 4])
            if out[a] < 0.0:
                for k in range(4):
                    out[a + k] = -out[a + k]
