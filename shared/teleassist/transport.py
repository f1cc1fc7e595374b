"""The thin Zenoh shell shared by every service: options, sessions, hand-over slots, QoS, health.

Zenoh runs subscriber and queryable callbacks on its own threads, and prints and swallows what they raise: the
callbacks here only decode, validate and hand the newest message over under a lock, and count every reject in
:class:`Counters`. The pattern a service follows: docs/design/services.md.
"""

from __future__ import annotations

import argparse
import itertools
import json
import logging
import math
import os
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Generic, TypeVar

import zenoh

from teleassist.keys import Keys
from teleassist.messages import Health, Message, MessageError, SequenceGate, load_checks

__all__ = [
    "MODES",
    "Counters",
    "HealthHandle",
    "LatestSlot",
    "SourcedPublisher",
    "ZenohOptions",
    "add_zenoh_arguments",
    "declare_health",
    "publisher_latest",
    "publisher_reliable",
    "query_all",
    "query_latest",
    "read_credentials",
    "sample_sender",
    "serve_message",
    "subscribe_latest",
    "wait_for_subscribers",
    "zenoh_config",
    "zenoh_options_from_args",
    "zenoh_settings",
]

logger = logging.getLogger(__name__)

MODES: tuple[str, ...] = ("peer", "client", "router")

M = TypeVar("M", bound=Message)


# ---------------------------------------------------------------------------------------------------------
# Options and configuration
# ---------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ZenohOptions:
    """How a service joins the Zenoh network.

    Parameters
    ----------
    mode : {"peer", "client", "router"} or None, default="peer"
        Zenoh mode; None leaves it to the configuration file (or Zenoh's default, peer).
    connect : sequence of str, default=()
        Endpoints to connect to, e.g. ``"tcp/127.0.0.1:7447"``.
    listen : sequence of str, default=()
        Endpoints to listen on; none for a client (a client only connects: it opens no port others could reach).
    multicast_scouting : bool or None, default=True
        Whether to discover peers by UDP multicast; None leaves it to the configuration file.
    config_file : str or None, default=None
        A Zenoh json5 configuration file, applied first; the settings above override it.
    ingress_limits : sequence of (str, float), default=()
        ``(key_expr, hz)``: puts arriving on ``key_expr`` faster than ``hz`` are dropped by Zenoh's downsampling
        interceptor on the way in, before any Python code runs for them (the first sample to arrive ``1 / hz``
        after the last one let through passes; a dropped one is never delivered later, so the last of a burst may
        be lost): for a process that only watches a continuous stream. Added to the downsampling of the file, if
        any.
    egress_limits : sequence of (str, str, float), default=()
        ``(interface, key_expr, hz)``: puts on ``key_expr`` leave through the network interface ``interface`` at
        most ``hz`` times a second (Zenoh's downsampling on the way out, e.g. a router thinning what crosses a slow
        link: docs/sites.md); links on other interfaces get them all. A link's interface is the one holding its
        local address.
    user : str or None, default=None
        User name to log in to the router with (its ``transport/auth/usrpwd``); needs ``password``.
    password : str or None, default=None
        The password; never shown by ``repr`` nor in error messages.
    tls_root_ca : str or None, default=None
        CA certificate file that the router's TLS certificate must be signed by (for ``tls/`` endpoints).
    tls_certificate, tls_private_key : str or None, default=None
        This session's own certificate and key files: mutual TLS (the router identifies the session by the
        certificate's common name). Both or neither.
    """

    mode: str | None = "peer"
    connect: Sequence[str] = ()
    listen: Sequence[str] = ()
    multicast_scouting: bool | None = True
    config_file: str | None = None
    ingress_limits: Sequence[tuple[str, float]] = ()
    egress_limits: Sequence[tuple[str, str, float]] = ()
    user: str | None = None
    password: str | None = field(default=None, repr=False)
    tls_root_ca: str | None = None
    tls_certificate: str | None = None
    tls_private_key: str | None = None

    def __post_init__(self) -> None:
        if self.mode is not None and self.mode not in MODES:
            raise ValueError(f"Zenoh mode must be one of {', '.join(MODES)}, got {self.mode!r}")
        for name in ("connect", "listen"):
            value = getattr(self, name)
            if isinstance(value, str):
                raise ValueError(f"{name} must be a sequence of endpoints, got the string {value!r}")
            endpoints = tuple(value)
            for endpoint in endpoints:
                if not isinstance(endpoint, str) or "/" not in endpoint:
                    raise ValueError(f"{name}: each endpoint must look like 'tcp/127.0.0.1:7447', got {endpoint!r}")
            object.__setattr__(self, name, endpoints)
        if self.mode == "client" and self.listen:
            raise ValueError(f"a Zenoh client only connects and listens on nothing, got listen={list(self.listen)}: "
                             "drop the listen endpoints (or run as a peer or router)")
        limits = tuple((str(key), float(hz)) for key, hz in self.ingress_limits)
        for key, hz in limits:
            if not key or not math.isfinite(hz) or hz <= 0.0:
                raise ValueError(f"ingress_limits: each limit must be (key_expr, positive Hz), got ({key!r}, {hz!r})")
        object.__setattr__(self, "ingress_limits", limits)
        egress = tuple((str(interface), str(key), float(hz)) for interface, key, hz in self.egress_limits)
        for interface, key, hz in egress:
            if not interface or not key or not math.isfinite(hz) or hz <= 0.0:
                raise ValueError(f"egress_limits: each limit must be (interface, key_expr, positive Hz), got "
                                 f"({interface!r}, {key!r}, {hz!r})")
        object.__setattr__(self, "egress_limits", egress)
        if (self.user is None) != (self.password is None):
            raise ValueError("user and password go together: give both (a credentials file holds 'user:password')")
        if self.user is not None and (not self.user or ":" in self.user or not self.password):
            raise ValueError(f"user must be a non-empty name without ':' and the password non-empty, got user "
                             f"{self.user!r}")
        if (self.tls_certificate is None) != (self.tls_private_key is None):
            raise ValueError("tls_certificate and tls_private_key go together (mutual TLS): give both or neither")


def add_zenoh_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add the Zenoh flags of :class:`teleassist.service_kit.ZenohSettings` to ``parser`` (dests ``zenoh_*``).

    ``--mode``, ``--connect ENDPOINT`` (repeatable), ``--listen ENDPOINT`` (repeatable), ``--config FILE``,
    ``--no-multicast-scouting``, ``--credentials FILE`` and the TLS files; returns ``parser``.
    """
    from teleassist.service_kit import ZenohSettings, add_arguments

    add_arguments(parser.add_argument_group("zenoh"), ZenohSettings)
    return parser


def read_credentials(path: str | os.PathLike[str]) -> tuple[str, str]:
    """``(user, password)`` from a file holding one ``user:password`` line (as ``teleassist certs`` writes them).

    Raises
    ------
    ValueError
        If the file cannot be read or does not hold exactly one ``user:password`` line. The message never
        quotes the file's content.
    """
    try:
        text = Path(path).read_text(encoding="utf-8")
    except OSError as exc:
        raise ValueError(f"cannot read the Zenoh credentials file {os.fspath(path)!r}: {exc.strerror}") from exc
    lines = [line.strip() for line in text.splitlines() if line.strip()]
    user, sep, password = lines[0].partition(":") if len(lines) == 1 else ("", "", "")
    if not (sep and user and password):
        raise ValueError(
            f"the Zenoh credentials file {os.fspath(path)!r} must hold exactly one 'user:password' line "
            "(make one with `teleassist certs --out DIR`)"
        )
    return user, password


def zenoh_options_from_args(namespace: argparse.Namespace, environ: Mapping[str, str] | None = None) -> ZenohOptions:
    """Options from parsed :func:`add_zenoh_arguments` flags over ``environ`` (default ``os.environ``).

    Raises
    ------
    ValueError
        A ``pydantic.ValidationError`` naming what is wrong.
    """
    from teleassist.service_kit import ZenohSettings, settings_from_namespace

    return settings_from_namespace(ZenohSettings, namespace, environ).options


#: How long a client's session keeps trying to reach its router when it opens, in s (Zenoh's own default for a
#: client is one attempt: a service started a moment before its router would exit).
CLIENT_CONNECT_TIMEOUT_S = 30.0


def zenoh_settings(options: ZenohOptions) -> dict[str, Any]:
    """The explicit settings of ``options`` as Zenoh configuration paths and values.

    Returns
    -------
    settings : dict
        E.g. ``{"mode": "peer", "connect/endpoints": [...], "scouting/multicast/enabled": False}``; unset
        options are absent.
    """
    settings: dict[str, Any] = {}
    if options.mode is not None:
        settings["mode"] = options.mode
    if options.connect:
        settings["connect/endpoints"] = list(options.connect)
        if options.mode == "client":  # services start beside their router: wait for it rather than exit at once
            settings["connect/timeout_ms"] = int(CLIENT_CONNECT_TIMEOUT_S * 1000)
            settings["connect/retry"] = {"period_init_ms": 100, "period_max_ms": 1000, "period_increase_factor": 2}
    if options.listen:
        settings["listen/endpoints"] = list(options.listen)
    if options.multicast_scouting is not None:
        settings["scouting/multicast/enabled"] = bool(options.multicast_scouting)
    downsampling = []
    if options.ingress_limits:
        downsampling.append({
            "flows": ["ingress"],
            "messages": ["put"],
            "rules": [{"key_expr": key, "freq": hz} for key, hz in options.ingress_limits],
        })
    for interface in dict.fromkeys(interface for interface, _, _ in options.egress_limits):
        downsampling.append({
            "interfaces": [interface],
            "flows": ["egress"],
            "messages": ["put"],
            "rules": [{"key_expr": key, "freq": hz} for i, key, hz in options.egress_limits if i == interface],
        })
    if downsampling:
        settings["downsampling"] = downsampling
    if options.user is not None:
        settings["transport/auth/usrpwd/user"] = options.user
        settings["transport/auth/usrpwd/password"] = options.password
    if options.tls_root_ca is not None:
        settings["transport/link/tls/root_ca_certificate"] = options.tls_root_ca
    if options.tls_certificate is not None:
        settings["transport/link/tls/connect_certificate"] = options.tls_certificate
        settings["transport/link/tls/connect_private_key"] = options.tls_private_key
        settings["transport/link/tls/enable_mtls"] = True
    return settings


def _redacted(settings: Mapping[str, Any]) -> dict[str, Any]:
    """``settings`` without secrets, for error messages and logs."""
    return {path: "<redacted>" if path.endswith("password") else value for path, value in settings.items()}


def zenoh_config(options: ZenohOptions) -> zenoh.Config:
    """Build the ``zenoh.Config``: the configuration file first (if any), then the explicit settings.

    Parameters
    ----------
    options : ZenohOptions

    Returns
    -------
    config : zenoh.Config

    Raises
    ------
    ValueError
        If the file cannot be read or Zenoh refuses a setting (e.g. a malformed endpoint).
    """
    settings = zenoh_settings(options)
    if options.config_file is None:
        nested: dict[str, Any] = {}
        for path, value in settings.items():
            *parents, leaf = path.split("/")
            node = nested
            for parent in parents:
                node = node.setdefault(parent, {})
            node[leaf] = value
        try:
            return zenoh.Config.from_json5(json.dumps(nested))
        except zenoh.ZError as exc:
            raise ValueError(f"Zenoh refused the settings {_redacted(settings)}: {exc}") from exc
    try:
        config = zenoh.Config.from_file(options.config_file)
    except zenoh.ZError as exc:
        raise ValueError(f"cannot load the Zenoh configuration file {options.config_file!r}: {exc}") from exc
    for path, value in settings.items():
        if path == "downsampling":
            value = [*json.loads(config.get_json("downsampling") or "[]"), *value]
        try:
            config.insert_json5(path, json.dumps(value))
        except zenoh.ZError as exc:
            shown = "<redacted>" if path.endswith("password") else repr(value)
            raise ValueError(f"Zenoh refused the setting {path} = {shown}: {exc}") from exc
    _check_client_listens_nowhere(config, options.config_file)
    return config


def _check_client_listens_nowhere(config: zenoh.Config, source: str) -> None:
    """Refuse a configuration (file) that makes a client listen: Zenoh would open the port."""
    if json.loads(config.get_json("mode") or "null") != "client":
        return
    endpoints = json.loads(config.get_json("listen/endpoints") or "[]")
    if isinstance(endpoints, dict):  # per mode: {"router": [...], "peer": [...], "client": [...]}
        endpoints = endpoints.get("client", [])
    if endpoints:
        raise ValueError(f"{source!r} makes a Zenoh client listen on {endpoints}: a client only connects; "
                         "remove listen/endpoints from the file (or run as a peer or router)")


# ---------------------------------------------------------------------------------------------------------
# Counters and the one-slot hand-over
# ---------------------------------------------------------------------------------------------------------


class Counters:
    """Thread-safe named integer counters.

    Parameters
    ----------
    names : sequence of str, optional
        Counters to create at 0, so that they appear in :meth:`snapshot` before their first increment.
    """

    def __init__(self, names: Sequence[str] = ()) -> None:
        self._lock = threading.Lock()
        self._counts: dict[str, int] = dict.fromkeys(names, 0)

    def increment(self, name: str, n: int = 1) -> None:
        """Add ``n`` to counter ``name`` (created at 0 if new)."""
        with self._lock:
            self._counts[name] = self._counts.get(name, 0) + n

    def get(self, name: str) -> int:
        """Current value of counter ``name`` (0 if never incremented)."""
        with self._lock:
            return self._counts.get(name, 0)

    def __getitem__(self, name: str) -> int:
        return self.get(name)

    def snapshot(self) -> dict[str, int]:
        """A consistent copy of all counters."""
        with self._lock:
            return dict(self._counts)


class LatestSlot(Generic[M]):
    """One-slot, thread-safe hand-over of the newest valid message from a Zenoh callback to the loop.

    The callback (:meth:`on_sample`) decodes and validates the payload, drops out-of-order and duplicate
    messages (a :class:`~teleassist.messages.SequenceGate` per key expression, unless ``ordered=False``), and
    keeps only the newest one with its receive time on the receiver's monotonic clock. Rejects are logged and
    counted, never raised.

    Sequence numbers are gated per sender: a stream is a key expression and the sending session (the Zenoh id in
    the sample's source info, which :func:`publisher_latest` and :func:`publisher_reliable` set; "" when a sample
    carries none). One sender owns a key at a time: while its messages keep coming, another sender's are dropped and
    counted (``foreign``), so that a second publisher can neither interleave with the current one nor, with a huge
    ``seq``, disable its gate; within a stream a forward jump beyond
    :data:`~teleassist.messages.MAX_SEQ_JUMP` is dropped too (``jumps``).

    A key expression whose owner has been silent (no message kept) for more than ``restart_after_s`` starts afresh:
    any sender may take it over (``takeovers``), and its next message is kept whatever its ``seq`` (a restart if it
    is not newer). A sender that restarted, or another sender that took over the key (an arm simulation replaced
    by another), is then recognised even when its first messages (``seq`` 0) were lost before its publisher
    matched: otherwise its first ``restart_gap`` messages would look late and be dropped.

    Parameters
    ----------
    message_cls : type of Message
        What the payloads must decode to.
    validate : callable, optional
        Extra check ``validate(message)`` raising ``ValueError`` (e.g. the wrong state space) to reject it.
    ordered : bool, default=True
        Drop messages whose ``seq`` is not newer than the last one kept from the same key expression.
    counters : Counters, optional
        Where to count; a new one by default. Names: ``received``, ``accepted``, ``rejected``, ``duplicates``,
        ``out_of_order``, ``restarts``, ``jumps``, ``foreign``, ``takeovers``, ``ignored`` (delete samples),
        ``callback_errors``.
    clock : callable, default=time.monotonic
        Receive-time clock, in s.
    restart_after_s : float, default=1.0
        Silence of a key expression (on ``clock``, in s) after which its sequence numbers start afresh.
    """

    COUNTER_NAMES = (
        "received",
        "accepted",
        "rejected",
        "duplicates",
        "out_of_order",
        "restarts",
        "jumps",
        "foreign",
        "takeovers",
        "ignored",
        "callback_errors",
    )

    def __init__(
        self,
        message_cls: type[M],
        *,
        validate: Callable[[M], None] | None = None,
        ordered: bool = True,
        counters: Counters | None = None,
        clock: Callable[[], float] = time.monotonic,
        restart_after_s: float = 1.0,
    ) -> None:
        self.message_cls = message_cls
        self.validate = validate
        self.ordered = ordered
        self.counters = counters if counters is not None else Counters(self.COUNTER_NAMES)
        self.clock = clock
        self.restart_after_s = restart_after_s
        self._lock = threading.Lock()
        self._gate = SequenceGate()
        self._owner: dict[str, str] = {}  # the sender whose messages each key expression keeps
        self._last_kept: dict[str, float] = {}  # receive time of the last message kept, per key expression
        self._item: tuple[M, float] | None = None
        load_checks()  # the compiled array check, loaded now: not on the first message

    def offer(self, payload: bytes, stream: str = "", sender: str = "") -> bool:
        """Decode ``payload`` and keep it if valid and new; what the subscriber callback does.

        Parameters
        ----------
        payload : bytes
            The msgpack payload.
        stream : str, default=""
            The sample's key expression.
        sender : str, default=""
            The sending session (:func:`sample_sender`), "" if unknown.

        Returns
        -------
        kept : bool
        """
        recv_time = self.clock()
        self.counters.increment("received")
        try:
            message = self.message_cls.decode(payload)
            if self.validate is not None:
                self.validate(message)
        except ValueError as exc:  # MessageError, or the validate hook's ValueError
            self.counters.increment("rejected")
            level = logging.WARNING if self.counters["rejected"] == 1 else logging.DEBUG
            logger.log(level, "rejected a %s on %r: %s", self.message_cls.__name__, stream, exc)
            return False
        with self._lock:
            if self.ordered:
                restarted = False
                owner = self._owner.get(stream)
                kept_t = self._last_kept.get(stream)
                silent = kept_t is not None and recv_time - kept_t > self.restart_after_s
                if owner is not None and owner != sender:
                    if not silent:
                        self.counters.increment("foreign")
                        level = logging.WARNING if self.counters["foreign"] == 1 else logging.DEBUG
                        logger.log(level, "dropped a %s on %r from sender %r: %r sends on it",
                                   self.message_cls.__name__, stream, sender, owner)
                        return False
                    self.counters.increment("takeovers")
                    logger.info("%s sender %r took %r over from %r", self.message_cls.__name__, sender, owner, stream)
                    self._gate.reset((stream, owner))
                gate_stream = (stream, sender)
                if silent:
                    restarted = message.seq <= self._gate.last_seq_.get(gate_stream, -1)
                    self._gate.reset(gate_stream)
                before = self._gate.n_restarts_, self._gate.n_jumps_
                if not self._gate.accept(message.seq, gate_stream):
                    last = self._gate.last_seq_[gate_stream]
                    if self._gate.n_jumps_ != before[1]:
                        self.counters.increment("jumps")
                        logger.debug("dropped a %s on %r: seq %d jumps from %d", self.message_cls.__name__,
                                     stream, message.seq, last)
                    else:
                        self.counters.increment("duplicates" if message.seq == last else "out_of_order")
                    return False
                if restarted or self._gate.n_restarts_ != before[0]:
                    self.counters.increment("restarts")
                    logger.info("%s sender on %r restarted (seq %d)", self.message_cls.__name__, stream, message.seq)
                self._owner[stream] = sender
                self._last_kept[stream] = recv_time
            self._item = (message, recv_time)
        self.counters.increment("accepted")
        return True

    def on_sample(self, sample: zenoh.Sample) -> None:
        """Zenoh subscriber callback: :meth:`offer` the sample's payload. Never raises."""
        try:
            if sample.kind != zenoh.SampleKind.PUT:
                self.counters.increment("ignored")
                return
            self.offer(sample.payload.to_bytes(), str(sample.key_expr), sample_sender(sample))
        except Exception:  # Zenoh would print and swallow it: count it instead
            self.counters.increment("callback_errors")
            logger.exception("unexpected error in the %s subscriber callback", self.message_cls.__name__)

    def take(self) -> tuple[M, float] | None:
        """The newest message and its receive time (``clock()``, s), emptying the slot; None if empty."""
        with self._lock:
            item, self._item = self._item, None
        return item

    def peek(self) -> tuple[M, float] | None:
        """The newest message and its receive time, leaving it in the slot; None if empty."""
        with self._lock:
            return self._item

    def clear(self) -> None:
        """Empty the slot and forget the sequence numbers seen (e.g. after a mode change)."""
        with self._lock:
            self._item = None
            self._gate.reset()
            self._owner.clear()
            self._last_kept.clear()


def sample_sender(sample: zenoh.Sample) -> str:
    """The sending session of ``sample``: the Zenoh id of its source info, "" when it carries none."""
    info = sample.source_info
    if info is None:
        return ""
    return str(info.source_id.zid)


def subscribe_latest(session: zenoh.Session, key: str, message_cls: type[M], slot: LatestSlot[M]) -> zenoh.Subscriber:
    """Declare a subscriber on ``key`` whose callback hands messages over to ``slot``.

    Parameters
    ----------
    session : zenoh.Session
    key : str
        Key expression, from :class:`~teleassist.keys.Keys`.
    message_cls : type of Message
        Must be ``slot.message_cls`` (a guard against wiring the wrong slot).
    slot : LatestSlot

    Returns
    -------
    subscriber : zenoh.Subscriber
        A callback subscriber runs until it is undeclared or the session closes, whether or not the handle is
        kept; keep it to undeclare it.
    """
    if slot.message_cls is not message_cls:
        raise ValueError(
            f"slot holds {slot.message_cls.__name__} messages, not {message_cls.__name__}: "
            f"create it as LatestSlot({message_cls.__name__})"
        )
    return session.declare_subscriber(key, slot.on_sample)


# ---------------------------------------------------------------------------------------------------------
# Publishers and queries
# ---------------------------------------------------------------------------------------------------------


class SourcedPublisher:
    """A ``zenoh.Publisher`` whose puts carry its source info (its id and a count), for per-sender gating.

    Everything but :meth:`put` is the wrapped publisher's (``matching_status``, ``undeclare``, ...).
    """

    def __init__(self, publisher: zenoh.Publisher) -> None:
        self._publisher = publisher
        self._id = publisher.id
        self._sn = itertools.count()
        self._lock = threading.Lock()

    def put(self, payload: bytes, **kwargs: Any) -> None:
        with self._lock:
            sn = next(self._sn) & 0xFFFFFFFF
        self._publisher.put(payload, source_info=zenoh.SourceInfo(self._id, sn), **kwargs)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._publisher, name)


def publisher_latest(
    session: zenoh.Session, key: str, priority: zenoh.Priority = zenoh.Priority.REAL_TIME
) -> SourcedPublisher:
    """Publisher for a stream where only the newest value matters (commands, states, references).

    Congestion control DROP (a full queue drops the message rather than delaying the next one), express off
    (express with DROP lost bursts at 1 kHz here), priority REAL_TIME by default. Its puts carry the source info
    that :class:`LatestSlot` gates per sender.
    """
    return SourcedPublisher(session.declare_publisher(
        key, congestion_control=zenoh.CongestionControl.DROP, priority=priority, express=False
    ))


def publisher_reliable(
    session: zenoh.Session, key: str, priority: zenoh.Priority = zenoh.Priority.DATA
) -> SourcedPublisher:
    """Publisher for messages that must all arrive (models, demonstrations, mode switches, statuses).

    Congestion control BLOCK (a full queue makes ``put`` wait), express off; its puts carry their source info.
    """
    return SourcedPublisher(session.declare_publisher(
        key, congestion_control=zenoh.CongestionControl.BLOCK, priority=priority, express=False
    ))


def wait_for_subscribers(publisher: zenoh.Publisher, timeout_s: float = 2.0, poll_s: float = 0.002) -> bool:
    """Wait until a subscriber matches ``publisher`` (a put before that may be lost).

    Returns
    -------
    matched : bool
        False if none matched within ``timeout_s``.
    """
    deadline = time.monotonic() + timeout_s
    while not publisher.matching_status.matching:
        if time.monotonic() >= deadline:
            return False
        time.sleep(poll_s)
    return True


def query_all(session: zenoh.Session, key: str, message_cls: type[M], timeout_s: float = 1.0) -> list[tuple[str, M]]:
    """Query ``key`` (may hold wildcards) and decode every reply.

    Error replies and replies that fail to decode are logged and skipped.

    Returns
    -------
    replies : list of (str, Message)
        Each reply's key expression and message, in arrival order.
    """
    results: list[tuple[str, M]] = []
    # No consolidation: every queryable's reply comes through (Zenoh's default keeps one per key).
    for reply in session.get(key, timeout=timeout_s, consolidation=zenoh.ConsolidationMode.NONE):
        sample = reply.ok
        if sample is None:
            error = reply.err
            text = error.payload.to_bytes().decode("utf-8", "replace") if error is not None else "?"
            logger.warning("error reply to a %s query on %r: %s", message_cls.__name__, key, text)
            continue
        try:
            message = message_cls.decode(sample.payload.to_bytes())
        except MessageError as exc:
            logger.warning("undecodable reply to a %s query on %r: %s", message_cls.__name__, key, exc)
            continue
        results.append((str(sample.key_expr), message))
    return results


def query_latest(session: zenoh.Session, key: str, message_cls: type[M], timeout_s: float = 1.0) -> M | None:
    """Query ``key`` and return the decodable reply with the latest ``stamp_ns``, or None.

    No reply (nobody serves ``key``), only error replies and only undecodable replies all mean "absent".

    Parameters
    ----------
    session : zenoh.Session
    key : str
    message_cls : type of Message
    timeout_s : float, default=1.0
        Query timeout, in s.

    Returns
    -------
    message : Message or None
    """
    replies = query_all(session, key, message_cls, timeout_s)
    if not replies:
        return None
    return max((message for _, message in replies), key=lambda message: message.stamp_ns)


def serve_message(session: zenoh.Session, key: str, message_fn: Callable[[], Message | None]) -> zenoh.Queryable:
    """Declare a queryable on ``key`` replying with ``message_fn().encode()``.

    ``message_fn`` runs on a Zenoh thread for every query: keep it quick (return a prepared message). Returning
    None sends no reply ("absent"); an exception is logged and sent as an error reply.

    Returns
    -------
    queryable : zenoh.Queryable
    """

    def on_query(query: zenoh.Query) -> None:
        # Leaving the `with` block finalises the query even if something (a logged traceback) still refers to
        # it; otherwise the querier would wait for its timeout.
        with query:
            try:
                message = message_fn()
                if message is not None:
                    query.reply(key, message.encode())
            except Exception as exc:  # Zenoh would swallow it: log it and tell the querier
                logger.exception("queryable %r failed", key)
                try:
                    query.reply_err(f"{type(exc).__name__}: {exc}".encode())
                except zenoh.ZError:
                    logger.debug("could not send the error reply on %r", key)

    return session.declare_queryable(key, on_query)


class HealthHandle:
    """The liveliness token and health queryable of one service; a context manager.

    Attributes
    ----------
    token : zenoh.LivelinessToken
        At ``keys.alive(service)``.
    queryable : zenoh.Queryable
        At ``keys.health(service)``.
    """

    def __init__(self, token: zenoh.LivelinessToken, queryable: zenoh.Queryable) -> None:
        self.token = token
        self.queryable = queryable
        self._undeclared = False

    def undeclare(self) -> None:
        """Withdraw the token and the queryable (idempotent)."""
        if self._undeclared:
            return
        self._undeclared = True
        self.queryable.undeclare()
        self.token.undeclare()

    def __enter__(self) -> HealthHandle:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.undeclare()


def declare_health(session: zenoh.Session, keys: Keys, service: str, health_fn: Callable[[], Health]) -> HealthHandle:
    """Declare ``service``'s liveliness token and its health queryable.

    Parameters
    ----------
    session : zenoh.Session
    keys : Keys
    service : str
        Service name (one of :data:`teleassist.keys.SERVICES`).
    health_fn : callable
        ``health_fn() -> Health``, called on a Zenoh thread for every query (keep it quick). Its ``seq`` and
        ``stamp_ns`` are set here: 0, 1, 2, ... per reply, and the current wall clock.

    Returns
    -------
    handle : HealthHandle
        Undeclare it, or use it as a context manager.
    """
    replies = itertools.count()
    lock = threading.Lock()

    def health() -> Health:
        message = health_fn()
        with lock:
            message.seq = next(replies)
        message.stamp_ns = time.time_ns()
        return message

    # The queryable first: a peer that sees the token can then already query it (declarations travel in order).
    queryable = serve_message(session, keys.health(service), health)
    token = session.liveliness().declare_token(keys.alive(service))
    return HealthHandle(token, queryable)
