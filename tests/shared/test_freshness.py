"""teleassist.freshness: the two freshness rules, the latency filter and the command interpolation.

Ages and verdicts are checked against hand-computed cases, the interpolation against straight lines, wrapped
angles and scipy's Slerp.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from teleassist.freshness import (
    CommandInterpolator,
    Freshness,
    LatencyEstimate,
    command_age_s,
    judge,
    transit_s,
)
from teleassist.spaces import PLANAR, POSE

MS = 1_000_000  # ns


def test_transit_and_age_by_hand() -> None:
    assert transit_s(1_000 * MS, 1_300 * MS) == pytest.approx(0.3)
    assert transit_s(1_300 * MS, 1_000 * MS) == pytest.approx(-0.3)  # the sender's clock is ahead
    # 0.3 s on the link, 50 ms in the receiver's slot, 20 ms of skew bound: 0.37 s
    assert command_age_s(0.3, 10.0, 10.05, 0.02) == pytest.approx(0.37)


RULES = {"timeout_s": 0.1, "max_age_s": 0.5, "skew_bound_s": 0.02}


@pytest.mark.parametrize(("transit", "received_t", "now", "expected"), [
    (0.3, 10.0, 10.05, Freshness.FRESH),  # 0.3 + 0.05 + 0.02 = 0.37 <= 0.5
    (0.3, 10.0, 10.11, Freshness.SILENT),  # 0.11 s without a command: T_rx first, whatever the age
    (2.0, 10.0, 10.0, Freshness.LATE),  # steady but 2 s late: fresh by arrival, not by age
    (0.45, 10.0, 10.04, Freshness.LATE),  # 0.45 + 0.04 + 0.02 = 0.51 > 0.5
    (0.45, 10.0, 10.02, Freshness.FRESH),  # 0.45 + 0.02 + 0.02 = 0.49
    (-0.03, 10.0, 10.0, Freshness.FUTURE),  # the sender's clock 30 ms ahead of a 20 ms bound
    (-0.02, 10.0, 10.0, Freshness.FRESH),  # exactly at the bound: age 0
])
def test_judge(transit: float, received_t: float, now: float, expected: Freshness) -> None:
    assert judge(transit, received_t, now, **RULES) == expected


def test_age_rule_disabled_with_inf() -> None:
    assert judge(100.0, 0.0, 0.0, timeout_s=0.1, max_age_s=math.inf, skew_bound_s=0.0) == Freshness.FRESH


def test_skew_within_bound_never_makes_a_command_look_fresher(rng: np.random.Generator) -> None:
    """A sender's clock ``delta`` ahead (|delta| <= bound) lowers the measured transit by delta; the age stays an
    upper bound of the true one."""
    bound = 0.05
    for _ in range(1000):
        latency, waited = rng.uniform(0.0, 3.0), rng.uniform(0.0, 0.2)
        delta = rng.uniform(-bound, bound)
        measured = latency - delta
        age = command_age_s(measured, 0.0, waited, bound)
        assert latency + waited <= age + 1e-12 <= latency + waited + 2 * bound + 1e-12
        if latency + waited > 0.5:  # truly late: never judged fresh
            assert judge(measured, 0.0, waited, timeout_s=1.0, max_age_s=0.5, skew_bound_s=bound) != \
                Freshness.FRESH


def test_latency_estimate_by_hand() -> None:
    est = LatencyEstimate(time_constant_s=1.0)
    assert est.update(0.3, 0.0) == pytest.approx(0.3)  # the first sets it
    alpha = 1.0 - math.exp(-1.0)  # 1 s later, a time constant away
    assert est.update(0.5, 1.0) == pytest.approx(0.3 + alpha * 0.2)
    assert est.update(0.5, 1.0) == pytest.approx(0.3 + alpha * 0.2)  # no time passed: no weight
    assert est.last_transit_s_ == 0.5
    with pytest.raises(ValueError, match="time_constant_s must be a positive number of seconds, got 0"):
        LatencyEstimate(0)


def _play(interp: CommandInterpolator, space, commands: np.ndarray, period_s: float, rate_hz: float):
    """Commands every ``period_s`` (stamp and arrival alike), stepped at ``rate_hz``; (times, poses, knots)."""
    dt = 1.0 / rate_hz
    n_steps = round(period_s / dt)
    poses, knots = [], []
    for k, command in enumerate(commands):
        t_k = k * period_s
        interp.command(space, command, round(t_k * 1e9), t_k)
        for i in range(n_steps):
            interp.step(t_k + i * dt)
            poses.append(interp.pose_.copy())
        interp.step(t_k + period_s)  # the knot: just before the next command
        knots.append(interp.pose_.copy())
    return np.array(poses), np.array(knots)


def test_planar_50hz_at_1khz_smooth_and_exact_at_knots(rng: np.random.Generator) -> None:
    n = 20
    commands = np.column_stack([np.cumsum(rng.uniform(-0.01, 0.01, (n, 2)), axis=0),
                                np.cumsum(rng.uniform(-0.1, 0.1, n))])
    commands[:, 2] = (commands[:, 2] + math.pi) % (2 * math.pi) - math.pi
    interp = CommandInterpolator(max_interval_s=0.1)
    poses, knots = _play(interp, PLANAR, commands, 0.02, 1000.0)
    # one interval late, through every command
    np.testing.assert_array_equal(knots[1:], commands[1:])
    np.testing.assert_array_equal(knots[0], commands[0])  # the first is taken as it is
    # between knots: the straight line, 20 equal steps of 1/20 of the command step
    steps = np.abs(np.diff(poses, axis=0))
    largest = np.abs(np.diff(commands, axis=0)).max(axis=0) / 20
    assert np.all(steps <= largest + 1e-12)
    k = 5  # midway through the segment toward command k
    np.testing.assert_allclose(poses[20 * k + 10], 0.5 * (commands[k - 1] + commands[k]), atol=1e-12)


def test_angle_goes_the_short_way() -> None:
    interp = CommandInterpolator(max_interval_s=0.1)
    interp.command(PLANAR, np.array([0.0, 0.0, 3.1]), 0, 0.0)
    interp.command(PLANAR, np.array([0.0, 0.0, -3.1]), 20 * MS, 0.0)
    interp.step(0.01)
    assert abs(interp.pose_[2]) == pytest.approx(math.pi, abs=1e-12)  # through pi, not through 0


def test_pose_slerp_against_scipy(rng: np.random.Generator) -> None:
    rot = Rotation.random(2, random_state=1)
    quats_xyzw = rot.as_quat()
    a = np.concatenate([[0.1, 0.2, 0.3], np.roll(quats_xyzw[0], 1)])
    b = np.concatenate([[0.2, 0.0, 0.3], np.roll(quats_xyzw[1], 1)])
    interp = CommandInterpolator(max_interval_s=0.1)
    interp.command(POSE, a, 0, 0.0)
    interp.command(POSE, b, 20 * MS, 1.0)
    slerp = Slerp([0.0, 1.0], rot)
    for s in (0.0, 0.25, 0.5, 0.9, 1.0):
        interp.step(1.0 + 0.02 * s)
        np.testing.assert_allclose(interp.pose_[:3], (1 - s) * a[:3] + s * b[:3], atol=1e-12)
        expected = slerp([s]).as_quat()[0]
        got = np.roll(interp.pose_[3:], -1)
        assert min(np.abs(got - expected).max(), np.abs(got + expected).max()) < 1e-9  # q and -q alike
    np.testing.assert_array_equal(interp.pose_, b)


def test_bounded_extrapolation_then_stay() -> None:
    interp = CommandInterpolator(max_interval_s=0.1, extrapolation_s=0.01)
    interp.command(PLANAR, np.array([0.0, 0.0, 0.0]), 0, 0.0)
    interp.command(PLANAR, np.array([0.02, 0.0, 0.0]), 20 * MS, 0.0)  # 1 m/s
    interp.step(0.025)
    assert interp.pose_[0] == pytest.approx(0.025)  # 5 ms past the command, along its segment
    interp.step(1.0)
    assert interp.pose_[0] == pytest.approx(0.03)  # at most 10 ms past: 10 mm
    assert not interp.step(2.0)  # it stays


@pytest.mark.parametrize("second_stamp_ms", [
    200,  # a gap longer than max_interval_s: the stream restarted
    0,  # the same stamp (no interval)
    -20,  # stamped before the previous one
])
def test_taken_as_it_is(second_stamp_ms: int) -> None:
    interp = CommandInterpolator(max_interval_s=0.1)
    interp.command(PLANAR, np.zeros(3), 0, 0.0)
    target = np.array([0.5, 0.0, 1.0])
    interp.command(PLANAR, target, second_stamp_ms * MS, 0.0)
    interp.step(0.0)
    np.testing.assert_array_equal(interp.pose_, target)


def test_reset_and_disabled() -> None:
    interp = CommandInterpolator(max_interval_s=0.0)  # 0 disables
    interp.command(PLANAR, np.zeros(3), 0, 0.0)
    interp.command(PLANAR, np.ones(3), 20 * MS, 0.0)
    interp.step(0.0)
    np.testing.assert_array_equal(interp.pose_, np.ones(3))
    interp = CommandInterpolator(max_interval_s=0.1)
    interp.command(PLANAR, np.zeros(3), 0, 0.0)
    interp.reset()
    interp.command(PLANAR, np.ones(3), 20 * MS, 0.0)
    interp.step(0.0)
    np.testing.assert_array_equal(interp.pose_, np.ones(3))
    with pytest.raises(ValueError, match="extrapolation_s must be a non-negative number of seconds, got -1"):
        CommandInterpolator(0.1, -1.0)


@pytest.mark.parametrize("name", ["planar", "pose", "euclidean-3", "pose[orientation,position]"])
def test_the_compiled_step_is_the_space_exp(name: str, rng: np.random.Generator) -> None:
    from teleassist.freshness import _exp_into, _layout
    from teleassist.spaces import space_from_name

    space = POSE.subspace(("orientation", "position")) if name.startswith("pose[") else space_from_name(name)
    for _ in range(50):
        base = space.canonicalize(space.exp(space.canonicalize(np.zeros(space.n_ambient) + 1.0),
                                            rng.normal(size=space.n_tangent)))
        tangent, s = rng.normal(size=space.n_tangent) * 2.0, rng.uniform(-0.5, 1.5)
        out = np.empty(space.n_ambient)
        _exp_into(_layout(space), base, tangent, s, out)
        np.testing.assert_allclose(out, space.exp(base, s * tangent), rtol=1e-13, atol=1e-13)


@pytest.mark.parametrize("name", ["planar", "pose", "euclidean-3", "pose[orientation,position]"])
def test_the_compiled_segment_is_the_space_log(name: str, rng: np.random.Generator) -> None:
    from teleassist.freshness import _layout, _log_into
    from teleassist.spaces import space_from_name

    space = POSE.subspace(("orientation", "position")) if name.startswith("pose[") else space_from_name(name)
    for scale in (1e-9, 1e-3, 1.0, 3.0):  # tiny rotations take the small-angle branch
        for _ in range(30):
            base = space.canonicalize(space.exp(space.canonicalize(np.zeros(space.n_ambient) + 1.0),
                                                rng.normal(size=space.n_tangent)))
            x = space.exp(base, rng.normal(size=space.n_tangent) * scale)
            if "orientation" in space.part_names and rng.uniform() < 0.5:
                x[space.ambient_slice("orientation")] *= -1.0  # the other sign of the same rotation
            out = np.empty(space.n_tangent)
            _log_into(_layout(space), base, x, out)
            np.testing.assert_allclose(out, space.log(base, x), rtol=1e-12, atol=1e-15)
