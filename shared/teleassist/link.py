"""A slow, lossy link's schedule: when each chunk of a TCP byte stream reaches the far end.

Pure and deterministic from a seed: one-way delay per direction, jitter that never lets a chunk overtake an
earlier one, a bandwidth cap (serialisation delay), stalls (the link carries nothing, then sends what it held) and
cuts (connections reset, new ones refused). The sockets are in ``services/link_emulator.py``; docs/link.md says
what is emulated and what is not.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np

__all__ = ["LinkProfile", "Schedule", "parse_window", "schedules"]

Window = tuple[float, float]  # (at_s, duration_s): from at_s seconds after the link starts, for duration_s


def parse_window(text: str) -> Window:
    """``"AT_S:DURATION_S"`` (e.g. ``"10:2.5"``) as ``(10.0, 2.5)``; ValueError naming the expected form."""
    try:
        at_s, duration_s = (float(part) for part in text.split(":"))
    except ValueError:
        raise ValueError(f"expected AT_S:DURATION_S in seconds, e.g. 10:2.5, got {text!r}") from None
    return at_s, duration_s


def _check_windows(name: str, windows: tuple[Window, ...], disjoint: bool) -> tuple[Window, ...]:
    for at_s, duration_s in windows:
        if not (math.isfinite(at_s) and at_s >= 0 and math.isfinite(duration_s) and duration_s > 0):
            raise ValueError(f"{name} window ({at_s}, {duration_s}): expected at_s >= 0 and duration_s > 0, "
                             "both finite, in s")
    windows = tuple(sorted(windows))
    if disjoint:
        for (a0, d0), (a1, d1) in itertools.pairwise(windows):
            if a1 < a0 + d0:
                raise ValueError(f"{name} windows ({a0}, {d0}) and ({a1}, {d1}) overlap: merge them into one")
    return windows


@dataclass(frozen=True)
class LinkProfile:
    """What the link does to the bytes it carries; validated on construction (ValueError naming the field).

    Parameters
    ----------
    delay_s : float, default=0.0
        One-way delay from the client to the upstream, in s.
    jitter_s : float, default=0.0
        Each chunk's delay varies uniformly within ``delay +- jitter_s``, in s; at most the delay.
    rate_bps : float, optional
        Bandwidth cap per direction, in bytes/s (a chunk of n bytes occupies the link for n / rate_bps s).
    stalls : tuple of (at_s, duration_s), default=()
        The link carries nothing during each window; what was written meanwhile is sent when it ends.
    cuts : tuple of (at_s, duration_s), default=()
        Open connections are reset at at_s and new ones refused for duration_s; windows must not overlap.
    seed : int, default=0
        Seeds the jitter, one independent stream per direction.
    return_delay_s : float, optional
        One-way delay from the upstream back to the client, in s; default ``delay_s``.
    """

    delay_s: float = 0.0
    jitter_s: float = 0.0
    rate_bps: float | None = None
    stalls: tuple[Window, ...] = ()
    cuts: tuple[Window, ...] = ()
    seed: int = 0
    return_delay_s: float | None = None

    def __post_init__(self) -> None:
        for name in ("delay_s", "jitter_s", "return_delay_s"):
            value = getattr(self, name)
            if value is not None and not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name}={value}: expected a finite delay >= 0, in s")
        if self.jitter_s > min(self.delay_s, self.return_delay):
            raise ValueError(f"jitter_s={self.jitter_s} exceeds the delay ({self.delay_s} s, return "
                             f"{self.return_delay} s): a chunk would arrive before it was sent; lower the jitter")
        if self.rate_bps is not None and not (math.isfinite(self.rate_bps) and self.rate_bps > 0):
            raise ValueError(f"rate_bps={self.rate_bps}: expected a finite rate > 0 in bytes/s, or None for no cap")
        object.__setattr__(self, "stalls", _check_windows("stall", tuple(self.stalls), disjoint=False))
        object.__setattr__(self, "cuts", _check_windows("cut", tuple(self.cuts), disjoint=True))

    @property
    def return_delay(self) -> float:
        """The upstream-to-client delay, in s."""
        return self.delay_s if self.return_delay_s is None else self.return_delay_s


class Schedule:
    """One direction's delivery times, chunk after chunk (state: when the link is next free, the last delivery).

    A chunk written at ``sent_s`` waits for the link (earlier chunks still being serialised, or a stall), occupies
    it for ``n_bytes / rate_bps``, then travels ``delay_s + u * jitter_s`` with ``u ~ U(-1, 1)``; it is delivered
    no earlier than the chunk before it, so jitter never reorders the byte stream.
    """

    def __init__(self, delay_s: float, jitter_s: float, rate_bps: float | None, stalls: tuple[Window, ...],
                 random_state: np.random.Generator) -> None:
        self.delay_s = delay_s
        self.jitter_s = jitter_s
        self.rate_bps = rate_bps
        self.stalls = stalls
        self.random_state = random_state
        self.link_free_s = 0.0  # when the link has carried everything written so far, in s since the start
        self.last_delivery_s = 0.0

    def _start_s(self, sent_s: float) -> float:
        """When the link starts carrying a byte written at ``sent_s``: after the backlog, outside the stalls."""
        start_s = max(sent_s, self.link_free_s)
        for at_s, duration_s in self.stalls:  # sorted: a stall that ends inside the next one defers to its end
            if at_s <= start_s < at_s + duration_s:
                start_s = at_s + duration_s
        return start_s

    def deliver_at(self, sent_s: float, n_bytes: int) -> float:
        """When a chunk of ``n_bytes`` written at ``sent_s`` (s since the link started) reaches the far end."""
        self.link_free_s = self._start_s(sent_s) + (n_bytes / self.rate_bps if self.rate_bps else 0.0)
        jitter_s = self.jitter_s * self.random_state.uniform(-1.0, 1.0) if self.jitter_s else 0.0
        self.last_delivery_s = max(self.link_free_s + self.delay_s + jitter_s, self.last_delivery_s)
        return self.last_delivery_s

    def queue_delay_s(self, now_s: float) -> float:
        """How long a byte written at ``now_s`` waits before the link carries it (rate backlog, stall), in s."""
        return self._start_s(now_s) - now_s


def schedules(profile: LinkProfile) -> tuple[Schedule, Schedule]:
    """The (client -> upstream, upstream -> client) schedules, each with its own random stream from the seed."""
    forward, back = np.random.default_rng(profile.seed).spawn(2)
    return (Schedule(profile.delay_s, profile.jitter_s, profile.rate_bps, profile.stalls, forward),
            Schedule(profile.return_delay, profile.jitter_s, profile.rate_bps, profile.stalls, back))
