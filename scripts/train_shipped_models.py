"""Train the task models shipped in ``models/`` from seeded synthetic demonstrations.

The same library call as the model-training service (``teleassist.fit`` through
``teleassist_services.model_training.jobs.fit_task_model``: local data, eq. 1; EM; the model file), on the
demonstrations
of ``teleassist.synthetic``:

- ``planar-ndt``: the planar NDT task (paper Section IV): planar space, frame ``surface``, GMR from
  ``position`` to ``angle``, K = 2;
- ``baxter-ndt``: the NDT task with full poses (Section V): pose space, frame ``surface``, GMR from ``position``
  to ``orientation``, K = 2;
- ``plug``: the two-frame plug task: pose space, frames ``base`` and ``socket``, a virtual fixture from
  ``position`` to ``position`` and ``orientation``, K = 3 (approach, insertion, hold), on 10 demonstrations
  with sockets and starts drawn where the Baxter mock-up carries and reaches them (:func:`baxter_plug_demonstrations`).

Each is written as ``<output-dir>/<model_id>/v1.json`` (atomically). Run from the repository root::

    .venv/bin/python scripts/train_shipped_models.py            # writes models/planar-ndt/v1.json, ...
    .venv/bin/python scripts/train_shipped_models.py --output-dir /tmp/models
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from teleassist.demonstrations import Demonstration
from teleassist.model_file import TaskModel, model_sha256, save_task_model
from teleassist.operator_scripts import PLUG_EXPERT
from teleassist.synthetic import planar_ndt_demonstrations, plug_demonstrations, pose_ndt_demonstrations
from teleassist_services.model_training.jobs import TrainingParams, fit_task_model

logger = logging.getLogger("train_shipped_models")
SCRIPT = "train_shipped_models.py"


def baxter_plug_demonstrations(rng: np.random.Generator, n_demos: int) -> list[Demonstration]:
    """:func:`~teleassist.synthetic.plug_demonstrations` in the Baxter mock-up's geometry: the socket (the tray the
    left arm carries, axis up) in the box and tilt range of ``Baxter.random_reachable_surface_pose`` (up to 20
    degrees here), the plug starting in the plug expert's box, as the ``plug-expert`` script plays it."""
    return plug_demonstrations(
        rng, n_demos, socket_box=((0.5, 0.65), (-0.15, 0.1), (-0.3, -0.1)), socket_orientation=(1.0, 0.0, 0.0, 0.0),
        socket_tilt_max_deg=20.0, **PLUG_EXPERT,
    )


@dataclass(frozen=True)
class ShippedModel:
    model_id: str
    generator: Callable[..., list[Demonstration]]
    seed: int
    n_demos: int
    params: TrainingParams


SHIPPED: tuple[ShippedModel, ...] = (
    ShippedModel(
        "planar-ndt", planar_ndt_demonstrations, seed=0, n_demos=8,
        params=TrainingParams(frames=("surface",), input_parts=("position",), output_parts=("angle",),
                              n_components=2, init_params=("kmeans++",), n_init=1, random_state=0,
                              background_weight=0.0),
    ),
    ShippedModel(
        "baxter-ndt", pose_ndt_demonstrations, seed=0, n_demos=8,
        params=TrainingParams(frames=("surface",), input_parts=("position",), output_parts=("orientation",),
                              n_components=2, init_params=("kmeans++",), n_init=1, random_state=0,
                              background_weight=0.0),
    ),
    ShippedModel(
        "plug", baxter_plug_demonstrations, seed=0, n_demos=10,
        params=TrainingParams(frames=("base", "socket"), input_parts=("position",),
                              output_parts=("position", "orientation"), n_components=3, init_params=("time",),
                              random_state=0, background_weight=0.0),
    ),
)


def train(shipped: ShippedModel, version: int = 1, created_at: str | None = None) -> TaskModel:
    """Generate the demonstrations of ``shipped`` and fit its model; returns the ``TaskModel``."""
    demos = shipped.generator(np.random.default_rng(shipped.seed), shipped.n_demos)
    module, name = shipped.generator.__module__, shipped.generator.__name__
    source = {
        "generator": f"{module}.{name}" if module.startswith("teleassist.") else f"scripts/{SCRIPT}:{name}",
        "seed": shipped.seed,
        "n_demos": shipped.n_demos,
    }
    return fit_task_model(
        demos, shipped.params, shipped.model_id, version, [{"id": None, "name": d.name} for d in demos],
        created_at=created_at, extra={"source": source},
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--output-dir", type=Path, default=Path("models"), help="models directory (models/)")
    parser.add_argument("--created-at", default=None, help="ISO 8601 time stamp to record (default: now)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    for shipped in SHIPPED:
        model = train(shipped, created_at=args.created_at)
        directory = args.output_dir / shipped.model_id
        directory.mkdir(parents=True, exist_ok=True)
        path = save_task_model(model, directory / "v1.json")
        t = model.training
        logger.info("%s: K=%d, BIC %.6g, log-likelihood %.6g per sample, %d EM iterations, converged %s, "
                    "sha256 %s -> %s", shipped.model_id, model.n_components, t["bic"], t["log_likelihood"],
                    t["n_iter"], t["converged"], model_sha256(model)[:12], path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
