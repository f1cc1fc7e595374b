"""Cost of one simulation tick (controller + dynamics) for Baxter and the planar probe, against the 1 ms budget.

Run: python bench/bench_sim_step.py

Prints medians in microseconds, the fraction of the 1 kHz real-time budget each tick uses, and the ratio to
Pinocchio's raw ``aba()`` on the same reduced model measured in the same run (the machine is shared and noisy:
compare ratios, not absolute numbers). BLAS is limited to one thread, as in the service.

The last rows are whole assisted loops as one process would run them, the shipped models' assistance tick
(:func:`teleassist.assist.assist_tick` at the measured state) followed by the robot's step, with the loop rate
they allow: the planar NDT task, Baxter's NDT task and Baxter's two-frame plug task (the virtual fixture).
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pinocchio as pin
from threadpoolctl import threadpool_limits

from teleassist.assist import AssistData, AssistModel, assist_tick
from teleassist.model_file import load_task_model
from teleassist.robots.baxter import Baxter, build_baxter_model
from teleassist.robots.planar_probe import PlanarProbe

MODELS = Path(__file__).resolve().parent.parent / "models"

BUDGET_US = 1000.0  # one tick at 1 kHz
DT = 1e-3  # in s


def median_us(fn: Callable[[], object], n: int) -> float:
    for _ in range(min(200, n)):
        fn()
    times = np.empty(n)
    for i in range(n):
        t0 = time.perf_counter()
        fn()
        times[i] = time.perf_counter() - t0
    return float(np.median(times) * 1e6)


def main(n: int) -> None:
    model = build_baxter_model()
    reduced, full = model.model, model.full_model
    data_reduced, data_full = reduced.createData(), full.createData()
    q, v, tau = model.q_home.copy(), np.zeros(14), np.zeros(14)
    q_full = pin.neutral(full)
    q_full[model.full_index] = q
    v_full, tau_full = np.zeros(19), np.zeros(19)

    rows: list[tuple[str, float]] = []
    aba_us = median_us(lambda: pin.aba(reduced, data_reduced, q, v, tau), n)
    rows.append(("pin.aba, reduced 14-DOF model (reference)", aba_us))
    full_aba_us = median_us(lambda: pin.aba(full, data_full, q_full, v_full, tau_full), n)
    rows.append(("pin.aba, full 19-DOF URDF model", full_aba_us))

    K, D = 100.0 * np.eye(6), 20.0 * np.eye(6)
    baxter = Baxter(model)
    target = baxter.tool_pose()
    target[:3] += [0.03, 0.02, 0.04]

    def track() -> None:
        baxter.step(DT, target, K, D, "track")

    rows.append(("Baxter.step track (reference 5 cm away)", median_us(track, n)))
    baxter.reset()
    rows.append(("Baxter.step hold", median_us(lambda: baxter.step(DT, None, mode="hold"), n)))
    baxter.reset()
    rows.append(("Baxter.step free", median_us(lambda: baxter.step(DT, None, mode="free"), n)))

    far = target.copy()
    far[:3] = [1.8, -1.6, 0.9]  # out of reach: pinned joints, saturated torques
    baxter.reset()
    for _ in range(3000):
        baxter.step(DT, far, K, D, "track")
    pinned_us = median_us(lambda: baxter.step(DT, far, K, D), n)
    rows.append(("Baxter.step track, out of reach (joint limits active)", pinned_us))

    probe = PlanarProbe()
    reference = np.array([0.2, 0.1, 1.0])
    K3, D3 = 25.0 * np.eye(3), 10.0 * np.eye(3)
    rows.append(("PlanarProbe.step track", median_us(lambda: probe.step(DT, reference, K3, D3, "track"), n)))

    loops = [("planar NDT: assist_tick + PlanarProbe.step", "planar-ndt", probe),
             ("Baxter NDT: assist_tick + Baxter.step", "baxter-ndt", Baxter(model)),
             ("Baxter plug (fixture, 2 frames): assist_tick + Baxter.step", "plug", Baxter(model, task="plug"))]
    for name, model_id, robot in loops:
        task = load_task_model(MODELS / model_id / "v1.json")
        assist = AssistModel.build(task)
        data = AssistData.for_model(assist)
        poses = robot.frame_poses()
        frames = np.stack([poses[f] for f in task.frame_names])
        command = robot.tool_pose()
        cov = np.eye(len(command) - (1 if len(command) == 7 else 0)) * 1e-2

        def loop(robot=robot, assist=assist, data=data, frames=frames, command=command, cov=cov) -> None:
            assist_tick(assist, data, frames, robot.tool_pose(), command, cov)
            robot.step(DT, data.reference, data.stiffness, data.damping, "track")

        rows.append((name, median_us(loop, n)))

    print(f"{'tick':58s} {'us':>8s} {'budget':>8s} {'x aba':>8s} {'rate':>9s}")
    for name, us in rows:
        print(f"{name:58s} {us:8.1f} {us / BUDGET_US:8.3f} {us / aba_us:8.1f} {1e6 / us:7.0f}Hz")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=5000, help="timed calls per row")
    args = parser.parse_args()
    with threadpool_limits(limits=1):
        main(args.n)
