"""Command line of the assistance-fusion service: ``python -m teleassist_services.assistance_fusion [options]``.

Every option falls back to ``TELEASSIST_<OPTION>`` (``--rate-hz`` -> ``TELEASSIST_RATE_HZ``), all declared once in
:class:`Config`. The bearer token of the requests to model-training is read from ``TELEASSIST_API_READ_TOKEN``,
else ``TELEASSIST_API_TOKEN``, never from the command line (it would show in the process list).
"""

from __future__ import annotations

import sys
from collections.abc import Mapping, Sequence

from teleassist.service_kit import parse_settings, run_cli
from teleassist_services.assistance_fusion.service import SERVICE, Config, main

__all__ = ["main", "parse_args", "run"]

PARSER = {"prog": "python -m teleassist_services.assistance_fusion",
          "description": f"{SERVICE}: fuses the operator's command "
          "with the active task model (TP-GMM + GMR) into a reference with LQR gains for the arm."}


def parse_args(argv: Sequence[str] | None = None, environ: Mapping[str, str] | None = None) -> Config:
    """Parse the command line over ``environ`` (default ``os.environ``); exit 2 with a usage message on errors."""
    return parse_settings(Config, argv, environ=environ, **PARSER)


def run(argv: Sequence[str] | None = None) -> int:
    """Parse ``argv`` (default ``sys.argv[1:]``), configure logging and run :func:`main`."""
    return run_cli(Config, main, argv, **PARSER)


if __name__ == "__main__":
    sys.exit(run())
