"""Tests of teleassist.lqr (and its compiled twin) against scipy's DARE solver, a 50-digit Riccati solver and analytic
cases."""

from __future__ import annotations

from decimal import Decimal, localcontext

import numpy as np
import pytest
import scipy.linalg

from teleassist import _tick_kernels
from teleassist.lqr import (
    closed_loop_spectral_radius,
    continuous_gains,
    double_integrator,
    scalar_gains,
    tracking_gains,
    tracking_gains_exact,
)

R_DEMO = 1e-2  # control cost weight of the reference demonstration
DTS = (1e-3, 1e-2)  # controller periods, in s


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(20160101)


# ---- independent references ----------------------------------------------------------------------------------
def _mm(X, Y):
    cols = range(len(Y[0]))
    return [[sum((row[k] * Y[k][j] for k in range(len(Y))), Decimal(0)) for j in cols] for row in X]


def _add(X, Y):
    return [[a + b for a, b in zip(rx, ry, strict=True)] for rx, ry in zip(X, Y, strict=True)]


def _tr(X):
    return [list(row) for row in zip(*X, strict=True)]


def _solve(M, Y):
    """M^{-1} Y in Decimal, Gauss-Jordan with partial pivoting."""
    n = len(M)
    aug = [list(M[i]) + list(Y[i]) for i in range(n)]
    for c in range(n):
        p = max(range(c, n), key=lambda i: abs(aug[i][c]))
        aug[c], aug[p] = aug[p], aug[c]
        aug[c] = [v / aug[c][c] for v in aug[c]]
        for i in range(n):
            if i != c and aug[i][c] != 0:
                f = aug[i][c]
                aug[i] = [a - f * b for a, b in zip(aug[i], aug[c], strict=True)]
    return [row[n:] for row in aug]


def dare_gains_decimal(precision, r, dt, digits=50):
    """Gains ``(Kp, Kd)`` of the full DARE, solved in ``digits``-digit decimal arithmetic by the structure-preserving
    doubling algorithm (A_k, G_k, H_k -> X), and the relative DARE residual of the solution."""
    P = np.asarray(precision, dtype=float)
    n = P.shape[0]
    with localcontext() as ctx:
        ctx.prec = digits
        Z, one, h, rr = Decimal(0), Decimal(1), Decimal(float(dt)), Decimal(float(r))
        A = [[Z] * (2 * n) for _ in range(2 * n)]
        B = [[Z] * n for _ in range(2 * n)]
        Q = [[Z] * (2 * n) for _ in range(2 * n)]
        for i in range(n):
            A[i][i] = A[n + i][n + i] = one
            A[i][n + i] = h
            B[i][i], B[n + i][i] = h * h / 2, h
            for j in range(n):
                Q[i][j] = Decimal(float(P[i, j]))  # exact value of the stored double
        eye = [[one if i == j else Z for j in range(2 * n)] for i in range(2 * n)]
        G = [[v / rr for v in row] for row in _mm(B, _tr(B))]
        H, Ak = Q, A
        for _ in range(200):
            W = _add(eye, _mm(G, H))
            WiA, WiG = _solve(W, Ak), _solve(W, G)
            H_next = _add(H, _mm(_mm(_tr(Ak), H), WiA))
            G = _add(G, _mm(_mm(Ak, WiG), _tr(Ak)))
            Ak = _mm(Ak, WiA)
            change = max(abs(a - b) for ra, rb in zip(H_next, H, strict=True) for a, b in zip(ra, rb, strict=True))
            H = H_next
            if change <= max(abs(v) for row in H for v in row) * Decimal(10) ** (8 - digits):
                break
        else:
            raise RuntimeError("doubling did not converge")
        X = H
        BtX = _mm(_tr(B), X)
        K = _solve(_add([[rr if i == j else Z for j in range(n)] for i in range(n)], _mm(BtX, B)), _mm(BtX, A))
        AtX = _mm(_tr(A), X)
        res = _add(_add(_mm(AtX, A), Q), [[-a - b for a, b in zip(rx, rk, strict=True)]
                                           for rx, rk in zip(X, _mm(_mm(AtX, B), K), strict=True)])
        residual = max(abs(v) for row in res for v in row) / max(abs(v) for row in X for v in row)
    K = np.array([[float(v) for v in row] for row in K])
    return K[:, :n], K[:, n:], float(residual)


def scipy_scalar_gains(s, dt):
    A, B = double_integrator(1, dt)
    X = scipy.linalg.solve_discrete_are(A, B, np.diag([s, 0.0]), np.eye(1))
    K = np.linalg.solve(np.eye(1) + B.T @ X @ B, B.T @ X @ A)
    return K[0, 0], K[0, 1]


def random_rotation(rng, n):
    V, upper = np.linalg.qr(rng.standard_normal((n, n)))
    return V * np.sign(np.diag(upper))


def random_precision(rng, eigenvalues, V=None):
    """``V diag(eigenvalues) V^T`` with ``V`` a random (or the given) orthogonal matrix."""
    V = random_rotation(rng, len(eigenvalues)) if V is None else V
    P = (V * np.asarray(eigenvalues)) @ V.T
    return 0.5 * (P + P.T)


def rel_fro(a, b):
    return np.linalg.norm(a - b) / np.linalg.norm(b)


# ---- scalar gains --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("dt", [1e-3, 1e-2, 1.0])
def test_scalar_gains_match_scipy_where_scipy_is_accurate(dt):
    s = np.logspace(-6, 14, 41)
    kp, kd = scalar_gains(s, dt)
    ref = np.array([scipy_scalar_gains(si, dt) for si in s])
    np.testing.assert_allclose(kp, ref[:, 0], rtol=1e-8)
    np.testing.assert_allclose(kd, ref[:, 1], rtol=1e-8)


@pytest.mark.parametrize("dt", [1e-4, 1e-3, 1e-2, 1.0])
def test_scalar_gains_match_50_digit_riccati_solution_over_the_whole_range(dt):
    s = np.concatenate([np.logspace(-12, 14, 14), [1e-20, 1e24]])
    kp, kd = scalar_gains(s, dt)
    for si, kpi, kdi in zip(s, kp, kd, strict=True):
        ref_kp, ref_kd, residual = dare_gains_decimal([[si]], 1.0, dt)
        assert residual < 1e-35  # the reference solves the DARE
        assert kpi == pytest.approx(ref_kp[0, 0], rel=1e-13)
        assert kdi == pytest.approx(ref_kd[0, 0], rel=1e-13)


def test_scalar_gains_are_at_least_as_accurate_as_scipy_at_the_extremes():
    # at s = 1e-12, dt = 1e-3 the closed-loop poles are within 1e-6 of 1 and scipy's solver loses digits
    dt = 1e-3
    for s in (1e-12, 1e-10, 1e14):
        ref_kp, ref_kd, _ = dare_gains_decimal([[s]], 1.0, dt)
        ours = np.array(scalar_gains(s, dt))
        theirs = np.array(scipy_scalar_gains(s, dt))
        ref = np.array([ref_kp[0, 0], ref_kd[0, 0]])
        err_ours = np.abs(ours / ref - 1).max()
        err_scipy = np.abs(theirs / ref - 1).max()
        assert err_ours < 1e-14
        assert err_ours <= max(err_scipy, 1e-15)


def test_scalar_gains_limits():
    dt = 1e-2
    kp, kd = scalar_gains(0.0, dt)  # no precision: no gain
    assert kp == 0.0
    assert kd == 0.0
    # small s: the continuous-time gains, with a relative correction -s^(1/4) dt / sqrt(2) (module docstring)
    s = np.array([1e-16, 1e-12, 1e-8])
    kp, kd = scalar_gains(s, dt)
    ckp, ckd = continuous_gains(s)
    correction = s**0.25 * dt / np.sqrt(2)
    np.testing.assert_allclose(kp / ckp - 1, -correction, rtol=1e-3)
    np.testing.assert_allclose(kd / ckd - 1, -correction / 2, rtol=1e-3)
    # large s: the deadbeat-position limit 2 / dt^2, 2 / dt
    kp, kd = scalar_gains(1e40, dt)
    assert kp == pytest.approx(2 / dt**2, rel=1e-12)
    assert kd == pytest.approx(2 / dt, rel=1e-12)


@pytest.mark.parametrize("dt", [1e-4, 1e-3, 1e-2, 1.0])
def test_scalar_gains_are_increasing_in_s(dt):
    s = np.logspace(-12, 14, 3000)
    kp, kd = scalar_gains(s, dt)
    assert np.all(np.diff(kp) > 0)
    assert np.all(np.diff(kd) > 0)
    kp, kd = scalar_gains(np.logspace(-12, 300, 3000), dt)  # non-decreasing up to rounding
    assert np.all(np.diff(kp) >= -4 * np.finfo(float).eps * kp[1:])
    assert np.all(np.diff(kd) >= -4 * np.finfo(float).eps * kd[1:])
    assert np.all(np.isfinite(kp))
    assert np.all(np.isfinite(kd))


def test_scalar_gains_keep_the_shape_of_s():
    kp, kd = scalar_gains(np.ones((2, 3)), 1e-3)
    assert kp.shape == (2, 3)
    assert kd.shape == (2, 3)


@pytest.mark.parametrize("dt", [1e-3, 1e-2, 1.0])
def test_closed_loop_poles_follow_the_closed_form(dt):
    # poles are the roots of z^2 - (4 g - 1 - g^2) z + g^2 with g = 2 / (2 + t + sqrt(t (t + 4)))
    for s in np.logspace(-8, 14, 23):
        t = np.sqrt(s) * dt**2 / 2
        g = 2 / (2 + t + np.sqrt(t * (t + 4)))
        expected = np.abs(np.roots([1.0, -(4 * g - 1 - g * g), g * g])).max()
        kp, kd = scalar_gains(s, dt)
        assert closed_loop_spectral_radius([[kp]], [[kd]], dt) == pytest.approx(expected, rel=1e-9)


def test_fastest_closed_loop_is_critically_damped_at_t_4():
    dt = 1e-2
    s_best = (2 * 4 / dt**2) ** 2  # t = 4
    kp, kd = scalar_gains(s_best, dt)
    assert closed_loop_spectral_radius([[kp]], [[kd]], dt) == pytest.approx(3 - 2 * np.sqrt(2), rel=1e-6)
    for s in (s_best / 4, s_best * 4):
        kp, kd = scalar_gains(s, dt)
        assert closed_loop_spectral_radius([[kp]], [[kd]], dt) > 3 - 2 * np.sqrt(2) + 1e-3


# ---- stability and the continuous-gain trap ------------------------------------------------------------------
@pytest.mark.parametrize("dt", DTS)
def test_discrete_gains_are_stabilising_for_variances_1e_10_to_1e2(dt, rng):
    for variance in np.logspace(-10, 2, 25):
        Kp, Kd = tracking_gains([[1.0 / variance]], R_DEMO, dt)
        assert closed_loop_spectral_radius(Kp, Kd, dt) < 1
    # mixed variances along random directions
    for _ in range(20):
        variances = 10.0 ** rng.uniform(-10, 2, size=3)
        Kp, Kd = tracking_gains(random_precision(rng, 1.0 / variances), R_DEMO, dt)
        assert closed_loop_spectral_radius(Kp, Kd, dt) < 1


def test_discrete_gains_at_variance_1e_8_and_dt_1e_2_match_the_measured_radius():
    # method notes: the discrete Riccati solution stays stable at 0.38; the closed form gives (3 - sqrt(5)) / 2
    dt = 1e-2
    Kp, Kd = tracking_gains([[1e8]], R_DEMO, dt)
    assert closed_loop_spectral_radius(Kp, Kd, dt) == pytest.approx((3 - np.sqrt(5)) / 2, rel=1e-8)


@pytest.mark.parametrize(
    ("dt", "variance"),
    [
        (1e-2, 1e-8),  # the regularisation floor at a 100 Hz loop
        (1e-3, 1e-12),  # at 1 kHz the trap needs a variance below dt^4 / (4 r) = 2.5e-11
    ],
)
def test_continuous_gains_are_a_trap_at_small_variance(dt, variance):
    kp, kd = continuous_gains(1.0 / (variance * R_DEMO))
    assert closed_loop_spectral_radius([[kp]], [[kd]], dt) > 1
    Kp, Kd = tracking_gains([[1.0 / variance]], R_DEMO, dt)
    assert closed_loop_spectral_radius(Kp, Kd, dt) < 1


@pytest.mark.parametrize("dt", DTS)
def test_continuous_gains_become_unstable_at_s_4_over_dt4(dt):
    # Jury: with kd = sqrt(2 kp), the sampled loop has a pole at -1 when kd dt = 2, i.e. s = 4 / dt^4
    s_star = 4 / dt**4
    for factor, unstable in ((0.99, False), (1.01, True)):
        kp, kd = continuous_gains(s_star * factor)
        assert (closed_loop_spectral_radius([[kp]], [[kd]], dt) > 1) == unstable
    assert float(continuous_gains(0.0)[1]) == 0.0


def test_continuous_gain_trap_radius_at_variance_1e_8():
    # exact zero-order-hold discretisation: 7.26 (a semi-implicit Euler integrator gives 12.7)
    kp, kd = continuous_gains(1e10)
    assert closed_loop_spectral_radius([[kp]], [[kd]], 1e-2) == pytest.approx(7.2617, abs=1e-3)


# ---- full tracking gains -------------------------------------------------------------------------------------
@pytest.mark.parametrize("dt", DTS)
@pytest.mark.parametrize("n_dofs", [1, 3, 6])
@pytest.mark.parametrize(
    ("log10_min", "log10_max"),
    [
        (0, 2),  # well conditioned
        (-2, 6),  # variances 1e-6 .. 1e2
        (-2, 10),  # variances 1e-10 .. 1e2: condition number 1e12
    ],
)
def test_tracking_gains_match_scipy_on_the_full_system(dt, n_dofs, log10_min, log10_max, rng):
    for _ in range(3):
        lam = 10.0 ** rng.uniform(log10_min, log10_max, size=n_dofs)
        lam[0], lam[-1] = 10.0**log10_min, 10.0**log10_max
        P = random_precision(rng, lam)
        Kp, Kd = tracking_gains(P, R_DEMO, dt)
        ref_kp, ref_kd = tracking_gains_exact(P, R_DEMO, dt)
        # norm-wise: a backward-stable eigh perturbs small eigenvalues by eps ||P||, so the error grows like
        # eps cond(P)^(3/4) in Kd (1e-7 at cond 1e12)
        assert rel_fro(Kp, ref_kp) < 1e-6
        assert rel_fro(Kd, ref_kd) < 1e-6


def test_tracking_gains_match_a_50_digit_solution_of_the_full_system(rng):
    dt = 1e-2
    for lam, rtol in (
        ([1.0, 3.0, 10.0], 1e-8),  # well conditioned
        ([1e-2, 1e4, 1e10], 1e-6),  # condition number 1e12: eigh's eps ||P|| on the smallest eigenvalue
    ):
        P = random_precision(rng, lam)
        ref_kp, ref_kd, residual = dare_gains_decimal(P, R_DEMO, dt)
        assert residual < 1e-30
        Kp, Kd = tracking_gains(P, R_DEMO, dt)
        assert rel_fro(Kp, ref_kp) < rtol
        assert rel_fro(Kd, ref_kd) < rtol


def test_tracking_gains_are_exactly_symmetric_and_equivariant_under_rotation(rng):
    for n_dofs in (2, 3, 6):
        P = random_precision(rng, 10.0 ** rng.uniform(-2, 10, size=n_dofs))
        Kp, Kd = tracking_gains(P, R_DEMO, 1e-3)
        np.testing.assert_array_equal(Kp, Kp.T)
        np.testing.assert_array_equal(Kd, Kd.T)
        P = random_precision(rng, 10.0 ** rng.uniform(-2, 4, size=n_dofs))
        Kp, Kd = tracking_gains(P, R_DEMO, 1e-3)
        Rot = random_rotation(rng, n_dofs)
        Kp_rot, Kd_rot = tracking_gains(Rot @ P @ Rot.T, R_DEMO, 1e-3)
        np.testing.assert_allclose(Kp_rot, Rot @ Kp @ Rot.T, atol=1e-9 * np.abs(Kp).max())
        np.testing.assert_allclose(Kd_rot, Rot @ Kd @ Rot.T, atol=1e-9 * np.abs(Kd).max())


def test_tracking_gains_of_diagonal_precision_are_the_scalar_gains():
    dt = 1e-3
    lam = np.array([0.0, 1e-2, 1.0, 1e4, 1e10])
    Kp, Kd = tracking_gains(np.diag(lam), R_DEMO, dt)
    kp, kd = scalar_gains(lam / R_DEMO, dt)
    np.testing.assert_allclose(np.diag(Kp), kp, rtol=1e-14)
    np.testing.assert_allclose(np.diag(Kd), kd, rtol=1e-14)
    assert np.count_nonzero(Kp - np.diag(np.diag(Kp))) == 0


def test_the_variance_floor_clips_the_precision_and_bounds_the_stiffness(rng):
    dt, min_variance = 1e-3, 1e-5
    V = random_rotation(rng, 3)
    P = random_precision(rng, [1e2, 1e6, 1e12], V)  # the last two beyond 1 / min_variance = 1e5
    Kp, Kd = tracking_gains(P, R_DEMO, dt, min_variance=min_variance)
    kp, kd = scalar_gains(np.array([1e2, 1e5, 1e5]) / R_DEMO, dt)
    np.testing.assert_allclose(Kp, (V * kp) @ V.T, atol=1e-9 * kp.max())
    np.testing.assert_allclose(Kd, (V * kd) @ V.T, atol=1e-9 * kd.max())
    assert np.linalg.eigvalsh(Kp).max() <= kp.max() * (1 + 1e-12)
    assert closed_loop_spectral_radius(Kp, Kd, dt) < 1  # the clipped gains still stabilise
    unclipped = tracking_gains(P, R_DEMO, dt, min_variance=1e-13)[0]  # a floor below every variance: no change
    np.testing.assert_array_equal(unclipped, tracking_gains(P, R_DEMO, dt)[0])


@pytest.mark.parametrize("max_precision", [np.inf, 1e5])  # no floor; the variance floor of AssistConfig
def test_the_compiled_gains_equal_tracking_gains(max_precision, rng):
    dt = 1e-3
    for n_dofs in (1, 3, 6):
        P = random_precision(rng, 10.0 ** rng.uniform(-2, 10, size=n_dofs))
        kp, kd = np.empty((n_dofs, n_dofs)), np.empty((n_dofs, n_dofs))
        _tick_kernels.gains_kernel(P, R_DEMO, dt, max_precision, kp, kd)
        ref_kp, ref_kd = tracking_gains(P, R_DEMO, dt, min_variance=1.0 / max_precision)
        np.testing.assert_allclose(kp, ref_kp, rtol=1e-12, atol=1e-12 * np.abs(ref_kp).max())
        np.testing.assert_allclose(kd, ref_kd, rtol=1e-12, atol=1e-12 * np.abs(ref_kd).max())
    _tick_kernels.gains_kernel(np.zeros((n_dofs, n_dofs)), R_DEMO, dt, max_precision, kp, kd)
    assert not kp.any() and not kd.any()  # no precision: no gain


def test_zero_precision_gives_zero_gains():
    Kp, Kd = tracking_gains(np.zeros((3, 3)), R_DEMO, 1e-3)
    np.testing.assert_array_equal(Kp, 0.0)
    np.testing.assert_array_equal(Kd, 0.0)


def test_round_off_negative_eigenvalues_are_clipped_to_zero(rng):
    dt = 1e-3
    V = random_rotation(rng, 3)
    P = random_precision(rng, [-1e-12, 1.0, 2.0], V)  # -1e-12 relative to the largest: round-off
    Kp, Kd = tracking_gains(P, R_DEMO, dt)
    kp, kd = scalar_gains(np.array([0.0, 1.0, 2.0]) / R_DEMO, dt)
    np.testing.assert_allclose(Kp, (V * kp) @ V.T, atol=1e-9 * kp.max())
    np.testing.assert_allclose(Kd, (V * kd) @ V.T, atol=1e-9 * kd.max())


def test_tracking_gains_write_into_out_arrays(rng):
    P = random_precision(rng, [1.0, 1e3, 1e6])
    out_kp, out_kd = np.empty((3, 3)), np.empty((3, 3))
    Kp, Kd = tracking_gains(P, R_DEMO, 1e-3, out_kp=out_kp, out_kd=out_kd)
    assert Kp is out_kp
    assert Kd is out_kd
    ref_kp, ref_kd = tracking_gains(P, R_DEMO, 1e-3)
    np.testing.assert_array_equal(out_kp, ref_kp)
    np.testing.assert_array_equal(out_kd, ref_kd)


def test_tracking_gains_exact_returns_the_scipy_gains():
    dt, s = 1e-2, 1e6
    Kp, Kd = tracking_gains_exact([[s * R_DEMO]], R_DEMO, dt)
    ref = scipy_scalar_gains(s, dt)
    assert Kp[0, 0] == pytest.approx(ref[0], rel=1e-12)
    assert Kd[0, 0] == pytest.approx(ref[1], rel=1e-12)


def test_double_integrator_is_the_exact_discretisation():
    dt = 0.05
    A, B = double_integrator(2, dt)
    Ac = np.block([[np.zeros((2, 2)), np.eye(2)], [np.zeros((2, 2)), np.zeros((2, 2))]])
    Bc = np.vstack([np.zeros((2, 2)), np.eye(2)])
    M = scipy.linalg.expm(np.block([[Ac, Bc], [np.zeros((2, 6))]]) * dt)  # zero-order hold
    np.testing.assert_allclose(A, M[:4, :4], atol=1e-15)
    np.testing.assert_allclose(B, M[:4, 4:], atol=1e-15)


# ---- bad input -----------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("precision", "match"),
    [
        (np.ones((2, 3)), r"square 2-D array of shape \(n_dofs, n_dofs\), got shape \(2, 3\)"),  # non-square
        (np.ones(3), r"square 2-D array .* got shape \(3,\)"),  # 1-D
        (np.ones((2, 2, 2)), r"square 2-D array .* got shape \(2, 2, 2\)"),  # 3-D
        (np.zeros((0, 0)), r"square 2-D array .* got shape \(0, 0\)"),  # empty
        (np.array([[1.0, np.nan], [np.nan, 1.0]]), "contains NaN or infinite values"),  # NaN
        (np.array([[np.inf, 0.0], [0.0, 1.0]]), "contains NaN or infinite values"),  # infinite
        (np.array([[1.0, 0.1], [0.0, 1.0]]), r"not symmetric: max \|P - P\^T\| = 0.1 exceeds"),  # non-symmetric
        (np.diag([1.0, -1e-3]), "not positive semidefinite: smallest eigenvalue -0.001"),  # indefinite
    ],
)
def test_tracking_gains_reject_bad_precision(precision, match):
    with pytest.raises(ValueError, match=match):
        tracking_gains(precision, R_DEMO, 1e-3)


def test_tracking_gains_accept_asymmetry_within_tolerance_and_read_the_lower_triangle():
    P = np.array([[2.0, 0.5 + 1e-9], [0.5, 1.0]])
    Kp, Kd = tracking_gains(P, R_DEMO, 1e-3)  # 5e-10 relative asymmetry: round-off of an inverse
    np.testing.assert_array_equal(Kp, Kp.T)
    ref_kp, ref_kd = tracking_gains_exact(np.array([[2.0, 0.5], [0.5, 1.0]]), R_DEMO, 1e-3)
    assert rel_fro(Kp, ref_kp) < 1e-8
    assert rel_fro(Kd, ref_kd) < 1e-8
    np.testing.assert_array_equal(tracking_gains_exact(P, R_DEMO, 1e-3)[0], ref_kp)


def test_tracking_gains_accept_nested_lists():
    P = [[2.0, 0.5], [0.5, 1.0]]
    np.testing.assert_array_equal(tracking_gains(P, R_DEMO, 1e-3)[0], tracking_gains(np.array(P), R_DEMO, 1e-3)[0])


@pytest.mark.parametrize(
    "r",
    [
        0.0,  # zero
        -1e-2,  # negative
        float("nan"),  # NaN
        float("inf"),  # infinite
        "0.01",  # not a number
    ],
)
def test_tracking_gains_reject_bad_r(r):
    with pytest.raises(ValueError, match=r"r \(the control cost weight, R = r I\) must be positive and finite"):
        tracking_gains(np.eye(2), r, 1e-3)
    with pytest.raises(ValueError, match=r"r \(the control cost weight"):
        tracking_gains_exact(np.eye(2), r, 1e-3)


def test_tracking_gains_reject_bad_out():
    P = np.eye(2)
    with pytest.raises(ValueError, match=r"out_kp must be a float64 array of shape \(2, 2\), got float64 array"):
        tracking_gains(P, R_DEMO, 1e-3, out_kp=np.empty((3, 3)))
    with pytest.raises(ValueError, match=r"out_kd must be a float64 array of shape \(2, 2\), got float32"):
        tracking_gains(P, R_DEMO, 1e-3, out_kd=np.empty((2, 2), dtype=np.float32))
    with pytest.raises(ValueError, match=r"out_kp must be a float64 array .* got list"):
        tracking_gains(P, R_DEMO, 1e-3, out_kp=[[0.0, 0.0], [0.0, 0.0]])
    buf = np.empty((2, 2))
    with pytest.raises(ValueError, match="out_kp and out_kd must not share memory"):
        tracking_gains(P, R_DEMO, 1e-3, out_kp=buf, out_kd=buf)
    frozen = np.empty((2, 2))
    frozen.setflags(write=False)
    with pytest.raises(ValueError, match="out_kd must be writeable"):
        tracking_gains(P, R_DEMO, 1e-3, out_kd=frozen)


@pytest.mark.parametrize(
    "dt",
    [
        0.0,  # zero
        -1e-3,  # negative
        float("nan"),  # NaN
        float("inf"),  # infinite
        None,  # missing
    ],
)
def test_bad_dt_is_rejected_everywhere(dt):
    match = "dt must be a positive finite controller period in s"
    with pytest.raises(ValueError, match=match):
        scalar_gains(1.0, dt)
    with pytest.raises(ValueError, match=match):
        tracking_gains(np.eye(2), R_DEMO, dt)
    with pytest.raises(ValueError, match=match):
        tracking_gains_exact(np.eye(2), R_DEMO, dt)
    with pytest.raises(ValueError, match=match):
        closed_loop_spectral_radius(np.eye(2), np.eye(2), dt)
    with pytest.raises(ValueError, match=match):
        double_integrator(2, dt)


@pytest.mark.parametrize(
    ("s", "match"),
    [
        (-1.0, r"must be >= 0, got a minimum of -1"),  # negative
        ([1.0, np.nan], "contains NaN or infinite values"),  # NaN
        (np.inf, "contains NaN or infinite values"),  # infinite
    ],
)
def test_bad_s_is_rejected(s, match):
    with pytest.raises(ValueError, match=match):
        scalar_gains(s, 1e-3)
    with pytest.raises(ValueError, match=match):
        continuous_gains(s)


@pytest.mark.parametrize(
    "min_variance",
    [
        -1e-5,  # negative
        float("nan"),  # NaN
        float("inf"),  # infinite
        "1e-5",  # not a number
    ],
)
def test_tracking_gains_reject_bad_min_variance(min_variance):
    with pytest.raises(ValueError, match="min_variance must be >= 0 and finite"):
        tracking_gains(np.eye(2), R_DEMO, 1e-3, min_variance=min_variance)


def test_tracking_gains_exact_rejects_singular_precision():
    with pytest.raises(ValueError, match=r"needs a positive definite precision .* Use tracking_gains"):
        tracking_gains_exact(np.diag([1.0, 0.0]), R_DEMO, 1e-3)


@pytest.mark.parametrize(
    ("Kp", "Kd", "match"),
    [
        (np.eye(2), np.eye(3), r"same shape \(n_dofs, n_dofs\), got \(2, 2\) and \(3, 3\)"),  # mismatch
        (np.ones((2, 3)), np.ones((2, 3)), r"square arrays .* got \(2, 3\)"),  # non-square
        (np.full((1, 1), np.nan), np.eye(1), "Kp and Kd must be finite"),  # NaN
    ],
)
def test_closed_loop_spectral_radius_rejects_bad_gains(Kp, Kd, match):
    with pytest.raises(ValueError, match=match):
        closed_loop_spectral_radius(Kp, Kd, 1e-3)
