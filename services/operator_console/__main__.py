"""``python -m teleassist_services.operator_console``: play a scripted operator (optionally recording and uploading
it), or
serve the operator's web page with ``--web``. Flags and their environment variables are declared in :class:`Config`.

Examples: ``python -m teleassist_services.operator_console --script expert --record demo-1 --upload-url http://127.0.0.1:8000``,
``python -m teleassist_services.operator_console --web --web-port 8080 --api-url http://127.0.0.1:8000``.
"""

from __future__ import annotations

import sys
from collections.abc import Mapping, Sequence

from teleassist.service_kit import configure_logging, parse_settings
from teleassist_services.operator_console.service import Config, main

PARSER = {"prog": "teleassist serve operator-console", "description": __doc__}


def parse(argv: Sequence[str] | None = None, environ: Mapping[str, str] | None = None) -> Config:
    """Parse the command line over ``environ`` (default ``os.environ``) and set up logging; exit 2 on errors."""
    config = parse_settings(Config, argv, environ=environ, **PARSER)
    configure_logging(config.log_level)
    return config


def run(argv: Sequence[str] | None = None) -> int:
    return main(parse(argv))


if __name__ == "__main__":
    sys.exit(run())
