"""Compiled twins of the per-tick math in :mod:`teleassist.assist` (numba, ``cache=True``).

Each function here computes the same numbers as a readable numpy function elsewhere in the library, which is its
reference (the tests hold the two together to ~1e-10):

- :func:`predict_kernel` - :func:`teleassist.gmr.condition` for one query, Euclidean inputs, one output part or a
  whole pose (paper eqs. (3)-(7), spread-of-means term included; virtual fixtures too);
- :func:`fuse_kernel` - :func:`teleassist.fusion.fuse` (eqs. (8)-(9));
- :func:`gains_kernel` - :func:`teleassist.lqr.tracking_gains` (the closed form, eigenvalues clipped by the floor).

A tick of small matrices costs numpy a few microseconds per call in overhead alone; compiled, the whole tick is a
few microseconds. Nothing here validates its inputs: :mod:`teleassist.assist` checks them once at model load and
message decoding. Output part kinds: ``0`` = R^n, ``1`` = S^1, ``2`` = S^3 (quaternion ``(w, x, y, z)``), ``3`` =
a pose R^3 x S^3 (``(p, q)``, tangent ``(v, w)``: the ``pose`` space's conventions, :mod:`teleassist.spaces`).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

KIND_R, KIND_S1, KIND_S3, KIND_POSE = 0, 1, 2, 3
_TWO_PI = 2.0 * math.pi


@njit(cache=True)
def _wrap(a: float) -> float:
    return (a + math.pi) % _TWO_PI - math.pi


@njit(cache=True)
def _qmul(a, b, out) -> None:
    w1, x1, y1, z1 = a[0], a[1], a[2], a[3]
    w2, x2, y2, z2 = b[0], b[1], b[2], b[3]
    out[0] = w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2
    out[1] = w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2
    out[2] = w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2
    out[3] = w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2


@njit(cache=True)
def _log_rel(base, q, out) -> None:
    """Rotation vector of conj(base) * q, sign-aware (as quaternion.to_rotvec)."""
    bw, bx, by, bz = base[0], -base[1], -base[2], -base[3]
    w = bw * q[0] - bx * q[1] - by * q[2] - bz * q[3]
    x = bw * q[1] + bx * q[0] + by * q[3] - bz * q[2]
    y = bw * q[2] - bx * q[3] + by * q[0] + bz * q[1]
    z = bw * q[3] + bx * q[2] - by * q[1] + bz * q[0]
    s = math.sqrt(x * x + y * y + z * z)
    aw = abs(w)
    if s < 1e-8:
        scale = 2.0 / aw if aw != 0.0 else 2.0
    else:
        scale = 2.0 * math.atan2(s, aw) / s
    if w < 0.0:
        scale = -scale
    out[0] = scale * x
    out[1] = scale * y
    out[2] = scale * z


@njit(cache=True)
def _exp(v, out) -> None:
    theta = math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    if theta < 1e-8:
        scale = 0.5 - theta * theta / 48.0
    else:
        scale = math.sin(0.5 * theta) / theta
    out[0] = math.cos(0.5 * theta)
    out[1] = scale * v[0]
    out[2] = scale * v[1]
    out[3] = scale * v[2]


@njit(cache=True)
def _jr(v, inverse: bool, out) -> None:
    """Right Jacobian of SO(3) (or its inverse), as quaternion.right_jacobian(_inverse): ``I - a K + b K^2`` with
    ``K = [v]_x``, written out entry by entry (no temporaries: this runs several times per tick)."""
    x, y, z = v[0], v[1], v[2]
    theta2 = x * x + y * y + z * z
    theta = math.sqrt(theta2)
    if inverse:
        a = -0.5  # J^-1 = I + K/2 + b K^2
        if theta < 1e-4:
            b = 1.0 / 12.0 + theta2 / 720.0
        else:
            b = 1.0 / theta2 - (1.0 + math.cos(theta)) / (2.0 * theta * math.sin(theta))
    else:
        if theta < 1e-4:
            a = 0.5 - theta2 / 24.0
            b = 1.0 / 6.0 - theta2 / 120.0
        else:
            a = (1.0 - math.cos(theta)) / theta2
            b = (theta - math.sin(theta)) / (theta2 * theta)
    # K = [[0, -z, y], [z, 0, -x], [-y, x, 0]]; K^2 = v v^T - theta^2 I
    out[0, 0] = 1.0 + b * (x * x - theta2)
    out[1, 1] = 1.0 + b * (y * y - theta2)
    out[2, 2] = 1.0 + b * (z * z - theta2)
    out[0, 1] = a * z + b * x * y
    out[1, 0] = -a * z + b * x * y
    out[0, 2] = -a * y + b * x * z
    out[2, 0] = a * y + b * x * z
    out[1, 2] = a * x + b * y * z
    out[2, 1] = -a * x + b * y * z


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
def _pose_sandwich(J, A, out) -> None:
    """``out = B A B^T`` with ``B = blkdiag(I_3, J)`` (``J`` 3x3, ``A`` 6x6): a pose tangent transport."""
    for i in range(3):
        for j in range(3):
            out[i, j] = A[i, j]
    for i in range(3):
        for j in range(3):
            acc_r = 0.0  # (A_pr J^T)[i, j]
            acc_l = 0.0  # (J A_rp)[i, j]
            for m in range(3):
                acc_r += A[i, 3 + m] * J[j, m]
                acc_l += J[i, m] * A[3 + m, j]
            out[i, 3 + j] = acc_r
            out[3 + i, j] = acc_l
    rr = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            rr[i, j] = A[3 + i, 3 + j]
    tmp = np.empty((3, 3))
    _sandwich3(J, rr, tmp)
    for i in range(3):
        for j in range(3):
            out[3 + i, 3 + j] = tmp[i, j]


@njit(cache=True)
def _pose_log(base, x, out) -> None:
    """``StateSpace.log`` of the pose space: position difference, then the body rotation vector."""
    for i in range(3):
        out[i] = x[i] - base[i]
    _log_rel(base[3:], x[3:], out[3:])


@njit(cache=True)
def _pose_exp(base, v, out) -> None:
    e = np.empty(4)
    for i in range(3):
        out[i] = base[i] + v[i]
    _exp(v[3:], e)
    _qmul(base[3:], e, out[3:])


@njit(cache=True)
def _pose_jr(v, inverse: bool, out) -> None:
    """``blockdiag(I_3, J_r(w))`` (or its inverse): ``StateSpace.transport_out`` (``transport``) of the pose."""
    out[:] = 0.0
    for i in range(3):
        out[i, i] = 1.0
    J = np.empty((3, 3))
    _jr(v[3:], inverse, J)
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
        _jr(d[k, 3:], True, J)
        _pose_sandwich(J, covs[k], moved)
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
def _pose_product_many(means, lams, n_iter: int, tol: float, out_mean, out_lam) -> None:
    """Product of ``P`` pose Gaussians (means (P, 7), precisions (P, 6, 6)) by Gauss-Newton from the first mean
    (:func:`teleassist.gaussian.product`): the mean and the precision at it."""
    P = means.shape[0]
    base = means[0].copy()
    d = np.empty(6)
    J = np.empty((3, 3))
    lj = np.empty((6, 6))
    eta = np.empty(6)
    tmp = np.empty(7)
    for it in range(n_iter + 1):
        out_lam[:] = 0.0
        eta[:] = 0.0
        for j in range(P):
            _pose_log(base, means[j], d)
            _jr(d[3:], True, J)
            _pose_sandwich(J, lams[j], lj)
            for a in range(6):
                acc = 0.0
                for b in range(6):
                    out_lam[a, b] += lj[a, b]
                    acc += lj[a, b] * d[b]
                eta[a] += acc
        if it == n_iter:
            break
        step = np.linalg.solve(out_lam, eta)
        _pose_exp(base, step, tmp)
        base[:] = tmp
        if step[3] * step[3] + step[4] * step[4] + step[5] * step[5] < tol:
            n_iter = it + 1
    if base[3] < 0.0:
        base[3:] = -base[3:]
    out_mean[:] = base


@njit(cache=True)
def _pose_product(mean, lam_m, op_mean, op_prec, n_iter: int, tol: float, out_mean, out_lam) -> None:
    """Product of two pose Gaussians (:func:`_pose_product_many`)."""
    means = np.empty((2, 7))
    lams = np.empty((2, 6, 6))
    means[0], means[1], lams[0], lams[1] = mean, op_mean, lam_m, op_prec
    _pose_product_many(means, lams, n_iter, tol, out_mean, out_lam)


@njit(cache=True)
def frames_product_kernel(means, covs, frames, n_iter: int, tol: float, out_means, out_covs) -> None:
    """:func:`teleassist.gmr.global_mixture` in the pose space: every component's local Gaussians mapped by the
    frames (``(R_j p + b_j, q_j q)``, covariance ``blkdiag(R_j, I) Sigma blkdiag(R_j, I)^T``) and multiplied.

    ``means`` (P, K, 7), ``covs`` (P, K, 6, 6), ``frames`` (P, 7); ``out_means`` (K, 7), ``out_covs`` (K, 6, 6).
    """
    P, K = means.shape[0], means.shape[1]
    R = np.empty((P, 3, 3))
    for j in range(P):
        w, x, y, z = frames[j, 3], frames[j, 4], frames[j, 5], frames[j, 6]
        n = math.sqrt(w * w + x * x + y * y + z * z)
        w, x, y, z = w / n, x / n, y / n, z / n
        R[j, 0, 0], R[j, 0, 1], R[j, 0, 2] = 1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)
        R[j, 1, 0], R[j, 1, 1], R[j, 1, 2] = 2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)
        R[j, 2, 0], R[j, 2, 1], R[j, 2, 2] = 2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)
    world = np.empty((P, 7))
    lams = np.empty((P, 6, 6))
    T = np.eye(6)
    q = np.empty(4)
    lam = np.empty((6, 6))
    for k in range(K):
        for j in range(P):
            world[j, :3] = R[j] @ means[j, k, :3] + frames[j, :3]
            _qmul(frames[j, 3:], means[j, k, 3:], q)
            n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
            s = -1.0 / n if q[0] < 0.0 else 1.0 / n
            world[j, 3:] = s * q
            T[:3, :3] = R[j]
            cov = T @ covs[j, k] @ T.T
            if P == 1:
                out_means[k] = world[0]
                out_covs[k] = 0.5 * (cov + cov.T)
            else:
                lams[j] = np.linalg.inv(cov)
        if P > 1:
            _pose_product_many(world, lams, n_iter, tol, out_means[k], lam)
            cov = np.linalg.inv(lam)
            out_covs[k] = 0.5 * (cov + cov.T)


@njit(cache=True)
def fixture_kernel(
    gate, log_weights, means, covs, precs, op_mean, op_cov, op_prec, n_mean_iter: int, n_fuse_iter: int, tol: float,
    out_mean, out_prec, out_authority, out_model_mean, out_model_cov,
) -> None:
    """:func:`teleassist.fusion.fuse_mixture` for a pose mixture: the evidence of each component on the gating
    tangent coordinates ``gate``, each component's product with the operator's Gaussian, the collapse (7).
    ``precs`` are the inverses of ``covs``, computed when the mixture changes."""
    K = means.shape[0]
    g = gate.shape[0]
    lw = np.empty(K)
    d = np.empty(6)
    r = np.empty(g)
    S = np.empty((g, g))
    for k in range(K):
        _pose_log(means[k], op_mean, d)
        for a in range(g):
            r[a] = d[gate[a]]
            for b in range(g):
                S[a, b] = covs[k, gate[a], gate[b]] + op_cov[gate[a], gate[b]]
        L = np.linalg.cholesky(S)
        y = np.linalg.solve(L, r)
        log_det = 0.0
        for a in range(g):
            log_det += 2.0 * math.log(L[a, a])
        lw[k] = log_weights[k] - 0.5 * (y @ y + log_det + g * math.log(_TWO_PI))
    w = np.exp(lw - lw.max())
    w /= w.sum()
    fused_means = np.empty((K, 7))
    fused_covs = np.empty((K, 6, 6))
    lam = np.empty((6, 6))
    for k in range(K):
        _pose_product(means[k], precs[k], op_mean, op_prec, n_fuse_iter, tol, fused_means[k], lam)
        fused_covs[k] = np.linalg.inv(lam)
    cov = np.empty((6, 6))
    _pose_collapse(w, fused_means, fused_covs, n_mean_iter, out_mean, cov)
    _pose_collapse(w, means, covs, n_mean_iter, out_model_mean, out_model_cov)
    prec = np.linalg.inv(cov)
    J = np.empty((6, 6))
    _pose_log(out_mean, op_mean, d)
    _pose_jr(d, True, J)
    share = cov @ (J @ op_prec @ J.T)
    for i in range(6):
        out_authority[i] = min(1.0, max(0.0, 1.0 - share[i, i]))
        for j in range(6):
            out_prec[i, j] = 0.5 * (prec[i, j] + prec[j, i])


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
            _exp(v[k], e)
            _qmul(mean_out[k], e, means[k])
            _jr(v[k], False, J)
            _sandwich3(J, cov_out[k], covs[k])
        m = means[best].copy()
        tmp = np.empty(4)
        step = np.empty(3)
        for _ in range(n_mean_iter):
            step[:] = 0.0
            for k in range(K):
                _log_rel(m, means[k], d[k])
                step += h[k] * d[k]
            _exp(step, e)
            _qmul(m, e, tmp)
            m[:] = tmp
            if step[0] * step[0] + step[1] * step[1] + step[2] * step[2] < 1e-24:  # gmr.MEAN_TOL
                break
        moved = np.empty((3, 3))
        for k in range(K):
            _log_rel(m, means[k], d[k])
            _jr(d[k], True, J)
            _sandwich3(J, covs[k], moved)
            covs[k] = moved
        if m[0] < 0.0:
            m = -m
        out_mean[:] = m
    elif kind == KIND_POSE:
        means = np.empty((K, 7))
        J = np.empty((6, 6))
        for k in range(K):
            _pose_exp(mean_out[k], v[k], means[k])
            _pose_jr(v[k], False, J)
            covs[k] = J @ cov_out[k] @ J.T
        _pose_collapse(h, means, covs, n_mean_iter, out_mean, out_cov)
        return
    else:
        for k in range(K):
            covs[k] = cov_out[k]
            for o in range(d_out):
                d[k, o] = mean_out[k, o] + v[k, o] - (mean_out[best, o] + v[best, o])
                if kind == KIND_S1:
                    d[k, o] = _wrap(d[k, o])
        for o in range(n_amb):
            acc = mean_out[best, o] + v[best, o]
            for k in range(K):
                acc += h[k] * d[k, o]
            out_mean[o] = _wrap(acc) if kind == KIND_S1 else acc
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
    lam_m = np.linalg.inv(cov)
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
            _log_rel(base, op_mean, d_o)
            _log_rel(base, mean, d_m)
            # Gauss-Newton as gaussian.product: H_m = T Lambda_m T^T with T = J_r(d_m)^-1
            _jr(d_o, True, J_o)
            _jr(d_m, True, J_m)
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
            _exp(step, e)
            _qmul(base, e, tmp)
            base[:] = tmp
            if step[0] * step[0] + step[1] * step[1] + step[2] * step[2] < tol:
                n_iter = it + 1
        if base[0] < 0.0:
            base = -base
        out_mean[:] = base
    elif kind == KIND_POSE:
        lam = np.empty_like(lam_m)
        _pose_product(mean, lam_m, op_mean, op_prec, n_iter, tol, out_mean, lam)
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
                diff[i] = _wrap(diff[i])
        step = np.linalg.solve(lam, op_prec @ diff)
        for i in range(mean.shape[0]):
            out_mean[i] = _wrap(mean[i] + step[i]) if kind == KIND_S1 else mean[i] + step[i]
    share = np.linalg.solve(lam, lm)
    for i in range(lam.shape[0]):
        out_authority[i] = min(1.0, max(0.0, share[i, i]))
        for j in range(lam.shape[0]):
            out_prec[i, j] = 0.5 * (lam[i, j] + lam[j, i])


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
    w, x, y, z = q[0], q[1], q[2], q[3]
    n = stiffness.shape[0]
    Rb = np.eye(n)
    s = start
    Rb[s, s], Rb[s, s + 1], Rb[s, s + 2] = 1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)
    Rb[s + 1, s], Rb[s + 1, s + 1], Rb[s + 1, s + 2] = 2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)
    Rb[s + 2, s], Rb[s + 2, s + 1], Rb[s + 2, s + 2] = 2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)
    stiffness[:] = Rb @ stiffness @ Rb.T
    damping[:] = Rb @ damping @ Rb.T


@njit(cache=True)
def s3_log_many_kernel(bases, X, out, offset: int) -> None:
    """``out[b, m, offset:offset+3, n] = rotvec(conj(bases[b, m]) * X[b, n])`` (as ``StateSpace.log_many``).

    ``bases`` (B, M, 4), ``X`` (B, N, 4), ``out`` (B, M, n_tangent, N): one pass over the samples, no temporaries.
    """
    B, M, _ = bases.shape
    N = X.shape[1]
    for b in range(B):
        for m in range(M):
            bw, bx, by, bz = bases[b, m, 0], -bases[b, m, 1], -bases[b, m, 2], -bases[b, m, 3]
            for n in range(N):
                qw, qx, qy, qz = X[b, n, 0], X[b, n, 1], X[b, n, 2], X[b, n, 3]
                w = bw * qw - bx * qx - by * qy - bz * qz
                x = bw * qx + bx * qw + by * qz - bz * qy
                y = bw * qy - bx * qz + by * qw + bz * qx
                z = bw * qz + bx * qy - by * qx + bz * qw
                s = math.sqrt(x * x + y * y + z * z)
                aw = abs(w)
                if s < 1e-8:
                    scale = 2.0 / aw if aw != 0.0 else 2.0
                else:
                    scale = 2.0 * math.atan2(s, aw) / s
                if w < 0.0:
                    scale = -scale
                out[b, m, offset, n] = scale * x
                out[b, m, offset + 1, n] = scale * y
                out[b, m, offset + 2, n] = scale * z
