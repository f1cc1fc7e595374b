"""Per-tick assistance cost (frames product + GMR + fusion + LQR gains) against the gmr package's predict.

Run: python bench/bench_assist_tick.py

Prints medians in microseconds and the ratio to ``gmr.GMM.predict`` for one sample on the same mixture,
measured in the same run (the machine is shared and noisy: compare ratios, not absolute numbers), and the tick's
``fuse`` step that :meth:`AssistModel.build` chose. The last line is the plug task's virtual fixture (K = 3, frames
base and socket, position -> the whole pose: the operator fused with the whole mixture, compiled).
"""

from __future__ import annotations

import time
import types

import numpy as np
from gmr import GMM
from threadpoolctl import threadpool_limits

from teleassist import quaternion as quat
from teleassist.assist import AssistData, AssistModel, assist_tick
from teleassist.spaces import PLANAR, POSE, StateSpace


def median_us(fn, n: int = 3000) -> float:
    for _ in range(50):
        fn()
    times = np.empty(n)
    for i in range(n):
        t0 = time.perf_counter()
        fn()
        times[i] = time.perf_counter() - t0
    return float(np.median(times) * 1e6)


def random_task(space: StateSpace, n_components: int, n_frames: int, rng: np.random.Generator,
                output_parts: tuple[str, ...] | None = None):
    d = space.n_tangent
    means = np.zeros((n_frames, n_components, space.n_ambient))
    means[..., :3 if space is POSE else 2] = rng.normal(size=(n_frames, n_components, 3 if space is POSE else 2))
    if space is POSE:
        means[..., 3:] = quat.canonical(quat.from_rotvec(rng.normal(size=(n_frames, n_components, 3)) * 0.5))
    else:
        means[..., 2] = rng.uniform(-np.pi, np.pi, size=(n_frames, n_components))
    A = rng.normal(size=(n_frames, n_components, d, d)) * 0.2
    covs = A @ np.swapaxes(A, -1, -2) + 0.01 * np.eye(d)
    out = ("orientation",) if space is POSE else ("angle",)
    return types.SimpleNamespace(
        model_id="bench", version=1, space=space, frame_names=tuple(f"f{j}" for j in range(n_frames)),
        input_parts=("position",), output_parts=output_parts or out, weights=np.full(n_components, 1.0 / n_components),
        means=means, covariances=covs,
    )


def frame_poses(space: StateSpace, n_frames: int, rng: np.random.Generator) -> np.ndarray:
    if space is POSE:
        return np.concatenate([rng.normal(size=(n_frames, 3)), quat.from_rotvec(rng.normal(size=(n_frames, 3)))], 1)
    return np.concatenate([rng.normal(size=(n_frames, 2)), rng.uniform(-1, 1, size=(n_frames, 1))], 1)


def bench(space: StateSpace, n_components: int, n_frames: int, output_parts: tuple[str, ...] | None = None) -> None:
    rng = np.random.default_rng(0)
    task = random_task(space, n_components, n_frames, rng, output_parts)
    model = AssistModel.build(task)
    data = AssistData.for_model(model)
    frames = frame_poses(space, n_frames, rng)
    state = frame_poses(space, 1, rng)[0]
    command = frame_poses(space, 1, rng)[0]
    cov = np.eye(space.n_tangent) * 1e-2
    static = median_us(lambda: assist_tick(model, data, frames, state, command, cov))
    moving_frames = [frames + 1e-3 * i for i in range(2)]
    k = [0]

    def moving() -> None:
        k[0] ^= 1
        assist_tick(model, data, moving_frames[k[0]], state, command, cov)

    moved = median_us(moving, n=500)
    d = space.n_tangent
    joint_mean = np.zeros((n_components, d))
    joint_cov = np.stack([np.eye(d)] * n_components) + 0.1
    g = GMM(n_components, priors=task.weights, means=joint_mean, covariances=joint_cov)
    n_in = 3 if space is POSE else 2
    x = np.zeros((1, n_in))
    ref = median_us(lambda: g.predict(np.arange(n_in), x), n=500)
    kind = "fixture" if output_parts else space.name
    path = getattr(model.fuse, "func", model.fuse).__name__
    print(
        f"{kind:7s} K={n_components} P={n_frames}: tick {static:8.1f} us (frames static), "
        f"{moved:8.1f} us (frames moving) | gmr.GMM.predict {ref:8.1f} us | "
        f"speed-up {ref / static:5.1f}x static, {ref / moved:5.1f}x moving | {path}"
    )


if __name__ == "__main__":
    with threadpool_limits(1):
        bench(PLANAR, 2, 1)
        bench(POSE, 2, 1)
        bench(POSE, 5, 2)
        bench(POSE, 3, 2, ("position", "orientation"))
