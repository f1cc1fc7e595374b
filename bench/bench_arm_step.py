"""Per-step cost of UrdfArm.step (panda, ur5) and Baxter.step, against a bare Pinocchio step on the same model.

Claim: a UrdfArm tick (impedance, posture, limits, forward dynamics, kinematics) costs at most 40 us median and
at most 3x the bare step ``pin.aba`` + ``pin.computeJointJacobians`` + ``pin.updateFramePlacements`` on the same
model. Each
robot's step is timed in one loop with its bare step (and, for UrdfArm, the Pinocchio calls its tick makes), one
call of each per iteration, so that machine noise hits them alike; the tool tracks a reference circling 5 cm
around its home. BLAS is limited to one thread, as in the service.

Run: ``python bench/bench_arm_step.py [--n 20000]``
"""

from __future__ import annotations

import argparse
import math
import os
import time
from collections.abc import Callable

import numpy as np
import pinocchio as pin
from threadpoolctl import threadpool_limits

from teleassist.robots.baxter import Baxter
from teleassist.robots.urdf_arm import UrdfArm

DT = 1e-3  # in s
K, D = 400.0 * np.eye(6), 40.0 * np.eye(6)  # in 1/s^2, 1/s
MAX_MEDIAN_US = 40.0
MAX_RATIO = 3.0


def tracker(robot: UrdfArm | Baxter) -> Callable[[int], None]:
    """One tick of ``robot`` tracking a reference on a 5 cm circle (period 2 s) around its home pose (the references
    computed beforehand: only the step is timed)."""
    home = robot.tool_pose()
    references = []
    for i in range(2000):
        angle = 2.0 * math.pi * i * DT / 2.0
        reference = home.copy()
        reference[0] += 0.05 * math.cos(angle) - 0.05
        reference[1] += 0.05 * math.sin(angle)
        references.append(reference)
    return lambda i: robot.step(DT, references[i % 2000], K, D, "track")


def bare(model: pin.Model, q: np.ndarray) -> Callable[[int], None]:
    """The reference step: forward dynamics, joint Jacobians and frame placements, nothing else."""
    data = model.createData()
    v, tau = np.zeros(model.nv), np.zeros(model.nv)
    return lambda i: (pin.aba(model, data, q, v, tau), pin.computeJointJacobians(model, data, q),
                      pin.updateFramePlacements(model, data))


def floor(arm: UrdfArm) -> Callable[[int], None]:
    """The Pinocchio calls a UrdfArm tick makes, alone: the part of its cost no Python or kernel work can remove."""
    model, data, q, fid = arm._plant_model, arm.model.createData(), arm.q_home, arm.tool_frame_id
    v, a = np.zeros(model.nv), np.zeros(model.nv)
    return lambda i: (pin.computeMinverse(model, data, q), pin.rnea(model, data, q, v, a),
                      pin.computeFrameJacobian(model, data, q, fid, pin.LOCAL_WORLD_ALIGNED))


def interleaved(candidates: dict[str, Callable[[int], None]], n: int) -> dict[str, np.ndarray]:
    """Median, p99 and max (us) of each candidate, one call of each per iteration of the same loop."""
    samples = {name: np.empty(n) for name in candidates}
    for i in range(200):  # warm-up
        for fn in candidates.values():
            fn(i)
    for i in range(n):
        for name, fn in candidates.items():
            t0 = time.perf_counter()
            fn(i)
            samples[name][i] = time.perf_counter() - t0
    return {name: np.percentile(s, [50, 99, 100]) * 1e6 for name, s in samples.items()}


def main(n: int) -> bool:
    stats: dict[str, np.ndarray] = {}
    for name in ("panda", "ur5"):  # one loop per robot: a 14-DOF Baxter tick in between would evict the caches
        arm = UrdfArm.from_name(name)
        stats |= interleaved({f"UrdfArm.step {name}": tracker(arm), f"bare step {name}": bare(arm.model, arm.q_home),
                              f"its Pinocchio calls alone {name}": floor(arm)}, n)
    baxter = Baxter()
    stats |= interleaved({"Baxter.step (right arm, 14 DOF)": tracker(baxter),
                          "bare step Baxter": bare(baxter.model.model, baxter.model.q_home)}, n)
    print(f"one step, dt = {DT} s, one BLAS thread, {n} interleaved calls each; in us; load average "
          f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    print(f"{'step':36s} {'median':>8s} {'p99':>8s} {'max':>9s} {'x bare':>7s}")
    passed = True
    for name, (median, p99, worst) in stats.items():
        if name.startswith("bare"):
            print(f"{name:36s} {median:8.1f} {p99:8.1f} {worst:9.1f}")
            continue
        key = name.split()[-1] if name.startswith(("UrdfArm", "its")) else "Baxter"
        ratio = median / stats[f"bare step {key}"][0]
        verdict = ""
        if name.startswith("UrdfArm"):
            ok = median <= MAX_MEDIAN_US and ratio <= MAX_RATIO
            passed &= ok
            verdict = "PASS" if ok else "FAIL"
        print(f"{name:36s} {median:8.1f} {p99:8.1f} {worst:9.1f} {ratio:7.1f} {verdict}")
    print(f"goal: UrdfArm.step median <= {MAX_MEDIAN_US:g} us and <= {MAX_RATIO:g}x the bare step: "
          f"{'PASS' if passed else 'FAIL'}")
    return passed


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=20000, help="timed calls per candidate")
    args = parser.parse_args()
    with threadpool_limits(limits=1):
        main(args.n)
