"""The link schedule: exact delivery times for delay, rate cap and stalls, jitter against its own draws."""

from __future__ import annotations

import numpy as np
import pytest

from teleassist.link import LinkProfile, Schedule, parse_window, schedules


def _schedule(delay_s: float = 0.0, jitter_s: float = 0.0, rate_bps: float | None = None,
              stalls: tuple[tuple[float, float], ...] = (), seed: int = 0) -> Schedule:
    return schedules(LinkProfile(delay_s=delay_s, jitter_s=jitter_s, rate_bps=rate_bps, stalls=stalls,
                                 seed=seed))[0]


def test_delay_alone_shifts_every_chunk():
    schedule = _schedule(delay_s=0.25)
    assert [schedule.deliver_at(t, 100) for t in (0.0, 0.5, 0.5, 3.0)] == [0.25, 0.75, 0.75, 3.25]
    assert schedule.queue_delay_s(3.0) == 0.0


def test_rate_cap_serialises_chunks():
    schedule = _schedule(delay_s=0.5, rate_bps=1000.0)
    assert schedule.deliver_at(0.0, 500) == 1.0  # 0.5 s on the link, then 0.5 s of delay
    assert schedule.deliver_at(0.0, 500) == 1.5  # waits for the first chunk
    assert schedule.queue_delay_s(0.25) == 0.75  # the link is busy until 1.0 s
    assert schedule.deliver_at(2.0, 250) == 2.75  # the link was idle again


def test_stall_holds_bytes_until_it_ends():
    schedule = _schedule(delay_s=0.1, stalls=((1.0, 2.0), (2.5, 1.0)))  # overlapping: held until 3.5 s
    assert schedule.deliver_at(0.5, 10) == pytest.approx(0.6)
    assert schedule.queue_delay_s(0.5) == 0.0
    assert schedule.queue_delay_s(1.5) == 2.0  # stalled: nothing written yet, but a byte written now would wait
    assert schedule.deliver_at(1.5, 10) == pytest.approx(3.6)
    assert schedule.deliver_at(4.0, 10) == pytest.approx(4.1)


def test_stall_defers_a_rate_capped_backlog():
    schedule = _schedule(rate_bps=100.0, stalls=((1.0, 1.0),))
    assert schedule.deliver_at(0.0, 100) == 1.0  # occupies the link until the stall starts
    assert schedule.deliver_at(0.0, 100) == 3.0  # starts at the stall's end, 1 s on the link


def test_jitter_is_uniform_draws_made_monotonic():
    sent_s = np.arange(200) * 0.01
    schedule = _schedule(delay_s=0.3, jitter_s=0.05, seed=7)
    got = np.array([schedule.deliver_at(t, 1) for t in sent_s])
    draws = np.random.default_rng(7).spawn(2)[0].uniform(-1.0, 1.0, sent_s.size)  # the forward stream
    np.testing.assert_array_equal(got, np.maximum.accumulate(sent_s + 0.3 + 0.05 * draws))
    assert np.all(np.diff(got) >= 0)  # never overtakes
    assert np.all((got - sent_s >= 0.25) & (got - sent_s <= 0.35))
    assert np.any(np.diff(got) == 0)  # some chunks really were held behind a later-drawn one


def test_same_seed_same_times_and_directions_independent():
    def times(profile: LinkProfile) -> list[list[float]]:
        return [[s.deliver_at(0.01 * i, 1) for i in range(50)] for s in schedules(profile)]

    profile = LinkProfile(delay_s=0.3, jitter_s=0.1, seed=3)
    forward, back = times(profile)
    assert times(LinkProfile(delay_s=0.3, jitter_s=0.1, seed=3)) == [forward, back]
    assert forward != back
    assert times(LinkProfile(delay_s=0.3, jitter_s=0.1, seed=4))[0] != forward


def test_return_delay_defaults_to_the_forward_one():
    forward, back = schedules(LinkProfile(delay_s=0.2, return_delay_s=1.5))
    assert (forward.deliver_at(0.0, 1), back.deliver_at(0.0, 1)) == (0.2, 1.5)
    assert LinkProfile(delay_s=0.2).return_delay == 0.2


def test_windows_are_sorted():
    assert LinkProfile(cuts=((5.0, 1.0), (1.0, 2.0))).cuts == ((1.0, 2.0), (5.0, 1.0))


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"delay_s": -0.1}, r"delay_s=-0.1: expected a finite delay >= 0"),  # negative delay
    ({"return_delay_s": float("inf")}, r"return_delay_s=inf: expected a finite"),  # infinite return delay
    ({"delay_s": 0.1, "jitter_s": 0.2}, r"jitter_s=0.2 exceeds the delay .* lower the jitter"),  # jitter > delay
    ({"delay_s": 1.0, "return_delay_s": 0.1, "jitter_s": 0.2}, r"jitter_s=0.2 exceeds"),  # > the return delay
    ({"rate_bps": 0.0}, r"rate_bps=0.0: expected a finite rate > 0"),  # zero rate
    ({"stalls": ((1.0, 0.0),)}, r"stall window \(1.0, 0.0\): expected at_s >= 0 and duration_s > 0"),  # empty
    ({"cuts": ((-1.0, 1.0),)}, r"cut window \(-1.0, 1.0\)"),  # before the start
    ({"cuts": ((3.0, 1.0), (1.0, 2.5))}, r"cut windows \(1.0, 2.5\) and \(3.0, 1.0\) overlap: merge them"),
])
def test_profile_rejects(kwargs: dict, match: str):
    with pytest.raises(ValueError, match=match):
        LinkProfile(**kwargs)


@pytest.mark.parametrize(("text", "expected"), [
    ("10:2.5", (10.0, 2.5)),  # fractional duration
    ("0:1", (0.0, 1.0)),  # at the start
])
def test_parse_window(text: str, expected: tuple[float, float]):
    assert parse_window(text) == expected


@pytest.mark.parametrize("text", ["10", "a:b", "1:2:3"])  # one number; not numbers; three fields
def test_parse_window_rejects(text: str):
    with pytest.raises(ValueError, match=rf"expected AT_S:DURATION_S in seconds, e.g. 10:2.5, got '{text}'"):
        parse_window(text)
