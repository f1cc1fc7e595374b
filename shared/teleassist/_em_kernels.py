"""Compiled passes over the samples for TP-GMM EM (:class:`teleassist.tpgmm.TPGMM`; numba, ``cache=True``).

The E-step with the first moments, then the second moments, each one pass over the samples in blocks of
:data:`BLOCK_SIZE`, nothing per sample kept but the responsibilities. Residuals are :meth:`StateSpace.log`'s, the
S^3 ones from :mod:`teleassist._rotation_kernels`. Layout, lanes and accuracy: ``docs/design/tick.md``.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from numpy.typing import NDArray

from teleassist import _rotation_kernels as _r
from teleassist.spaces import StateSpace

KIND_R, KIND_S1, KIND_S3 = 0, 1, 2
BLOCK_SIZE = 128  # samples per block: residual buffers stay in cache, and sums are blocked
_KINDS = {"R": KIND_R, "S1": KIND_S1, "S3": KIND_S3}
_UNROLLED = 8  # tangent sizes up to this use the written-out quadratic form (_quad_form_8)
_TINY = 2.2250738585072014e-308  # the smallest normal double; smaller responsibilities are set to 0
_EXP_TINY = -709.0  # exp(x) < _TINY below this, so the responsibility would be set to 0 anyway


def part_table(space: StateSpace) -> NDArray[np.int64]:
    """Segments of ``space`` for the kernels, shape ``(n_segments, 4)``: kind, ambient start, tangent start, size.

    Consecutive R^n parts (and consecutive S^1 parts) are contiguous in both the ambient and the tangent vector
    and become one segment, so that ``euclidean-7`` is one row rather than seven.
    """
    rows: list[list[int]] = []
    for part in space.parts:
        kind = _KINDS[part.kind]
        a = space.ambient_slice(part.name).start
        t = space.tangent_slice(part.name).start
        last = rows[-1] if rows else None
        if (
            last is not None
            and kind != KIND_S3
            and last[0] == kind
            and last[1] + last[3] == a
            and last[2] + last[3] == t
        ):
            last[3] += part.n_tangent
        else:
            rows.append([kind, a, t, part.n_tangent])
    return np.array(rows, dtype=np.int64)


@njit(cache=True, fastmath=False, error_model="numpy")
def _residual_block(XT, p, start, nb, mean, parts, rb) -> None:
    """``rb[:, m] = log_mean(X^(p)_{start + m})`` for ``m < nb``; ``rb`` (n_tangent, BLOCK_SIZE), tangent-major.

    R^n: ``x - mean``; S^1: ``wrap(x - mean)`` in ``[-pi, pi)``; S^3: the rotation vector of ``conj(mean) * x``,
    sign-aware (:func:`teleassist._rotation_kernels.log_rel`).
    """
    for s in range(parts.shape[0]):
        kind, a, t, size = parts[s, 0], parts[s, 1], parts[s, 2], parts[s, 3]
        if kind == KIND_R:
            for i in range(size):
                src = XT[p, a + i, start : start + nb]
                dst = rb[t + i]
                mu = mean[a + i]
                for m in range(nb):
                    dst[m] = src[m] - mu
        elif kind == KIND_S1:
            for i in range(size):
                src = XT[p, a + i, start : start + nb]
                dst = rb[t + i]
                mu = mean[a + i]
                for m in range(nb):
                    dst[m] = _r.wrap(src[m] - mu)
        else:
            bw, bx, by, bz = mean[a], mean[a + 1], mean[a + 2], mean[a + 3]
            Qw = XT[p, a, start : start + nb]
            Qx = XT[p, a + 1, start : start + nb]
            Qy = XT[p, a + 2, start : start + nb]
            Qz = XT[p, a + 3, start : start + nb]
            Rx, Ry, Rz = rb[t], rb[t + 1], rb[t + 2]
            for m in range(nb):
                Rx[m], Ry[m], Rz[m] = _r.log_rel(bw, bx, by, bz, Qw[m], Qx[m], Qy[m], Qz[m])


@njit(cache=True, fastmath=False, error_model="numpy")
def _quad_form(rb, U, d: int, nb: int, y, q) -> None:
    """``q[m] = |r_m U|^2 = sum_j (sum_{i <= j} r_i U_ij)^2`` for ``m < nb``, ``U`` upper triangular (d, d).

    One vector loop over the samples per ``(i, j)``; ``y`` (BLOCK_SIZE,) is a work buffer.
    """
    for m in range(nb):
        q[m] = 0.0
    for j in range(d):
        for m in range(nb):
            y[m] = 0.0
        for i in range(j + 1):
            u = U[i, j]
            ri = rb[i]
            for m in range(nb):
                y[m] += ri[m] * u
        for m in range(nb):
            q[m] += y[m] * y[m]


@njit(cache=True, fastmath=False, error_model="numpy")
def _quad_form_8(rb, U, nb: int, q) -> None:
    """:func:`_quad_form` for up to 8 tangent dimensions, written out so that the sums stay in registers.

    ``rb`` has 8 rows and ``U`` is (8, 8), both zero beyond the tangent size: the extra terms are exact zeros,
    and the sums are formed in the same order as :func:`_quad_form`'s, so the two give the same bits.
    """
    u00, u01, u02, u03, u04, u05, u06, u07 = U[0, 0], U[0, 1], U[0, 2], U[0, 3], U[0, 4], U[0, 5], U[0, 6], U[0, 7]
    u11, u12, u13, u14, u15, u16, u17 = U[1, 1], U[1, 2], U[1, 3], U[1, 4], U[1, 5], U[1, 6], U[1, 7]
    u22, u23, u24, u25, u26, u27 = U[2, 2], U[2, 3], U[2, 4], U[2, 5], U[2, 6], U[2, 7]
    u33, u34, u35, u36, u37 = U[3, 3], U[3, 4], U[3, 5], U[3, 6], U[3, 7]
    u44, u45, u46, u47 = U[4, 4], U[4, 5], U[4, 6], U[4, 7]
    u55, u56, u57 = U[5, 5], U[5, 6], U[5, 7]
    u66, u67 = U[6, 6], U[6, 7]
    u77 = U[7, 7]
    R0, R1, R2, R3, R4, R5, R6, R7 = rb[0], rb[1], rb[2], rb[3], rb[4], rb[5], rb[6], rb[7]
    for m in range(nb):
        r0, r1, r2, r3, r4, r5, r6, r7 = R0[m], R1[m], R2[m], R3[m], R4[m], R5[m], R6[m], R7[m]
        y0 = r0 * u00
        y1 = r0 * u01 + r1 * u11
        y2 = r0 * u02 + r1 * u12 + r2 * u22
        y3 = r0 * u03 + r1 * u13 + r2 * u23 + r3 * u33
        y4 = r0 * u04 + r1 * u14 + r2 * u24 + r3 * u34 + r4 * u44
        y5 = r0 * u05 + r1 * u15 + r2 * u25 + r3 * u35 + r4 * u45 + r5 * u55
        y6 = r0 * u06 + r1 * u16 + r2 * u26 + r3 * u36 + r4 * u46 + r5 * u56 + r6 * u66
        y7 = r0 * u07 + r1 * u17 + r2 * u27 + r3 * u37 + r4 * u47 + r5 * u57 + r6 * u67 + r7 * u77
        q[m] = y0 * y0 + y1 * y1 + y2 * y2 + y3 * y3 + y4 * y4 + y5 * y5 + y6 * y6 + y7 * y7


@njit(cache=True, fastmath=False, error_model="numpy")
def _padded_factors(prec_chol):
    """The upper triangles of the factors, zero-padded to (n_frames, n_components, 8, 8) if ``n_tangent <= 8``.

    Only the upper triangle is used: ``U`` comes from an inverse computed by LU, whose strictly lower part is
    rounding noise (of order 1e-16 of the largest entry), not part of the factor.
    """
    n_frames, n_components, d, _ = prec_chol.shape
    n = _UNROLLED if d <= _UNROLLED else d
    out = np.zeros((n_frames, n_components, n, n))
    for p in range(n_frames):
        for k in range(n_components):
            for i in range(d):
                for j in range(i, d):
                    out[p, k, i, j] = prec_chol[p, k, i, j]
    return out


@njit(cache=True, fastmath=False, error_model="numpy")
def _block_log_prob(XT, start, nb, means, U, d, log_const, log_weights, parts, r, y, q, a) -> None:
    """``a[i, m] = log pi_i + sum_j log N(X^(j)_{start+m} | mu_i^(j), Sigma_i^(j))``; residuals into ``r``.

    ``log N = log_const - |r U|^2 / 2`` with ``U`` the upper factor of the precision (``precision = U U^T``,
    from :func:`_padded_factors`) and ``log_const = sum log diag U - d log(2 pi) / 2``. Work buffers: ``r``
    (n_frames, n_components, max(n_tangent, 8), BLOCK_SIZE), rows beyond ``d`` zero; ``y`` and ``q``
    (BLOCK_SIZE,); ``a`` is (n_components, BLOCK_SIZE).
    """
    n_frames, n_components = r.shape[0], r.shape[1]
    for k in range(n_components):
        for m in range(nb):
            a[k, m] = log_weights[k]
    for p in range(n_frames):
        for k in range(n_components):
            rb = r[p, k]
            _residual_block(XT, p, start, nb, means[p, k], parts, rb)
            if d <= _UNROLLED:
                _quad_form_8(rb, U[p, k], nb, q)
            else:
                _quad_form(rb, U[p, k], d, nb, y, q)
            c = log_const[p, k]
            ak = a[k]
            for m in range(nb):
                ak[m] += c - 0.5 * q[m]


@njit(cache=True, fastmath=False, error_model="numpy")
def _lane_sums(acc, out) -> None:
    """``out[...] = sum_m acc[..., m]``, in order: the totals of per-lane running sums (see :func:`e_step_kernel`)."""
    flat_acc = acc.reshape(-1, acc.shape[-1])
    flat_out = out.reshape(-1)
    for i in range(flat_out.shape[0]):
        total = 0.0
        for m in range(flat_acc.shape[1]):
            total += flat_acc[i, m]
        flat_out[i] = total


@njit(cache=True, fastmath=False, error_model="numpy")
def weighted_log_prob_kernel(XT, means, prec_chol, log_const, log_weights, parts, out) -> None:
    """``out[n, i] = log pi_i + sum_j log N(X^(j)_n | mu_i^(j), Sigma_i^(j))``, shape (n_samples, n_components).

    ``XT`` (n_frames, n_ambient, n_samples), ``means`` (n_frames, n_components, n_ambient), ``prec_chol``
    (n_frames, n_components, n_tangent, n_tangent), upper factors of the precisions, ``log_const`` (n_frames,
    n_components), ``log_weights`` (n_components,), ``parts`` from :func:`part_table`.
    """
    n_frames, _, n_samples = XT.shape
    n_components = means.shape[1]
    d = prec_chol.shape[-1]
    U = _padded_factors(prec_chol)
    r = np.zeros((n_frames, n_components, U.shape[-1], BLOCK_SIZE))
    y = np.empty(BLOCK_SIZE)
    q = np.empty(BLOCK_SIZE)
    a = np.empty((n_components, BLOCK_SIZE))
    for start in range(0, n_samples, BLOCK_SIZE):
        nb = min(BLOCK_SIZE, n_samples - start)
        _block_log_prob(XT, start, nb, means, U, d, log_const, log_weights, parts, r, y, q, a)
        for m in range(nb):
            for k in range(n_components):
                out[start + m, k] = a[k, m]


@njit(cache=True, fastmath=False, error_model="numpy")
def e_step_kernel(XT, means, prec_chol, log_const, log_weights, parts, resp, log_norm, first) -> None:
    """E-step and the first moments at the current means, in one pass over the samples.

    Writes ``resp`` (n_components, n_samples), the responsibilities ``h_{n,i}`` (component-major);
    ``log_norm`` (n_samples,), the log-likelihood of each sample; and ``first`` (n_frames, n_components,
    n_tangent), ``sum_n h_{n,i} log_{mu_i^(j)}(X^(j)_n)``. Inputs as :func:`weighted_log_prob_kernel`.

    Log-sum-exp: with ``t = max_i a_i`` of the weighted log-probabilities ``a_i``, ``log sum_i exp a_i = t +
    log sum_i exp(a_i - t)``, where every term is at most one and the largest is one, so nothing overflows and
    the sum never underflows to zero (14-dimensional densities initialised far from the data would). Then
    ``h_i = exp(a_i - t) / sum_k exp(a_k - t)``. Responsibilities below the smallest normal double, 2.2e-308,
    are set to zero: no sum changes by more than that, while arithmetic on subnormal numbers is some hundred
    times slower on common processors, and a fitted mixture has many of them (samples far from a component).
    Terms more than 709 below the largest are therefore zero without a call to ``exp`` (most terms, for
    well-separated components).

    The first moments are sums over samples in lanes (``docs/design/tick.md``; :func:`_lane_sums`): a single running
    sum would be one chain of dependent additions, which compiled code without reassociation (``fastmath``)
    cannot spread over vector lanes.
    """
    n_frames, _, n_samples = XT.shape
    n_components = means.shape[1]
    d = prec_chol.shape[-1]
    U = _padded_factors(prec_chol)
    r = np.zeros((n_frames, n_components, U.shape[-1], BLOCK_SIZE))
    y = np.empty(BLOCK_SIZE)
    q = np.empty(BLOCK_SIZE)
    a = np.empty((n_components, BLOCK_SIZE))
    acc = np.zeros((n_frames, n_components, d, BLOCK_SIZE))
    for start in range(0, n_samples, BLOCK_SIZE):
        nb = min(BLOCK_SIZE, n_samples - start)
        _block_log_prob(XT, start, nb, means, U, d, log_const, log_weights, parts, r, y, q, a)
        for m in range(nb):
            top = a[0, m]
            for k in range(1, n_components):
                top = max(top, a[k, m])
            total = 0.0
            for k in range(n_components):
                e = a[k, m] - top
                a[k, m] = 0.0 if e < _EXP_TINY else math.exp(e)
                total += a[k, m]
            log_norm[start + m] = math.log(total) + top
            q[m] = 1.0 / total
        for k in range(n_components):
            hk = a[k]
            out = resp[k, start : start + nb]
            for m in range(nb):
                h = hk[m] * q[m]
                hk[m] = h if h >= _TINY else 0.0
                out[m] = hk[m]
            for p in range(n_frames):
                for i in range(d):
                    lane = acc[p, k, i]
                    ri = r[p, k, i]
                    for m in range(nb):
                        lane[m] += hk[m] * ri[m]
    _lane_sums(acc, first)


@njit(cache=True, fastmath=False, error_model="numpy")
def first_moments_kernel(XT, means, resp, parts, first) -> None:
    """``first[j, i] = sum_n resp[i, n] log_{mu_i^(j)}(X^(j)_n)``, shape (n_frames, n_components, n_tangent).

    ``resp`` is component-major, (n_components, n_samples). Sums as in :func:`e_step_kernel`.
    """
    n_frames, _, n_samples = XT.shape
    n_components = means.shape[1]
    d = first.shape[-1]
    rb = np.empty((d, BLOCK_SIZE))
    acc = np.zeros((n_frames, n_components, d, BLOCK_SIZE))
    for start in range(0, n_samples, BLOCK_SIZE):
        nb = min(BLOCK_SIZE, n_samples - start)
        for k in range(n_components):
            hk = resp[k, start : start + nb]
            for p in range(n_frames):
                _residual_block(XT, p, start, nb, means[p, k], parts, rb)
                for i in range(d):
                    lane = acc[p, k, i]
                    ri = rb[i]
                    for m in range(nb):
                        lane[m] += hk[m] * ri[m]
    _lane_sums(acc, first)


@njit(cache=True, fastmath=False, error_model="numpy")
def second_moments_kernel(XT, means, resp, parts, second) -> None:
    """``second[j, i] = sum_n resp[i, n] r r^T`` with ``r = log_{mu_i^(j)}(X^(j)_n)``, symmetric.

    ``resp`` is component-major, (n_components, n_samples); ``second`` has shape (n_frames, n_components,
    n_tangent, n_tangent). The upper triangle is accumulated (sums as in :func:`e_step_kernel`) and mirrored.
    """
    n_frames, _, n_samples = XT.shape
    n_components = means.shape[1]
    d = second.shape[-1]
    rb = np.empty((d, BLOCK_SIZE))
    hr = np.empty((d, BLOCK_SIZE))
    acc = np.zeros((n_frames, n_components, d * (d + 1) // 2, BLOCK_SIZE))  # lanes of the upper triangle
    for start in range(0, n_samples, BLOCK_SIZE):
        nb = min(BLOCK_SIZE, n_samples - start)
        for k in range(n_components):
            hk = resp[k, start : start + nb]
            for p in range(n_frames):
                _residual_block(XT, p, start, nb, means[p, k], parts, rb)
                for i in range(d):
                    for m in range(nb):
                        hr[i, m] = hk[m] * rb[i, m]
                pair = 0
                for i in range(d):
                    x = hr[i]
                    for j in range(i, d):
                        lane = acc[p, k, pair]
                        rj = rb[j]
                        for m in range(nb):
                            lane[m] += x[m] * rj[m]
                        pair += 1
    upper = np.empty((n_frames, n_components, d * (d + 1) // 2))
    _lane_sums(acc, upper)
    for p in range(n_frames):
        for k in range(n_components):
            pair = 0
            for i in range(d):
                for j in range(i, d):
                    second[p, k, i, j] = upper[p, k, pair]
                    second[p, k, j, i] = upper[p, k, pair]
                    pair += 1
