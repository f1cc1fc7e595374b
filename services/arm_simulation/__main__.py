"""``python -m teleassist_services.arm_simulation``: simulate the arm at a fixed rate and publish its state and task
frames.

Every option falls back to ``TELEASSIST_<OPTION>`` (``TELEASSIST_RATE_HZ``, ``TELEASSIST_ROBOT``, ...), the Zenoh
flags to those of :class:`teleassist.service_kit.ZenohSettings`; all are declared once, in :class:`Config`.
"""

from __future__ import annotations

import sys
from collections.abc import Mapping, Sequence

from teleassist.service_kit import parse_settings, run_cli
from teleassist_services.arm_simulation.service import Config, main

__all__ = ["parse_args", "run"]

PARSER = {"prog": "teleassist serve arm-simulation", "description": __doc__.splitlines()[0].split(": ", 1)[1]}


def parse_args(argv: Sequence[str] | None = None, environ: Mapping[str, str] | None = None) -> Config:
    """Parse the command line over ``environ`` (default ``os.environ``); exit 2 with a usage message on errors."""
    return parse_settings(Config, argv, environ=environ, **PARSER)


def run(argv: Sequence[str] | None = None) -> int:
    """Parse ``argv`` (default ``sys.argv[1:]``), configure logging and run :func:`main`."""
    return run_cli(Config, main, argv, **PARSER)


if __name__ == "__main__":
    sys.exit(run())
