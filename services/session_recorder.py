"""``teleassist record``: a session's teleassist streams to an MCAP file, JSON-encoded, that opens in Foxglove.

    teleassist record --out FILE.mcap [--namespace NS] [--duration-s S] [Zenoh flags, e.g. --credentials FILE]

Operator commands, references, arm states, task frames and fusion status, each decoded by teleassist.messages and
written on a channel named by its key with a JSON schema; docs/recording.md has the file's layout.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
import time
from pathlib import Path

import zenoh

from teleassist.keys import DEFAULT_NAMESPACE, DEFAULT_PREFIX, Keys
from teleassist.session_recording import SessionRecorder, streams
from teleassist.transport import Counters, ZenohOptions, add_zenoh_arguments, zenoh_config, zenoh_options_from_args

__all__ = ["record", "run"]

logger = logging.getLogger("teleassist.record")

EXIT_ZENOH = 1  # the Zenoh session could not be opened
_POLL_S = 0.1


def record(out: str | Path, keys: Keys, options: ZenohOptions, *, duration_s: float | None = None,
           stop: threading.Event | None = None, counters: Counters | None = None) -> dict[str, int]:
    """Open a Zenoh session and record every stream of :func:`streams` to ``out`` (:class:`SessionRecorder`) until
    ``stop`` is set or ``duration_s`` has passed; the counts."""
    stop = stop if stop is not None else threading.Event()
    end = None if duration_s is None else time.monotonic() + duration_s
    with zenoh.open(zenoh_config(options)) as session:
        recorder = SessionRecorder(session, out, streams(keys), counters).start()
        try:
            while not stop.is_set() and (end is None or time.monotonic() < end):
                stop.wait(_POLL_S if end is None else max(0.0, min(_POLL_S, end - time.monotonic())))
        finally:
            counts = recorder.stop()
    return counts


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="teleassist record", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True, help="the MCAP file to write")
    p.add_argument("--namespace", default=DEFAULT_NAMESPACE, help=f"robot namespace (default {DEFAULT_NAMESPACE})")
    p.add_argument("--prefix", default=DEFAULT_PREFIX, help=f"key prefix (default {DEFAULT_PREFIX})")
    p.add_argument("--duration-s", type=float, default=None, help="stop after this long (default: SIGINT/SIGTERM)")
    return add_zenoh_arguments(p)


def run(argv: list[str]) -> int:
    """Parse ``argv`` and record until ``--duration-s`` has passed or SIGINT/SIGTERM."""
    args = parser().parse_args(argv)
    try:
        keys, options = Keys(args.namespace, args.prefix), zenoh_options_from_args(args)
    except ValueError as exc:
        logger.error("%s", exc)
        return 2
    stop = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        record(args.out, keys, options, duration_s=args.duration_s, stop=stop)
    except (ValueError, zenoh.ZError) as exc:
        logger.error("cannot open the Zenoh session: %s", exc)
        return EXIT_ZENOH
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)
    return 0


if __name__ == "__main__":
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    sys.exit(run(sys.argv[1:]))
