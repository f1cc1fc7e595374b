"""The HTTP servers' limits on a real uvicorn server (in a thread, on a free port) with raw sockets: half-sent
requests and silent connections are closed after the header timeout while the server goes on answering; idle
kept-alive connections are closed; oversized headers are refused."""

from __future__ import annotations

import selectors
import socket
import threading
import time
from collections.abc import Iterator

import httpx
import pytest
import uvicorn
from starlette.applications import Starlette
from starlette.responses import PlainTextResponse
from starlette.routing import Route

from teleassist.http_server import HttpLimits, uvicorn_options

HEADER_TIMEOUT_S = 1.0
KEEP_ALIVE_S = 0.5
BOUND_S = 15.0  # bound of every wait (a correctness bound on a busy machine, not a speed claim)


async def hello(request) -> PlainTextResponse:
    return PlainTextResponse("hello")


@pytest.fixture
def server(free_port_factory) -> Iterator[int]:
    port = free_port_factory()
    limits = HttpLimits(header_timeout_s=HEADER_TIMEOUT_S, keep_alive_timeout_s=KEEP_ALIVE_S,
                        max_header_bytes=4096, max_connections=2000)
    app = Starlette(routes=[Route("/", hello)])
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_config=None, lifespan="off",
                                           **uvicorn_options(limits)))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + BOUND_S
    while not server.started and time.monotonic() < deadline:
        time.sleep(0.01)
    assert server.started
    yield port
    server.should_exit = True
    thread.join(BOUND_S)


def connect(port: int) -> socket.socket:
    sock = socket.create_connection(("127.0.0.1", port), timeout=BOUND_S)
    return sock


def closed_after(socks: list[socket.socket], start: float) -> list[float]:
    """Seconds from ``start`` until the server closed each of ``socks`` (read until EOF; all within BOUND_S of
    ``start``, else the test fails then rather than waiting on each socket in turn)."""
    times: dict[socket.socket, float] = {}
    with selectors.DefaultSelector() as selector:
        for sock in socks:
            sock.setblocking(False)
            selector.register(sock, selectors.EVENT_READ)
        while len(times) < len(socks):
            left = start + BOUND_S - time.monotonic()
            assert left > 0, f"{len(socks) - len(times)} of {len(socks)} connections still open after {BOUND_S} s"
            for key, _ in selector.select(timeout=left):
                sock = key.fileobj
                try:
                    data = sock.recv(4096)
                except BlockingIOError:
                    continue
                except ConnectionResetError:
                    data = b""
                if not data:
                    times[sock] = time.monotonic() - start
                    selector.unregister(sock)
    return [times[sock] for sock in socks]


def test_half_sent_requests_are_closed_and_the_server_still_answers(server: int) -> None:
    port = server
    start = time.monotonic()
    half = [connect(port) for _ in range(100)]
    for sock in half[:50]:
        sock.sendall(b"GET / HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Slow: ")  # headers never finished
    for sock in half[50:75]:
        sock.sendall(b"GET /hel")  # half a request line
    # the other 25 send nothing at all
    # Meanwhile the server answers others.
    assert httpx.get(f"http://127.0.0.1:{port}/", timeout=BOUND_S).text == "hello"
    try:
        times = closed_after(half, start)
    finally:
        for sock in half:
            sock.close()
    assert min(times) >= HEADER_TIMEOUT_S * 0.9, "closed before the header timeout"
    assert httpx.get(f"http://127.0.0.1:{port}/", timeout=BOUND_S).text == "hello"


def test_a_dribbling_client_is_closed_although_it_keeps_sending(server: int) -> None:
    sock = connect(server)
    start = time.monotonic()
    sock.sendall(b"GET / HTTP/1.1\r\nHost: 127.0.0.1\r\n")
    closed = False
    while time.monotonic() - start < BOUND_S:
        try:
            sock.sendall(b"X-A: b\r\n")  # a header line every 0.1 s, never the blank line
        except (BrokenPipeError, ConnectionResetError):
            closed = True
            break
        time.sleep(0.1)
    sock.close()
    assert closed, f"still open after {BOUND_S} s of dribbled headers"
    assert time.monotonic() - start >= HEADER_TIMEOUT_S * 0.9


def test_kept_alive_connections_serve_then_close_when_idle(server: int) -> None:
    sock = connect(server)
    for i in range(3):  # complete requests on one connection, each well within the keep-alive timeout
        if i:
            time.sleep(KEEP_ALIVE_S / 4)
        sock.sendall(b"GET / HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
        reply = b""
        while not reply.endswith(b"hello"):
            reply += sock.recv(4096)
        start = time.monotonic()
        assert reply.startswith(b"HTTP/1.1 200")
    assert closed_after([sock], start)[0] >= KEEP_ALIVE_S * 0.9
    sock.close()


def test_oversized_headers_are_refused(server: int) -> None:
    sock = connect(server)
    sock.sendall(b"GET / HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Big: " + b"a" * 8000)  # over 4096, not finished
    reply = b""
    while b"\r\n\r\n" not in reply:
        chunk = sock.recv(4096)
        if not chunk:
            break
        reply += chunk
    sock.close()
    assert reply.startswith(b"HTTP/1.1 400"), reply[:200]


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"header_timeout_s": 0.0}, r"header_timeout_s must be in \(0, 3600\) s, got 0.0"),  # no timeout
        ({"keep_alive_timeout_s": float("inf")}, r"keep_alive_timeout_s must be in \(0, 3600\) s"),  # forever
        ({"max_header_bytes": 10}, "max_header_bytes must be in 1024..1048576, got 10"),  # too small for a request
        ({"max_connections": 0}, "max_connections must be in 1..65536, got 0"),
    ],
)
def test_limits_are_checked(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        HttpLimits(**kwargs)
