"""State spaces: products of Euclidean parts, angles (S^1) and unit quaternions (S^3).

A state is a flat *ambient* vector made of named parts; Gaussians over states have a mean on the manifold and a
covariance in the *tangent space at the mean*. This module holds the maps between the two
(:meth:`StateSpace.log`, :meth:`StateSpace.exp`), the task-frame transform of the paper's eq. (1), and the
Jacobians that carry a covariance from one tangent space to another.

Tangent coordinates (``docs/conventions.md``):

- R^n: ``x - mu``;
- S^1: ``wrap(x - mu)`` in ``[-pi, pi)``;
- S^3: the body-frame rotation vector of ``conj(mu) * x``, sign-aware.

With body-frame orientation tangents a task frame acts on tangent vectors as ``blkdiag(R_j, I)``: a frame rotates
position covariances and leaves orientation covariances unchanged.

References
----------
Zeestraten, M. J. A. et al. "An approach for imitation learning on Riemannian manifolds", RA-L 2(3), 2017,
doi:10.1109/LRA.2017.2657001.
Havoutis, I. and Calinon, S. "Learning assistive teleoperation behaviors from demonstration", SSRR 2016, eq. (1).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from teleassist import quaternion as quat

Array = NDArray[np.float64]
Kind = Literal["R", "S1", "S3"]

_AMBIENT = {"S1": 1, "S3": 4}
_TANGENT = {"S1": 1, "S3": 3}
UNIT_TOLERANCE = 1e-6  # largest accepted | |q| - 1 | in a validated state
_TWO_PI = 2.0 * math.pi
MAX_EUCLIDEAN_DIM = 32  # largest n of a euclidean-<n> space, in messages, models and demonstrations


def wrap_angle(a: float | Array) -> float | Array:
    """Wrap angles (rad) into ``[-pi, pi)``: a float for a float, elementwise for an array.

    Just below ``-pi`` the modulo rounds up to ``2 pi``, which would give ``pi``: it is moved to ``-pi``, so the
    interval stays half-open (the S^1 tangent convention of ``docs/conventions.md``).
    """
    w = (a + math.pi) % _TWO_PI - math.pi
    return w - _TWO_PI * (w >= math.pi)


@dataclass(frozen=True)
class Part:
    """One named factor of a state space: ``kind`` is ``"R"`` (with ``size``), ``"S1"`` or ``"S3"``."""

    name: str
    kind: Kind
    size: int = 1

    @property
    def n_ambient(self) -> int:
        return self.size if self.kind == "R" else _AMBIENT[self.kind]

    @property
    def n_tangent(self) -> int:
        return self.size if self.kind == "R" else _TANGENT[self.kind]


@dataclass(frozen=True)
class StateSpace:
    """A product manifold of :class:`Part` s.

    Parameters
    ----------
    name : str
        ``"planar"``, ``"pose"``, ``"euclidean-<n>"`` or a sub-space name.
    parts : tuple of Part
    """

    name: str
    parts: tuple[Part, ...]

    # ---- layout -------------------------------------------------------------------------------------------
    @cached_property
    def n_ambient(self) -> int:
        return sum(p.n_ambient for p in self.parts)

    @cached_property
    def n_tangent(self) -> int:
        return sum(p.n_tangent for p in self.parts)

    @cached_property
    def part_names(self) -> tuple[str, ...]:
        return tuple(p.name for p in self.parts)

    @cached_property
    def _slices(self) -> tuple[tuple[slice, slice], ...]:
        out, a, t = [], 0, 0
        for p in self.parts:
            out.append((slice(a, a + p.n_ambient), slice(t, t + p.n_tangent)))
            a += p.n_ambient
            t += p.n_tangent
        return tuple(out)

    @cached_property
    def is_euclidean(self) -> bool:
        return all(p.kind == "R" for p in self.parts)

    def ambient_slice(self, name: str) -> slice:
        return self._slices[self._index(name)][0]

    def tangent_slice(self, name: str) -> slice:
        return self._slices[self._index(name)][1]

    def _index(self, name: str) -> int:
        try:
            return self.part_names.index(name)
        except ValueError:
            raise ValueError(
                f"state space {self.name!r} has no part {name!r}; its parts are {list(self.part_names)}"
            ) from None

    def ambient_indices(self, names: tuple[str, ...] | list[str]) -> Array:
        """Indices of the ambient coordinates of the named parts, in the given order."""
        return np.concatenate([np.arange(self.n_ambient)[self.ambient_slice(n)] for n in names])

    def tangent_indices(self, names: tuple[str, ...] | list[str]) -> Array:
        """Indices of the tangent coordinates of the named parts, in the given order."""
        return np.concatenate([np.arange(self.n_tangent)[self.tangent_slice(n)] for n in names])

    def subspace(self, names: tuple[str, ...] | list[str]) -> StateSpace:
        """The product of the named parts, in the given order."""
        names = tuple(names)
        if len(set(names)) != len(names) or not names:
            raise ValueError(f"sub-space parts must be distinct and non-empty, got {list(names)}")
        return StateSpace(f"{self.name}[{','.join(names)}]", tuple(self.parts[self._index(n)] for n in names))

    # ---- manifold maps ------------------------------------------------------------------------------------
    def log(self, base: ArrayLike, x: ArrayLike) -> Array:
        """Tangent coordinates of ``x`` at ``base``; shapes broadcast, ``(..., n_ambient) -> (..., n_tangent)``."""
        base = np.asarray(base, dtype=float)
        x = np.asarray(x, dtype=float)
        shape = np.broadcast_shapes(base.shape[:-1], x.shape[:-1])
        out = np.empty((*shape, self.n_tangent))
        for part, (sa, st) in zip(self.parts, self._slices, strict=True):
            if part.kind == "R":
                out[..., st] = x[..., sa] - base[..., sa]
            elif part.kind == "S1":
                out[..., st] = wrap_angle(x[..., sa] - base[..., sa])
            else:
                out[..., st] = quat.to_rotvec(quat.multiply(quat.conjugate(base[..., sa]), x[..., sa]))
        return out

    def log_many(self, bases: Array, X: Array) -> Array:
        """:meth:`log` of every state at every base, tangent-major: ``(..., M, n_t, N)``.

        ``bases`` has shape ``(..., M, n_ambient)`` and ``X`` ``(..., N, n_ambient)``; entry ``[..., m, :, n]`` is
        ``log(bases[..., m, :], X[..., n, :])``. The layout keeps the ``N`` samples contiguous, so that the EM
        products that follow are plain matrix products; for S^3 parts the products ``conj(mu) * x`` are one
        matrix product with the left-multiplication matrices ``E(conj mu)``.
        """
        M, N = bases.shape[-2], X.shape[-2]
        lead = np.broadcast_shapes(bases.shape[:-2], X.shape[:-2])
        out = np.empty((*lead, M, self.n_tangent, N))
        XT = np.swapaxes(X, -1, -2)[..., None, :, :]  # (..., 1, n_ambient, N)
        for part, (sa, st) in zip(self.parts, self._slices, strict=True):
            if part.kind == "S3":
                flat_out = out.reshape(-1, M, self.n_tangent, N)
                b = np.ascontiguousarray(np.broadcast_to(bases[..., sa], (*lead, M, 4)).reshape(-1, M, 4))
                x = np.ascontiguousarray(np.broadcast_to(X[..., sa], (*lead, N, 4)).reshape(-1, N, 4))
                from teleassist._tick_kernels import s3_log_many_kernel  # numba: off the import path

                s3_log_many_kernel(b, x, flat_out, st.start)
            else:
                diff = XT[..., sa, :] - bases[..., sa, None]
                out[..., st, :] = wrap_angle(diff) if part.kind == "S1" else diff
        return out

    def exp(self, base: ArrayLike, v: ArrayLike) -> Array:
        """The state reached from ``base`` along the tangent vector ``v``; inverse of :meth:`log`."""
        base = np.asarray(base, dtype=float)
        v = np.asarray(v, dtype=float)
        shape = np.broadcast_shapes(base.shape[:-1], v.shape[:-1])
        out = np.empty((*shape, self.n_ambient))
        for part, (sa, st) in zip(self.parts, self._slices, strict=True):
            if part.kind == "R":
                out[..., sa] = base[..., sa] + v[..., st]
            elif part.kind == "S1":
                out[..., sa] = wrap_angle(base[..., sa] + v[..., st])
            else:
                out[..., sa] = quat.canonical(quat.multiply(base[..., sa], quat.from_rotvec(v[..., st])))
        return out

    def canonicalize(self, x: ArrayLike) -> Array:
        """Wrap angles and normalise quaternions to a non-negative scalar part, ``(..., n_ambient)``."""
        x = np.array(x, dtype=float)
        for part, (sa, _) in zip(self.parts, self._slices, strict=True):
            if part.kind == "S1":
                x[..., sa] = wrap_angle(x[..., sa])
            elif part.kind == "S3":
                x[..., sa] = quat.canonical(quat.normalize(x[..., sa]))
        return x

    def transport(self, v: ArrayLike) -> Array:
        """Jacobian taking tangent vectors at ``exp(mu, v)`` to tangent vectors at ``mu``, ``(..., n_t, n_t)``.

        For S^3, ``Exp(v) Exp(d) ~ Exp(v + J_r(v)^{-1} d)``, so a covariance ``S`` at ``exp(mu, v)`` is
        ``J S J^T`` at ``mu`` with ``J = J_r(v)^{-1}``. Euclidean and S^1 parts: identity.
        """
        v = np.asarray(v, dtype=float)
        out = np.zeros((*v.shape[:-1], self.n_tangent, self.n_tangent))
        for part, (_, st) in zip(self.parts, self._slices, strict=True):
            if part.kind == "S3":
                out[..., st, st] = quat.right_jacobian_inverse(v[..., st])
            else:
                idx = np.arange(st.start, st.stop)
                out[..., idx, idx] = 1.0
        return out

    def transport_out(self, v: ArrayLike) -> Array:
        """Jacobian taking tangent vectors at ``mu`` to tangent vectors at ``exp(mu, v)`` (``J_r(v)`` for S^3).

        Used in GMR: a conditional covariance computed at a component mean ``mu`` is expressed at the shifted
        conditional mean ``exp(mu, v)`` as ``J S J^T``.
        """
        v = np.asarray(v, dtype=float)
        out = np.zeros((*v.shape[:-1], self.n_tangent, self.n_tangent))
        for part, (_, st) in zip(self.parts, self._slices, strict=True):
            if part.kind == "S3":
                out[..., st, st] = quat.right_jacobian(v[..., st])
            else:
                idx = np.arange(st.start, st.stop)
                out[..., idx, idx] = 1.0
        return out

    def mean(self, X: ArrayLike, weights: ArrayLike | None = None, n_iter: int = 10, tol: float = 1e-12) -> Array:
        """Weighted Karcher mean of states ``X`` of shape ``(n_samples, n_ambient)`` by Gauss-Newton.

        Initialised with the arithmetic mean for R^n, the circular mean for S^1 and Markley's sign-invariant
        eigenvector mean for S^3, then ``mu <- exp(mu, sum_n w_n log(mu, x_n))`` until the step is below ``tol``.
        """
        X = np.asarray(X, dtype=float)
        w = np.full(len(X), 1.0 / len(X)) if weights is None else np.asarray(weights, dtype=float)
        w = w / w.sum()
        mu = np.empty(self.n_ambient)
        for part, (sa, _) in zip(self.parts, self._slices, strict=True):
            if part.kind == "R":
                mu[sa] = w @ X[:, sa]
            elif part.kind == "S1":
                mu[sa] = np.arctan2(w @ np.sin(X[:, sa]), w @ np.cos(X[:, sa]))
            else:
                mu[sa] = quat.mean(X[:, sa], w)
        if self.is_euclidean:
            return mu
        for _ in range(n_iter):
            step = w @ self.log(mu, X)
            mu = self.exp(mu, step)
            if step @ step < tol * tol:
                break
        return mu

    # ---- task frames, eq. (1) -----------------------------------------------------------------------------
    def frame_from_pose(self, pose: ArrayLike) -> tuple[Array, Array]:
        """``A_j`` (``(..., n_ambient, n_ambient)``) and ``b_j`` (``(..., n_ambient)``) of frame poses.

        A frame pose is a state of this space. R^2 and R^3 parts named ``position`` are rotated by the frame's
        (single) rotation part; other Euclidean parts are translated only. S^1: ``A = 1``, ``b = angle``.
        S^3: ``A = E(q_j)``, ``b = 0`` (eq. 1 with the left-multiplication matrix).
        """
        pose = np.asarray(pose, dtype=float)
        lead = pose.shape[:-1]
        A = np.zeros((*lead, self.n_ambient, self.n_ambient))
        b = np.zeros((*lead, self.n_ambient))
        R = self._frame_rotation(pose)
        for part, (sa, _) in zip(self.parts, self._slices, strict=True):
            if part.kind == "R":
                b[..., sa] = pose[..., sa]
                if part.name == "position" and R is not None and R.shape[-1] == part.size:
                    A[..., sa, sa] = R
                else:
                    idx = np.arange(sa.start, sa.stop)
                    A[..., idx, idx] = 1.0
            elif part.kind == "S1":
                A[..., sa, sa] = 1.0
                b[..., sa] = pose[..., sa]
            else:
                A[..., sa, sa] = quat.left_matrix(pose[..., sa])
        return A, b

    def _frame_rotation(self, pose: Array) -> Array | None:
        rot = [(p, sa) for p, (sa, _) in zip(self.parts, self._slices, strict=True) if p.kind != "R"]
        if len(rot) != 1:
            return None
        part, sa = rot[0]
        if part.kind == "S1":
            c, s = np.cos(pose[..., sa.start]), np.sin(pose[..., sa.start])
            return np.stack((np.stack((c, -s), axis=-1), np.stack((s, c), axis=-1)), axis=-2)
        return quat.matrix_from_quaternion(pose[..., sa])

    def to_local(self, x: ArrayLike, A: ArrayLike, b: ArrayLike) -> Array:
        """Eq. (1), ``X^(j) = A_j^{-1} (xi - b_j)``, canonicalised; ``A_j`` is orthogonal, so ``A_j^{-1} = A_j^T``."""
        x = np.asarray(x, dtype=float)
        local = np.einsum("...ji,...j->...i", np.asarray(A, dtype=float), x - np.asarray(b, dtype=float))
        return self.canonicalize(local)

    def from_local(self, x_local: ArrayLike, A: ArrayLike, b: ArrayLike) -> Array:
        """Inverse of eq. (1): ``xi = A_j X^(j) + b_j``, canonicalised."""
        glob = np.einsum("...ij,...j->...i", np.asarray(A, dtype=float), np.asarray(x_local, dtype=float))
        return self.canonicalize(glob + np.asarray(b, dtype=float))

    def tangent_frame_matrix(self, A: ArrayLike) -> Array:
        """The action of a frame on tangent vectors, ``(..., n_tangent, n_tangent)``: ``blkdiag(R_j, I)``."""
        A = np.asarray(A, dtype=float)
        T = np.zeros((*A.shape[:-2], self.n_tangent, self.n_tangent))
        for part, (sa, st) in zip(self.parts, self._slices, strict=True):
            if part.kind == "R":
                T[..., st, st] = A[..., sa, sa]
            else:
                idx = np.arange(st.start, st.stop)
                T[..., idx, idx] = 1.0
        return T

    # ---- validation ---------------------------------------------------------------------------------------
    def check_states(self, X: ArrayLike, what: str = "X") -> Array:
        """Validate states of shape ``(n_samples, n_ambient)``: finite, unit quaternions; returns canonical copy."""
        X = np.asarray(X, dtype=float)
        if X.ndim != 2 or X.shape[1] != self.n_ambient:
            raise ValueError(
                f"{what}: expected shape (n_samples, {self.n_ambient}) for state space {self.name!r}, "
                f"got {X.shape}"
            )
        if not np.all(np.isfinite(X)):
            raise ValueError(f"{what}: contains NaN or infinite values")
        for part, (sa, _) in zip(self.parts, self._slices, strict=True):
            if part.kind == "S3":
                err = np.abs(np.linalg.norm(X[:, sa], axis=1) - 1.0)
                if np.any(err > 1e-3):
                    raise ValueError(
                        f"{what}: part {part.name!r} must hold unit quaternions (w, x, y, z); the largest norm "
                        f"error is {err.max():.3g} (tolerance 1e-3; normalise the data first)"
                    )
        return self.canonicalize(X)

    def to_dict(self) -> dict:
        return {"name": self.name, "parts": [{"name": p.name, "kind": p.kind, "size": p.size} for p in self.parts]}

    @classmethod
    def from_dict(cls, d: dict) -> StateSpace:
        parts = tuple(Part(str(p["name"]), p["kind"], int(p["size"])) for p in d["parts"])
        for p in parts:
            if p.kind not in ("R", "S1", "S3") or p.size < 1 or (p.kind != "R" and p.size != 1):
                raise ValueError(f"invalid state-space part {p}")
        return cls(str(d["name"]), parts)


PLANAR = StateSpace("planar", (Part("position", "R", 2), Part("angle", "S1")))
"""Planar probe: position ``(x1, x2)`` in m and angle in rad (Section IV)."""

POSE = StateSpace("pose", (Part("position", "R", 3), Part("orientation", "S3")))
"""Spatial tool pose: position in m and unit quaternion ``(w, x, y, z)`` (Section V)."""


def euclidean(n_features: int) -> StateSpace:
    """``R^n`` as ``n`` one-dimensional parts ``x0 .. x{n-1}``, so that any input/output split is possible."""
    if n_features < 1:
        raise ValueError(f"n_features must be >= 1, got {n_features}")
    return StateSpace(f"euclidean-{n_features}", tuple(Part(f"x{i}", "R", 1) for i in range(n_features)))


def space_from_name(name: str) -> StateSpace:
    """``"planar"``, ``"pose"`` or ``"euclidean-<n>"`` (``n <= MAX_EUCLIDEAN_DIM``)."""
    if name == "planar":
        return PLANAR
    if name == "pose":
        return POSE
    n = name.removeprefix("euclidean-")
    if n != name and n.isdigit() and int(n) <= MAX_EUCLIDEAN_DIM:
        return euclidean(int(n))
    raise ValueError(f"unknown state space {name!r}; expected 'planar', 'pose' or 'euclidean-<n>'")


def pose_distances(space: str, a: NDArray[np.float64], b: NDArray[np.float64]) -> tuple[float, float]:
    """How far apart two tool states of ``space`` are: (position distance in m, rotation angle in rad); for
    ``euclidean-<n>`` the Euclidean distance and 0.

    Plain float arithmetic on a few values, no array is made (it runs on the control path, every tick).
    """
    if space == "planar":
        ax, ay, aa = a.tolist()
        bx, by, ba = b.tolist()
        return math.hypot(bx - ax, by - ay), abs((ba - aa + math.pi) % (2.0 * math.pi) - math.pi)
    if space == "pose":
        av, bv = a.tolist(), b.tolist()
        dot = abs(sum(av[i] * bv[i] for i in range(3, 7)))
        return math.dist(av[:3], bv[:3]), 2.0 * math.acos(min(1.0, dot))
    return math.dist(a.tolist(), b.tolist()), 0.0
