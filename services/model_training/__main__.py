"""Command line of the model-training service: ``python -m services.model_training`` or
``teleassist serve model-training``.

Every flag falls back to ``TELEASSIST_<FLAG>``, then to its default (:mod:`.config`); the API token is never a flag.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys

from pydantic import ValidationError

from teleassist.keys import DEFAULT_NAMESPACE
from teleassist.paths import DATA_DIR_ENV, default_demonstrations_dir, default_models_dir
from teleassist.transport import add_zenoh_arguments, zenoh_options_from_args

from .config import DEFAULT_MAX_BODY_SIZE, LOG_LEVELS, Config, Settings
from .service import main

__all__ = ["build_parser", "config_from_args", "run"]

logger = logging.getLogger("services.model_training")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="model-training",
        description="REST service that stores demonstrations, trains TP-GMM task models and announces the active "
        "model of each robot namespace on Zenoh.",
    )
    # default=None everywhere: an unset flag falls back to the environment, then to Settings' default.
    parser.add_argument("--namespace", default=None,
                        help=f"robot namespace of the health keys and of --default-active-model "
                             f"(env TELEASSIST_NAMESPACE; {DEFAULT_NAMESPACE})")
    parser.add_argument("--host", default=None, help="HTTP bind address (env TELEASSIST_HOST; 127.0.0.1)")
    parser.add_argument("--port", type=int, default=None, help="HTTP port (env TELEASSIST_PORT; 8000)")
    parser.add_argument("--models-dir", default=None,
                        help=f"task models and active.json; the shipped models are installed into a new one (env "
                             f"TELEASSIST_MODELS_DIR; {default_models_dir()})")
    parser.add_argument("--data-dir", default=None,
                        help=f"uploaded demonstrations and training-job records ({default_demonstrations_dir()}; "
                             f"env {DATA_DIR_ENV} moves both defaults)")
    parser.add_argument("--default-active-model", default=None, metavar="MODEL_ID",
                        help="make this model (latest version) active in --namespace at start-up if none is recorded "
                             "(env TELEASSIST_DEFAULT_ACTIVE_MODEL)")
    parser.add_argument("--api-token-file", default=None, metavar="FILE",
                        help="file holding the API token (env TELEASSIST_API_TOKEN_FILE; or set TELEASSIST_API_TOKEN)")
    parser.add_argument("--max-body-size", type=int, default=None, metavar="BYTES",
                        help=f"largest request body, larger ones get 413 (env TELEASSIST_MAX_BODY_SIZE; "
                             f"{DEFAULT_MAX_BODY_SIZE})")
    parser.add_argument("--header-timeout-s", type=float, default=None, metavar="S",
                        help="a request's headers must arrive within this time, else the connection is closed "
                             "(env TELEASSIST_HEADER_TIMEOUT_S; 10)")
    parser.add_argument("--keep-alive-timeout-s", type=float, default=None, metavar="S",
                        help="idle kept-alive connections are closed after this time "
                             "(env TELEASSIST_KEEP_ALIVE_TIMEOUT_S; 5)")
    parser.add_argument("--max-queued-jobs", type=int, default=None,
                        help="training jobs waiting at most (env TELEASSIST_MAX_QUEUED_JOBS; 16)")
    parser.add_argument("--log-level", default=None, type=str.upper, choices=LOG_LEVELS,
                        help="env TELEASSIST_LOG_LEVEL; INFO")
    parser.add_argument("--duration-s", type=float, default=None,
                        help="run this long (s), then exit 0 (env TELEASSIST_DURATION_S; until SIGINT/SIGTERM)")
    add_zenoh_arguments(parser)
    return parser


_SETTINGS_FLAGS = (
    "namespace", "host", "port", "models_dir", "data_dir", "default_active_model", "api_token_file",
    "max_body_size", "header_timeout_s", "keep_alive_timeout_s", "max_queued_jobs", "log_level", "duration_s",
)


def config_from_args(args: argparse.Namespace) -> Config:
    """Validate the parsed flags, with the environment (``os.environ``) as fallback, into a :class:`Config`.

    Raises
    ------
    pydantic.ValidationError
        If a setting is invalid (e.g. no API token); the message never shows the token.
    ValueError
        If the Zenoh options are invalid.
    """
    given = {name: getattr(args, name) for name in _SETTINGS_FLAGS if getattr(args, name, None) is not None}
    settings = Settings(**given)
    return Config(settings=settings, zenoh=zenoh_options_from_args(args))


def _describe(exc: ValidationError) -> str:
    lines = []
    for error in exc.errors(include_input=False, include_url=False):
        text = error["msg"].removeprefix("Value error, ")
        where = ".".join(str(part) for part in error["loc"])
        lines.append(f"{where}: {text}" if where else text)  # model-level messages name their field
    return "; ".join(lines)


def run(argv: list[str] | None = None) -> int:
    """Parse ``argv`` (default ``sys.argv[1:]``), validate the settings and run :func:`main`."""
    args = build_parser().parse_args(argv)
    level = args.log_level or os.environ.get("TELEASSIST_LOG_LEVEL", "INFO").upper()
    logging.basicConfig(
        level=getattr(logging, level, logging.INFO),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    try:
        config = config_from_args(args)
    except ValidationError as exc:
        logger.error("invalid settings, not starting: %s", _describe(exc))
        return 2
    except ValueError as exc:
        logger.error("invalid Zenoh options, not starting: %s", exc)
        return 2
    return main(config)


if __name__ == "__main__":
    sys.exit(run())
