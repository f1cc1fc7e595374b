"""EM cost per iteration of the TP-GMM against scikit-learn's GaussianMixture on the frame-stacked data.

Run: python bench/bench_em.py

P = 2 frames, K = 5 components, N = 1e4 and 1e5 samples, D = 7: pose data (position + unit quaternion, 6 tangent
dimensions, on the manifold) and plain 7-D Euclidean data; both with BLAS limited to one thread. scikit-learn fits
one full 14-dimensional covariance per component on the stacked data; the TP-GMM fits two 7- (or 6-) dimensional
ones (the block structure of eq. (1)). On the pose manifold every residual needs a quaternion logarithm (an atan2
per sample, component and frame), which the Euclidean case does not pay.
"""

from __future__ import annotations

import time
import warnings

import numpy as np
from sklearn.mixture import GaussianMixture
from threadpoolctl import threadpool_limits

from teleassist import quaternion as quat
from teleassist.spaces import POSE, euclidean
from teleassist.tpgmm import TPGMM

N_ITER = 10


def data(n_samples: int, rng: np.random.Generator) -> np.ndarray:
    centers = rng.normal(size=(5, 3))
    labels = rng.integers(0, 5, size=n_samples)
    X = np.empty((2, n_samples, 7))
    for j in range(2):
        X[j, :, :3] = centers[labels] + 0.1 * rng.normal(size=(n_samples, 3)) + j
        rot = quat.from_rotvec(rng.normal(size=(5, 3)))[labels]
        X[j, :, 3:] = quat.canonical(quat.multiply(rot, quat.from_rotvec(0.1 * rng.normal(size=(n_samples, 3)))))
    return X


def per_iteration(make) -> tuple[float, float]:
    """Cost of one EM iteration (the difference of fits of 2 and 2 + N_ITER iterations) and of initialisation."""
    def timed(n_iter: int) -> float:
        best = np.inf
        for _ in range(3):
            t0 = time.perf_counter()
            make(n_iter)
            best = min(best, time.perf_counter() - t0)
        return best

    short, long = timed(2), timed(2 + N_ITER)
    return (long - short) / N_ITER, short


def main() -> None:
    rng = np.random.default_rng(0)
    for space, n in ((POSE, 10_000), (POSE, 100_000), (euclidean(7), 10_000), (euclidean(7), 100_000)):
        X = data(n, rng)
        if space is not POSE:
            X = X + 0.1 * rng.normal(size=X.shape)  # plain 7-D vectors: no unit-norm constraint
        stacked = np.concatenate([X[0], X[1]], axis=1)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            ours, ours_init = per_iteration(
                lambda k, X=X, space=space: TPGMM(space, 5, max_iter=k, min_iter=k, tol=0, random_state=0).fit(X)
            )
            ref, ref_init = per_iteration(
                lambda k, s=stacked: GaussianMixture(5, max_iter=k, tol=0, random_state=0).fit(s)
            )
        print(
            f"{space.name:12s} N={n:>7d}: TP-GMM {ours * 1e3:8.2f} ms/iter | sklearn GaussianMixture (stacked 14-D) "
            f"{ref * 1e3:8.2f} ms/iter | speed-up {ref / ours:4.2f}x per iteration "
            f"(fit of 2 iterations with initialisation: {ours_init:.2f} s vs {ref_init:.2f} s)"
        )


if __name__ == "__main__":
    with threadpool_limits(1):
        main()
