"""``python -m teleassist_services.zenoh_router``: a Zenoh router in a plain Python process (eclipse-zenoh's own
router).

No ``zenohd`` binary installs on every machine, so local runs and tests use this; deployments use the
``eclipse/zenoh`` image (docker-compose.yml). ``--config FILE`` takes the JSON5 file of ``zenohd -c``
(``teleassist certs`` writes one: user/password logins, TLS, the access-control list; see docs/security.md).
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import sys
import threading
from collections.abc import Sequence

import zenoh

from teleassist.keys import link_thinned_any
from teleassist.service_kit import ServiceRuntime, ServiceSettings, run_cli, setting
from teleassist.transport import ZenohOptions, zenoh_config

logger = logging.getLogger("teleassist.zenoh_router")

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"
CLOSE_TIMEOUT_S = 3.0  # longest wait for the session to close on stop, in s


class Settings(ServiceSettings):
    """The router's command line."""

    listen: tuple[str, ...] = setting((), "endpoint to listen on (repeatable)", env=False, metavar="ENDPOINT",
                                      default_text=f"the file's, else {DEFAULT_LISTEN}")
    config_file: str | None = setting(None, "JSON5 router configuration (as `teleassist certs` writes: logins, TLS, "
                                      "ACL)", flag="--config", env=False, metavar="FILE")
    link_interface: tuple[str, ...] = setting((), "network interface of the link to the operator's site: the arm "
                                              "state and the references leave through it at --link-state-hz "
                                              "(repeatable; docs/sites.md)", env=False, metavar="NAME")
    link_state_hz: float = setting(50.0, "rate of the arm state and of the references across --link-interface, in "
                                   "Hz", env=False, gt=0.0, allow_inf_nan=False)


def main(listen: tuple[str, ...], stop: threading.Event | None = None, config_file: str | None = None,
         link_interface: tuple[str, ...] = (), link_state_hz: float = 50.0) -> int:
    """Run a router listening on ``listen`` (else the file's endpoints) until ``stop`` is set (or SIGINT/SIGTERM);
    the 1 kHz streams leave through each of ``link_interface`` at ``link_state_hz`` at most.

    Returns 2, with the reason logged, if the configuration file cannot be used.
    """
    if config_file is None and not listen:
        listen = (DEFAULT_LISTEN,)
    limits = tuple((interface, key, link_state_hz) for interface in link_interface for key in link_thinned_any())
    options = ZenohOptions(mode="router", listen=listen, multicast_scouting=False, config_file=config_file,
                           egress_limits=limits)
    try:
        config = zenoh_config(options)
    except ValueError as exc:
        logger.error("%s", exc)
        return 2
    acl = json.loads(config.get_json("access_control") or "{}")
    auth = json.loads(config.get_json("transport/auth/usrpwd/dictionary_file") or "null")
    if not acl.get("enabled"):
        logger.warning("no access-control list: every session that reaches this router may put on every key")
    mtls = json.loads(config.get_json("transport/link/tls/enable_mtls") or "false") is True
    logins = "user/password" if auth is not None else "client certificate (mutual TLS)" if mtls else "NOT required"
    if auth is None and not mtls:
        logger.warning("no user/password dictionary and no mutual TLS: sessions are not authenticated")
    endpoints = json.loads(config.get_json("listen/endpoints") or "[]")
    endpoints = tuple(endpoints.get("router", []) if isinstance(endpoints, dict) else endpoints)
    # Closing can hang while every client drops at once (the launcher and its services killed together): bounded.
    runtime = ServiceRuntime(config, stop, close_timeout_s=CLOSE_TIMEOUT_S)
    with contextlib.ExitStack() as stack:
        try:
            stack.enter_context(runtime)
        except zenoh.ZError as exc:
            logger.error("cannot start the router on %s: %s", ", ".join(endpoints), exc)
            return 2
        logger.info("zenoh router %s listening on %s (access control %s, %d rules; login %s)",
                    runtime.session.info.zid(), ", ".join(endpoints), "on" if acl.get("enabled") else "OFF",
                    len(acl.get("rules") or []), logins)
        if link_interface:
            logger.info("toward interface %s: %s at %g Hz at most", ", ".join(link_interface),
                        ", ".join(link_thinned_any()), link_state_hz)
        runtime.wait()
    if runtime.close_timed_out:
        logger.warning("the router's session did not close within %.0f s: exiting without it", CLOSE_TIMEOUT_S)
        logging.shutdown()
        os._exit(0)
    logger.info("zenoh router stopped")
    return 0


def run(argv: Sequence[str] | None = None) -> int:
    return run_cli(Settings, lambda s: main(s.listen, config_file=s.config_file, link_interface=s.link_interface,
                                            link_state_hz=s.link_state_hz), argv,
                   prog="teleassist serve zenoh-router", description=__doc__)


if __name__ == "__main__":
    sys.exit(run())
