"""``python -m services.zenoh_router``: a Zenoh router in a plain Python process.

No ``zenohd`` binary is installable on every machine; the router built into eclipse-zenoh routes pub/sub,
queries and liveliness for peers and clients (no plugins). Deployments use the ``eclipse/zenoh`` image instead
(docker-compose.yml); local runs and tests use this.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import threading

import zenoh

from teleassist.transport import ZenohOptions, zenoh_config

logger = logging.getLogger("teleassist.zenoh_router")


def main(listen: tuple[str, ...], stop: threading.Event | None = None) -> int:
    """Run a router listening on ``listen`` until ``stop`` is set (or SIGINT/SIGTERM)."""
    stop = stop or threading.Event()
    if threading.current_thread() is threading.main_thread():
        for s in (signal.SIGINT, signal.SIGTERM):
            signal.signal(s, lambda *_: stop.set())
    options = ZenohOptions(mode="router", listen=listen, multicast_scouting=False)
    with zenoh.open(zenoh_config(options)) as session:
        logger.info("zenoh router %s listening on %s", session.info.zid(), ", ".join(listen))
        stop.wait()
    return 0


def run(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="teleassist serve zenoh-router", description=__doc__)
    parser.add_argument("--listen", action="append", metavar="ENDPOINT",
                        help="endpoint to listen on (repeatable; default tcp/127.0.0.1:7447)")
    parser.add_argument("--log-level", default=os.environ.get("TELEASSIST_LOG_LEVEL", "INFO"))
    args = parser.parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(name)s %(levelname)s %(message)s")
    return main(tuple(args.listen or ["tcp/127.0.0.1:7447"]))


if __name__ == "__main__":
    sys.exit(run())
