"""Train the task models shipped in ``models/`` from seeded synthetic demonstrations.

The same library calls as the model-training service (``services.model_training.jobs.fit_task_model`` and
``build_task_model``: local data, eq. 1; EM; the model file), on the demonstrations of ``teleassist.synthetic``:

- ``planar-ndt``: the planar NDT task (paper Section IV): planar space, frame ``surface``, GMR from
  ``position`` to ``angle``, K = 2;
- ``baxter-ndt``: the NDT task with full poses (Section V): pose space, frame ``surface``, GMR from ``position``
  to ``orientation``, K = 2.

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

from services.model_training.jobs import TrainingParams, build_task_model, fit_task_model
from teleassist.demonstrations import Demonstration
from teleassist.model_file import TaskModel, model_sha256, save_task_model
from teleassist.synthetic import planar_ndt_demonstrations, pose_ndt_demonstrations

logger = logging.getLogger("train_shipped_models")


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
                              n_components=2, random_state=0),
    ),
    ShippedModel(
        "baxter-ndt", pose_ndt_demonstrations, seed=0, n_demos=8,
        params=TrainingParams(frames=("surface",), input_parts=("position",), output_parts=("orientation",),
                              n_components=2, random_state=0),
    ),
)


def train(shipped: ShippedModel, version: int = 1, created_at: str | None = None) -> TaskModel:
    """Generate the demonstrations of ``shipped`` and fit its model; returns the ``TaskModel``."""
    demos = shipped.generator(np.random.default_rng(shipped.seed), shipped.n_demos)
    fit = fit_task_model(demos, shipped.params)
    source = {
        "generator": f"teleassist.synthetic.{shipped.generator.__name__}",
        "seed": shipped.seed,
        "n_demos": shipped.n_demos,
    }
    return build_task_model(
        fit, shipped.params, shipped.model_id, version, [{"id": None, "name": d.name} for d in demos],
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
