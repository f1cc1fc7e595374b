"""Compiled twins of the per-tick math (numba, ``cache=True``), chosen by :meth:`teleassist.assist.AssistModel.build`.

Each kernel computes the numbers of a NumPy reference (frames' product, GMR, fusion, fixture, LQR gains) and the
tests hold the two together; the table and the output kinds (``KIND_*``) are in ``docs/design/tick.md``. Rotation
maths comes from :mod:`teleassist._rotation_kernels`. Nothing here validates its inputs.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from teleassist import _rotation_kernels as _r

KIND_R, KIND_S1, KIND_S3, KIND_POSE = 0, 1, 2, 3


@njit(cache=True)
def _sandwich3(J, A, out) -> None:
    """``out = J A J^T`` for 3x3 matrices, written out."""
    for i in range(3):
        t0 = J[i, 0] * A[0, 0] + J[i, 1] * A[1, 0] + J[i, 2] * A[2, 0]
        t1 = J[i, 0] * A[0, 1] + J[i, 1] * A[1, 1] + J[i, 2] * A[2, 1]
        t2 = J[i, 0] * A[0, 2] + J[i, 1] * A[1, 2] + J[i, 2] * A[2, 2]
        for j in range(3):
            out[i, j] = t0 * J[j, 0] + t1 * J[j, 1] + t2 * J[j, 2]


@njit(cache=True)
def _inv3(A, out) -> None:
    """Inverse of a 3x3 matrix by its adjugate (the precisions and covariances here are well conditioned SPD)."""
    c00 = A[1, 1] * A[2, 2] - A[1, 2] * A[2, 1]
    c01 = A[1, 2] * A[2, 0] - A[1, 0] * A[2, 2]
    c02 = A[1, 0] * A[2, 1] - A[1, 1] * A[2, 0]
    det = A[0, 0] * c00 + A[0, 1] * c01 + A[0, 2] * c02
    inv = 1.0 / det
    out[0, 0] = c00 * inv
    out[1, 0] = c01 * inv
    out[2, 0] = c02 * inv
    out[0, 1] = (A[0, 2] * A[2, 1] - A[0, 1] * A[2, 2]) * inv
    out[1, 1] = (A[0, 0] * A[2, 2] - A[0, 2] * A[2, 0]) * inv
    out[2, 1] = (A[0, 1] * A[2, 0] - A[0, 0] * A[2, 1]) * inv
    out[0, 2] = (A[0, 1] * A[1, 2] - A[0, 2] * A[1, 1]) * inv
    out[1, 2] = (A[0, 2] * A[1, 0] - A[0, 0] * A[1, 2]) * inv
    out[2, 2] = (A[0, 0] * A[1, 1] - A[0, 1] * A[1, 0]) * inv


@njit(cache=True)
def _pose_log(base, x, out) -> None:
    """``StateSpace.log`` of the pose space: position difference, then the body rotation vector."""
    for i in range(3):
        out[i] = x[i] - base[i]
    _r.log_into(base[3:], x[3:], out[3:])


@njit(cache=True)
def _pose_exp(base, v, out) -> None:
    e = np.empty(4)
    for i in range(3):
        out[i] = base[i] + v[i]
    _r.exp_into(v[3:], e)
    _r.multiply(base[3:], e, out[3:])


@njit(cache=True)
def _pose_jr(v, inverse: bool, out) -> None:
    """``blockdiag(I_3, J_r(w))`` (or its inverse): ``StateSpace.transport_out`` (``transport``) of the pose."""
    out[:] = 0.0
    for i in range(3):
        out[i, i] = 1.0
    J = np.empty((3, 3))
    _r.right_jacobian_into(v[3:], inverse, J)
    out[3:, 3:] = J


@njit(cache=True)
def _pose_collapse(h, means, covs, n_mean_iter: int, out_mean, out_cov) -> None:
    """:func:`teleassist.gmr.collapse` of one pose mixture (eq. 7): Karcher mean from the heaviest component, the
    components' covariances carried to it (``J_r^-1``), plus the spread of the means."""
    K = h.shape[0]
    best = 0
    for k in range(K):
        if h[k] > h[best]:
            best = k
    m = means[best].copy()
    tmp = np.empty(7)
    step = np.empty(6)
    d = np.empty((K, 6))
    for _ in range(n_mean_iter):
        step[:] = 0.0
        for k in range(K):
            _pose_log(m, means[k], d[k])
            step += h[k] * d[k]
        _pose_exp(m, step, tmp)
        m[:] = tmp
        if step[3] * step[3] + step[4] * step[4] + step[5] * step[5] < 1e-24:  # gmr.MEAN_TOL
            break
    J = np.empty((3, 3))
    moved = np.empty((6, 6))
    dbar = np.zeros(6)
    for k in range(K):
        _pose_log(m, means[k], d[k])
        dbar += h[k] * d[k]
    out_cov[:] = 0.0
    for k in range(K):
        _r.right_jacobian_into(d[k, 3:], True, J)
        _block_sandwich(J, covs[k], 3, moved)
        for i in range(6):
            di = d[k, i] - dbar[i]
            for j in range(6):
                out_cov[i, j] += h[k] * (moved[i, j] + di * (d[k, j] - dbar[j]))
    for i in range(6):
        for j in range(i + 1, 6):
            sym = 0.5 * (out_cov[i, j] + out_cov[j, i])
            out_cov[i, j] = sym
            out_cov[j, i] = sym
    if m[3] < 0.0:
        m[3:] = -m[3:]
    out_mean[:] = m


@njit(cache=True)
def _pose_product_many(means, lams, start, n_iter: int, tol: float, out_mean, out_lam) -> None:
    """Product of ``P`` pose Gaussians (means (P, 7), precisions (P, 6, 6)) by Gauss-Newton from ``start`` (the
    first mean in :func:`teleassist.gaussian.product`): the mean and the precision at it."""
    P = means.shape[0]
    base = start.copy()
    d = np.empty(6)
    J = np.empty((3, 3))
    lj = np.empty((6, 6))
    eta = np.empty(6)
    step = np.empty(6)
    tmp = np.empty(7)
    for it in range(n_iter + 1):
        out_lam[:] = 0.0
        eta[:] = 0.0
        for j in range(P):
            _pose_log(base, means[j], d)
            _r.right_jacobian_into(d[3:], True, J)
            _block_sandwich(J, lams[j], 3, lj)
            for a in range(6):
                acc = 0.0
                for b in range(6):
                    out_lam[a, b] += lj[a, b]
                    acc += lj[a, b] * d[b]
                eta[a] += acc
        if it == n_iter:
            break
        _spd_solve(out_lam, eta, step)
        _pose_exp(base, step, tmp)
        base[:] = tmp
        if step[3] * step[3] + step[4] * step[4] + step[5] * step[5] < tol:
            n_iter = it + 1
    if base[3] < 0.0:
        base[3:] = -base[3:]
    out_mean[:] = base


@njit(cache=True)
def _pose_product(mean, lam_m, op_mean, op_prec, start, n_iter: int, tol: float, out_mean, out_lam) -> None:
    """Product of two pose Gaussians from ``start`` (:func:`_pose_product_many`)."""
    means = np.empty((2, 7))
    lams = np.empty((2, 6, 6))
    means[0], means[1], lams[0], lams[1] = mean, op_mean, lam_m, op_prec
    _pose_product_many(means, lams, start, n_iter, tol, out_mean, out_lam)


@njit(cache=True)
def _block_sandwich(M, A, start: int, out) -> None:
    """``out = B A B^T`` with ``B`` the identity but for ``M`` (3x3) at rows/columns ``start:start+3``, written
    out (``out`` must not be ``A``): a frame's rotation, or a pose tangent transport ``blkdiag(I_3, J)``."""
    n = A.shape[0]
    for i in range(n):
        bi = start <= i < start + 3
        for j in range(n):
            bj = start <= j < start + 3
            acc = 0.0
            if bi and bj:
                for m in range(3):
                    for p in range(3):
                        acc += M[i - start, m] * A[start + m, start + p] * M[j - start, p]
            elif bi:
                for m in range(3):
                    acc += M[i - start, m] * A[start + m, j]
            elif bj:
                for p in range(3):
                    acc += A[i, start + p] * M[j - start, p]
            else:
                acc = A[i, j]
            out[i, j] = acc


@njit(cache=True)
def _cholesky(A, L) -> None:
    """Lower ``L`` with ``L L^T = A`` (SPD ``A``), written out: no allocation, no LAPACK call per small matrix."""
    n = A.shape[0]
    for j in range(n):
        s = A[j, j]
        for m in range(j):
            s -= L[j, m] * L[j, m]
        L[j, j] = math.sqrt(s)
        for i in range(j + 1, n):
            s = A[i, j]
            for m in range(j):
                s -= L[i, m] * L[j, m]
            L[i, j] = s / L[j, j]
        for i in range(j):
            L[i, j] = 0.0


@njit(cache=True)
def _lower_inverse(L, out) -> None:
    """``out = L^-1`` of a lower triangular ``L`` (forward substitution)."""
    n = L.shape[0]
    for c in range(n):
        for i in range(n):
            s = 1.0 if i == c else 0.0
            for m in range(c, i):
                s -= L[i, m] * out[m, c]
            out[i, c] = s / L[i, i] if i >= c else 0.0


@njit(cache=True)
def _spd_solve(A, b, out) -> None:
    """``out = A^-1 b`` for an SPD ``A`` by its Cholesky factor."""
    n = A.shape[0]
    L = np.empty((n, n))
    _cholesky(A, L)
    for i in range(n):
        s = b[i]
        for m in range(i):
            s -= L[i, m] * out[m]
        out[i] = s / L[i, i]
    for i in range(n - 1, -1, -1):
        s = out[i]
        for m in range(i + 1, n):
            s -= L[m, i] * out[m]
        out[i] = s / L[i, i]


@njit(cache=True)
def _spd_inverse(A, out) -> None:
    """``out = A^-1`` (symmetric) for an SPD ``A``: ``L^-T L^-1``."""
    n = A.shape[0]
    L = np.empty((n, n))
    Li = np.empty((n, n))
    _cholesky(A, L)
    _lower_inverse(L, Li)
    for i in range(n):
        for j in range(i + 1):
            s = 0.0
            for m in range(i, n):
                s += Li[m, i] * Li[m, j]
            out[i, j] = s
            out[j, i] = s


@njit(cache=True)
def spd_inverse_many(A, out) -> None:
    """``out[k] = A[k]^-1`` for SPD matrices ``A`` (K, n, n) (:func:`_spd_inverse`)."""
    for k in range(A.shape[0]):
        _spd_inverse(A[k], out[k])


@njit(cache=True)
def _frames_residual(base, world, lams, out) -> None:
    """``eta(b) = sum_j T_j Lambda_j d_j`` (``d_j = log_b(mu_j)``, ``T_j = blkdiag(I, J_r(d_j)^-1)``): the
    Gauss-Newton right-hand side of the frames' product, zero at the product's mean."""
    d = np.empty(6)
    g = np.empty(6)
    J = np.empty((3, 3))
    out[:] = 0.0
    for j in range(world.shape[0]):
        _pose_log(base, world[j], d)
        _r.right_jacobian_into(d[3:], True, J)
        for a in range(6):
            acc = 0.0
            for b in range(6):
                acc += lams[j, a, b] * d[b]
            g[a] = acc
        for a in range(3):
            out[a] += g[a]
            out[3 + a] += J[a, 0] * g[3] + J[a, 1] * g[4] + J[a, 2] * g[5]


@njit(cache=True)
def _newton_matrix(base, world, lams, h: float, out) -> None:
    """``out = -(d eta / d delta)^-1`` at ``base`` by central differences (step ``h`` in m and rad)."""
    Jac = np.empty((6, 6))
    plus = np.empty(6)
    minus = np.empty(6)
    v = np.zeros(6)
    b = np.empty(7)
    for i in range(6):
        v[i] = h
        _pose_exp(base, v, b)
        _frames_residual(b, world, lams, plus)
        v[i] = -h
        _pose_exp(base, v, b)
        _frames_residual(b, world, lams, minus)
        v[i] = 0.0
        for a in range(6):
            Jac[a, i] = (minus[a] - plus[a]) / (2.0 * h)
    out[:] = np.linalg.inv(Jac)


@njit(cache=True)
def frames_product_kernel(means, covs, precs, frames, n_iter: int, tol: float, n_warm_iter: int, warm_tol: float,
                          warm: bool, bases, newton, out_means, out_covs) -> int:
    """:func:`teleassist.gmr.global_mixture` in the pose space: every component's local Gaussians mapped by the
    frames (``(R_j p + b_j, q_j q)``, precision ``T_j Lambda T_j^T`` with ``T_j = blkdiag(R_j, I)``: rotated,
    not re-inverted) and multiplied. Returns how many components took the cold path.

    The product's mean is the root of ``eta`` (:func:`_frames_residual`). ``warm``: Newton's iteration from the
    previous tick's mean ``bases[k]`` with the previous tick's matrix ``newton[k]`` (at most ``n_warm_iter``
    steps), stopped once the error left after a step, estimated as ``rho |step| / (1 - rho)`` with ``rho`` the
    observed contraction (below 0.1), is below ``sqrt(warm_tol)``; the matrix is refreshed at the root when ``rho`` was
    above 1e-3. Otherwise, or if that did not converge, the reference's Gauss-Newton from the first frame's mean
    (at most ``n_iter`` steps, until a step's squared norm is below ``tol``), then ``newton[k]`` at its root. The
    covariance is the inverse Gauss-Newton precision at the mean.

    ``means`` (P, K, 7), ``covs``, ``precs`` (P, K, 6, 6) local, ``frames`` (P, 7); ``bases`` (K, 7),
    ``newton`` (K, 6, 6) in and out; ``out_means`` (K, 7), ``out_covs`` (K, 6, 6).
    """
    P, K = means.shape[0], means.shape[1]
    R = np.empty((P, 3, 3))
    for j in range(P):
        _r.matrix_into(frames[j, 3:] / math.sqrt(frames[j, 3:] @ frames[j, 3:]), R[j], 0)
    world = np.empty((P, 7))
    lams = np.empty((P, 6, 6))
    q = np.empty(4)
    lam = np.empty((6, 6))
    lj = np.empty((6, 6))
    eta = np.empty(6)
    step = np.empty(6)
    tmp = np.empty(7)
    J = np.empty((3, 3))
    d = np.empty(6)
    n_cold = 0
    for k in range(K):
        for j in range(P):
            for a in range(3):
                world[j, a] = frames[j, a] + R[j, a, 0] * means[j, k, 0] + R[j, a, 1] * means[j, k, 1] \
                    + R[j, a, 2] * means[j, k, 2]
            _r.multiply(frames[j, 3:], means[j, k, 3:], q)
            n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
            s = -1.0 / n if q[0] < 0.0 else 1.0 / n
            world[j, 3:] = s * q
            if P == 1:
                _block_sandwich(R[j], covs[j, k], 0, out_covs[k])
                out_means[k] = world[0]
            else:
                _block_sandwich(R[j], precs[j, k], 0, lams[j])
        if P == 1:
            continue
        converged = False
        base = bases[k]
        if warm:
            last = -1.0
            for _ in range(n_warm_iter):
                _frames_residual(base, world, lams, eta)
                for a in range(6):
                    acc = 0.0
                    for b in range(6):
                        acc += newton[k, a, b] * eta[b]
                    step[a] = acc
                _pose_exp(base, step, tmp)
                base[:] = tmp
                s2 = step @ step
                ratio2 = s2 / last if last > 0.0 else 1.0  # squared contraction rho^2 of the last step
                last = s2
                if s2 < tol or (ratio2 < 1e-2 and s2 * ratio2 < warm_tol):  # left: <= rho |step| / (1 - rho)
                    converged = True
                    if ratio2 > 1e-3:  # rho > 0.03: the matrix is stale
                        _newton_matrix(base, world, lams, 1e-6, newton[k])
                    break
        if not converged:  # gaussian.product's Gauss-Newton from the first frame's mean
            n_cold += 1
            base[:] = world[0]
            for _ in range(n_iter):
                lam[:] = 0.0
                eta[:] = 0.0
                for j in range(P):
                    _pose_log(base, world[j], d)
                    _r.right_jacobian_into(d[3:], True, J)
                    _block_sandwich(J, lams[j], 3, lj)
                    for a in range(6):
                        for b in range(6):
                            lam[a, b] += lj[a, b]
                            eta[a] += lj[a, b] * d[b]
                _spd_solve(lam, eta, step)
                _pose_exp(base, step, tmp)
                base[:] = tmp
                if step @ step < tol:
                    break
            _newton_matrix(base, world, lams, 1e-6, newton[k])
        lam[:] = 0.0
        for j in range(P):
            _pose_log(base, world[j], d)
            _r.right_jacobian_into(d[3:], True, J)
            _block_sandwich(J, lams[j], 3, lj)
            for a in range(6):
                for b in range(6):
                    lam[a, b] += lj[a, b]
        _spd_inverse(lam, out_covs[k])
        out_means[k] = base
        if base[3] < 0.0:
            out_means[k, 3:] = -base[3:]
    return n_cold


@njit(cache=True)
def planar_frames_product_kernel(means, covs, precs, frames, n_iter: int, tol: float, out_means, out_covs) -> None:
    """:func:`teleassist.gmr.global_mixture` in the planar space (R^2 x S^1): every component's local Gaussians
    mapped by the frames (``(R_j p + b_j, wrap(theta + phi_j))``, precision ``T_j Lambda T_j^T`` with ``T_j =
    blkdiag(R_j, 1)``: rotated, not re-inverted) and multiplied.

    The S^1 transport is the identity, so the product's precision does not depend on the base point: it is
    summed and inverted once, and the Gauss-Newton steps from the first frame's mean (at most ``n_iter``, until a
    step's squared norm is below ``tol``) only move the mean, as in :func:`teleassist.gaussian.product`. One frame:
    the mapped Gaussian itself (its covariance rotated).

    ``means`` (P, K, 3), ``covs``, ``precs`` (P, K, 3, 3) local, ``frames`` (P, 3); ``out_means`` (K, 3),
    ``out_covs`` (K, 3, 3).
    """
    P, K = means.shape[0], means.shape[1]
    R = np.zeros((P, 3, 3))
    for j in range(P):
        c, s = math.cos(frames[j, 2]), math.sin(frames[j, 2])
        R[j, 0, 0], R[j, 0, 1], R[j, 1, 0], R[j, 1, 1], R[j, 2, 2] = c, -s, s, c, 1.0
    world = np.empty((P, 3))
    lams = np.empty((P, 3, 3))
    lam = np.empty((3, 3))
    cov = np.empty((3, 3))
    for k in range(K):
        for j in range(P):
            x, y = means[j, k, 0], means[j, k, 1]
            world[j, 0] = R[j, 0, 0] * x + R[j, 0, 1] * y + frames[j, 0]
            world[j, 1] = R[j, 1, 0] * x + R[j, 1, 1] * y + frames[j, 1]
            world[j, 2] = _r.wrap(means[j, k, 2] + frames[j, 2])
            if P == 1:
                _sandwich3(R[j], covs[j, k], out_covs[k])
                out_means[k] = world[0]
            else:
                _sandwich3(R[j], precs[j, k], lams[j])
        if P == 1:
            continue
        lam[:] = 0.0
        for j in range(P):
            lam += lams[j]
        _inv3(lam, cov)
        b0, b1, b2 = world[0, 0], world[0, 1], world[0, 2]
        for _ in range(n_iter):
            e0 = e1 = e2 = 0.0
            for j in range(P):
                d0, d1, d2 = world[j, 0] - b0, world[j, 1] - b1, _r.wrap(world[j, 2] - b2)
                e0 += lams[j, 0, 0] * d0 + lams[j, 0, 1] * d1 + lams[j, 0, 2] * d2
                e1 += lams[j, 1, 0] * d0 + lams[j, 1, 1] * d1 + lams[j, 1, 2] * d2
                e2 += lams[j, 2, 0] * d0 + lams[j, 2, 1] * d1 + lams[j, 2, 2] * d2
            s0 = cov[0, 0] * e0 + cov[0, 1] * e1 + cov[0, 2] * e2
            s1 = cov[1, 0] * e0 + cov[1, 1] * e1 + cov[1, 2] * e2
            s2 = cov[2, 0] * e0 + cov[2, 1] * e1 + cov[2, 2] * e2
            b0, b1, b2 = b0 + s0, b1 + s1, _r.wrap(b2 + s2)
            if s0 * s0 + s1 * s1 + s2 * s2 < tol:
                break
        out_means[k, 0], out_means[k, 1], out_means[k, 2] = b0, b1, b2
        for a in range(3):
            for b in range(3):
                out_covs[k, a, b] = 0.5 * (cov[a, b] + cov[b, a])


@njit(cache=True)
def regression_kernel(log_weights, means, covs, ai, ti, ao, to, mean_in, mean_out, prec_chol_in, log_norm, coef,
                      cov_out) -> None:
    """:func:`teleassist.gmr.regression` (eqs. (4)-(6)'s fixed factors) for Euclidean inputs, and the
    responsibilities' log normalisers ``log pi_k + sum log diag U_k - d_in log(2 pi) / 2``."""
    K = means.shape[0]
    d_in, d_out = ti.shape[0], to.shape[0]
    s_ii = np.empty((d_in, d_in))
    L = np.empty((d_in, d_in))
    Li = np.empty((d_in, d_in))
    x = np.empty((d_out, d_in))
    for k in range(K):
        for a in range(ai.shape[0]):
            mean_in[k, a] = means[k, ai[a]]
        for a in range(ao.shape[0]):
            mean_out[k, a] = means[k, ao[a]]
        for a in range(d_in):
            for b in range(d_in):
                s_ii[a, b] = covs[k, ti[a], ti[b]]
        _cholesky(s_ii, L)
        _lower_inverse(L, Li)
        ld = 0.0
        for a in range(d_in):
            ld -= math.log(L[a, a])
            for b in range(d_in):
                prec_chol_in[k, a, b] = Li[b, a]
        log_norm[k] = log_weights[k] + ld - 0.5 * d_in * math.log(_r.TWO_PI)
        for o in range(d_out):  # x = S_OI L^-T, coef = x L^-1 = S_OI S_II^-1
            for a in range(d_in):
                acc = 0.0
                for b in range(a + 1):
                    acc += covs[k, to[o], ti[b]] * Li[a, b]
                x[o, a] = acc
        for o in range(d_out):
            for a in range(d_in):
                acc = 0.0
                for b in range(d_in):
                    acc += x[o, b] * Li[b, a]
                coef[k, o, a] = acc
        for o in range(d_out):
            for p in range(o + 1):
                acc = covs[k, to[o], to[p]]
                for b in range(d_in):
                    acc -= x[o, b] * x[p, b]
                cov_out[k, o, p] = acc
                cov_out[k, p, o] = acc


@njit(cache=True)
def fixture_kernel(
    gate, log_weights, means, covs, precs, op_mean, op_cov, op_prec, n_mean_iter: int, n_fuse_iter: int, tol: float,
    warm_step: float, last, out_mean, out_prec, out_authority, out_model_mean, out_model_cov,
) -> int:
    """:func:`teleassist.fusion.fuse_mixture` for a pose mixture: the evidence of each component on the gating
    tangent coordinates ``gate``, each component's product with the operator's Gaussian, the collapse (7).
    ``precs`` are the inverses of ``covs``, computed when the mixture changes.

    ``last`` (K + 1, 2, 7) holds, per component, its mean and its product at the previous tick, and the operator's
    mean then (row K, first half; inf before the first tick). A product starts from the previous one when neither
    the component's mean nor the operator's moved by more than ``warm_step`` (largest coordinate) since: the
    same root as the reference's start from the component's mean, in fewer steps; otherwise from the component's
    mean. Returns how many products started from the component's mean."""
    K = means.shape[0]
    g = gate.shape[0]
    lw = np.empty(K)
    d = np.empty(6)
    r = np.empty(g)
    S = np.empty((g, g))
    L = np.empty((g, g))
    for k in range(K):
        _pose_log(means[k], op_mean, d)
        for a in range(g):
            r[a] = d[gate[a]]
            for b in range(g):
                S[a, b] = covs[k, gate[a], gate[b]] + op_cov[gate[a], gate[b]]
        _cholesky(S, L)
        log_det = 0.0
        yy = 0.0
        for a in range(g):
            y = r[a]
            for b in range(a):
                y -= L[a, b] * r[b]
            r[a] = y / L[a, a]
            yy += r[a] * r[a]
            log_det += 2.0 * math.log(L[a, a])
        lw[k] = log_weights[k] - 0.5 * (yy + log_det + g * math.log(_r.TWO_PI))
    w = np.exp(lw - lw.max())
    w /= w.sum()
    fused_means = np.empty((K, 7))
    fused_covs = np.empty((K, 6, 6))
    lam = np.empty((6, 6))
    op_still = max_abs_difference(last[K, 0], op_mean) <= warm_step
    n_cold = 0
    for k in range(K):
        warm = op_still and max_abs_difference(last[k, 0], means[k]) <= warm_step
        n_cold += 0 if warm else 1
        _pose_product(means[k], precs[k], op_mean, op_prec, last[k, 1] if warm else means[k], n_fuse_iter, tol,
                      fused_means[k], lam)
        last[k, 0], last[k, 1] = means[k], fused_means[k]
        _spd_inverse(lam, fused_covs[k])
    cov = np.empty((6, 6))
    _pose_collapse(w, fused_means, fused_covs, n_mean_iter, out_mean, cov)
    _pose_collapse(w, means, covs, n_mean_iter, out_model_mean, out_model_cov)
    prec = np.empty((6, 6))
    _spd_inverse(cov, prec)
    J = np.empty((6, 6))
    _pose_log(out_mean, op_mean, d)
    _pose_jr(d, True, J)
    share = cov @ (J @ op_prec @ J.T)
    for i in range(6):
        out_authority[i] = min(1.0, max(0.0, 1.0 - share[i, i]))
        for j in range(6):
            out_prec[i, j] = 0.5 * (prec[i, j] + prec[j, i])
    last[K, 0] = op_mean
    return n_cold


@njit(cache=True)
def predict_kernel(
    kind: int,
    x_in,
    mean_in,
    prec_chol_in,
    log_norm,
    coef,
    mean_out,
    cov_out,
    n_mean_iter: int,
    out_mean,
    out_cov,
) -> None:
    """GMR for one query (eqs. (3)-(7)) into ``out_mean`` (n_ambient_out,) and ``out_cov`` (d_out, d_out)."""
    K, d_in = mean_in.shape
    d_out = coef.shape[1]
    n_amb = mean_out.shape[1]
    h = np.empty(K)
    r = np.empty((K, d_in))
    for k in range(K):
        for i in range(d_in):
            r[k, i] = x_in[i] - mean_in[k, i]
        q = 0.0
        for j in range(d_in):
            y = 0.0
            for i in range(d_in):
                y += r[k, i] * prec_chol_in[k, i, j]
            q += y * y
        h[k] = log_norm[k] - 0.5 * q
    hmax = h.max()
    total = 0.0
    for k in range(K):
        h[k] = math.exp(h[k] - hmax)
        total += h[k]
    best = 0
    for k in range(K):
        h[k] /= total
        if h[k] > h[best]:
            best = k
    v = np.zeros((K, d_out))
    for k in range(K):
        for o in range(d_out):
            acc = 0.0
            for i in range(d_in):
                acc += coef[k, o, i] * r[k, i]
            v[k, o] = acc
    covs = np.empty((K, d_out, d_out))
    d = np.empty((K, d_out))
    if kind == KIND_S3:
        means = np.empty((K, 4))
        e = np.empty(4)
        J = np.empty((3, 3))
        for k in range(K):
            _r.exp_into(v[k], e)
            _r.multiply(mean_out[k], e, means[k])
            _r.right_jacobian_into(v[k], False, J)
            _sandwich3(J, cov_out[k], covs[k])
        m = means[best].copy()
        tmp = np.empty(4)
        step = np.empty(3)
        for _ in range(n_mean_iter):
            step[:] = 0.0
            for k in range(K):
                _r.log_into(m, means[k], d[k])
                step += h[k] * d[k]
            _r.exp_into(step, e)
            _r.multiply(m, e, tmp)
            m[:] = tmp
            if step[0] * step[0] + step[1] * step[1] + step[2] * step[2] < 1e-24:  # gmr.MEAN_TOL
                break
        moved = np.empty((3, 3))
        for k in range(K):
            _r.log_into(m, means[k], d[k])
            _r.right_jacobian_into(d[k], True, J)
            _sandwich3(J, covs[k], moved)
            covs[k] = moved
        if m[0] < 0.0:
            m = -m
        out_mean[:] = m
    elif kind == KIND_POSE:
        means = np.empty((K, 7))
        J = np.empty((3, 3))
        for k in range(K):
            _pose_exp(mean_out[k], v[k], means[k])
            _r.right_jacobian_into(v[k, 3:], False, J)
            _block_sandwich(J, cov_out[k], 3, covs[k])
        _pose_collapse(h, means, covs, n_mean_iter, out_mean, out_cov)
        return
    else:
        for k in range(K):
            covs[k] = cov_out[k]
            for o in range(d_out):
                d[k, o] = mean_out[k, o] + v[k, o] - (mean_out[best, o] + v[best, o])
                if kind == KIND_S1:
                    d[k, o] = _r.wrap(d[k, o])
        for o in range(n_amb):
            acc = mean_out[best, o] + v[best, o]
            for k in range(K):
                acc += h[k] * d[k, o]
            out_mean[o] = _r.wrap(acc) if kind == KIND_S1 else acc
    dbar = np.zeros(d_out)
    for k in range(K):
        dbar += h[k] * d[k]
    out_cov[:] = 0.0
    for k in range(K):
        for i in range(d_out):
            di = d[k, i] - dbar[i]
            for j in range(d_out):
                out_cov[i, j] += h[k] * (covs[k, i, j] + di * (d[k, j] - dbar[j]))
    for i in range(d_out):
        for j in range(i + 1, d_out):
            s = 0.5 * (out_cov[i, j] + out_cov[j, i])
            out_cov[i, j] = s
            out_cov[j, i] = s


@njit(cache=True)
def fuse_kernel(
    kind: int, mean, cov, op_mean, op_prec, n_iter: int, tol: float, out_mean, out_prec, out_authority
) -> None:
    """Product of the model's and the operator's Gaussians (eqs. (8)-(9)) and the model's authority."""
    lam_m = np.empty_like(cov)
    _spd_inverse(cov, lam_m)
    if kind == KIND_S3:
        base = mean.copy()
        d_o = np.empty(3)
        d_m = np.empty(3)
        J_o = np.empty((3, 3))
        J_m = np.empty((3, 3))
        lm = np.empty((3, 3))
        lo = np.empty((3, 3))
        lam = np.empty((3, 3))
        cov_f = np.empty((3, 3))
        eta = np.empty(3)
        step = np.empty(3)
        e = np.empty(4)
        tmp = np.empty(4)
        for it in range(n_iter + 1):
            _r.log_into(base, op_mean, d_o)
            _r.log_into(base, mean, d_m)
            # Gauss-Newton as gaussian.product: H_m = T Lambda_m T^T with T = J_r(d_m)^-1
            _r.right_jacobian_into(d_o, True, J_o)
            _r.right_jacobian_into(d_m, True, J_m)
            _sandwich3(J_m, lam_m, lm)
            _sandwich3(J_o, op_prec, lo)
            for i in range(3):
                eta[i] = 0.0
                for j in range(3):
                    lam[i, j] = lm[i, j] + lo[i, j]
                    eta[i] += lm[i, j] * d_m[j] + lo[i, j] * d_o[j]
            if it == n_iter:
                break  # precisions at the final base
            _inv3(lam, cov_f)
            for i in range(3):
                step[i] = cov_f[i, 0] * eta[0] + cov_f[i, 1] * eta[1] + cov_f[i, 2] * eta[2]
            _r.exp_into(step, e)
            _r.multiply(base, e, tmp)
            base[:] = tmp
            if step[0] * step[0] + step[1] * step[1] + step[2] * step[2] < tol:
                n_iter = it + 1
        if base[0] < 0.0:
            base = -base
        out_mean[:] = base
    elif kind == KIND_POSE:
        lam = np.empty_like(lam_m)
        _pose_product(mean, lam_m, op_mean, op_prec, mean, n_iter, tol, out_mean, lam)
        base_log = np.empty(6)
        _pose_log(out_mean, mean, base_log)
        J_m = np.empty((6, 6))
        _pose_jr(base_log, True, J_m)
        lm = J_m @ lam_m @ J_m.T
    else:
        lm = lam_m
        lam = lam_m + op_prec
        diff = op_mean - mean
        if kind == KIND_S1:
            for i in range(diff.shape[0]):
                diff[i] = _r.wrap(diff[i])
        step = np.linalg.solve(lam, op_prec @ diff)
        for i in range(mean.shape[0]):
            out_mean[i] = _r.wrap(mean[i] + step[i]) if kind == KIND_S1 else mean[i] + step[i]
    share = np.linalg.solve(lam, lm)
    for i in range(lam.shape[0]):
        out_authority[i] = min(1.0, max(0.0, share[i, i]))
        for j in range(lam.shape[0]):
            out_prec[i, j] = 0.5 * (lam[i, j] + lam[j, i])


@njit(cache=True)
def max_abs_difference(a, b) -> float:
    """``max |a - b|`` over two arrays of one shape (the tick's "did it change" checks)."""
    x, y = a.ravel(), b.ravel()
    out = 0.0
    for i in range(x.shape[0]):
        out = max(out, abs(x[i] - y[i]))
    return out


@njit(cache=True)
def assemble_kernel(command, oi, ot, others, fused_mean, fused_authority, fused_precision, other_precision,
                    reference, authority, precision) -> None:
    """The tick's outputs: the command with the fused output parts, the model's authority on them, and the
    precision, block diagonal in the output parts ``ot`` (fused) and the ``others`` (the operator's)."""
    reference[:] = command
    authority[:] = 0.0
    precision[:] = 0.0
    for a in range(oi.shape[0]):
        reference[oi[a]] = fused_mean[a]
    for a in range(ot.shape[0]):
        authority[ot[a]] = fused_authority[a]
        for b in range(ot.shape[0]):
            precision[ot[a], ot[b]] = fused_precision[a, b]
    for a in range(others.shape[0]):
        for b in range(others.shape[0]):
            precision[others[a], others[b]] = other_precision[a, b]


@njit(cache=True)
def gains_kernel(precision, r: float, dt: float, max_precision: float, out_kp, out_kd) -> None:
    """:func:`teleassist.lqr.tracking_gains`: eigenbasis, the closed-form scalar gains, reassembly; the precision's
    eigenvalues clipped to ``[0, max_precision]`` (``docs/design/lqr.md``)."""
    lam, V = np.linalg.eigh(precision)
    n = lam.shape[0]
    kp = np.empty(n)
    kd = np.empty(n)
    half_dt2 = 0.5 * dt * dt
    for i in range(n):
        sqrt_s = math.sqrt(min(max(lam[i], 0.0), max_precision) / r)
        t = sqrt_s * half_dt2
        root = math.sqrt(t) * math.sqrt(t + 4.0)  # sqrt(t (t + 4)) without overflow of t^2
        den = (t + 2.0) + root
        kp[i] = 2.0 * sqrt_s / den
        kd[i] = (2.0 / dt) * (t + root) / den
    for a in range(n):
        for b in range(a, n):
            sp = 0.0
            sd = 0.0
            for i in range(n):
                sp += V[a, i] * kp[i] * V[b, i]
                sd += V[a, i] * kd[i] * V[b, i]
            out_kp[a, b] = sp
            out_kp[b, a] = sp
            out_kd[a, b] = sd
            out_kd[b, a] = sd


@njit(cache=True)
def rotate_block_kernel(q, start: int, stiffness, damping) -> None:
    """``M <- Rb M Rb^T`` with ``Rb`` the identity but for ``R(q)`` at rows/columns ``start:start+3``."""
    R = np.empty((3, 3))
    _r.matrix_into(q, R, 0)
    tmp = stiffness.copy()
    _block_sandwich(R, tmp, start, stiffness)
    tmp[:] = damping
    _block_sandwich(R, tmp, start, damping)


@njit(cache=True)
def s3_log_many_kernel(bases, X, out, offset: int) -> None:
    """``out[b, m, offset:offset+3, n] = rotvec(conj(bases[b, m]) * X[b, n])`` (as ``StateSpace.log_many``).

    ``bases`` (B, M, 4), ``X`` (B, N, 4), ``out`` (B, M, n_tangent, N): one pass over the samples, no temporaries.
    """
    B, M, _ = bases.shape
    N = X.shape[1]
    for b in range(B):
        for m in range(M):
            bw, bx, by, bz = bases[b, m, 0], bases[b, m, 1], bases[b, m, 2], bases[b, m, 3]
            for n in range(N):
                x, y, z = _r.log_rel(bw, bx, by, bz, X[b, n, 0], X[b, n, 1], X[b, n, 2], X[b, n, 3])
                out[b, m, offset, n] = x
                out[b, m, offset + 1, n] = y
                out[b, m, offset + 2, n] = z
