"""Record teleassist's Zenoh streams to MCAP, one JSON document per message, so a session opens in Foxglove.

:class:`SessionRecorder` runs on a session its caller opened (the ``teleassist record`` command's, or the operator
console's); docs/recording.md has the file's layout.
"""

from __future__ import annotations

import contextlib
import json
import logging
import queue
import threading
import time
from dataclasses import fields
from pathlib import Path
from typing import Any

import numpy as np
import zenoh
from mcap.writer import Writer

from teleassist.keys import Keys
from teleassist.messages import ArmState, FusionStatus, Message, MessageError, OperatorCommand, Reference, TaskFrames
from teleassist.transport import Counters

__all__ = ["SessionRecorder", "json_document", "json_schema", "streams"]

logger = logging.getLogger("teleassist.record")
_POLL_S = 0.1  # how often the writer thread looks for the stop, in s


def streams(keys: Keys) -> dict[str, type[Message]]:
    """The recorded keys and their message types (what the ``demo-recorder`` subject may subscribe to)."""
    return {keys.operator_command: OperatorCommand, keys.reference: Reference, keys.arm_state: ArmState,
            keys.task_frames: TaskFrames, keys.fusion_status: FusionStatus}


def json_document(message: Message) -> dict[str, Any]:
    """The message's fields by name, arrays as nested lists (row-major), as written to the file."""
    values = {f.name: getattr(message, f.name) for f in fields(message)}
    return {k: v.tolist() if isinstance(v, np.ndarray) else v for k, v in values.items()}


def _schema_of(value: Any) -> dict[str, Any]:
    if isinstance(value, np.ndarray):
        schema: dict[str, Any] = {"type": "number"}
        for _ in range(value.ndim):
            schema = {"type": "array", "items": schema}
        return schema
    if isinstance(value, dict):  # FusionStatus.counters
        return {"type": "object", "additionalProperties": {"type": "integer"}}
    if isinstance(value, list):  # TaskFrames.names
        return {"type": "array", "items": {"type": "string"}}
    kind = {bool: "boolean", str: "string", float: "number"}.get(type(value), "integer")
    return {"type": kind}


def json_schema(message: Message) -> dict[str, Any]:
    """The JSON schema of the message's documents (array nesting as in ``message``, which fixes its space)."""
    properties = {f.name: _schema_of(getattr(message, f.name)) for f in fields(message)}
    return {"title": f"teleassist.{type(message).__name__}", "type": "object", "properties": properties,
            "required": list(properties)}


class SessionRecorder:
    """Writes every message on ``types`` heard by an open Zenoh session to an MCAP file, on a thread of its own.

    A message's log time is when it arrived (ns since the epoch, this clock), its publish time its ``stamp_ns``
    and its sequence its ``seq``. Zenoh's threads only hand the payloads over; the recorder's thread decodes and
    writes. A payload that does not decode is counted (``rejected``) and logged, never written.

    Parameters
    ----------
    session : zenoh.Session
        Open, and allowed to subscribe to ``types`` (the caller's; it stays open).
    out : str or Path
        The MCAP file to write (created or replaced).
    types : dict of str to type
        The keys to record and their message types (:func:`streams`, or part of it).
    counters : Counters, optional
        ``received``, ``written`` and ``rejected``; a fresh one by default.
    """

    def __init__(self, session: zenoh.Session, out: str | Path, types: dict[str, type[Message]],
                 counters: Counters | None = None) -> None:
        self.session, self.out, self.types = session, Path(out), dict(types)
        self.counters = counters if counters is not None else Counters(("received", "written", "rejected"))
        self._inbox: queue.SimpleQueue[tuple[str, int, bytes]] = queue.SimpleQueue()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._subscribers: list[Any] = []

    def _on_sample(self, sample: zenoh.Sample) -> None:  # a Zenoh thread: hand over, nothing else
        self._inbox.put((str(sample.key_expr), time.time_ns(), sample.payload.to_bytes()))
        self.counters.increment("received")

    def start(self) -> SessionRecorder:
        """Open the file, subscribe and start writing; returns ``self``."""
        f = self.out.open("wb")
        self._thread = threading.Thread(target=self._run, args=(f,), name="session-recorder", daemon=True)
        self._subscribers = [self.session.declare_subscriber(key, self._on_sample) for key in self.types]
        self._thread.start()
        logger.info("recording %s to %s", ", ".join(self.types), self.out)
        return self

    @property
    def running(self) -> bool:
        """Whether the file is still being written."""
        return self._thread is not None and self._thread.is_alive()

    def stop(self) -> dict[str, int]:
        """Unsubscribe, write what arrived, finish the file; the counts (``received``, ``written``, ``rejected``)."""
        for subscriber in self._subscribers:
            subscriber.undeclare()
        self._subscribers = []
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        counts = self.counters.snapshot()
        logger.info("wrote %s: %d messages (%d rejected)", self.out, counts["written"], counts["rejected"])
        return counts

    def _run(self, f: Any) -> None:
        channels: dict[str, int] = {}
        with f:
            writer = Writer(f)
            writer.start(profile="", library="teleassist")

            def write(key: str, log_time: int, payload: bytes) -> None:
                try:
                    message = self.types[key].decode(payload)
                except MessageError as exc:
                    self.counters.increment("rejected")
                    logger.warning("%s: %s (not written)", key, exc)
                    return
                if key not in channels:
                    schema_id = writer.register_schema(type(message).__name__, "jsonschema",
                                                       json.dumps(json_schema(message)).encode())
                    channels[key] = writer.register_channel(key, "json", schema_id)
                writer.add_message(channels[key], log_time, json.dumps(json_document(message)).encode(),
                                   publish_time=message.stamp_ns, sequence=message.seq % 2**32)
                self.counters.increment("written")

            while not self._stop.is_set():
                with contextlib.suppress(queue.Empty):  # at most _POLL_S late to see the stop
                    write(*self._inbox.get(timeout=_POLL_S))
            while not self._inbox.empty():
                write(*self._inbox.get())
            writer.finish()
