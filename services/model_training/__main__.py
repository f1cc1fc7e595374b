"""Command line of the model-training service: ``python -m teleassist_services.model_training`` or
``teleassist serve model-training``.

Every flag falls back to ``TELEASSIST_<FLAG>``, then to its default, all declared once in :class:`.config.Settings`;
the API token is never a flag.
"""

from __future__ import annotations

import sys
from collections.abc import Mapping, Sequence

from teleassist.service_kit import parse_settings, run_cli

from .config import Settings
from .service import main

__all__ = ["parse_args", "run"]

PARSER = {"prog": "model-training", "description": "REST service that stores demonstrations, trains TP-GMM task "
          "models and announces the active model of each robot namespace on Zenoh."}


def parse_args(argv: Sequence[str] | None = None, environ: Mapping[str, str] | None = None) -> Settings:
    """Parse the command line over ``environ`` (default ``os.environ``); exit 2 with a usage message on errors."""
    return parse_settings(Settings, argv, environ=environ, **PARSER)


def run(argv: Sequence[str] | None = None) -> int:
    """Parse ``argv`` (default ``sys.argv[1:]``), configure logging and run :func:`main`."""
    return run_cli(Settings, main, argv, **PARSER)


if __name__ == "__main__":
    sys.exit(run())
