"""Waiting for a condition, with a bound: :func:`poll_until`, the one deadline loop of services, tests and benches.

Polling suits conditions that nothing announces (a subprocess's output, a peer's liveliness token, a REST answer);
a loop that owns its state waits on an event, or paces itself by deadlines, instead.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import TypeVar

__all__ = ["poll_until"]

T = TypeVar("T")


def poll_until(predicate: Callable[[], T], timeout_s: float, what: str, interval_s: float = 0.01) -> T:
    """Call ``predicate`` every ``interval_s`` s until it returns something truthy, and return that.

    It is called at least once, and once more after ``timeout_s`` has passed. What it raises goes through.

    Raises
    ------
    TimeoutError
        ``timed out after {timeout_s} s waiting for {what}`` if no call returned a truthy value within ``timeout_s``.
    """
    deadline = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            raise TimeoutError(f"timed out after {timeout_s:g} s waiting for {what}")
        time.sleep(interval_s)
