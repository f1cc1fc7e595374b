"""The non-assistive background component: the data's Gaussian, widened, that takes over far from the data."""

from __future__ import annotations

import numpy as np
import pytest

from teleassist.background import BACKGROUND_SPREAD, with_background
from teleassist.demonstrations import local_data
from teleassist.gmr import gmr
from teleassist.spaces import PLANAR
from teleassist.synthetic import planar_ndt_demonstrations
from teleassist.tpgmm import TPGMM

IN, OUT = ("position",), ("angle",)


@pytest.fixture(scope="module")
def planar():
    demos = planar_ndt_demonstrations(np.random.default_rng(0), 8)
    X, phase, _ = local_data(demos, ["surface"])
    model = TPGMM(PLANAR, n_components=2, init_params="time", random_state=0).fit(X, phase)
    return X, model


def test_the_background_is_the_data_gaussian_widened(planar):
    X, model = planar
    weights, means, covariances = with_background(PLANAR, X, model.weights_, model.means_, model.covariances_,
                                                  weight=0.01, reg_covar=1e-6)
    assert weights.shape == (3,) and means.shape == (1, 3, 3) and covariances.shape == (1, 3, 3, 3)
    np.testing.assert_allclose(weights, [0.99 * model.weights_[0], 0.99 * model.weights_[1], 0.01], rtol=1e-12)
    np.testing.assert_array_equal(means[:, :2], model.means_)  # the learned components are kept as they are
    np.testing.assert_array_equal(covariances[:, :2], model.covariances_)
    # Independent reference: the sample mean and (biased) covariance of the local data, which lie far from the
    # angle's wrap at +-pi, so that the tangent statistics are the linear ones.
    data = X[0]
    np.testing.assert_allclose(means[0, 2], data.mean(axis=0), atol=1e-9)
    reference = BACKGROUND_SPREAD**2 * (np.cov(data.T, bias=True) + 1e-6 * np.eye(3))
    np.testing.assert_allclose(covariances[0, 2], reference, rtol=1e-6)


def test_gmr_is_unchanged_near_the_data_and_wide_far_from_it(planar):
    X, model = planar
    weights, means, covariances = with_background(PLANAR, X, model.weights_, model.means_, model.covariances_,
                                                  weight=0.01)
    near, far = np.array([[0.0, 0.02]]), np.array([[0.0, 3.0]])
    plain_near = gmr(PLANAR, model.weights_, model.means_[0], model.covariances_[0], IN, OUT, near)
    with_near = gmr(PLANAR, weights, means[0], covariances[0], IN, OUT, near)
    assert with_near.resp[0, 2] < 1e-3
    assert abs(with_near.mean[0, 0] - plain_near.mean[0, 0]) < 1e-3
    # Its share of the spread of the means (eq. 7) widens the near prediction a little: the model keeps the
    # authority against the operator's 1e-2 rad^2 there (eq. 9's weight), 0.96 before and above 0.9 after.
    operator = 1e-2
    authority = [operator / (operator + g.covariance[0, 0, 0]) for g in (plain_near, with_near)]
    assert authority[0] > 0.95 and authority[1] > 0.9, authority

    plain_far = gmr(PLANAR, model.weights_, model.means_[0], model.covariances_[0], IN, OUT, far)
    with_far = gmr(PLANAR, weights, means[0], covariances[0], IN, OUT, far)
    assert with_far.resp[0, 2] > 0.99
    # Far away the prediction is the background's own conditional (eqs. 4-5), written out here.
    S = covariances[0, 2]
    conditional = S[2, 2] - S[2, :2] @ np.linalg.solve(S[:2, :2], S[:2, 2])
    assert with_far.covariance[0, 0, 0] == pytest.approx(conditional, rel=0.02)
    assert with_far.covariance[0, 0, 0] > 5.0 * plain_far.covariance[0, 0, 0]
    assert operator / (operator + with_far.covariance[0, 0, 0]) < 0.05  # the operator has it


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"weight": 0.0}, r"weight must be in \(0, 1\)"),
        ({"weight": 1.0}, r"weight must be in \(0, 1\)"),
        ({"weight": 0.1, "spread": 0.5}, r"spread must be a finite number >= 1"),
        ({"weight": 0.1, "spread": float("inf")}, r"spread must be a finite number >= 1"),
    ],
)
def test_bad_settings_are_refused(planar, kwargs, match):
    X, model = planar
    with pytest.raises(ValueError, match=match):
        with_background(PLANAR, X, model.weights_, model.means_, model.covariances_, **kwargs)


def test_shapes_that_do_not_fit_are_refused(planar):
    X, model = planar
    with pytest.raises(ValueError, match=r"X: expected shape \(n_frames, n_samples, 3\)"):  # TPGMM's check
        with_background(PLANAR, X[:, :, :2], model.weights_, model.means_, model.covariances_, weight=0.1)
    with pytest.raises(ValueError, match="shapes do not fit"):
        with_background(PLANAR, X, model.weights_[:1], model.means_, model.covariances_, weight=0.1)
