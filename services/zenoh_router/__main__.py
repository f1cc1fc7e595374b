"""``python -m services.zenoh_router``: a Zenoh router in a plain Python process.

No ``zenohd`` binary is installable on every machine; the router built into eclipse-zenoh routes pub/sub,
queries and liveliness for peers and clients (no plugins). Deployments use the ``eclipse/zenoh`` image instead
(docker-compose.yml); local runs and tests use this. ``--config FILE`` takes the same JSON5 file as ``zenohd -c``
(``teleassist certs`` writes one: user/password logins, TLS, the access-control list; see docs/security.md).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import sys
import threading

import zenoh

from teleassist.transport import ZenohOptions, zenoh_config

logger = logging.getLogger("teleassist.zenoh_router")

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"


CLOSE_TIMEOUT_S = 3.0  # longest wait for the session to close on stop, in s


def main(listen: tuple[str, ...], stop: threading.Event | None = None, config_file: str | None = None) -> int:
    """Run a router listening on ``listen`` (else the file's endpoints) until ``stop`` is set (or SIGINT/SIGTERM).

    Returns 2, with the reason logged, if the configuration file cannot be used.
    """
    stop = stop or threading.Event()
    if threading.current_thread() is threading.main_thread():
        for s in (signal.SIGINT, signal.SIGTERM):
            signal.signal(s, lambda *_: stop.set())
    if config_file is None and not listen:
        listen = (DEFAULT_LISTEN,)
    options = ZenohOptions(mode="router", listen=listen, multicast_scouting=False, config_file=config_file)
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
    try:
        session = zenoh.open(config)
    except zenoh.ZError as exc:
        logger.error("cannot start the router on %s: %s", ", ".join(endpoints), exc)
        return 2
    logger.info("zenoh router %s listening on %s (access control %s, %d rules; login %s)", session.info.zid(),
                ", ".join(endpoints), "on" if acl.get("enabled") else "OFF", len(acl.get("rules") or []), logins)
    # A timed wait: SIGTERM often lands on one of zenoh's threads, and a plain wait() in the main thread would
    # then never see the handler run (it runs only when the main thread wakes).
    while not stop.wait(0.2):
        pass
    # Closing can hang while every client drops at once (the launcher and its services killed together): bounded.
    closer = threading.Thread(target=session.close, name="router-close", daemon=True)
    closer.start()
    closer.join(CLOSE_TIMEOUT_S)
    if closer.is_alive():
        logger.warning("the router's session did not close within %.0f s: exiting without it", CLOSE_TIMEOUT_S)
        logging.shutdown()
        os._exit(0)
    logger.info("zenoh router stopped")
    return 0


def run(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="teleassist serve zenoh-router", description=__doc__)
    parser.add_argument("--listen", action="append", metavar="ENDPOINT",
                        help=f"endpoint to listen on (repeatable; default the file's, else {DEFAULT_LISTEN})")
    parser.add_argument("--config", metavar="FILE", default=None,
                        help="JSON5 router configuration (as `teleassist certs` writes: logins, TLS, ACL)")
    parser.add_argument("--log-level", default=os.environ.get("TELEASSIST_LOG_LEVEL", "INFO"))
    args = parser.parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(name)s %(levelname)s %(message)s")
    return main(tuple(args.listen or ()), config_file=args.config)


if __name__ == "__main__":
    sys.exit(run())
