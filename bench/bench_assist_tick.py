"""Per-tick assistance cost (frames' product + GMR + fusion + LQR gains), frames static and moving every tick.

Run: python bench/bench_assist_tick.py                 (every row, 1000 ticks each)
     python bench/bench_assist_tick.py --n 300 --rows pose plug       (the rows whose name starts so)

Each row times ``assist_tick`` and, interleaved in the same loop, ``gmr.GMM.predict`` (the ``gmr`` package) for one
sample on the same world mixture (positions and rotation vectors), with one BLAS thread. Moving frames turn and
slide by 1 mm / 1 mrad per tick. Random tasks see the same world components from every frame, up to 0.2 rad, as a
learned TP-GMM does; ``plug`` is the shipped plug model (``models/plug``). Goals: ``docs/design/tick.md``.
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import time
import types
from pathlib import Path

import numpy as np
from gmr import GMM
from threadpoolctl import threadpool_limits

from teleassist import quaternion as quat
from teleassist.assist import AssistData, AssistModel, assist_tick
from teleassist.model_file import load_task_model
from teleassist.spaces import PLANAR, POSE, StateSpace

PLUG = Path(__file__).resolve().parents[1] / "models" / "plug" / "v1.json"
GOALS = {  # (row, frames): (most median tick in us, least speed-up over gmr's predict)
    ("pose K=5 P=2", "moving"): (50.0, 10.0),
    ("pose K=20 P=3", "moving"): (200.0, None),
    ("plug K=3 P=2", "static"): (50.0, None),
}


def random_pose(space: StateSpace, rng: np.random.Generator, n: int) -> np.ndarray:
    if space is POSE:
        return np.concatenate([rng.normal(size=(n, 3)) * 0.3, quat.from_rotvec(rng.normal(size=(n, 3)))], axis=-1)
    return np.concatenate([rng.normal(size=(n, 2)) * 0.3, rng.uniform(-np.pi, np.pi, size=(n, 1))], axis=-1)


def random_task(space: StateSpace, n_components: int, n_frames: int, rng: np.random.Generator):
    """A task whose frames see the same world components, and the frames' poses."""
    d = space.n_tangent
    world, frames = random_pose(space, rng, n_components), random_pose(space, rng, n_frames)
    means = np.empty((n_frames, n_components, space.n_ambient))
    for j in range(n_frames):
        A, b = space.frame_from_pose(frames[j])
        means[j] = space.exp(space.to_local(world, A, b), rng.normal(size=(n_components, d)) * 0.2)
    A = rng.normal(size=(n_frames, n_components, d, d)) * 0.2
    task = types.SimpleNamespace(
        model_id="bench", version=1, space=space, frame_names=tuple(f"f{j}" for j in range(n_frames)),
        input_parts=("position",), output_parts=(space.parts[1].name,),
        weights=np.full(n_components, 1.0 / n_components), means=means,
        covariances=A @ np.swapaxes(A, -1, -2) + 0.01 * np.eye(d),
    )
    return task, frames


def plug_task():
    """The shipped plug model, its base frame at the origin and the socket where its last component lands."""
    task = load_task_model(PLUG)
    base = np.array([0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0])
    A, b = POSE.frame_from_pose(task.means[1, -1])  # socket -> last component: socket = world * local^-1
    socket = POSE.from_local(POSE.to_local(base, A, b), *POSE.frame_from_pose(task.means[0, -1]))
    return task, np.stack([base, socket])


def trajectory(space: StateSpace, frames: np.ndarray, n: int, rng: np.random.Generator) -> list[np.ndarray]:
    velocity = rng.normal(size=(len(frames), space.n_tangent))
    velocity *= 1e-3 / np.linalg.norm(velocity, axis=1, keepdims=True)
    out = [frames]
    for _ in range(n):
        out.append(space.exp(out[-1], velocity))
    return out


def reference_gmm(model: AssistModel, frames: np.ndarray) -> GMM:
    """``gmr.GMM`` on the world mixture, in positions and rotation vectors (angles in the plane)."""
    task = model.task
    means, covs = model.world_mixture(model, AssistData.for_model(model), frames)
    if task.space is POSE:
        means = np.concatenate([means[:, :3], quat.to_rotvec(means[:, 3:])], axis=1)
    return GMM(len(task.weights), priors=task.weights, means=means, covariances=covs)


def run(name: str, task, frames: np.ndarray, mode: str, rng: np.random.Generator, n_ticks: int) -> bool:
    space = task.space
    model = AssistModel.build(task)
    data = AssistData.for_model(model)
    n_in = 3 if space is POSE else 2
    state = model.world_mixture(model, AssistData.for_model(model), frames)[0][-1].copy()
    state[:n_in] += 0.01  # 1 cm from the last component
    command = state.copy()
    cov = np.eye(space.n_tangent) * 1e-2
    poses = trajectory(space, frames, n_ticks + 50, rng) if mode == "moving" else [frames] * (n_ticks + 51)
    gmm, inputs, x = reference_gmm(model, frames), np.arange(n_in), state[None, :n_in]
    ticks, refs = np.empty(n_ticks + 50), np.empty(n_ticks + 50)
    for i, f in enumerate(poses[1:]):
        t0 = time.perf_counter()
        assist_tick(model, data, f, state, command, cov)
        t1 = time.perf_counter()
        gmm.predict(inputs, x)
        t2 = time.perf_counter()
        ticks[i], refs[i] = t1 - t0, t2 - t1
    ticks, refs = ticks[50:] * 1e6, refs[50:] * 1e6
    med, ref = np.median(ticks), np.median(refs)
    goal = GOALS.get((name, mode))
    ok = True
    if goal is None:
        verdict = "-"
    else:
        ok = med <= goal[0] and (goal[1] is None or ref / med >= goal[1])
        verdict = (f"goal <= {goal[0]:.0f} us" + (f", >= {goal[1]:.0f}x" if goal[1] else "")
                   + (": PASS" if ok else ": FAIL"))
    print(f"{name:14s} {mode:6s} | tick median {med:7.1f} p99 {np.percentile(ticks, 99):7.1f} "
          f"max {ticks.max():8.1f} us | gmr.predict median {ref:7.1f} us | {ref / med:6.1f}x | "
          f"cold products {data.n_cold_products:3d} | {verdict}")
    return ok


def main(n_ticks: int, prefixes: list[str] | None) -> int:
    rows = [(f"planar K={k} P=1", *random_task(PLANAR, k, 1, np.random.default_rng(k))) for k in range(2, 6)]
    rows += [("pose K=5 P=2", *random_task(POSE, 5, 2, np.random.default_rng(5))),
             ("pose K=20 P=3", *random_task(POSE, 20, 3, np.random.default_rng(20))),
             ("plug K=3 P=2", *plug_task())]
    rows = [row for row in rows if not prefixes or any(row[0].startswith(p) for p in prefixes)]
    print(f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs, {n_ticks} ticks per row")
    ok = True
    with threadpool_limits(1):
        for name, task, frames in rows:
            for mode in ("static", "moving"):
                ok &= run(name, task, frames, mode, np.random.default_rng(0), n_ticks)
    print(f"bench_assist_tick: {'PASS' if ok else 'FAIL'}; load average {os.getloadavg()[0]:.1f} at the end")
    return 0


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=1000, help="timed ticks per row (after 50 warm-up ticks)")
    parser.add_argument("--rows", nargs="*", help="only the rows whose name starts with one of these (planar, pose "
                        "K=5, plug, ...)")
    args = parser.parse_args()
    raise SystemExit(main(args.n, args.rows))
