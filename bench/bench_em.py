"""EM cost per iteration of the TP-GMM against scikit-learn's GaussianMixture on the frame-stacked data.

Run: python bench/bench_em.py

P = 2 frames, K = 5 components, N = 1e4 and 1e5 samples, D = 7: pose data (position + unit quaternion, 6 tangent
dimensions, on the manifold) and plain 7-D Euclidean data; both with BLAS limited to one thread. scikit-learn fits
one full 14-dimensional covariance per component on the stacked data; the TP-GMM fits two 7- (or 6-) dimensional
ones (the block structure of eq. (1)). On the pose manifold every residual needs a quaternion logarithm (an
arctangent per sample, component and frame), which the Euclidean case does not pay. The TP-GMM's passes over the
samples are compiled (:mod:`teleassist._em_kernels`); they are compiled (or loaded from numba's cache) by a warm-up
fit before anything is timed.

The figures are ratios of times measured in the same run, the two estimators interleaved; the headline uses the
CPU time of the process (robust to other processes taking turns on the cores), the wall-clock ratio is printed
beside it, and so is the load average before and after the run.
"""

from __future__ import annotations

import os
import time
import warnings

import numpy as np
from sklearn.mixture import GaussianMixture
from threadpoolctl import threadpool_limits

from teleassist import quaternion as quat
from teleassist.spaces import POSE, euclidean
from teleassist.tpgmm import TPGMM

N_ITER = 10
N_REPEAT = 3


def data(n_samples: int, rng: np.random.Generator) -> np.ndarray:
    centers = rng.normal(size=(5, 3))
    labels = rng.integers(0, 5, size=n_samples)
    X = np.empty((2, n_samples, 7))
    for j in range(2):
        X[j, :, :3] = centers[labels] + 0.1 * rng.normal(size=(n_samples, 3)) + j
        rot = quat.from_rotvec(rng.normal(size=(5, 3)))[labels]
        X[j, :, 3:] = quat.canonical(quat.multiply(rot, quat.from_rotvec(0.1 * rng.normal(size=(n_samples, 3)))))
    return X


def per_iteration(fits: dict) -> dict[str, dict[str, float]]:
    """Cost of one EM iteration (the difference of fits of 2 and 2 + N_ITER iterations) and of a 2-iteration fit.

    ``fits`` maps a name to ``fit(n_iter)``. The fits are interleaved (every estimator once, then again, ...)
    and the best of N_REPEAT runs is kept, so that a change of load during the run hits all of them alike. Both
    clocks are kept: wall-clock time, and the CPU time of this process, which time-slicing with other processes
    does not inflate (everything runs on one thread here, so the two agree on an idle machine).
    """
    clocks = {"wall": time.perf_counter, "cpu": time.process_time}
    best = {(name, n_iter, c): np.inf for name in fits for n_iter in (2, 2 + N_ITER) for c in clocks}
    for _ in range(N_REPEAT):
        for name, fit in fits.items():
            for n_iter in (2, 2 + N_ITER):
                t0 = {c: clock() for c, clock in clocks.items()}
                fit(n_iter)
                for c, clock in clocks.items():
                    best[name, n_iter, c] = min(best[name, n_iter, c], clock() - t0[c])
    return {
        name: {
            **{c: (best[name, 2 + N_ITER, c] - best[name, 2, c]) / N_ITER for c in clocks},
            "fit2": best[name, 2, "wall"],
        }
        for name in fits
    }


def main() -> None:
    rng = np.random.default_rng(0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for space in (POSE, euclidean(7)):  # compile the kernels (or load them from the cache)
            TPGMM(space, 5, max_iter=2, random_state=0).fit(data(500, np.random.default_rng(1)))
    print("load average before: {:.2f} {:.2f} {:.2f}".format(*os.getloadavg()))
    for space, n in ((POSE, 10_000), (POSE, 100_000), (euclidean(7), 10_000), (euclidean(7), 100_000)):
        X = data(n, rng)
        if space is not POSE:
            X = X + 0.1 * rng.normal(size=X.shape)  # plain 7-D vectors: no unit-norm constraint
        stacked = np.concatenate([X[0], X[1]], axis=1)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            times = per_iteration(
                {
                    "ours": lambda k, X=X, space=space: TPGMM(
                        space, 5, max_iter=k, min_iter=k, tol=0, random_state=0
                    ).fit(X),
                    "sklearn": lambda k, s=stacked: GaussianMixture(5, max_iter=k, tol=0, random_state=0).fit(s),
                }
            )
        ours, ref = times["ours"], times["sklearn"]
        print(
            f"{space.name:12s} N={n:>7d}: TP-GMM {ours['cpu'] * 1e3:7.2f} ms/iter | sklearn GaussianMixture "
            f"(stacked 14-D) {ref['cpu'] * 1e3:7.2f} ms/iter | speed-up {ref['cpu'] / ours['cpu']:4.2f}x per "
            f"iteration (CPU time; wall clock {ours['wall'] * 1e3:.2f} vs {ref['wall'] * 1e3:.2f} ms, "
            f"{ref['wall'] / ours['wall']:.2f}x; fit of 2 iterations with initialisation: {ours['fit2']:.2f} s vs "
            f"{ref['fit2']:.2f} s)"
        )
    print("load average after: {:.2f} {:.2f} {:.2f}".format(*os.getloadavg()))


if __name__ == "__main__":
    with threadpool_limits(1):
        main()
