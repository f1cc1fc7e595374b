"""Tests of teleassist.demonstrations: validation, canonical states and the local view of eq. (1)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from teleassist import quaternion as quat
from teleassist.demonstrations import (
    Demonstration,
    canonical_states,
    local_data,
    make_demonstration,
)
from teleassist.spaces import PLANAR, POSE, euclidean


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(20160101)


def random_unit_quaternions(rng: np.random.Generator, n: int) -> np.ndarray:
    q = rng.standard_normal((n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def random_states(rng: np.random.Generator, space, n: int) -> np.ndarray:
    if space is PLANAR:
        return np.column_stack((rng.uniform(-1, 1, (n, 2)), rng.uniform(-3 * np.pi, 3 * np.pi, n)))
    if space is POSE:
        return np.column_stack((rng.uniform(-1, 1, (n, 3)), random_unit_quaternions(rng, n)))
    return rng.standard_normal((n, space.n_ambient))


def assert_states_equal(space, A, B, atol=1e-9):
    """Sign-aware and wrap-aware comparison of states."""
    A, B = np.asarray(A), np.asarray(B)
    np.testing.assert_allclose(space.log(A, B), 0.0, atol=atol)


def demo(rng, space=PLANAR, n=50, n_frames=1, **kwargs) -> Demonstration:
    frames = {f"frame{j}": random_states(rng, space, n) for j in range(n_frames)}
    return make_demonstration(space, np.arange(n) * 0.01, random_states(rng, space, n), frames, **kwargs)


# ---- make_demonstration --------------------------------------------------------------------------------------------
def test_make_demonstration_validates_and_canonicalises(rng):
    n = 40
    X = random_states(rng, POSE, n)
    X[::2, 3:] *= -1.0  # both signs
    X[1, 3:] *= 1.0005  # a slightly off-unit quaternion (within the 1e-3 tolerance)
    frame = np.array([0.1, 0.2, 0.3, -0.5, 0.5, 0.5, 0.5])  # constant frame, negative w
    d = make_demonstration(POSE, np.linspace(0.0, 1.0, n), X, {"surface": frame}, "run-1", {"operator": ("a", "b")})
    assert d.n_samples == n and d.frame_names == ("surface",) and d.name == "run-1"
    assert d.duration == pytest.approx(1.0)
    assert np.all(d.X[:, 3] >= 0.0)
    np.testing.assert_allclose(np.linalg.norm(d.X[:, 3:], axis=1), 1.0, atol=1e-15)
    unit = X.copy()
    unit[:, 3:] /= np.linalg.norm(X[:, 3:], axis=1, keepdims=True)
    assert_states_equal(POSE, d.X, unit, atol=1e-12)
    assert d.frames["surface"].shape == (n, 7)
    np.testing.assert_array_equal(d.frames["surface"][7], [0.1, 0.2, 0.3, 0.5, -0.5, -0.5, -0.5])  # w >= 0
    assert d.metadata == {"operator": ["a", "b"]}  # normalised as JSON would return it
    for arr in (d.t, d.X, d.frames["surface"]):
        with pytest.raises(ValueError, match="read-only"):
            arr[0] = 0.0


def test_canonical_signs_false_keeps_signs_but_renormalises(rng):
    X = random_states(rng, POSE, 10)
    X[:5, 3:] *= -1.0
    X[0, 3:] *= 1.0002
    d = make_demonstration(POSE, np.arange(10.0), X, {"f": X}, canonical_signs=False)
    np.testing.assert_array_equal(np.sign(d.X[:, 3]), np.sign(X[:, 3]))
    np.testing.assert_allclose(np.linalg.norm(d.X[:, 3:], axis=1), 1.0, atol=1e-15)
    np.testing.assert_array_equal(d.X[1:], X[1:])


def test_planar_angles_are_wrapped(rng):
    X = random_states(rng, PLANAR, 30)
    d = make_demonstration(PLANAR, np.arange(30.0), X, {"line": X})
    assert np.all((d.X[:, 2] >= -np.pi) & (d.X[:, 2] < np.pi))
    np.testing.assert_allclose(np.cos(d.X[:, 2]), np.cos(X[:, 2]), atol=1e-12)
    np.testing.assert_allclose(np.sin(d.X[:, 2]), np.sin(X[:, 2]), atol=1e-12)


@pytest.mark.parametrize("space", [PLANAR, POSE, euclidean(3)])
def test_canonical_states_is_exactly_idempotent(rng, space):
    X = random_states(rng, space, 2000)
    if space is PLANAR:
        X[:10, 2] = np.nextafter(np.pi, 0.0) - np.arange(10) * 1e-16  # just below pi
        X[10:20, 2] = -np.pi + np.arange(10) * 1e-16
    if space is POSE:
        X[:500, 3:] *= 1.0 + rng.uniform(-5e-4, 5e-4, (500, 1))
    once = canonical_states(space, X)
    twice = canonical_states(space, once)
    np.testing.assert_array_equal(once, twice)
    assert_states_equal(space, once, space.check_states(X))


def _base(rng):
    n = 5
    X = random_states(rng, PLANAR, n)
    return {"space": PLANAR, "t": np.arange(n) * 0.1, "X": X, "frames": {"line": X.copy()}}


@pytest.mark.parametrize(
    ("change", "match"),
    [
        ({"space": "planar"}, r"space: expected a StateSpace"),  # a name instead of a space
        ({"t": np.zeros((5, 1))}, r"t: expected shape \(n_samples,\)"),  # 2-D time stamps
        ({"t": [0.0]}, r"t: a demonstration needs at least 2 samples, got 1"),  # one sample
        ({"t": [0.0, 0.1, 0.1, 0.2, 0.3]}, r"t: time stamps \(s\) must be strictly increasing; t\[2\]"),  # repeat
        ({"t": [0.0, 0.1, np.nan, 0.2, 0.3]}, r"t: contains NaN or infinite"),  # NaN time
        ({"X": np.zeros((4, 3))}, r"X: expected shape \(5, 3\) \(one state per time stamp\)"),  # too few states
        ({"X": np.zeros((5, 2))}, r"X: expected shape \(n_samples, 3\)"),  # wrong width
        ({"X": np.full((5, 3), np.inf)}, r"X: contains NaN or infinite"),  # infinite states
        ({"frames": {}}, r"frames: at least one task frame is required"),  # no frame
        ({"frames": {"": np.zeros(3)}}, r"frames: '' is not a valid frame name"),  # empty name
        ({"frames": {"a.b": np.zeros(3)}}, r"frames: 'a.b' is not a valid frame name"),  # dot in a name
        ({"frames": [("a", np.zeros(3)), ("a", np.zeros(3))]}, r"frames: the frame name 'a' appears more than once"),
        ({"frames": {"line": np.zeros((4, 3))}}, r"frames\['line'\]: expected shape \(5, 3\)"),  # short frame
        ({"frames": {"line": np.full((5, 3), np.nan)}}, r"frames\['line'\]: contains NaN"),  # NaN pose
        ({"frames": ["line"]}, r"frames: expected a mapping of frame name to poses"),  # not pairs
        ({"name": 3}, r"name: expected a str, got int"),  # non-str name
        ({"metadata": {"x": object()}}, r"metadata: not JSON-serialisable"),  # unserialisable value
        ({"metadata": {1: "a"}}, r"metadata: keys must be str, got 1"),  # int key, silently str-ed by json
        ({"metadata": {"a": [{"b": {2.0: 1}}]}}, r"metadata\['a'\]\[0\]\['b'\]: keys must be str"),  # nested key
        ({"metadata": {"x": float("nan")}}, r"metadata: not JSON-serialisable"),  # NaN in metadata
        ({"metadata": [1, 2]}, r"metadata: expected a JSON object \(dict\), got list"),  # not an object
    ],
)
def test_make_demonstration_rejects(rng, change, match):
    kwargs = _base(rng) | change
    with pytest.raises(ValueError, match=match):
        make_demonstration(**kwargs)


def test_make_demonstration_rejects_non_unit_quaternions(rng):
    X = random_states(rng, POSE, 5)
    X[3, 3:] *= 1.01
    with pytest.raises(ValueError, match=r"frames\['f'\]: part 'orientation' must hold unit quaternions"):
        make_demonstration(POSE, np.arange(5.0), random_states(rng, POSE, 5), {"f": X})


# ---- local_data ------------------------------------------------------------------------------------------------------
def test_local_data_planar_matches_explicit_formula(rng):
    d1, d2 = demo(rng, PLANAR, 30, 2), demo(rng, PLANAR, 20, 2)
    X_local, phase, groups = local_data([d1, d2], ["frame1", "frame0"])
    assert X_local.shape == (2, 50, 3) and phase.shape == (50,) and groups.shape == (50,)
    for j, name in enumerate(["frame1", "frame0"]):
        rows = []
        for d in (d1, d2):
            f = d.frames[name]
            c, s = np.cos(f[:, 2]), np.sin(f[:, 2])
            dx, dy = d.X[:, 0] - f[:, 0], d.X[:, 1] - f[:, 1]
            angle = np.arctan2(np.sin(d.X[:, 2] - f[:, 2]), np.cos(d.X[:, 2] - f[:, 2]))
            rows.append(np.column_stack((c * dx + s * dy, -s * dx + c * dy, angle)))
        assert_states_equal(PLANAR, X_local[j], np.concatenate(rows), atol=1e-12)
    assert np.all((X_local[..., 2] >= -np.pi) & (X_local[..., 2] < np.pi))
    np.testing.assert_array_equal(groups, [0] * 30 + [1] * 20)
    np.testing.assert_allclose(phase[:30], np.linspace(0.0, 1.0, 30), atol=1e-15)
    np.testing.assert_allclose(phase[30:], np.linspace(0.0, 1.0, 20), atol=1e-15)


def test_local_data_pose_matches_scipy(rng):
    d = demo(rng, POSE, 60, 1)  # the frame moves at every sample
    X_local = local_data([d], ["frame0"])[0][0]
    f = d.frames["frame0"]
    R_f = Rotation.from_quat(f[:, 3:], scalar_first=True)
    R_x = Rotation.from_quat(d.X[:, 3:], scalar_first=True)
    p_ref = R_f.inv().apply(d.X[:, :3] - f[:, :3])
    q_ref = (R_f.inv() * R_x).as_quat(scalar_first=True)
    np.testing.assert_allclose(X_local[:, :3], p_ref, atol=1e-12)
    np.testing.assert_allclose(quat.angle_between(X_local[:, 3:], q_ref), 0.0, atol=1e-7)
    assert np.all(X_local[:, 3] >= 0.0)


@pytest.mark.parametrize("space", [PLANAR, POSE])
def test_local_data_invariant_to_a_common_rigid_transform(rng, space):
    demos = [demo(rng, space, 40, 2) for _ in range(3)]
    before = local_data(demos, ["frame0", "frame1"])[0]
    if space is PLANAR:
        phi, shift = 1.1, np.array([0.3, -2.0])
        c, s = math.cos(phi), math.sin(phi)
        R = np.array([[c, -s], [s, c]])

        def move(x):
            return np.column_stack((x[:, :2] @ R.T + shift, x[:, 2] + phi))
    else:
        q_T = random_unit_quaternions(rng, 1)[0]
        R = quat.matrix_from_quaternion(q_T)
        shift = np.array([0.5, -1.0, 2.0])

        def move(x):
            return np.column_stack((x[:, :3] @ R.T + shift, quat.multiply(q_T, x[:, 3:])))
    moved = [make_demonstration(space, d.t, move(d.X), {k: move(v) for k, v in d.frames.items()}) for d in demos]
    after = local_data(moved, ["frame0", "frame1"])[0]
    for j in range(2):
        assert_states_equal(space, before[j], after[j], atol=1e-9)


def test_local_data_invariant_to_quaternion_signs(rng):
    d = demo(rng, POSE, 50, 1)
    flip = rng.random((50, 1)) < 0.5
    X = np.where(np.column_stack((np.zeros((50, 3), bool), np.repeat(flip, 4, 1))), -d.X, d.X)
    F = d.frames["frame0"].copy()
    F[::3, 3:] *= -1.0
    flipped = make_demonstration(POSE, d.t, X, {"frame0": F}, canonical_signs=False)
    assert np.any(flipped.X[:, 3] < 0) and np.any(flipped.frames["frame0"][:, 3] < 0)
    np.testing.assert_allclose(local_data([flipped], ["frame0"])[0], local_data([d], ["frame0"])[0], atol=1e-12)


def test_local_data_euclidean_is_a_translation(rng):
    space = euclidean(2)
    d = demo(rng, space, 10, 1)
    np.testing.assert_allclose(local_data([d], ["frame0"])[0][0], d.X - d.frames["frame0"], atol=1e-15)


@pytest.mark.parametrize(
    ("frames", "match"),
    [
        (["frame0", "missing"], r"demos\[1\] \('second'\) has no frame 'missing'; its frames are \['frame0'"),
        ([], r"frame_names: at least one frame is required"),  # nothing requested
        (["frame0", "frame0"], r"frame_names: names must be unique"),  # duplicate request
    ],
)
def test_local_data_rejects(rng, frames, match):
    d1 = demo(rng, PLANAR, 10, 2)
    d2 = demo(rng, PLANAR, 10, 1, name="second")
    d1 = make_demonstration(PLANAR, d1.t, d1.X, {"frame0": d1.frames["frame0"], "missing": d1.frames["frame1"]})
    with pytest.raises(ValueError, match=match):
        local_data([d1, d2], frames)


def test_local_data_rejects_mixed_spaces_and_no_demos(rng):
    with pytest.raises(ValueError, match=r"demos\[1\] \(''\) is in state space 'pose', demos\[0\] in 'planar'"):
        local_data([demo(rng, PLANAR), demo(rng, POSE)], ["frame0"])
    with pytest.raises(ValueError, match=r"demos: at least one demonstration is required"):
        local_data([], ["frame0"])
