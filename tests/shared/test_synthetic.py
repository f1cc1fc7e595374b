"""Tests of teleassist.synthetic: determinism, shapes and the near/far statistics the paper's tasks rely on."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from sklearn.mixture import GaussianMixture

from teleassist import quaternion as quat
from teleassist.demonstrations import local_data
from teleassist.spaces import PLANAR, POSE
from teleassist.synthetic import (
    ndt_probe_orientation,
    planar_ndt_demonstrations,
    plug_demonstrations,
    pose_ndt_demonstrations,
    smooth_noise,
)

GENERATORS = [planar_ndt_demonstrations, pose_ndt_demonstrations, plug_demonstrations]


def rng(seed: int = 0) -> np.random.Generator:
    return np.random.default_rng(seed)


@pytest.mark.parametrize("generate", GENERATORS)
def test_same_seed_same_demonstrations_other_seed_other(generate):
    a, b, c = generate(rng(5), 3), generate(rng(5), 3), generate(rng(6), 3)
    for da, db, dc in zip(a, b, c, strict=True):
        np.testing.assert_array_equal(da.X, db.X)
        np.testing.assert_array_equal(da.t, db.t)
        for k in da.frames:
            np.testing.assert_array_equal(da.frames[k], db.frames[k])
        assert da.name == db.name and da.metadata == db.metadata
        assert not np.allclose(da.X, dc.X)


@pytest.mark.parametrize(
    ("generate", "space", "frames", "n_samples"),
    [
        (planar_ndt_demonstrations, PLANAR, ("surface",), 500),  # 2 s far, 1 s approach, 2 s near
        (pose_ndt_demonstrations, POSE, ("surface",), 480),  # 2 s far, 0.8 s approach, 2 s near
        (plug_demonstrations, POSE, ("base", "socket"), 450),  # 3 s approach, 1 s insertion, 0.5 s hold
    ],
)
def test_shapes_time_stamps_and_frames(generate, space, frames, n_samples):
    demos = generate(rng(1))
    assert len(demos) == 8
    assert len({d.name for d in demos}) == 8
    for d in demos:
        assert d.space == space and d.frame_names == frames
        assert d.X.shape == (n_samples, space.n_ambient)
        np.testing.assert_allclose(np.diff(d.t), 0.01, rtol=0, atol=1e-12)  # 100 Hz
        assert d.t[0] == 0.0
        for poses in d.frames.values():
            assert poses.shape == (n_samples, space.n_ambient)
            np.testing.assert_array_equal(poses, np.broadcast_to(poses[0], poses.shape))  # repeated
    moving = frames[-1]  # "surface" or "socket"
    first = np.array([d.frames[moving][0] for d in demos])
    assert np.all(np.ptp(first[:, :3], axis=0) > 0.1)  # the frame varies across demonstrations


@pytest.mark.parametrize("generate", GENERATORS)
def test_trajectories_are_smooth(generate):
    for d in generate(rng(2)):
        n_pos = 2 if d.space is PLANAR else 3
        speed = np.linalg.norm(np.diff(d.X[:, :n_pos], axis=0), axis=1) / np.diff(d.t)
        assert speed.max() < 2.5  # m/s
        accel = np.linalg.norm(np.diff(d.X[:, :n_pos], 2, axis=0), axis=1) / 0.01**2
        assert accel.max() < 50.0  # m/s^2: no jumps between the phases
        if d.space is PLANAR:
            rate = np.abs(np.diff(np.unwrap(d.X[:, 2]))) / 0.01
        else:
            rate = quat.angle_between(d.X[:-1, 3:], d.X[1:, 3:]) / 0.01
        assert rate.max() < 10.0  # rad/s, i.e. below 0.1 rad between samples


def test_smooth_noise_is_standardised_and_low_pass():
    x = smooth_noise(rng(3), 2000, 2, 0.2, 100.0)
    np.testing.assert_allclose(x.mean(axis=0), 0.0, atol=1e-12)
    np.testing.assert_allclose(x.std(axis=0), 1.0, atol=1e-12)
    lag1 = np.corrcoef(x[:-1, 0], x[1:, 0])[0, 1]
    assert lag1 > 0.98  # a 0.2 s kernel at 100 Hz: neighbouring samples nearly equal


# ---- Section IV ---------------------------------------------------------------------------------------------------
def planar_local(demos):
    return local_data(demos, ["surface"])[0][0]


def test_planar_near_line_points_at_it_far_angles_spread():
    L = planar_local(planar_ndt_demonstrations(rng(4)))
    near, far = L[:, 1] < 0.1, L[:, 1] > 0.4
    assert near.mean() > 0.35 and far.mean() > 0.35  # samples in the two areas
    assert np.all(L[:, 1] > 0.0) and np.all(L[:, 1] < 0.8)  # always on the probe's side of the line
    assert abs(L[near, 2].mean() + math.pi / 2) < 0.01  # perpendicular, pointing at the line
    assert L[near, 2].std() < 0.05
    assert L[far, 2].std() > 0.3
    assert np.all(np.abs(L[far, 2] + math.pi / 2) <= 1.0 + 0.1)  # within the spread (plus noise)


def test_planar_k2_gaussian_mixture_learns_near_tight_far_wide():
    """An independent GMM (scikit-learn) on the local data finds the two behaviours of Fig. 2."""
    L = planar_local(planar_ndt_demonstrations(rng(5)))
    gmm = GaussianMixture(n_components=2, covariance_type="full", random_state=0).fit(L)
    near, far = np.argsort(gmm.means_[:, 1])
    assert gmm.means_[near, 1] < 0.1 < 0.4 < gmm.means_[far, 1]
    assert math.sqrt(gmm.covariances_[near, 2, 2]) < 0.05
    assert math.sqrt(gmm.covariances_[far, 2, 2]) > 0.3
    assert gmm.means_[near, 2] == pytest.approx(-math.pi / 2, abs=0.01)


def test_planar_world_angle_is_frame_angle_minus_half_pi_near_the_line():
    for d in planar_ndt_demonstrations(rng(6), 3):
        a_f = d.frames["surface"][0, 2]
        assert -0.6 <= a_f <= 0.6
        x_f = d.frames["surface"][0, :2]
        normal = np.array([-math.sin(a_f), math.cos(a_f)])
        near = (d.X[:, :2] - x_f) @ normal < 0.1
        err = np.angle(np.exp(1j * (d.X[near, 2] - (a_f - math.pi / 2))))
        assert np.abs(err).max() < 0.1


def test_planar_fixed_surface_pose():
    demos = planar_ndt_demonstrations(rng(7), 3, surface_pose=(0.2, -0.1, 0.3))
    for d in demos:
        np.testing.assert_array_equal(d.frames["surface"][0], [0.2, -0.1, 0.3])


# ---- Section V -----------------------------------------------------------------------------------------------------
def test_probe_orientation_meets_the_surface_at_45_degrees():
    q = ndt_probe_orientation()
    ref = (Rotation.from_rotvec([math.pi, 0, 0]) * Rotation.from_rotvec([math.pi / 4, 0, 0]))
    assert quat.angle_between(q, ref.as_quat(scalar_first=True)) < 1e-12
    assert q[0] >= 0.0
    axis = quat.matrix_from_quaternion(q)[:, 2]
    np.testing.assert_allclose(axis, [0.0, math.sqrt(0.5), -math.sqrt(0.5)], atol=1e-15)
    assert math.degrees(math.acos(-axis[2])) == pytest.approx(45.0)
    assert quat.angle_between(ndt_probe_orientation(math.radians(30)), q) == pytest.approx(math.radians(15))


def test_pose_near_surface_fixed_orientation_far_wide():
    demos = pose_ndt_demonstrations(rng(8))
    L = local_data(demos, ["surface"])[0][0]
    target = ndt_probe_orientation()
    near, far = L[:, 2] < 0.05, L[:, 2] > 0.25
    assert near.mean() > 0.35 and far.mean() > 0.35
    err_deg = np.degrees(quat.angle_between(L[:, 3:], target))
    assert math.sqrt(np.mean(err_deg[near] ** 2)) < 3.0  # spread about the 45-degree target
    axis = quat.matrix_from_quaternion(L[:, 3:])[:, :, 2]  # probe axis in the surface frame
    tilt = np.degrees(np.arccos(np.clip(-axis[:, 2], -1.0, 1.0)))  # angle to the inward normal
    assert abs(tilt[near].mean() - 45.0) < 2.0
    assert math.sqrt(np.mean(err_deg[far] ** 2)) > 15.0  # tens of degrees far away
    assert np.abs(L[near, :2]).max() <= 0.15 + 1e-9  # spread along the surface
    assert np.ptp(L[near, 0]) > 0.1 and np.ptp(L[near, 1]) > 0.1


def test_pose_surface_frames_in_the_box_and_within_30_degrees():
    demos = pose_ndt_demonstrations(rng(9))
    frames = np.array([d.frames["surface"][0] for d in demos])
    lo, hi = np.array([0.6, -0.3, 0.0]), np.array([0.9, 0.1, 0.3])
    assert np.all((frames[:, :3] >= lo) & (frames[:, :3] <= hi))
    tilt = np.degrees(quat.angle_between(frames[:, 3:], [1.0, 0.0, 0.0, 0.0]))
    assert np.all(tilt <= 30.0 + 1e-9) and np.ptp(tilt) > 5.0


def test_pose_quaternion_signs_are_mixed():
    demos = pose_ndt_demonstrations(rng(10))
    w = np.concatenate([d.X[:, 3] for d in demos])
    assert 0.3 < np.mean(w < 0.0) < 0.7
    frame_w = np.array([d.frames["surface"][0, 3] for d in demos])
    assert np.any(frame_w < 0.0) and np.any(frame_w > 0.0)
    unmixed = pose_ndt_demonstrations(rng(10), mix_signs=False)
    for a, b in zip(demos, unmixed, strict=True):  # same rotations either way
        assert quat.angle_between(a.X[:, 3:], b.X[:, 3:]).max() < 1e-7


# ---- plugging --------------------------------------------------------------------------------------------------
def test_plug_converges_to_the_goal_in_the_socket_frame():
    demos = plug_demonstrations(rng(11))
    X_local, phase, groups = local_data(demos, ["base", "socket"])
    goal_q = quat.from_rotvec([math.pi, 0.0, 0.0])
    end = phase > 0.92  # the hold
    err_p = np.linalg.norm(X_local[1, end, :3] - [0.0, 0.0, 0.02], axis=1)
    err_q = np.degrees(quat.angle_between(X_local[1, end, 3:], goal_q))
    assert math.sqrt(np.mean(err_p**2)) < 0.003 and err_p.max() < 0.01  # 1 mm per axis of noise
    assert math.sqrt(np.mean(err_q**2)) < 1.5 and err_q.max() < 3.0  # 0.5 degree per axis
    start = phase == 0.0
    assert np.all(X_local[1, start, :3].std(axis=0) > 0.05)  # free start, seen from the socket
    start_err = np.degrees(quat.angle_between(X_local[1, start, 3:], goal_q))
    assert np.ptp(start_err) > 10.0
    # the base frame is the world: local data in it are the states themselves
    np.testing.assert_allclose(X_local[0, :, :3], np.concatenate([d.X[:, :3] for d in demos]), atol=1e-15)
    for d in demos:
        np.testing.assert_array_equal(d.frames["base"][0], [0, 0, 0, 1, 0, 0, 0])
    np.testing.assert_array_equal(groups, np.repeat(np.arange(8), 450))


def test_plug_insertion_starts_from_a_neighbourhood_above_the_socket():
    """At the end of the approach the plug is 6 cm above the goal along the socket axis, missed laterally by
    about pre_insertion_spread (1.5 cm per axis); the wobble has faded out."""
    demos = plug_demonstrations(rng(13), 40, wobble_position=0.0)
    X_local, _, _ = local_data(demos, ["base", "socket"])
    pre = X_local[1].reshape(40, 450, 7)[:, 299, :3]  # the last approach sample
    np.testing.assert_allclose(pre[:, 2], 0.08, atol=2e-4)
    assert np.all((pre[:, :2].std(axis=0) > 0.01) & (pre[:, :2].std(axis=0) < 0.02))
    assert np.all(np.abs(pre[:, :2].mean(axis=0)) < 0.01)


def test_plug_sockets_vary_and_signs_are_mixed():
    demos = plug_demonstrations(rng(12))
    sockets = np.array([d.frames["socket"][0] for d in demos])
    assert np.all(np.ptp(sockets[:, :3], axis=0) > 0.1)
    assert np.ptp(np.degrees(quat.angle_between(sockets[:, 3:], sockets[0, 3:]))) > 5.0
    w = np.concatenate([d.X[:, 3] for d in demos])
    assert np.any(w < 0.0) and np.any(w > 0.0)


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda: planar_ndt_demonstrations(rng(), 0), r"n_demos: expected an int >= 1, got 0"),
        (lambda: planar_ndt_demonstrations(rng(), 2.0), r"n_demos: expected an int >= 1, got 2.0"),
        (lambda: planar_ndt_demonstrations(rng(), rate_hz=0.0), r"rate_hz: must be > 0"),
        (lambda: planar_ndt_demonstrations(rng(), near_band=(0.0, 0.5)), r"near_band must end before far_band"),
        (lambda: pose_ndt_demonstrations(rng(), far_band=(0.4, 0.3)), r"far_band: expected \(low, high\) with low"),
        (lambda: pose_ndt_demonstrations(rng(), scan_duration_s=0.01), r"scan_duration_s: 0.01 s at 100.0 Hz gives"),
        (lambda: plug_demonstrations(rng(), hold_duration_s=0.0), r"hold_duration_s: 0.0 s at 100.0 Hz gives"),
    ],
)
def test_argument_errors(call, match):
    with pytest.raises(ValueError, match=match):
        call()
