"""The operator console's web mode: the page, its websocket, the 3D view and the calls to model-training.

:func:`create_app` serves the page's routes from one HTTP port (signed-in sessions, same-origin checks, JSON
bodies) and :func:`run_web` runs it with the loop and the viser server. The routes, the sign-in and the messages
on ``/ws``: ``docs/design/operator-console.md``.
"""

from __future__ import annotations

import asyncio
import base64
import contextlib
import hashlib
import hmac
import io
import ipaddress
import json
import logging
import re
import secrets
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import uvicorn
import viser
import websockets
import zenoh
from starlette.applications import Starlette
from starlette.concurrency import run_in_threadpool
from starlette.datastructures import UploadFile
from starlette.formparsers import MultiPartException
from starlette.middleware import Middleware
from starlette.middleware.trustedhost import TrustedHostMiddleware
from starlette.requests import Request
from starlette.responses import FileResponse, JSONResponse, Response
from starlette.routing import Mount, Route, WebSocketRoute
from starlette.staticfiles import StaticFiles
from starlette.websockets import WebSocket, WebSocketDisconnect, WebSocketState

from teleassist.http_server import HttpLimits, uvicorn_options
from teleassist.keys import Keys
from teleassist.messages import FusionStatus, MessageError
from teleassist.model_file import MODEL_ID_PATTERN
from teleassist.paths import user_data_dir
from teleassist.security import grants
from teleassist.session_recording import SessionRecorder, streams
from teleassist.timing import poll_until
from teleassist.training_client import TrainingApiError, TrainingClient
from teleassist.transport import zenoh_config
from teleassist_services.operator_console.ingress import watching
from teleassist_services.operator_console.jog import JogSettings
from teleassist_services.operator_console.scene import SceneUpdater
from teleassist_services.operator_console.teleop import ConsoleError, OperatorSettings, Teleop
from teleassist_services.operator_console.training_client import training_request
from teleassist_services.operator_console.twin import twin_runner

__all__ = ["SESSION_MAX_AGE_S", "STATIC_DIR", "LinkMonitor", "Sessions", "WebOptions", "allowed_hosts_for",
           "create_app", "run_web"]

logger = logging.getLogger("teleassist.operator_console.web")

STATIC_DIR = Path(__file__).resolve().parent / "static"
VISER_CLIENT = Path(viser.__file__).resolve().parent / "client" / "build" / "index.html"
SERVER_START_TIMEOUT_S = 10.0
SHUTDOWN_TIMEOUT_S = 5.0
MAX_MESSAGE_BYTES = 64 * 1024  # largest message accepted from the page on /ws
SESSION_MAX_AGE_S = 12 * 3600.0  # a sign-in lasts this long, in s
SIGN_IN_FAILURE_DELAY_S = 0.5  # a wrong token is answered this late, in s (slows guessing; tokens are >= 16 chars)
CLOSE_SIGNED_OUT = 4401  # websocket close code of a page whose session ended
MAX_UPLOAD_BYTES = 32 * 2**20  # largest file upload passed on to model-training, in bytes (its default body limit)
SESSION_FILE = re.compile(r"session-\d{8}T\d{6}Z(-\d+)?\.mcap")  # the names of the console's session recordings


class LinkMonitor:
    """The link to the robot site as the console sees it, from assistance-fusion's status messages.

    They come at the fusion's status rate (10 Hz) and are never thinned on the way, so their sequence numbers show
    what the link lost: ``loss`` is the share of the numbers missing among the last ``window_s`` of arrivals.
    ``latency_s`` is the newest one's age on arrival from its stamp (one way; the two sites' clocks in sync, as on
    one machine or with NTP/PTP). ``state``: ``up``, ``down`` (nothing for ``down_after_s``) or ``unknown`` (nothing
    yet). The page shows the robot's real state, as late as the link makes it.
    """

    def __init__(self, window_s: float = 10.0, down_after_s: float = 1.0,
                 clock: Any = time.monotonic, wall_ns: Any = time.time_ns) -> None:
        self.window_s = window_s
        self.down_after_s = down_after_s
        self._clock = clock
        self._wall_ns = wall_ns
        self._lock = threading.Lock()
        self._arrivals: list[tuple[float, int, float]] = []  # (monotonic s, seq, latency s), oldest first

    def on_status(self, sample: zenoh.Sample) -> None:
        try:
            message = FusionStatus.decode(sample.payload.to_bytes())
        except MessageError:
            return
        self.add(message.seq, message.stamp_ns)

    def add(self, seq: int, stamp_ns: int) -> None:
        now = self._clock()
        with self._lock:
            self._arrivals.append((now, seq, (self._wall_ns() - stamp_ns) * 1e-9))
            while self._arrivals and self._arrivals[0][0] < now - self.window_s:
                self._arrivals.pop(0)

    def view(self) -> dict:
        """``state``, ``latency_s``, ``loss`` (0-1, None with fewer than two messages), ``age_s`` (since the last)."""
        now = self._clock()
        with self._lock:
            arrivals = list(self._arrivals)
        if not arrivals:
            return {"state": "unknown", "latency_s": None, "loss": None, "age_s": None, "showing": "robot"}
        seqs = [seq for _, seq, _ in arrivals if seq >= arrivals[0][1]]  # a restarted fusion starts again at 0
        expected = max(seqs) - min(seqs) + 1
        age_s = now - arrivals[-1][0]
        return {"state": "down" if age_s > self.down_after_s else "up", "latency_s": arrivals[-1][2],
                "loss": 1.0 - len(set(seqs)) / expected if expected > 1 else None, "age_s": age_s,
                "showing": "robot"}


@dataclass(frozen=True)
class WebOptions:
    """What :func:`create_app` needs besides the loop.

    Parameters
    ----------
    viser_port : int
        Where the viser server listens on 127.0.0.1.
    sign_in_token : str or None
        The secret the operator signs in with (the API token); None: nobody can sign in.
    allowed_hosts : tuple of str
        Accepted ``Host`` header names (``"*"``: any).
    ui_rate_hz : float
        Rate of the state messages to each page.
    frame : str
        The task frame demonstrations and trainings use.
    max_upload_bytes : int
        Largest file upload (the whole multipart request), in bytes; larger ones get 413.
    recordings_dir : Path or None
        Where session recordings are written; None: ``recordings`` in the per-user data directory.
    """

    viser_port: int
    sign_in_token: str | None = field(default=None, repr=False)
    allowed_hosts: tuple[str, ...] = ("127.0.0.1", "localhost", "[::1]")
    ui_rate_hz: float = 20.0
    frame: str = "surface"
    max_upload_bytes: int = MAX_UPLOAD_BYTES
    recordings_dir: Path | None = None


def allowed_hosts_for(web_host: str) -> tuple[str, ...]:
    """The ``Host`` names to accept: the loopback names when bound to loopback, any otherwise.

    A page bound to 127.0.0.1 can only be reached from this machine, and checking the name defeats DNS
    rebinding (a foreign site's name resolving to 127.0.0.1). Bound to another address the console is meant to
    be reached by whatever name the network gives it.
    """
    loopback = ("127.0.0.1", "localhost", "[::1]", "::1")
    if web_host in ("localhost",):
        return loopback
    try:
        if ipaddress.ip_address(web_host).is_loopback:
            return loopback
    except ValueError:
        return (web_host, *loopback)
    return ("*",)


# ------------------------------------------------------------------------------------------------------------------
# Guards
# ------------------------------------------------------------------------------------------------------------------


def _same_origin(headers: Any) -> bool:
    """Whether the request's ``Origin`` (if any) is the page's own: same host and port as ``Host``."""
    origin = headers.get("origin")
    if origin is None:
        return True  # not a browser's cross-origin request (curl, tests, same-origin GET)
    host = headers.get("host", "")
    parts = urlsplit(origin)
    return parts.scheme in ("http", "https") and parts.netloc == host


def _error(status: int, detail: str) -> JSONResponse:
    return JSONResponse({"detail": detail}, status_code=status)


async def _json_body(request: Request) -> dict:
    """The request's JSON object body; raises ``_RefusedError`` for another content type or malformed JSON."""
    content_type = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if content_type != "application/json":
        raise _RefusedError(415, "send the body as application/json")
    raw = await request.body()
    if len(raw) > MAX_MESSAGE_BYTES:
        raise _RefusedError(413, f"body larger than {MAX_MESSAGE_BYTES} bytes")
    try:
        body = json.loads(raw or b"{}")
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise _RefusedError(422, f"malformed JSON: {exc}") from None
    if not isinstance(body, dict):
        raise _RefusedError(422, "the body must be a JSON object")
    return body


class _RefusedError(Exception):
    def __init__(self, status: int, detail: str) -> None:
        super().__init__(detail)
        self.status = status
        self.detail = detail


class Sessions:
    """Signed sessions of the operator's page: issued on sign-in with the API token, checked on every request.

    A session is the cookie value ``<issued>.<nonce>.<mac>``: the issue time (s since the epoch), 16 random bytes
    and an HMAC-SHA256 of both under a key derived from the token, so it needs no server-side storage and survives a
    restart of the console; changing the token ends every session. Signing out revokes the nonce (kept in memory
    until the session would have expired) and the page forgets the cookie.

    Parameters
    ----------
    token : str or None
        The secret the operator signs in with; None: every sign-in is refused.
    max_age_s : float, default=SESSION_MAX_AGE_S
        Lifetime of a session, in s.
    clock : callable, default=time.time
        Wall-clock time in s (tests pass their own).
    """

    def __init__(self, token: str | None, max_age_s: float = SESSION_MAX_AGE_S, clock: Any = time.time) -> None:
        self._token = token.encode("utf-8") if token else None
        self._key = hmac.new(self._token, b"teleassist operator console session v1", hashlib.sha256).digest() \
            if self._token else None
        self.max_age_s = max_age_s
        self._clock = clock
        self._revoked: dict[str, float] = {}  # nonce -> expiry
        self._lock = threading.Lock()

    @property
    def enabled(self) -> bool:
        """Whether anyone can sign in (a token is configured)."""
        return self._key is not None

    def _mac(self, issued: str, nonce: str) -> str:
        if self._key is None:  # callers check first
            raise RuntimeError("no sign-in token configured")
        digest = hmac.new(self._key, f"{issued}.{nonce}".encode("ascii"), hashlib.sha256).digest()
        return base64.urlsafe_b64encode(digest).rstrip(b"=").decode("ascii")

    def sign_in(self, given: str) -> str | None:
        """A new session's cookie value if ``given`` is the token (constant-time comparison), else None."""
        if self._token is None or not isinstance(given, str):
            return None
        if not secrets.compare_digest(given.strip().encode("utf-8"), self._token):
            return None
        issued, nonce = str(int(self._clock())), secrets.token_urlsafe(16)
        return f"{issued}.{nonce}.{self._mac(issued, nonce)}"

    def check(self, value: str | None) -> str | None:
        """The session's nonce if ``value`` is a valid, unexpired, unrevoked session, else None."""
        if self._key is None or not value or len(value) > 200:
            return None
        parts = value.split(".")
        if len(parts) != 3 or not parts[0].isdigit():
            return None
        issued, nonce, mac = parts
        try:
            expected = self._mac(issued, nonce)
        except UnicodeEncodeError:
            return None
        if not secrets.compare_digest(mac.encode("ascii", "replace"), expected.encode("ascii")):
            return None
        now = self._clock()
        if not (now - self.max_age_s <= int(issued) <= now + 60.0):  # expired, or from the future
            return None
        with self._lock:
            if nonce in self._revoked:
                return None
        return nonce

    def sign_out(self, value: str | None) -> None:
        """Revoke the session ``value`` (nothing if it is not a valid one)."""
        nonce = self.check(value)
        if nonce is None:
            return
        now = self._clock()
        with self._lock:
            self._revoked = {n: t for n, t in self._revoked.items() if t > now}
            self._revoked[nonce] = int(value.split(".")[0]) + self.max_age_s


def session_cookie_name(port: int | None) -> str:
    """The session cookie's name: per port, as browsers share cookies between the ports of one host."""
    return f"teleassist_console_{port or 0}"


class SessionRecordings:
    """The console's recordings of the session's streams to MCAP files in ``folder``, one at a time, on the
    console's own Zenoh session (``session_recorder.SessionRecorder``).

    Only the streams the ``operator-console`` subject may subscribe to are recorded (``teleassist.security``);
    the others are listed in :meth:`status` as ``not_granted`` (the operator's commands: the console puts them).
    """

    def __init__(self, session: zenoh.Session | None, keys: Keys, folder: Path) -> None:
        self.session, self.folder = session, folder
        granted = set(grants(keys)["operator-console"].subscribe)
        self.types = {key: kind for key, kind in streams(keys).items() if key in granted}
        self.not_granted = [key for key in streams(keys) if key not in granted]
        self._recorder: SessionRecorder | None = None
        self._lock = threading.Lock()

    def status(self) -> dict:
        recorder = self._recorder
        return {"active": recorder is not None and recorder.running,
                "file": recorder.out.name if recorder else None,
                "counts": recorder.counters.snapshot() if recorder else None,
                "keys": list(self.types), "not_granted": self.not_granted}

    def start(self) -> dict:
        with self._lock:
            if self.session is None:
                raise _RefusedError(503, "session recording needs the console's Zenoh session (the web console)")
            if self._recorder is not None and self._recorder.running:
                raise ConsoleError(f"already recording the session to {self._recorder.out.name}")
            self.folder.mkdir(parents=True, exist_ok=True)
            stem = time.strftime("session-%Y%m%dT%H%M%SZ", time.gmtime())
            out = self.folder / f"{stem}.mcap"
            for i in range(1, 1000):
                if not out.exists():
                    break
                out = self.folder / f"{stem}-{i}.mcap"
            self._recorder = SessionRecorder(self.session, out, self.types).start()
        return self.status()

    def stop(self) -> dict:
        with self._lock:
            if self._recorder is None or not self._recorder.running:
                raise ConsoleError("no session recording is running")
            self._recorder.stop()
        return self.status()

    def close(self) -> None:
        """Finish a running recording (the console stops)."""
        with contextlib.suppress(ConsoleError):
            self.stop()

    def path(self, name: str) -> Path:
        """The finished recording ``name``; 404 if there is none, 409 while it is being written."""
        path = self.folder / name
        if not SESSION_FILE.fullmatch(name) or not path.is_file():
            raise _RefusedError(404, f"no session recording {name[:64]!r}")
        recorder = self._recorder
        if recorder is not None and recorder.running and recorder.out == path:
            raise ConsoleError(f"{name} is still being written: stop the recording first")
        return path


# ------------------------------------------------------------------------------------------------------------------
# The application
# ------------------------------------------------------------------------------------------------------------------


def create_app(teleop: Teleop, client: TrainingClient | None, options: WebOptions,
               session: zenoh.Session | None = None) -> Starlette:
    """The console's Starlette application (see the module docstring for the routes).

    Parameters
    ----------
    teleop : Teleop
        The loop whose state the page shows and whose input it feeds.
    client : TrainingClient or None
        model-training's REST client; None: the models and training panels say it is not configured.
    options : WebOptions
    session : zenoh.Session or None
        The console's Zenoh session, which session recordings subscribe on; None: they are refused (503).
    """
    instance = secrets.token_hex(8)
    recordings = SessionRecordings(session, teleop.keys, options.recordings_dir or user_data_dir() / "recordings")
    link = LinkMonitor()
    link_subscriber = None if session is None else session.declare_subscriber(teleop.keys.fusion_status,
                                                                              link.on_status)
    # The 3D view's iframe may come from another origin than the page (the other loopback name, so that the
    # browser gives it a process of its own: see console.js); its websocket proves it was opened by this page with
    # a token that only the page's own (same-origin) /ws hands out.
    viewer_token = secrets.token_urlsafe(16)
    viser_html = VISER_CLIENT.read_bytes()

    def upstream() -> TrainingClient:
        if client is None:
            raise _RefusedError(503, "model-training is not configured: start the console with --api-url URL "
                                "(env TELEASSIST_API_URL) and TELEASSIST_API_TOKEN")
        return client

    sessions = Sessions(options.sign_in_token)

    def session_of(connection: Request | WebSocket) -> str | None:
        """The nonce of the connection's valid session, or None."""
        return sessions.check(connection.cookies.get(session_cookie_name(connection.url.port)))

    def guarded(handler, signed_in: bool = True):
        async def endpoint(request: Request) -> Response:
            if request.method not in ("GET", "HEAD") and not _same_origin(request.headers):
                return _error(403, "cross-origin request refused")
            if signed_in and session_of(request) is None:
                return _error(401, "sign in first: open the console's page and enter the API token "
                              "(TELEASSIST_API_TOKEN), or POST /api/session {\"token\": ...}")
            try:
                result = await handler(request)
                return result if isinstance(result, Response) else JSONResponse(result)
            except _RefusedError as exc:
                return _error(exc.status, exc.detail)
            except ConsoleError as exc:
                return _error(409, str(exc))
            except TrainingApiError as exc:
                status = exc.status if 400 <= exc.status < 600 else 502
                return _error(status, f"model-training: {exc.detail}")
        return endpoint

    async def page(request: Request) -> Response:
        return FileResponse(STATIC_DIR / "index.html", headers={"Cache-Control": "no-store"})

    async def favicon(request: Request) -> Response:
        return FileResponse(STATIC_DIR / "favicon.svg", media_type="image/svg+xml")

    async def viewer(request: Request) -> Response:
        return Response(viser_html, media_type="text/html; charset=utf-8")

    async def healthz(request: Request) -> Response:
        return JSONResponse({"status": "ok", "service": "operator-console", "instance": instance})

    async def session(request: Request) -> Response:
        name = session_cookie_name(request.url.port)
        if request.method == "GET":
            return JSONResponse({"signed_in": session_of(request) is not None, "enabled": sessions.enabled})
        if request.method == "DELETE":
            sessions.sign_out(request.cookies.get(name))
            response = JSONResponse({"signed_in": False, "enabled": sessions.enabled})
            response.delete_cookie(name, path="/", httponly=True, samesite="strict")
            return response
        if not _same_origin(request.headers):
            return _error(403, "cross-origin request refused")
        try:
            body = await _json_body(request)
        except _RefusedError as exc:
            return _error(exc.status, exc.detail)
        token = body.get("token")
        if not isinstance(token, str) or not token:
            return _error(422, "token must be a non-empty string (the API token, TELEASSIST_API_TOKEN)")
        value = sessions.sign_in(token)
        if value is None:
            await asyncio.sleep(SIGN_IN_FAILURE_DELAY_S)
            client_host = request.client.host if request.client else "?"
            logger.warning("a sign-in with a wrong token was refused (from %s)", client_host)
            detail = "wrong token" if sessions.enabled else \
                "signing in is disabled: the console was started without TELEASSIST_API_TOKEN"
            return _error(401, detail)
        response = JSONResponse({"signed_in": True, "enabled": True})
        response.set_cookie(name, value, max_age=int(sessions.max_age_s), path="/", httponly=True,
                            samesite="strict", secure=request.url.scheme == "https")
        logger.info("the operator signed in (from %s)", request.client.host if request.client else "?")
        return response

    async def status(request: Request) -> dict:
        return teleop.snapshot()

    async def models(request: Request) -> dict:
        api = upstream()
        data = await run_in_threadpool(api.models)
        active = await run_in_threadpool(api.active_model)
        return {"models": data, "active": active}

    async def active_model(request: Request) -> dict:
        api = upstream()
        if request.method == "DELETE":
            await run_in_threadpool(api.clear_active_model)
            return await run_in_threadpool(api.active_model)
        body = await _json_body(request)
        model_id, version = body.get("model_id"), body.get("version")
        if not isinstance(model_id, str) or not model_id:
            raise _RefusedError(422, "model_id must be a non-empty string")
        if version is not None and (isinstance(version, bool) or not isinstance(version, int)):
            raise _RefusedError(422, "version must be an integer or null (the latest)")
        return await run_in_threadpool(api.set_active_model, model_id, version)

    async def model_plot(request: Request) -> Response:
        model_id, version = request.path_params["model_id"], request.path_params["version"]
        if not MODEL_ID_PATTERN.fullmatch(model_id):
            raise _RefusedError(422, f"not a model id: {model_id[:64]!r}")
        png = await run_in_threadpool(upstream().model_plot, model_id, version)
        return Response(png, media_type="image/png", headers={"Cache-Control": "no-store"})

    async def demonstrations(request: Request) -> dict:
        return {"demonstrations": await run_in_threadpool(upstream().demonstrations)}

    async def recording(request: Request) -> dict:
        action = request.path_params["action"]
        body = await _json_body(request)
        if action == "start":
            return teleop.start_recording(body.get("name", ""))
        if action == "stop":
            return teleop.stop_recording()
        if action == "upload":
            api = upstream()
            demo, document = teleop.pending_upload()
            public = await run_in_threadpool(api.upload_demonstration, document)
            teleop.mark_uploaded(public)
            logger.info("uploaded the demonstration %r (%d samples) as %s", demo.name, demo.n_samples, public["id"])
            return teleop.recording_status()
        raise _RefusedError(404, f"unknown recording action {action!r}; use start, stop or upload")

    async def demonstration_files(request: Request) -> dict:
        api = upstream()
        content_type = request.headers.get("content-type", "").split(";")[0].strip().lower()
        if content_type != "multipart/form-data":
            raise _RefusedError(415, "send the file as multipart/form-data (the field 'file')")
        length = request.headers.get("content-length", "")
        if not length.isdigit():
            raise _RefusedError(411, "send the upload with a Content-Length")
        if int(length) > options.max_upload_bytes:
            raise _RefusedError(413, f"the upload is larger than {options.max_upload_bytes} bytes")
        try:
            async with request.form(max_files=1, max_fields=64) as form:
                upload = form.get("file")
                if not isinstance(upload, UploadFile):
                    raise _RefusedError(422, "file: send the demonstration or recording in the form field 'file'")
                fields = {k: v for k, v in form.multi_items() if k != "file" and isinstance(v, str)}
                answer = await run_in_threadpool(api.upload_file, upload.file, upload.filename or "upload",
                                                 fields, upload.content_type or "application/octet-stream")
        except MultiPartException as exc:
            raise _RefusedError(400, f"malformed multipart body: {exc.message}") from None
        logger.info("uploaded %s: %d demonstrations", upload.filename, answer.get("count", 0))
        return answer

    async def session_recording(request: Request) -> dict:
        action = request.path_params.get("action")
        if action is None:
            return recordings.status()
        if action == "start":
            return await run_in_threadpool(recordings.start)
        if action == "stop":
            return await run_in_threadpool(recordings.stop)
        raise _RefusedError(404, f"unknown session recording action {action!r}; use start or stop")

    async def session_recording_file(request: Request) -> Response:
        name = request.path_params["name"]
        return FileResponse(recordings.path(name), media_type="application/octet-stream", filename=name)

    async def training_jobs(request: Request) -> dict:
        api = upstream()
        if request.method == "GET":
            return await run_in_threadpool(api.job, request.path_params["job_id"])
        body = await _json_body(request)
        model_id, demos = body.get("model_id"), body.get("demonstrations")
        n_components = body.get("n_components")
        if not isinstance(model_id, str) or not model_id:
            raise _RefusedError(422, "model_id must be a non-empty string")
        if not isinstance(demos, list) or not demos or not all(isinstance(d, str) for d in demos):
            raise _RefusedError(422, "demonstrations must be a non-empty list of demonstration ids")
        if n_components is not None and (isinstance(n_components, bool) or not isinstance(n_components, int)):
            raise _RefusedError(422, "n_components must be an integer or null (chosen by BIC)")
        space = teleop.snapshot()["space"]
        if space is None:
            raise _RefusedError(409, "no arm state yet: the console does not know the task's state space")
        try:
            request = training_request(model_id, demos, space, [options.frame], n_components)
        except ValueError as exc:
            raise _RefusedError(422, str(exc)) from None
        return await run_in_threadpool(api.train, request)

    async def ws_page(ws: WebSocket) -> None:
        if not _same_origin(ws.headers):
            await ws.close(code=1008, reason="cross-origin websocket refused")
            return
        nonce = session_of(ws)
        if nonce is None:
            await ws.close(code=1008, reason="sign in first")
            return
        cookie = ws.cookies.get(session_cookie_name(ws.url.port))

        def still_signed_in() -> bool:
            return sessions.check(cookie) is not None

        await ws.accept()
        client_id = secrets.token_hex(6)
        await ws.send_text(json.dumps({"type": "hello", "client": client_id, "instance": instance,
                                       "viewer_token": viewer_token}))
        sender = asyncio.create_task(_send_states(ws, teleop, client_id, options.ui_rate_hz, still_signed_in,
                                                  link.view))
        try:
            while True:
                text = await ws.receive_text()
                if not still_signed_in():  # signed out (or expired) meanwhile: nothing more is applied
                    break
                reply = _handle_page_message(teleop, client_id, text)
                if reply is not None:
                    await ws.send_text(json.dumps(reply))
        except (WebSocketDisconnect, RuntimeError):  # RuntimeError: closed by the sender (signed out)
            pass
        finally:
            teleop.inputs.remove(client_id)
            sender.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await sender

    async def ws_viewer(ws: WebSocket) -> None:
        given = ws.query_params.get("token", "")
        if not secrets.compare_digest(given.encode(), viewer_token.encode()):
            await ws.close(code=1008, reason="the 3D view needs the token of the console's page")
            return
        await _relay(ws, options.viser_port)

    routes = [
        Route("/", page),
        Route("/favicon.ico", favicon),
        Route("/healthz", healthz),
        Route("/viewer/", viewer),
        WebSocketRoute("/viewer/ws", ws_viewer),
        WebSocketRoute("/ws", ws_page),
        Route("/api/session", session, methods=["GET", "POST", "DELETE"]),
        Route("/api/status", guarded(status)),
        Route("/api/models", guarded(models)),
        Route("/api/active-model", guarded(active_model), methods=["PUT", "DELETE"]),
        Route("/api/models/{model_id}/versions/{version:int}/plot.png", guarded(model_plot)),
        Route("/api/demonstrations", guarded(demonstrations)),
        Route("/api/demonstrations/files", guarded(demonstration_files), methods=["POST"]),
        Route("/api/session-recording", guarded(session_recording)),
        Route("/api/session-recording/{action}", guarded(session_recording), methods=["POST"]),
        Route("/api/session-recordings/{name}", guarded(session_recording_file)),
        Route("/api/recording/{action}", guarded(recording), methods=["POST"]),
        Route("/api/training-jobs", guarded(training_jobs), methods=["POST"]),
        Route("/api/training-jobs/{job_id}", guarded(training_jobs)),
        Mount("/static", StaticFiles(directory=STATIC_DIR), name="static"),
    ]
    middleware = [Middleware(TrustedHostMiddleware, allowed_hosts=list(options.allowed_hosts))]
    app = Starlette(routes=routes, middleware=middleware)
    app.state.recordings = recordings
    app.state.link, app.state.link_subscriber = link, link_subscriber
    return app


def _handle_page_message(teleop: Teleop, client_id: str, text: str) -> dict | None:
    """Apply one message from the page; an error message to send back, or None."""
    if len(text) > MAX_MESSAGE_BYTES:
        return {"type": "error", "text": f"message larger than {MAX_MESSAGE_BYTES} bytes ignored"}
    try:
        message = json.loads(text)
        kind = message.get("type") if isinstance(message, dict) else None
        if kind == "input":
            teleop.inputs.update(client_id, message.get("twist"), message.get("deadman"),
                                 message.get("fine", False), message.get("source", ""))
        elif kind == "settings":
            changes = message.get("changes")
            if not isinstance(changes, dict):
                raise ConsoleError("settings: 'changes' must be an object")
            teleop.update_settings(changes)
        elif kind == "pause":
            teleop.inputs.release(client_id)
        else:
            raise ConsoleError(f"unknown message type {kind!r}; expected input, settings or pause")
    except json.JSONDecodeError as exc:
        teleop.counters.increment("input_rejected")
        return {"type": "error", "text": f"malformed JSON: {exc}"}
    except ConsoleError as exc:
        teleop.counters.increment("input_rejected")
        return {"type": "error", "text": str(exc)}
    return None


async def _send_states(ws: WebSocket, teleop: Teleop, client_id: str, rate_hz: float,
                       signed_in: Any = lambda: True, link: Any = None) -> None:
    """Send the page its state at ``rate_hz``, paced by deadlines, until the socket closes or ``signed_in()`` is
    false (then the socket is closed with :data:`CLOSE_SIGNED_OUT`); ``link()`` gives its ``link`` part."""
    loop = asyncio.get_running_loop()
    period = 1.0 / rate_hz
    next_t = loop.time()
    while ws.client_state == WebSocketState.CONNECTED:
        if not signed_in():
            teleop.inputs.remove(client_id)
            with contextlib.suppress(Exception):
                await ws.close(code=CLOSE_SIGNED_OUT, reason="signed out")
            return
        snapshot = teleop.snapshot(client_id)
        snapshot["type"] = "state"
        snapshot["link"] = None if link is None else link()
        await ws.send_text(json.dumps(snapshot))
        next_t += period
        if next_t < loop.time() - 5 * period:
            next_t = loop.time()
        await asyncio.sleep(max(0.0, next_t - loop.time()))


async def _relay(ws: WebSocket, viser_port: int) -> None:
    """Relay a page's viser websocket to the viser server on 127.0.0.1, both ways, until either side closes."""
    subprotocols = list(ws.scope.get("subprotocols", []))
    try:
        upstream = await websockets.connect(
            f"ws://127.0.0.1:{viser_port}", subprotocols=subprotocols or None, max_size=None, compression=None,
            open_timeout=5,
        )
    except (TimeoutError, OSError, websockets.WebSocketException) as exc:
        logger.warning("the 3D view's server did not answer: %s", exc)
        await ws.close(code=1011)
        return
    async with upstream:
        await ws.accept(subprotocol=upstream.subprotocol)

        async def page_to_viser() -> None:
            while True:
                message = await ws.receive()
                if message["type"] == "websocket.disconnect":
                    return
                data = message.get("bytes")
                await upstream.send(data if data is not None else message.get("text", ""))

        async def viser_to_page() -> None:
            async for data in upstream:
                if isinstance(data, bytes):
                    await ws.send_bytes(data)
                else:
                    await ws.send_text(data)

        tasks = {asyncio.create_task(page_to_viser()), asyncio.create_task(viser_to_page())}
        _, pending = await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
        for task in pending:
            task.cancel()
        for task in tasks:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await task
    if ws.client_state == WebSocketState.CONNECTED:
        with contextlib.suppress(Exception):
            await ws.close()


# ------------------------------------------------------------------------------------------------------------------
# The service
# ------------------------------------------------------------------------------------------------------------------


def _start_viser() -> viser.ViserServer:
    """A viser server on 127.0.0.1 (a free port), configured for an embedded view; its banner is not printed."""
    with contextlib.redirect_stdout(io.StringIO()):
        server = viser.ViserServer(host="127.0.0.1", port=0, label="teleassist", verbose=False)
    server.gui.configure_theme(show_logo=False, show_share_button=False, dark_mode=False)
    server.gui.main_panel.minimize()
    # No environment map and no shadows: both cost the page seconds of main-thread time where WebGL runs in
    # software (a machine without a GPU, a headless browser), starving the page's input; the default lights remain.
    server.scene.configure_environment_map(hdri=None)
    server.scene.configure_default_lights(enabled=True, cast_shadow=False)
    return server


def run_web(config: Any, stop: threading.Event) -> int:
    """Run the web console until ``stop`` is set (or ``config.duration_s`` elapses).

    Parameters
    ----------
    config : teleassist_services.operator_console.service.Config
    stop : threading.Event

    Returns
    -------
    exit_code : int
        0 after a clean stop; 1 if the HTTP server could not start (e.g. the port is taken).
    """
    keys = Keys(config.namespace)
    if not config.api_token:
        logger.error("the web console needs TELEASSIST_API_TOKEN: the operator signs in to the page with it "
                     "(the token of model-training; generate one with: python -c 'import secrets; "
                     "print(secrets.token_urlsafe(32))')")
        return 1
    if logging.getLogger().getEffectiveLevel() > logging.DEBUG:
        # uvicorn logs every websocket's URL (the 3D view's carries its token) and viser's websockets server every
        # connection: only with --log-level DEBUG.
        for name in ("uvicorn.error", "websockets.server"):
            logging.getLogger(name).setLevel(logging.WARNING)
    settings = OperatorSettings(
        jog=JogSettings(linear_speed=config.linear_speed, angular_speed=config.angular_speed,
                        max_lead=config.max_lead),
        position_variance=config.position_variance, orientation_variance=config.orientation_variance,
    )
    teleop = Teleop(keys, rate_hz=config.rate_hz, settings=settings, state_timeout_s=config.state_timeout_s,
                    input_timeout_s=config.input_timeout_s, record_rate_hz=config.record_rate_hz, frame=config.frame)
    client = TrainingClient(config.upload_url, config.api_token, config.namespace) if config.upload_url else None
    teleop.twin = twin_runner(config, teleop.counters)
    viser_server = _start_viser()
    updater = SceneUpdater(viser_server, teleop.scene_view, robot=config.robot, rate_hz=20.0,
                           urdf_arm=config.urdf_arm)
    teleop.viewer_status = updater.status
    options = WebOptions(viser_port=viser_server.get_port(), sign_in_token=config.api_token.strip(),
                         allowed_hosts=allowed_hosts_for(config.web_host), frame=config.frame)
    exit_code = 0
    threads: list[threading.Thread] = []
    server: uvicorn.Server | None = None
    try:
        zenoh_options = watching(config.zenoh, keys, config.record_rate_hz)
        with zenoh.open(zenoh_config(zenoh_options)) as session:
            app = create_app(teleop, client, options, session)
            server = uvicorn.Server(uvicorn.Config(
                app, host=config.web_host, port=config.web_port, log_config=None, access_log=False,
                lifespan="off", timeout_graceful_shutdown=2, ws_max_size=16 * 1024 * 1024,
                **uvicorn_options(HttpLimits()),
            ))
            threads = [
                threading.Thread(target=teleop.run, args=(session, stop), name="operator-console-loop", daemon=True),
                threading.Thread(target=updater.run, args=(stop,), name="operator-console-scene", daemon=True),
                threading.Thread(target=server.run, name="operator-console-http", daemon=True),
            ]
            for thread in threads:
                thread.start()
            http = threads[2]
            with contextlib.suppress(TimeoutError):
                poll_until(lambda: server.started or not http.is_alive(), SERVER_START_TIMEOUT_S, "the HTTP server")
            if not server.started:
                logger.error("the web console could not listen on %s:%d (is the port taken?)", config.web_host,
                             config.web_port)
                exit_code = 1
                stop.set()
            else:
                port = server.servers[0].sockets[0].getsockname()[1] if server.servers else config.web_port
                logger.info(
                    "operator console (web) on http://%s:%d/ ; 3D view relayed to viser on 127.0.0.1:%d; publishing "
                    "%s at %.0f Hz; reading %s, %s, %s, %s; model-training %s", config.web_host, port,
                    options.viser_port, keys.operator_command, config.rate_hz, keys.arm_state, keys.task_frames,
                    keys.reference, keys.fusion_status, config.upload_url or "not configured",
                )
            end = None if config.duration_s is None else time.monotonic() + config.duration_s
            while not stop.is_set():
                if end is not None and time.monotonic() >= end:
                    logger.info("--duration-s %.3g s elapsed, stopping", config.duration_s)
                    break
                stop.wait(0.2)
                if not http.is_alive() or not threads[0].is_alive():
                    logger.error("the %s thread stopped unexpectedly",
                                 "HTTP" if not http.is_alive() else "command loop")
                    exit_code = 1
                    break
                logger.debug("counters: %s", teleop.counters.snapshot())
            stop.set()
            server.should_exit = True
            for thread in threads:
                thread.join(SHUTDOWN_TIMEOUT_S)
            app.state.recordings.close()
    finally:
        stop.set()
        if server is not None:
            server.should_exit = True
        with contextlib.redirect_stdout(io.StringIO()):
            viser_server.stop()
        if client is not None:
            client.close()
    logger.info("operator console stopped")
    return exit_code
