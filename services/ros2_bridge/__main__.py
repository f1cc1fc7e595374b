"""``python -m teleassist_services.ros2_bridge``: bridge teleassist's commands and references to ROS 2 over rmw_zenoh.

Every option falls back to ``TELEASSIST_<OPTION>`` (the domain to ``ROS_DOMAIN_ID``), the Zenoh flags to those of
:class:`teleassist.service_kit.ZenohSettings`; all are declared once, in :class:`Config`.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

from teleassist.service_kit import run_cli
from teleassist_services.ros2_bridge.service import Config, main

__all__ = ["run"]

PARSER = {"prog": "teleassist serve ros2-bridge", "description": __doc__.splitlines()[0].split(": ", 1)[1]}


def run(argv: Sequence[str] | None = None) -> int:
    """Parse ``argv`` (default ``sys.argv[1:]``), configure logging and run :func:`main`."""
    return run_cli(Config, main, argv, **PARSER)


if __name__ == "__main__":
    sys.exit(run())
