"""The model-training service: the REST API on uvicorn, and the Zenoh side of the active models.

:func:`main` opens the store, the Zenoh session (:class:`ActiveModelChannel` announces and answers the active
models), the health queryable, the training worker and uvicorn, in this order (docs/rest.md), until a signal.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time

import uvicorn
import zenoh

from teleassist.http_server import uvicorn_options
from teleassist.keys import Keys, active_model_any, namespace_from_active_model_key
from teleassist.messages import ActiveModel, Health
from teleassist.paths import shipped_models_dir
from teleassist.service_kit import ServiceRuntime
from teleassist.transport import Counters, publisher_reliable

from .api.app import create_app
from .config import SERVICE, Settings
from .job_records import JobRecords
from .runner import JobRunner
from .store import JOB_RECORDS_DIR, ModelRecord, NotFoundError, Store, install_shipped_models

__all__ = ["ActiveModelChannel", "main", "open_store"]

logger = logging.getLogger(__name__)

SERVER_START_TIMEOUT_S = 10.0
SHUTDOWN_TIMEOUT_S = 10.0
COUNTERS_PERIOD_S = 10.0  # period of the DEBUG counter lines


# ---- the active models on Zenoh -----------------------------------------------------------------------------------
class ActiveModelChannel:
    """Announces active-model changes on Zenoh and answers queries for the current ones.

    Each namespace is one stream: its ``ActiveModel`` at start-up has ``seq`` 0 (an empty document where
    nothing is active) and every change adds 1. A query gets exactly the message last announced for the
    namespace in its key (the same bytes, so a receiver sees a duplicate, not a new message); a query with a
    wildcard gets one reply per namespace that has an active model.

    Parameters
    ----------
    session : zenoh.Session
    prefix : str
        Key prefix (``Keys.prefix``).
    counters : Counters, optional
        Counts ``announced``, ``queries``, ``replies``, ``query_errors``.
    """

    def __init__(self, session: zenoh.Session, prefix: str, counters: Counters | None = None) -> None:
        self.session = session
        self.prefix = prefix
        self.counters = counters if counters is not None else Counters(("announced", "queries", "replies"))
        self._lock = threading.Lock()
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._current: dict[str, tuple[ActiveModel, bytes]] = {}
        self._started_ns = time.time_ns()
        self._empty = ActiveModel(seq=0, stamp_ns=self._started_ns).encode()
        self._queryable: zenoh.Queryable | None = None
        self.wildcard = active_model_any(prefix)

    def start(self, active: dict[str, ModelRecord]) -> None:
        """Declare the queryable and put the start-up state (``seq`` 0) of every namespace in ``active``."""
        with self._lock:
            for namespace, record in active.items():
                self._current[namespace] = self._message(record, seq=0)
        self._queryable = self.session.declare_queryable(self.wildcard, self._on_query)
        for namespace in sorted(active):
            self._put(namespace)

    def close(self) -> None:
        """Undeclare the queryable and the publishers (idempotent)."""
        if self._queryable is not None:
            self._queryable.undeclare()
            self._queryable = None
        with self._lock:
            publishers, self._publishers = self._publishers, {}
        for publisher in publishers.values():
            publisher.undeclare()

    def _message(self, record: ModelRecord | None, seq: int) -> tuple[ActiveModel, bytes]:
        stamp_ns = time.time_ns()
        if record is None:
            message = ActiveModel(seq=seq, stamp_ns=stamp_ns)
        else:
            message = ActiveModel.from_document(record.model_id, record.version, record.document, seq=seq,
                                                stamp_ns=stamp_ns)
        return message, message.encode()

    def on_change(self, namespace: str, record: ModelRecord | None) -> None:
        """Store listener: build the namespace's next message and put it (reliable, BLOCK)."""
        with self._lock:
            previous = self._current.get(namespace)
            seq = 1 if previous is None else previous[0].seq + 1
            self._current[namespace] = self._message(record, seq)
        self._put(namespace)

    def _put(self, namespace: str) -> None:
        # Changes arrive one at a time (the store calls its listeners under its lock); the put itself runs
        # outside this lock, so that a put blocked by congestion never holds up the query callback.
        with self._lock:
            message, payload = self._current[namespace]
            publisher = self._publishers.get(namespace)
            if publisher is None:
                publisher = publisher_reliable(self.session, Keys(namespace, self.prefix).active_model)
                self._publishers[namespace] = publisher
        publisher.put(payload)
        self.counters.increment("announced")
        logger.info("announced the active model of %r: %s (seq %d, %d bytes)", namespace,
                    f"{message.model_id} v{message.model_version}" if message.document else "none", message.seq,
                    len(payload))

    def _on_query(self, query: zenoh.Query) -> None:
        # A Zenoh thread: look up prepared payloads and reply, nothing else. The `with` finalises the query.
        with query:
            self.counters.increment("queries")
            try:
                key = str(query.key_expr)
                namespace = namespace_from_active_model_key(key, self.prefix)
                if namespace is not None:
                    with self._lock:
                        item = self._current.get(namespace)
                    query.reply(key, item[1] if item is not None else self._empty)
                    self.counters.increment("replies")
                    return
                with self._lock:
                    items = sorted(self._current.items())
                asked = zenoh.KeyExpr(key)
                for ns, (message, payload) in items:
                    ns_key = Keys(ns, self.prefix).active_model
                    if message.document and asked.intersects(zenoh.KeyExpr(ns_key)):
                        query.reply(ns_key, payload)
                        self.counters.increment("replies")
            except Exception:  # Zenoh would print and swallow it: count and log instead
                self.counters.increment("query_errors")
                logger.exception("active-model query on %r failed", str(query.key_expr))


# ---- wiring -------------------------------------------------------------------------------------------------------
def open_store(settings: Settings) -> Store:
    """Install the shipped models into a store that has none, load it and apply ``settings.default_active_model``.

    Damaged files are logged and skipped. The default model (its latest version) becomes the active model of
    ``settings.namespace`` if that namespace has none recorded, or if the recorded one is for another task setup
    (another state space or other task frames: left over from another scenario, it could not assist this robot); a
    model of the same setup, e.g. one trained since, is kept. A default that is not stored is logged as an error and
    ignored. The store, its models and the active one are logged; a namespace left without a model is a warning.
    """
    shipped = shipped_models_dir()
    installed = install_shipped_models(settings.models_dir, shipped)
    if installed:
        logger.info("installed the shipped models into %s: %s (from %s)", settings.models_dir, ", ".join(installed),
                    shipped)
    store = Store(settings.models_dir, settings.data_dir)
    report = store.load()
    logger.info(
        "store: %d model versions in %s, %d demonstrations in %s, %d active, %d files skipped, %d temporary files "
        "of interrupted writes removed", report.n_models, settings.models_dir, report.n_demonstrations,
        settings.data_dir, report.n_active, len(report.skipped), report.n_temporary_removed,
    )
    if settings.default_active_model is not None:
        _apply_default_model(store, settings)
    active = store.active(settings.namespace)
    if active is not None:
        logger.info("serving %d models from %s; the active model of %r is %s v%d", len(store.model_ids()),
                    settings.models_dir, settings.namespace, active.model_id, active.version)
    else:
        logger.warning(
            "no task model is active in %r (%d models in %s; %s): the operator's commands pass through unassisted "
            "until one is activated (PUT /api/v1/robots/%s/active-model or --default-active-model)",
            settings.namespace, len(store.model_ids()), settings.models_dir,
            "shipped ones are installed only into a new models folder" if any(shipped.glob("*/v*.json"))
            else f"none shipped in {shipped}", settings.namespace,
        )
    return store


def _apply_default_model(store: Store, settings: Settings) -> None:
    default = settings.default_active_model
    try:
        wanted = store.model(default).model
    except NotFoundError:
        logger.error("--default-active-model %r: no such model in %s; the active model of %r is unchanged",
                     default, settings.models_dir, settings.namespace)
        return
    current = store.active(settings.namespace)
    if current is not None:
        if (current.model.space, current.model.frame_names) == (wanted.space, wanted.frame_names):
            return
        logger.warning("the active model of %r, %s v%d (%s space, frames %s), is for another task setup than "
                       "--default-active-model %r (%s, frames %s): activating the default", settings.namespace,
                       current.model_id, current.version, current.model.space.name, list(current.model.frame_names),
                       default, wanted.space.name, list(wanted.frame_names))
    store.set_active(settings.namespace, default)


def main(config: Settings, *, stop: threading.Event | None = None) -> int:
    """Run the service until SIGINT/SIGTERM, ``config.duration_s`` or ``stop`` is set.

    Parameters
    ----------
    config : Settings
    stop : threading.Event, optional
        Set it to stop the service (for embedding, e.g. in a thread).

    Returns
    -------
    exit_code : int
        0 after a clean stop; 1 if the Zenoh session could not be opened or the HTTP server failed (e.g. the
        port is taken).
    """
    started = time.monotonic()
    store = open_store(config)
    jobs = JobRunner(store, max_queued=config.max_queued_jobs, records=JobRecords(config.data_dir / JOB_RECORDS_DIR))
    with contextlib.ExitStack() as stack:
        try:
            runtime = stack.enter_context(ServiceRuntime(config.zenoh, stop, duration_s=config.duration_s))
        except (ValueError, zenoh.ZError) as exc:
            logger.error("cannot open the Zenoh session (%s): %s", _endpoints(config), exc)
            return 1
        exit_code = _serve(runtime, config, store, jobs, started)
    logger.info("model-training stopped")
    return exit_code


def _serve(runtime: ServiceRuntime, config: Settings, store: Store, jobs: JobRunner, started: float) -> int:
    keys, counters = config.keys, Counters(("announced", "queries", "replies", "query_errors"))
    channel = ActiveModelChannel(runtime.session, config.prefix, counters)
    store.add_active_listener(channel.on_change)
    channel.start(store.active_all())

    def health() -> Health:
        counts = {**store.counts(), **{f"jobs_{k}": v for k, v in jobs.counts().items()}, **counters.snapshot()}
        return Health(SERVICE, status="ok" if jobs.alive else "degraded",
                      detail=f"REST on http://{config.host}:{config.port}"
                      + ("" if jobs.alive else "; the training worker is not running"),
                      uptime_s=time.monotonic() - started, counters=counts)

    try:
        runtime.declare_health(keys, SERVICE, health)
        jobs.start()
        server = uvicorn.Server(uvicorn.Config(
            create_app(config, store, jobs), host=config.host, port=config.port,
            log_config=None,  # keep the process's logging configuration
            access_log=config.log_level == "DEBUG", timeout_graceful_shutdown=5, lifespan="off",
            **uvicorn_options(config.http_limits)))
        http = runtime.serve_http(server, "model-training-http", SERVER_START_TIMEOUT_S, SHUTDOWN_TIMEOUT_S)
        if http is None:
            logger.error("the HTTP server did not start on %s:%d", config.host, config.port)
            return 1
        logger.info("model-training up: REST http://%s:%d/api/v1 (docs /docs); Zenoh %s; announcing %s; serving "
                    "queries on %s; health %s", config.host, config.port, _endpoints(config), keys.active_model,
                    channel.wildcard, keys.health(SERVICE))
        next_report = time.monotonic() + COUNTERS_PERIOD_S
        while not runtime.stop.wait(0.2):
            if not http.is_alive():
                logger.error("the HTTP server stopped unexpectedly")
                return 1
            if time.monotonic() >= next_report:
                logger.debug("counters: %s", health().counters)
                next_report += COUNTERS_PERIOD_S
        return 0
    finally:
        runtime.stop_http()
        jobs.stop(SHUTDOWN_TIMEOUT_S)
        channel.close()


def _endpoints(config: Settings) -> str:
    options = config.zenoh
    return (f"mode {options.mode or '(from file)'}, listen {list(options.listen) or 'default'}, "
            f"connect {list(options.connect) or 'none'}, multicast scouting {options.multicast_scouting}")
