"""Command line of the assistance-fusion service: ``python -m services.assistance_fusion [options]``.

Every option falls back to an environment variable ``TELEASSIST_<OPTION>`` (``--rate-hz`` ->
``TELEASSIST_RATE_HZ``); the Zenoh flags to those of :func:`teleassist.transport.add_zenoh_arguments`. The bearer token
of the requests to model-training is read from ``TELEASSIST_API_READ_TOKEN``, else ``TELEASSIST_API_TOKEN``, never
from the command line (it would show in the process list).
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import sys
from collections.abc import Mapping

from services.assistance_fusion.service import SERVICE, Config, main
from teleassist.keys import DEFAULT_NAMESPACE
from teleassist.transport import add_zenoh_arguments, zenoh_options_from_args

__all__ = ["build_parser", "config_from_args", "main", "run"]

LOG_LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR")

# (flag, Config attribute, help); the default and the environment variable follow from the attribute.
_NUMBERS = (
    ("--rate-hz", "rate_hz", "tick rate, in Hz"),
    ("--state-timeout-s", "state_timeout_s", "arm state age beyond which no reference is sent, in s"),
    ("--command-timeout-s", "command_timeout_s", "operator command age beyond which the arm holds, in s"),
    ("--frames-timeout-s", "frames_timeout_s", "task frames age beyond which the model is not used, in s"),
    ("--state-jump-m", "state_jump_m", "largest step between consecutive arm states (m, rad): beyond, hold"),
    ("--hold-variance", "hold_variance", "variance of the hold covariance, in m^2 / rad^2"),
    ("--control-dt-s", "control_dt_s", "period of the arm's controller that applies the gains, in s"),
    ("--control-cost", "control_cost", "r of the LQR's R = r I"),
    ("--min-variance", "min_variance", "floor of the reference covariance's eigenvalues, in m^2 / rad^2"),
    ("--model-query-period-s", "model_query_period_s", "period of the request to model-training till it answers, s"),
    ("--model-query-timeout-s", "model_query_timeout_s", "timeout of one request to model-training, in s"),
    ("--model-error-display-s", "model_error_display_s", "how long a rejected model shows as MODEL_ERROR, in s"),
    ("--status-rate-hz", "status_rate_hz", "rate of FusionStatus messages, in Hz"),
    ("--max-rate-factor", "max_rate_factor", "bound of the input-driven tick rate, as a multiple of --rate-hz"),
)
_TRUE, _FALSE = ("1", "true", "yes", "on"), ("0", "false", "no", "off")


def _env_name(flag: str) -> str:
    return "TELEASSIST_" + flag.lstrip("-").replace("-", "_").upper()


def _finite_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return value


def _env_bool(environ: Mapping[str, str], name: str, default: bool) -> bool:
    text = environ.get(name)
    if text is None:
        return default
    if text.strip().lower() in _TRUE:
        return True
    if text.strip().lower() in _FALSE:
        return False
    raise ValueError(f"{name} must be one of {', '.join(_TRUE + _FALSE)}, got {text!r}")


def build_parser(environ: Mapping[str, str] | None = None) -> argparse.ArgumentParser:
    """The argument parser, with defaults taken from ``environ`` (default ``os.environ``) where set."""
    env = os.environ if environ is None else environ
    defaults = Config()
    parser = argparse.ArgumentParser(
        prog="python -m services.assistance_fusion",
        description=f"{SERVICE}: fuses the operator's command with the active task model (TP-GMM + GMR) into a "
        "reference with LQR gains for the arm.",
    )
    parser.add_argument(
        "--namespace", default=env.get("TELEASSIST_NAMESPACE", DEFAULT_NAMESPACE),
        help=f"robot namespace of the keys (env TELEASSIST_NAMESPACE; {DEFAULT_NAMESPACE})",
    )
    for flag, attribute, text in _NUMBERS:
        env_name = _env_name(flag)
        default = getattr(defaults, attribute)
        parser.add_argument(
            flag, dest=attribute, type=_finite_float, default=env.get(env_name, str(default)),
            help=f"{text} (env {env_name}; {default})",
        )
    parser.add_argument(
        "--api-url", default=env.get("TELEASSIST_API_URL"),
        help="model-training's base URL, where announced task models are fetched from, e.g. http://127.0.0.1:8000 "
        "(env TELEASSIST_API_URL; without it every model is refused); the bearer token comes from "
        "TELEASSIST_API_READ_TOKEN, else TELEASSIST_API_TOKEN",
    )
    parser.add_argument(
        "--no-wake-on-input", dest="wake_on_input", action="store_false", default=None,
        help="tick only every 1 / --rate-hz s, not as soon as an operator command arrives "
        "(env TELEASSIST_WAKE_ON_INPUT=0)",
    )
    parser.add_argument(
        "--duration-s", type=_finite_float, default=env.get("TELEASSIST_DURATION_S"),
        help="run for this long, then exit 0 (env TELEASSIST_DURATION_S; default: until SIGINT/SIGTERM)",
    )
    parser.add_argument(
        "--log-level", type=str.upper, choices=LOG_LEVELS, default=env.get("TELEASSIST_LOG_LEVEL", "INFO"),
        help="logging level (env TELEASSIST_LOG_LEVEL; INFO)",
    )
    add_zenoh_arguments(parser)
    return parser


def config_from_args(args: argparse.Namespace, environ: Mapping[str, str] | None = None) -> Config:
    """The :class:`Config` of parsed arguments (raises ``ValueError`` for an invalid setting)."""
    env = os.environ if environ is None else environ
    wake_on_input = args.wake_on_input
    if wake_on_input is None:
        wake_on_input = _env_bool(env, "TELEASSIST_WAKE_ON_INPUT", Config.wake_on_input)
    token = env.get("TELEASSIST_API_READ_TOKEN") or env.get("TELEASSIST_API_TOKEN") or None
    return Config(
        namespace=args.namespace,
        api_url=args.api_url or None,
        api_token=token,
        zenoh=zenoh_options_from_args(args, environ),
        duration_s=args.duration_s,
        wake_on_input=wake_on_input,
        **{attribute: getattr(args, attribute) for _, attribute, _ in _NUMBERS},
    )


def run(argv: list[str] | None = None) -> int:
    """Parse ``argv`` (default ``sys.argv[1:]``), configure logging and run :func:`main`."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        config = config_from_args(args)
    except ValueError as exc:
        parser.error(str(exc))
    logging.basicConfig(level=args.log_level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    return main(config)


if __name__ == "__main__":
    sys.exit(run())
