"""poll_until: the value it returns, how often it asks, and its timeout's message."""

from __future__ import annotations

import time

import pytest

from teleassist.timing import poll_until


def test_returns_the_first_truthy_value():
    answers = iter([None, 0, [], "ready", "later"])
    assert poll_until(lambda: next(answers), 1.0, "an answer", interval_s=0.0) == "ready"


def test_times_out_naming_what_it_waited_for_after_a_last_call():
    calls = []
    t0 = time.monotonic()
    with pytest.raises(TimeoutError, match=r"^timed out after 0\.05 s waiting for the arm's state$"):
        poll_until(lambda: calls.append(time.monotonic()), 0.05, "the arm's state", interval_s=0.01)
    assert calls[-1] - t0 >= 0.05  # the last call came after the bound
    assert 2 <= len(calls) <= 7  # the first, one after the bound and about one per interval_s between


def test_what_the_predicate_raises_goes_through():
    def broken():
        raise RuntimeError("the service exited")

    with pytest.raises(RuntimeError, match="the service exited"):
        poll_until(broken, 1.0, "a service")
