"""A wide "non-assistive" component appended to a learned TP-GMM, so that assistance fades outside the demonstrations.

The data's Gaussian in each frame, ``spread`` times wider, with a small prior ``weight``, appended as an ordinary
last component (Zeestraten et al., RA-L 2018). Why and how it hands authority back is in docs/training.md.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from teleassist.spaces import StateSpace
from teleassist.tpgmm import TPGMM

Array = NDArray[np.float64]

#: Standard deviations of the background component, in multiples of the data's in each frame.
BACKGROUND_SPREAD = 3.0


def with_background(
    space: StateSpace,
    X_local: ArrayLike,
    weights: ArrayLike,
    means: ArrayLike,
    covariances: ArrayLike,
    *,
    weight: float,
    spread: float = BACKGROUND_SPREAD,
    reg_covar: float = 1e-6,
) -> tuple[Array, Array, Array]:
    """The TP-GMM ``(weights, means, covariances)`` with the background component appended last.

    Parameters
    ----------
    space : StateSpace
    X_local : array-like of shape (n_frames, n_samples, n_ambient)
        The local data the model was learned from (:func:`teleassist.demonstrations.local_data`).
    weights : array-like of shape (n_components,)
    means : array-like of shape (n_frames, n_components, n_ambient)
    covariances : array-like of shape (n_frames, n_components, n_tangent, n_tangent)
        The learned model (:class:`~teleassist.tpgmm.TPGMM`'s fitted attributes).
    weight : float
        Prior of the background component, in ``(0, 1)``.
    spread : float, default=BACKGROUND_SPREAD
        Its standard deviations in multiples of the data's, at least 1.
    reg_covar : float, default=1e-6
        Variance added to the data's covariance before scaling (as :class:`~teleassist.tpgmm.TPGMM`).

    Returns
    -------
    weights : ndarray of shape (n_components + 1,)
    means : ndarray of shape (n_frames, n_components + 1, n_ambient)
    covariances : ndarray of shape (n_frames, n_components + 1, n_tangent, n_tangent)

    Raises
    ------
    ValueError
        For a weight outside ``(0, 1)``, a spread below 1, or shapes that do not fit together.
    """
    if not (isinstance(weight, (int, float)) and 0.0 < weight < 1.0):
        raise ValueError(f"weight must be in (0, 1), got {weight!r}")
    if not (isinstance(spread, (int, float)) and math.isfinite(spread) and spread >= 1.0):
        raise ValueError(f"spread must be a finite number >= 1, got {spread!r}")
    weights = np.asarray(weights, dtype=float)
    means = np.asarray(means, dtype=float)
    covariances = np.asarray(covariances, dtype=float)
    X_local = np.asarray(X_local, dtype=float)
    n_frames, n_components = means.shape[:2]
    if (weights.shape != (n_components,) or means.shape != (n_frames, n_components, space.n_ambient)
            or covariances.shape != (n_frames, n_components, space.n_tangent, space.n_tangent)
            or X_local.ndim != 3 or X_local.shape[0] != n_frames):
        raise ValueError(
            f"shapes do not fit: weights {weights.shape}, means {means.shape}, covariances {covariances.shape}, "
            f"X_local {X_local.shape} (space {space.name!r}: ambient {space.n_ambient}, tangent {space.n_tangent})"
        )
    data = TPGMM(space, n_components=1, reg_covar=reg_covar).fit(X_local)
    return (
        np.concatenate(((1.0 - weight) * weights, [weight])),
        np.concatenate((means, data.means_), axis=1),
        np.concatenate((covariances, spread**2 * data.covariances_), axis=1),
    )
