"""Per-call cost of the LQR tracking gains vs scipy's discrete Riccati solver on the same problem.

Claim: the closed-form gains (one eigh, three square roots and two divisions per degree of freedom) are fast enough
for a 1 kHz loop, far below ``scipy.linalg.solve_discrete_are`` on the full ``2 n_dofs``-state system: the
compiled ``gains_kernel`` that runs every tick and its checked NumPy reference ``tracking_gains``. Medians of
many single-call timings (``time.perf_counter``), measured in this run in interleaved rounds; the machine is noisy,
so compare ratios, not absolute figures.
BLAS is limited to one thread, as in a control loop: with OpenBLAS's default threads on a busy 2-core machine the
scipy solver was measured ~9x slower still (thread contention), which would flatter the ratio.

Run: ``python bench/bench_lqr.py``
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np
import scipy.linalg
from threadpoolctl import threadpool_limits

from teleassist import _tick_kernels, lqr
from teleassist.lqr import double_integrator, tracking_gains, tracking_gains_exact

DT = 1e-3  # controller period, in s
R = 1e-2  # control cost weight of the reference demonstration
N_ROUNDS = 5  # candidates are timed in interleaved rounds, so that machine noise hits them alike
N_FAST = 600  # calls per round of the microsecond-scale candidates
N_SLOW = 30  # calls per round of scipy's solver


def time_interleaved(candidates: dict[str, tuple[Callable[[], object], int]]) -> dict[str, float]:
    """Median single-call time (us) of each candidate, over ``N_ROUNDS`` interleaved rounds."""
    samples: dict[str, list[float]] = {name: [] for name in candidates}
    for fn, _ in candidates.values():  # warm-up
        for _ in range(10):
            fn()
    for _ in range(N_ROUNDS):
        for name, (fn, n_calls) in candidates.items():
            for _ in range(n_calls):
                t0 = time.perf_counter()
                fn()
                samples[name].append(time.perf_counter() - t0)
    return {name: float(np.median(s)) * 1e6 for name, s in samples.items()}


def random_precision(rng: np.random.Generator, n_dofs: int) -> np.ndarray:
    """A precision with variances spread over 1e-10 .. 1e2 along random directions."""
    V, upper = np.linalg.qr(rng.standard_normal((n_dofs, n_dofs)))
    V *= np.sign(np.diag(upper))
    variances = 10.0 ** rng.uniform(-10, 2, size=n_dofs)
    P = (V / variances) @ V.T
    return 0.5 * (P + P.T)


def main() -> None:
    rng = np.random.default_rng(0)
    print(f"LQR tracking gains, dt = {DT} s, r = {R}, one BLAS thread; median per call in us")
    for n_dofs in (3, 6):
        P = random_precision(rng, n_dofs)
        A, B = double_integrator(n_dofs, DT)
        Q = scipy.linalg.block_diag(P, np.zeros((n_dofs, n_dofs)))
        Rm = R * np.eye(n_dofs)
        out_kp, out_kd = np.empty((n_dofs, n_dofs)), np.empty((n_dofs, n_dofs))
        s = np.linalg.eigvalsh(P) / R
        t = time_interleaved(
            {
                "dare": (lambda A=A, B=B, Q=Q, Rm=Rm: scipy.linalg.solve_discrete_are(A, B, Q, Rm), N_SLOW),
                "checked": (lambda P=P: tracking_gains(P, R, DT), N_FAST),
                "kernel": (lambda P=P, o1=out_kp, o2=out_kd: _tick_kernels.gains_kernel(P, R, DT, np.inf, o1, o2),
                           N_FAST),
                "eigh": (lambda P=P: np.linalg.eigh(P), N_FAST),
                "closed": (lambda s=s: lqr._scalar_gains(s, DT), N_FAST),
            }
        )
        ref_kp, ref_kd = tracking_gains_exact(P, R, DT)
        _tick_kernels.gains_kernel(P, R, DT, np.inf, out_kp, out_kd)
        err_kp = np.linalg.norm(out_kp - ref_kp) / np.linalg.norm(ref_kp)
        err_kd = np.linalg.norm(out_kd - ref_kd) / np.linalg.norm(ref_kd)
        print(f"\nn_dofs = {n_dofs}: cond(P) = {np.linalg.cond(P):.1e}, relative difference to scipy: "
              f"Kp {err_kp:.1e}, Kd {err_kd:.1e}")
        print(f"  scipy solve_discrete_are, {2 * n_dofs:2d} states       {t['dare']:8.1f}")
        for key, label in (("checked", "tracking_gains (checked, NumPy)"), ("kernel", "gains_kernel (compiled, out=)")):
            print(f"  {label:<40}{t[key]:8.1f}   scipy / this {t['dare'] / t[key]:6.1f}")
        print(f"    np.linalg.eigh alone                  {t['eigh']:8.1f}")
        print(f"    closed-form _scalar_gains alone       {t['closed']:8.1f}")


if __name__ == "__main__":
    with threadpool_limits(1):
        main()
