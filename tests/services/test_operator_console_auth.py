"""The operator console's sign-in: every API call, the page's websocket and the 3D view's token need a session
made from the API token; a local process without it gets 401 (Starlette's TestClient on the real application)."""

from __future__ import annotations

import time
import warnings
from typing import Any

import pytest
from starlette.routing import Route
from starlette.websockets import WebSocketDisconnect

from teleassist.keys import Keys
from teleassist.training_client import TrainingClient
from teleassist_services.operator_console.teleop import Teleop
from teleassist_services.operator_console.web import (
    CLOSE_SIGNED_OUT,
    Sessions,
    WebOptions,
    allowed_hosts_for,
    create_app,
    session_cookie_name,
)

with warnings.catch_warnings():
    warnings.simplefilter("ignore", DeprecationWarning)  # starlette's note on httpx2 (not installed here)
    from starlette.testclient import TestClient

pytestmark = pytest.mark.filterwarnings("ignore:Using .httpx. with .starlette.testclient. is deprecated")

TOKEN = "test-console-auth-token-0b7f3e"
BASE = "http://127.0.0.1:8080"
ORIGIN = {"Origin": BASE}
COOKIE = session_cookie_name(8080)

# Every route of the console's API except /api/session: (method, path, JSON body).
API_CALLS = [
    ("GET", "/api/status", None),  # the state the page shows (the arm's pose, the model)
    ("GET", "/api/models", None),  # model-training's models, read with the console's token
    ("GET", "/api/models/planar-ndt/versions/1/plot.png", None),  # a trained version's figure
    ("GET", "/api/demonstrations", None),  # recorded demonstrations
    ("PUT", "/api/active-model", {"model_id": "other-robot", "version": None}),  # switch the model
    ("DELETE", "/api/active-model", None),  # clear it
    ("POST", "/api/recording/start", {"name": "x"}),  # recording
    ("POST", "/api/recording/stop", {}),
    ("POST", "/api/recording/upload", {}),
    ("POST", "/api/training-jobs", {"model_id": "m", "demonstrations": ["d"]}),  # a training
    ("GET", "/api/training-jobs/abc", None),  # follow one
    ("POST", "/api/demonstrations/files", {}),  # a file upload (multipart; refused before model-training here)
    ("GET", "/api/session-recording", None),  # the session recording's state
    ("POST", "/api/session-recording/start", {}),  # record the session to MCAP
    ("POST", "/api/session-recording/stop", {}),
    ("GET", "/api/session-recordings/session-20260101T000000Z.mcap", None),  # download a finished one
]


def make_client(token: str | None = TOKEN, web_host: str = "127.0.0.1", base_url: str = BASE,
                upstream: TrainingClient | None = None, **options: Any) -> tuple[TestClient, Teleop]:
    teleop = Teleop(Keys("console-auth"))
    app = create_app(teleop, upstream, WebOptions(viser_port=9, sign_in_token=token,
                                                  allowed_hosts=allowed_hosts_for(web_host), **options))
    return TestClient(app, base_url=base_url), teleop


def test_the_calls_cover_every_api_route_and_method():
    client, _ = make_client()
    routes = {(route.path, method) for route in client.app.routes
              if isinstance(route, Route) and route.path.startswith("/api/") and route.path != "/api/session"
              for method in route.methods - {"HEAD"}}
    covered = {(route.path, method) for method, path, _ in API_CALLS for route in client.app.routes
               if isinstance(route, Route) and route.path_regex.fullmatch(path) and method in route.methods}
    assert routes - covered == set(), "add these console calls to API_CALLS"
    assert {"PUT", "DELETE"} <= {m for p, m in covered if p == "/api/active-model"}


def test_bound_to_every_address_the_console_still_needs_the_session():
    """--web-host 0.0.0.0: any Host name is accepted, from any client address; nothing is open without the
    session (the TestClient's client address is not a loopback one)."""
    lan = "http://192.168.1.20:8080"
    client, _ = make_client(web_host="0.0.0.0", base_url=lan)
    assert allowed_hosts_for("0.0.0.0") == ("*",)
    origin = {"Origin": lan}
    for method, path, body in API_CALLS:
        response = call(client, method, path, body, headers=origin)
        assert response.status_code == 401, (method, path, response.text)
    with pytest.raises(WebSocketDisconnect) as closed, client.websocket_connect("ws://192.168.1.20:8080/ws",
                                                                                headers=origin):
        pass
    assert closed.value.code == 1008
    assert client.post("/api/session", json={"token": TOKEN + "x"}, headers=origin).status_code == 401
    assert client.post("/api/session", json={"token": TOKEN}, headers=origin).status_code == 200
    for method, path, body in API_CALLS:
        assert call(client, method, path, body, headers=origin).status_code in (200, 404, 409, 503), (method, path)


def call(client: TestClient, method: str, path: str, body: dict | None, **kwargs):
    return client.request(method, path, json=body, **kwargs) if body is not None else \
        client.request(method, path, **kwargs)


def test_without_a_session_every_call_is_refused_and_health_stays_open():
    client, _ = make_client()
    for method, path, body in API_CALLS:
        response = call(client, method, path, body, headers=ORIGIN)
        assert response.status_code == 401, (method, path, response.text)
        assert "sign in first" in response.json()["detail"]
    assert client.get("/healthz").json()["status"] == "ok"
    assert client.get("/").status_code == 200  # the page itself, with its sign-in form
    assert 'id="signin-form"' in client.get("/").text
    assert client.get("/api/session").json() == {"signed_in": False, "enabled": True}
    with pytest.raises(WebSocketDisconnect) as closed, client.websocket_connect("ws://127.0.0.1:8080/ws",
                                                                                headers=ORIGIN):
        pass
    assert (closed.value.code, closed.value.reason) == (1008, "sign in first")


def test_sign_in_refuses_wrong_tokens_and_other_sites():
    client, _ = make_client()
    wrong = client.post("/api/session", json={"token": TOKEN + "x"}, headers=ORIGIN)
    assert wrong.status_code == 401 and wrong.json()["detail"] == "wrong token" and COOKIE not in wrong.cookies
    assert client.post("/api/session", json={"token": TOKEN[:-1]}).status_code == 401  # a prefix
    missing = client.post("/api/session", json={})
    assert missing.status_code == 422 and "token must be a non-empty string" in missing.json()["detail"]
    form = client.post("/api/session", content=f"token={TOKEN}".encode(),
                       headers={"Content-Type": "application/x-www-form-urlencoded"})
    assert form.status_code == 415  # a cross-site form cannot sign anyone in
    other = client.post("/api/session", json={"token": TOKEN}, headers={"Origin": "http://evil.example"})
    assert other.status_code == 403 and other.json()["detail"] == "cross-origin request refused"
    assert client.get("/api/status").status_code == 401


def test_a_signed_in_page_is_served_until_it_signs_out():
    client, teleop = make_client()
    signed = client.post("/api/session", json={"token": TOKEN}, headers=ORIGIN)
    assert signed.status_code == 200 and signed.json()["signed_in"] is True
    header = signed.headers["set-cookie"]
    assert header.startswith(f"{COOKIE}=") and "HttpOnly" in header and "SameSite=strict" in header
    assert "Path=/" in header and TOKEN not in header  # a session, not the token
    value = client.cookies[COOKIE]
    assert client.get("/api/session").json()["signed_in"] is True
    for method, path, body in API_CALLS:
        response = call(client, method, path, body, headers=ORIGIN)
        # Past the sign-in: what the console answers without model-training, an arm state or a recording.
        assert response.status_code in (200, 404, 409, 503), (method, path, response.text)
    assert client.get("/api/status").json()["space"] is None
    with client.websocket_connect("ws://127.0.0.1:8080/ws", headers=ORIGIN) as ws:
        hello = ws.receive_json()
        assert hello["type"] == "hello" and len(hello["viewer_token"]) >= 16
        ws.send_text('{"type": "input", "twist": [0, 0, 0, 0, 0, 1], "deadman": true, "source": "keyboard"}')
        deadline = time.monotonic() + 10.0
        while teleop.inputs.latest(hello["client"]) is None and time.monotonic() < deadline:
            time.sleep(0.01)
        assert teleop.inputs.latest(hello["client"]) is not None
        # Signing out (here from the same browser) closes the open page's channel and drops its input.
        out = client.delete("/api/session", headers=ORIGIN)
        assert out.json()["signed_in"] is False and COOKIE not in client.cookies
        with pytest.raises(WebSocketDisconnect) as closed:
            while True:
                ws.receive_json()
        assert closed.value.code == CLOSE_SIGNED_OUT
    assert teleop.inputs.latest(hello["client"]) is None
    # The old cookie, replayed, is revoked.
    client.cookies.set(COOKIE, value)
    replay = client.get("/api/status")
    assert replay.status_code == 401


def test_forged_expired_and_foreign_sessions_are_refused():
    now = [1_800_000_000.0]
    sessions = Sessions(TOKEN, max_age_s=3600.0, clock=lambda: now[0])
    value = sessions.sign_in(TOKEN)
    assert value is not None and sessions.check(value) is not None
    issued, nonce, mac = value.split(".")
    cases = [
        f"{int(issued) + 1}.{nonce}.{mac}",  # a later issue time under the old MAC
        f"{issued}.{nonce}x.{mac}",  # another nonce
        f"{issued}.{nonce}.{mac[:-1]}A" if not mac.endswith("A") else f"{issued}.{nonce}.{mac[:-1]}B",  # MAC bit
        f"{issued}.{nonce}",  # no MAC
        "", "a.b.c", "1.2.3.4", "x" * 500,  # malformed
        Sessions("another-token-for-another-console").sign_in("another-token-for-another-console"),
    ]
    for forged in cases:
        assert sessions.check(forged) is None, forged
    now[0] += 3599.0
    assert sessions.check(value) is not None
    now[0] += 2.0
    assert sessions.check(value) is None, "expired"
    assert Sessions(None).sign_in("") is None and Sessions(None).check(value) is None


def test_without_a_token_nobody_can_sign_in():
    client, _ = make_client(token=None)
    refused = client.post("/api/session", json={"token": TOKEN})
    assert refused.status_code == 401 and "started without TELEASSIST_API_TOKEN" in refused.json()["detail"]
    assert client.get("/api/status").status_code == 401


def test_a_file_upload_is_guarded_and_capped(tmp_path):
    """The upload route: 401 without a session, 403 from another site, 413 beyond the cap (before model-training,
    here unreachable, is asked), 415 for a body that is not multipart; the session recordings likewise."""
    upstream = TrainingClient("http://127.0.0.1:9", TOKEN, timeout_s=1.0)
    client, _ = make_client(upstream=upstream, max_upload_bytes=4096, recordings_dir=tmp_path)
    files = {"file": ("session.mcap", b"\x89MCAP0\r\n" + b"\0" * 8192, "application/octet-stream")}
    assert client.post("/api/demonstrations/files", files=files, headers=ORIGIN).status_code == 401
    assert client.post("/api/session-recording/start", headers=ORIGIN).status_code == 401
    assert client.post("/api/session", json={"token": TOKEN}, headers=ORIGIN).status_code == 200
    evil = {"Origin": "http://evil.example"}
    for path in ("/api/demonstrations/files", "/api/session-recording/start"):
        other = client.post(path, files=files, headers=evil)
        assert other.status_code == 403 and other.json()["detail"] == "cross-origin request refused"
    large = client.post("/api/demonstrations/files", files=files, headers=ORIGIN)
    assert large.status_code == 413 and large.json()["detail"] == "the upload is larger than 4096 bytes"
    json_body = client.post("/api/demonstrations/files", json={"file": "x"}, headers=ORIGIN)
    assert json_body.status_code == 415 and "multipart/form-data" in json_body.json()["detail"]
    no_file = client.post("/api/demonstrations/files", data={"tool": "/tool_pose"}, files={"x": ("a", b"1")},
                          headers=ORIGIN)
    assert no_file.status_code == 422 and no_file.json()["detail"].startswith("file: ")
    unreachable = client.post("/api/demonstrations/files", files={"file": ("a.json", b"{}", "application/json")},
                              headers=ORIGIN)
    assert unreachable.status_code == 502 and "unreachable" in unreachable.json()["detail"]
    # No Zenoh session in this app: recording is refused, nothing is written, names are checked.
    refused = client.post("/api/session-recording/start", headers=ORIGIN)
    assert refused.status_code == 503 and "Zenoh session" in refused.json()["detail"]
    assert client.get("/api/session-recording").json()["not_granted"] == [Keys("console-auth").operator_command]
    assert client.get("/api/session-recordings/..%2Fsecret.mcap").status_code == 404
    assert list(tmp_path.iterdir()) == []
