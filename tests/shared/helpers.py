"""Test helpers for the math core: sign-aware quaternion comparison and small random generators.

Everything here is written from scratch with numpy and scipy, independently of ``teleassist``, so that it can
serve as a reference. Quaternions are scalar first, ``(w, x, y, z)``, as in the library; scipy's ``Rotation`` is
used with ``scalar_first=True``.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

Array = NDArray[np.float64]


def assert_quaternion_equal(q1: ArrayLike, q2: ArrayLike, *, atol: float = 1e-12, err_msg: str = "") -> None:
    """Assert that ``q1`` and ``q2`` (``(..., 4)``) represent the same rotations, each row up to its sign.

    As pytransform3d's ``assert_quaternion_equal``: a row passes if it is close to ``q2`` or to ``-q2``.
    """
    q1 = np.asarray(q1, dtype=float)
    q2 = np.asarray(q2, dtype=float)
    assert q1.shape == q2.shape, f"shapes differ: {q1.shape} != {q2.shape}. {err_msg}"
    err_plus = np.max(np.abs(q1 - q2), axis=-1, initial=0.0)
    err_minus = np.max(np.abs(q1 + q2), axis=-1, initial=0.0)
    err = np.minimum(err_plus, err_minus)
    worst = float(np.max(err, initial=0.0))
    assert worst <= atol, f"quaternions differ by {worst:.3g} (atol {atol:.3g}) up to sign. {err_msg}"


def wxyz(rotation: Rotation) -> Array:
    """Scalar-first quaternions of a scipy ``Rotation``."""
    return rotation.as_quat(scalar_first=True)


def rotation(q: ArrayLike) -> Rotation:
    """scipy ``Rotation`` of scalar-first quaternions."""
    return Rotation.from_quat(np.asarray(q, dtype=float), scalar_first=True)


def random_quaternions(rng: np.random.Generator, n: int | None = None, *, random_signs: bool = True) -> Array:
    """Uniformly distributed unit quaternions, shape ``(n, 4)`` (or ``(4,)``), signs random unless told."""
    q = rng.normal(size=(1 if n is None else n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    if not random_signs:
        q *= np.where(q[:, :1] < 0.0, -1.0, 1.0)
    return q[0] if n is None else q


def random_spd(
    rng: np.random.Generator,
    n_features: int,
    n: int | None = None,
    *,
    min_eigenvalue: float = 0.05,
    max_eigenvalue: float = 2.0,
) -> Array:
    """Random symmetric positive definite matrices with eigenvalues in ``[min_eigenvalue, max_eigenvalue]``.

    Returns shape ``(n_features, n_features)`` or ``(n, n_features, n_features)``. Built as ``V diag(l) V^T`` with
    a Haar-random orthogonal ``V``, so the conditioning is known.
    """
    m = 1 if n is None else n
    out = np.empty((m, n_features, n_features))
    for i in range(m):
        V, R = np.linalg.qr(rng.normal(size=(n_features, n_features)))
        V = V * np.sign(np.diag(R))
        lam = np.exp(rng.uniform(np.log(min_eigenvalue), np.log(max_eigenvalue), size=n_features))
        S = (V * lam) @ V.T
        out[i] = 0.5 * (S + S.T)
    return out[0] if n is None else out


def random_states(rng: np.random.Generator, space_name: str, n: int | None = None, *, scale: float = 1.0) -> Array:
    """Random states of ``"planar"`` ``(x, y, angle)``, ``"pose"`` ``(p, q)`` or ``"euclidean-<d>"``.

    Positions are ``N(0, scale^2)``, angles uniform in ``[-pi, pi)``, quaternions uniform with random signs.
    """
    m = 1 if n is None else n
    if space_name == "planar":
        X = np.column_stack((scale * rng.normal(size=(m, 2)), rng.uniform(-np.pi, np.pi, size=m)))
    elif space_name == "pose":
        X = np.column_stack((scale * rng.normal(size=(m, 3)), random_quaternions(rng, m)))
    elif space_name.startswith("euclidean-"):
        X = scale * rng.normal(size=(m, int(space_name.split("-")[1])))
    else:
        raise ValueError(f"unknown space {space_name!r}")
    return X[0] if n is None else X


def wrap(a: ArrayLike) -> Array:
    """Angles wrapped into ``[-pi, pi)``: ``a - 2 pi floor((a + pi) / (2 pi))``."""
    a = np.asarray(a, dtype=float)
    return a - 2.0 * np.pi * np.floor((a + np.pi) / (2.0 * np.pi))


def rot2(angle: float) -> Array:
    """2-D rotation matrix of ``angle`` (rad)."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s], [s, c]])


def left_matrix_by_hand(q: ArrayLike) -> Array:
    """``E(q)`` with ``q * e = E(q) e``, spelled out from the Hamilton product (``docs/conventions.md``)."""
    w, x, y, z = np.asarray(q, dtype=float)
    return np.array([[w, -x, -y, -z], [x, w, -z, y], [y, z, w, -x], [z, -y, x, w]])


def block_diag(*blocks: ArrayLike) -> Array:
    """Block-diagonal matrix of square blocks."""
    blocks = [np.atleast_2d(np.asarray(b, dtype=float)) for b in blocks]
    n = sum(b.shape[0] for b in blocks)
    out = np.zeros((n, n))
    i = 0
    for b in blocks:
        k = b.shape[0]
        out[i : i + k, i : i + k] = b
        i += k
    return out


def gaussian_product_by_hand(means: ArrayLike, covariances: ArrayLike) -> tuple[Array, Array]:
    """Euclidean product of Gaussians with explicit inverses: ``S = (sum S_m^-1)^-1``, ``mu = S sum S_m^-1 mu_m``."""
    means = np.asarray(means, dtype=float)
    precisions = [np.linalg.inv(S) for S in np.asarray(covariances, dtype=float)]
    S = np.linalg.inv(sum(precisions))
    mu = S @ sum(P @ m for P, m in zip(precisions, means, strict=True))
    return mu, S
