"""Cost of one whole assisted tick in one process: the shipped model's assistance tick, then the robot's step.

Claim: for the planar NDT task, Baxter's NDT task and Baxter's two-frame plug task (the virtual fixture), the
assistance tick (:func:`teleassist.assist.assist_tick` at the robot's state) plus the robot's step fits the 1 kHz
period with room for the messaging: median <= 250 us and p99 <= 1000 us. Each loop is timed in the same loop as the
bare Pinocchio step of its robot (``pin.aba`` + ``computeJointJacobians`` + ``updateFramePlacements``), one call of
each per iteration. BLAS is limited to one thread, as in the service. The steps alone: bench_arm_step.py.

Run: ``python bench/bench_sim_step.py [--n 5000]``
"""

from __future__ import annotations

import argparse
import os
from collections.abc import Callable
from pathlib import Path

import numpy as np
from bench_arm_step import bare, interleaved
from threadpoolctl import threadpool_limits

from teleassist.assist import AssistData, AssistModel, assist_tick
from teleassist.model_file import load_task_model
from teleassist.robots import make_robot

MODELS = Path(__file__).resolve().parent.parent / "models"
DT = 1e-3  # in s
MAX_MEDIAN_US = 250.0
MAX_P99_US = 1000.0
LOOPS = (("planar NDT", "planar-ndt", "planar"), ("Baxter NDT", "baxter-ndt", "baxter"),
         ("Baxter plug (fixture, 2 frames)", "plug", "baxter-plug"))


def assisted_loop(model_id: str, robot_name: str) -> Callable[[int], None]:
    """One tick of the shipped model ``model_id`` assisting an operator who holds the tool where it is."""
    robot = make_robot(robot_name)
    task = load_task_model(MODELS / model_id / "v1.json")
    assist = AssistModel.build(task)
    data = AssistData.for_model(assist)
    poses = robot.frame_poses()
    frames = np.stack([poses[f] for f in task.frame_names])
    command = robot.tool_pose()
    cov = np.eye(len(command) - (1 if len(command) == 7 else 0)) * 1e-2

    def loop(i: int) -> None:
        assist_tick(assist, data, frames, robot.tool_pose(), command, cov)
        robot.step(DT, data.reference, data.stiffness, data.damping, "track")

    return loop


def main(n: int) -> bool:
    print(f"one assisted tick, dt = {DT} s, one BLAS thread, {n} interleaved calls each; in us; load average "
          f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    print(f"{'loop':34s} {'median':>8s} {'p99':>8s} {'max':>9s} {'x bare':>7s}")
    passed = True
    for name, model_id, robot_name in LOOPS:
        loop = assisted_loop(model_id, robot_name)
        robot = make_robot(robot_name)
        candidates = {name: loop}
        if hasattr(robot, "model") and hasattr(robot, "q_home"):  # a Pinocchio arm: its bare step as reference
            pin_model = robot.model.model if hasattr(robot.model, "model") else robot.model
            candidates["bare step"] = bare(pin_model, robot.q_home)
        stats = interleaved(candidates, n)
        median, p99, worst = stats[name]
        ok = median <= MAX_MEDIAN_US and p99 <= MAX_P99_US
        passed &= ok
        ratio = f"{median / stats['bare step'][0]:7.1f}" if "bare step" in stats else f"{'-':>7s}"
        print(f"{name:34s} {median:8.1f} {p99:8.1f} {worst:9.1f} {ratio} {'PASS' if ok else 'FAIL'}")
        if "bare step" in stats:
            print(f"{'  bare step ' + robot_name:34s} {stats['bare step'][0]:8.1f} {stats['bare step'][1]:8.1f} "
                  f"{stats['bare step'][2]:9.1f}")
    print(f"goal: every assisted tick median <= {MAX_MEDIAN_US:g} us and p99 <= {MAX_P99_US:g} us: "
          f"{'PASS' if passed else 'FAIL'}")
    return passed


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=5000, help="timed calls per loop")
    args = parser.parse_args()
    with threadpool_limits(limits=1):
        raise SystemExit(0 if main(args.n) else 1)
