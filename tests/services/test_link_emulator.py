"""The link emulator over real sockets: delay, jitter, rate cap, stall and cut measured, then two Zenoh routers.

Times are link times (``LinkEmulator.now_s``, s since the relay started), stamped in the test's own event loop
when a line is written and when the upstream server or the client reads it back.
"""

from __future__ import annotations

import asyncio
import json
import logging
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
import zenoh

from teleassist.link import LinkProfile
from teleassist_services.link_emulator import LinkEmulator, run

REPO = Path(__file__).resolve().parents[2]
LINE_LIMIT = 1 << 22  # the longest line the test's streams read, in bytes
TOLERANCE_S = 0.02  # late wake-ups on a loaded machine: every measured time may be this much later, in s
logger = logging.getLogger(__name__)  # the measured figures (pytest -o log_cli=true -o log_cli_level=INFO)


class Stamper:
    """An upstream server that stamps each line it reads with the link time and echoes it back."""

    def __init__(self) -> None:
        self.link: LinkEmulator | None = None
        self.arrivals: list[tuple[float, bytes]] = []
        self.resets: list[float] = []
        self.handlers: set[asyncio.Task[None]] = set()

    async def handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.handlers.add(asyncio.current_task())
        try:
            while line := await reader.readline():
                self.arrivals.append((self.link.now_s(), line))
                writer.write(line)
                await writer.drain()
        except ConnectionResetError:
            self.resets.append(self.link.now_s())
        writer.close()


async def _with_link(profile: LinkProfile, body: Callable[[LinkEmulator, Stamper], object]) -> object:
    stamper = Stamper()
    server = await asyncio.start_server(stamper.handle, "127.0.0.1", 0, limit=LINE_LIMIT)
    async with server:
        async with LinkEmulator(profile, ("127.0.0.1", server.sockets[0].getsockname()[1])) as link:
            stamper.link = link
            result = await body(link, stamper)
        await asyncio.wait(stamper.handlers, timeout=2.0)  # they see the link's connections close
    return result


async def _send_lines(link: LinkEmulator, n_lines: int, period_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Write ``n_lines`` lines every ``period_s`` through the link; (sent, echoed) link times, one row per line."""
    reader, writer = await asyncio.open_connection("127.0.0.1", link.port)
    sent, echoed = [], []

    async def read_back() -> None:
        for _ in range(n_lines):
            await reader.readline()
            echoed.append(link.now_s())

    reading = asyncio.create_task(read_back())
    next_s = link.now_s()
    for i in range(n_lines):
        await asyncio.sleep(max(0.0, next_s - link.now_s()))
        writer.write(b"%d\n" % i)
        sent.append(link.now_s())
        next_s += period_s
    await asyncio.wait_for(reading, 10.0)
    writer.close()
    return np.array(sent), np.array(echoed)


def _arrived(stamper: Stamper, n_lines: int) -> np.ndarray:
    assert [line for _, line in stamper.arrivals] == [b"%d\n" % i for i in range(n_lines)]  # all, in order
    return np.array([t for t, _ in stamper.arrivals])


def test_delay_per_direction_is_measured_as_configured():
    async def body(link: LinkEmulator, stamper: Stamper) -> tuple[np.ndarray, np.ndarray]:
        sent, echoed = await _send_lines(link, 40, 0.05)
        arrived = _arrived(stamper, 40)
        return arrived - sent, echoed - arrived

    forward, back = asyncio.run(_with_link(LinkProfile(delay_s=0.3, return_delay_s=0.2), body))
    for delays, delay_s in ((forward, 0.3), (back, 0.2)):
        logger.info("delay %.3f s measured %.4f s mean, %.4f-%.4f s over %d lines", delay_s, delays.mean(),
                    delays.min(), delays.max(), delays.size)
        assert delays.min() >= delay_s - 1e-3, delays
        assert delays.max() <= delay_s + TOLERANCE_S, delays
        assert abs(delays.mean() - delay_s) < 5e-3, delays  # 0.3 s +- a few ms over 40 one-way trips


def test_jitter_stays_within_its_bounds_and_keeps_the_order():
    async def body(link: LinkEmulator, stamper: Stamper) -> np.ndarray:
        sent, _ = await _send_lines(link, 60, 0.02)
        return _arrived(stamper, 60) - sent  # _arrived checks the order

    delays = asyncio.run(_with_link(LinkProfile(delay_s=0.2, jitter_s=0.05, seed=1), body))
    logger.info("delay 0.2 s +- 0.05 s measured %.4f-%.4f s", delays.min(), delays.max())
    assert delays.min() >= 0.15 - 1e-3, delays
    assert delays.max() <= 0.25 + TOLERANCE_S, delays
    assert delays.max() - delays.min() > 0.06, delays  # the jitter is there


def test_rate_cap_is_measured_within_ten_percent(caplog: pytest.LogCaptureFixture):
    n_bytes, rate_bps, delay_s = 2_000_000, 1_000_000.0, 0.05

    async def body(link: LinkEmulator, stamper: Stamper) -> tuple[float, float, object]:
        reader, writer = await asyncio.open_connection("127.0.0.1", link.port, limit=LINE_LIMIT)
        start_s = link.now_s()
        writer.write(b"x" * (n_bytes - 1) + b"\n")
        await writer.drain()
        await asyncio.sleep(0.05)
        queue_delay_s = link.counters().forward.queue_delay_s  # the link's backlog, 2 s when written
        await asyncio.wait_for(reader.readline(), 10.0)
        arrived_s = stamper.arrivals[0][0]
        writer.close()
        return n_bytes / (arrived_s - start_s - delay_s), queue_delay_s, link.counters()

    with caplog.at_level(logging.INFO, logger="teleassist.link"):
        measured_bps, queue_delay_s, counters = asyncio.run(
            _with_link(LinkProfile(delay_s=delay_s, rate_bps=rate_bps), body))
    logger.info("rate cap %.0f B/s measured %.0f B/s; queue delay %.3f s after the write", rate_bps, measured_bps,
                queue_delay_s)
    assert measured_bps == pytest.approx(rate_bps, rel=0.1)
    assert queue_delay_s == pytest.approx(n_bytes / rate_bps - 0.05, abs=0.1)
    assert counters.forward.bytes_in == counters.forward.bytes_out == n_bytes
    assert counters.back.bytes_out == n_bytes  # the echo, at the same cap
    assert counters.forward.chunks >= n_bytes / 16384
    logged = [r.getMessage() for r in caplog.records if r.getMessage().startswith("link: ->")]
    assert len(logged) >= 3, logged  # once per second over 4 s
    assert f"-> {n_bytes} B" in logged[-1], logged


def test_bytes_per_second_are_counted_and_logged(caplog: pytest.LogCaptureFixture):
    """A stream of 50 lines of 1000 B per second: the relay's figure, per direction, is 50 000 B/s."""
    line_bytes, rate_hz, duration_s = 1000, 50.0, 3.5

    async def body(link: LinkEmulator, stamper: Stamper) -> list[tuple[float, float]]:
        reader, writer = await asyncio.open_connection("127.0.0.1", link.port)
        figures = []

        async def read_back() -> None:
            while await reader.readline():
                pass

        reading = asyncio.create_task(read_back())
        next_s = link.now_s()
        n_lines = int(duration_s * rate_hz)
        for i in range(n_lines):
            await asyncio.sleep(max(0.0, next_s - link.now_s()))
            writer.write(b"x" * (line_bytes - 1) + b"\n")
            next_s += 1.0 / rate_hz
            if i % int(rate_hz) == 0 and i >= 2 * rate_hz:  # after two log periods
                counters = link.counters()
                figures.append((counters.forward.bytes_per_s, counters.back.bytes_per_s))
        writer.close()
        reading.cancel()
        return figures

    with caplog.at_level(logging.INFO, logger="teleassist.link"):
        figures = asyncio.run(_with_link(LinkProfile(delay_s=0.01), body))
    expected = line_bytes * rate_hz
    logger.info("bytes per second %s, %.0f B/s sent", figures, expected)
    assert figures
    for forward, back in figures:
        assert forward == pytest.approx(expected, rel=0.2)
        assert back == pytest.approx(expected, rel=0.2)  # the echo
    logged = [r.getMessage() for r in caplog.records if r.getMessage().startswith("link: ->")]
    rates = [float(m) for line in logged[1:3] for m in re.findall(r"([0-9]+) B/s", line)]
    assert rates and all(r == pytest.approx(expected, rel=0.2) for r in rates), logged


def test_stall_holds_the_bytes_then_releases_them():
    stall_at_s, stall_s, delay_s = 0.5, 1.0, 0.1

    async def body(link: LinkEmulator, stamper: Stamper) -> tuple[np.ndarray, np.ndarray]:
        sent, _ = await _send_lines(link, 50, 0.05)
        return sent, _arrived(stamper, 50)

    sent, arrived = asyncio.run(_with_link(LinkProfile(delay_s=delay_s, stalls=((stall_at_s, stall_s),)), body))
    held = (sent > stall_at_s + 0.01) & (sent < stall_at_s + stall_s - 0.01)
    free = (sent < stall_at_s - 0.01) | (sent > stall_at_s + stall_s + 0.01)
    assert held.sum() >= 15 and free.sum() >= 25
    release_s = stall_at_s + stall_s + delay_s
    logger.info("stall (0.5 s, 1.0 s): held lines arrived %.4f-%.4f s (release %.1f s), longest gap %.4f s",
                arrived[held].min(), arrived[held].max(), release_s, np.diff(arrived).max())
    assert np.all((arrived[held] >= release_s - 1e-3) & (arrived[held] <= release_s + TOLERANCE_S)), arrived[held]
    np.testing.assert_allclose(arrived[free] - sent[free], delay_s, atol=TOLERANCE_S)
    assert np.diff(arrived).max() == pytest.approx(stall_s, abs=0.06)  # the receiver saw nothing for ~ the stall


def test_cut_resets_connections_refuses_new_ones_then_accepts_again():
    cut_at_s, cut_s = 0.5, 1.0

    async def body(link: LinkEmulator, stamper: Stamper) -> tuple[float, list[float], list[float], float, list]:
        reader, writer = await asyncio.open_connection("127.0.0.1", link.port)
        try:
            await asyncio.wait_for(reader.read(), 2.0)
            pytest.fail("the cut did not reset the connection")
        except ConnectionResetError:
            reset_s = link.now_s()
        refused, accepted = [], []
        while not accepted:
            attempt_s = link.now_s()
            try:
                reader, writer = await asyncio.open_connection("127.0.0.1", link.port)
                accepted.append(link.now_s())
            except ConnectionRefusedError:
                refused.append(attempt_s)
                await asyncio.sleep(0.01)
        writer.write(b"after\n")
        assert await asyncio.wait_for(reader.readline(), 2.0) == b"after\n"
        round_trip_s = link.now_s() - accepted[0]
        writer.close()
        assert link.counters().reset == 1 and link.counters().connections == 2
        return reset_s, refused, accepted, round_trip_s, stamper.resets

    reset_s, refused, accepted, round_trip_s, stamper_resets = asyncio.run(
        _with_link(LinkProfile(delay_s=0.05, cuts=((cut_at_s, cut_s),)), body))
    logger.info("cut (0.5 s, 1.0 s): reset at %.4f s (upstream %.4f s), %d connects refused %.4f-%.4f s, "
                "accepted at %.4f s", reset_s, stamper_resets[0], len(refused), refused[0], refused[-1],
                accepted[0])
    assert cut_at_s <= reset_s <= cut_at_s + TOLERANCE_S
    assert len(stamper_resets) == 1 and cut_at_s <= stamper_resets[0] <= cut_at_s + TOLERANCE_S  # upstream too
    # the relay listens again when its timer fires, on a busy machine up to TOLERANCE_S after the cut's end
    assert len(refused) > 20 and refused[0] <= cut_at_s + TOLERANCE_S and refused[-1] < cut_at_s + cut_s + TOLERANCE_S
    assert cut_at_s + cut_s <= accepted[0] <= cut_at_s + cut_s + TOLERANCE_S
    assert round_trip_s == pytest.approx(0.1, abs=TOLERANCE_S)


def test_cli_relays_with_delay_and_stops_on_sigterm(free_port: int):
    with socket.create_server(("127.0.0.1", 0)) as upstream:
        upstream_port = upstream.getsockname()[1]

        def echo_once() -> None:
            conn, _ = upstream.accept()
            with conn:
                conn.sendall(conn.recv(100))

        threading.Thread(target=echo_once, daemon=True).start()
        link = subprocess.Popen(
            [sys.executable, "-m", "teleassist_services.cli", "link", "--listen", f"127.0.0.1:{free_port}",
             "--upstream", f"127.0.0.1:{upstream_port}", "--delay-s", "0.1"],
            cwd=REPO, stderr=subprocess.PIPE, text=True, env={**os.environ, "OPENBLAS_NUM_THREADS": "1"})
        try:
            deadline = time.monotonic() + 20.0
            while True:
                try:
                    client = socket.create_connection(("127.0.0.1", free_port))
                    break
                except ConnectionRefusedError:
                    assert time.monotonic() < deadline and link.poll() is None, "the link did not start"
                    time.sleep(0.05)
            with client:
                start = time.monotonic()
                client.sendall(b"ping")
                assert client.recv(100) == b"ping"
                assert time.monotonic() - start >= 0.2  # 0.1 s each way
        finally:
            link.send_signal(signal.SIGTERM)
            _, stderr = link.communicate(timeout=10)
    assert link.returncode == 0, stderr
    assert f"link 127.0.0.1:{free_port} -> 127.0.0.1:{upstream_port}: delay 0.1 s" in stderr
    assert "link stopped" in stderr


@pytest.mark.parametrize(("argv", "match"), [
    (["--cut", "5"], r"--cut: expected AT_S:DURATION_S in seconds, e.g. 10:2.5, got '5'"),  # no duration
    (["--listen", "localhost:x"], r"--listen: expected HOST:PORT or PORT"),  # port not a number
    (["--delay-s", "0.1", "--jitter-s", "0.2"], r"jitter_s=0.2 exceeds the delay"),  # profile rejected
])
def test_cli_rejects(argv: list[str], match: str, capsys: pytest.CaptureFixture[str]):
    with pytest.raises(SystemExit) as exit_info:
        run(["--upstream", "127.0.0.1:7447", *argv])
    assert exit_info.value.code == 2
    assert re.search(match, capsys.readouterr().err)


class LinkThread:
    """A :class:`LinkEmulator` on its own event loop in a thread, for tests whose other parts block."""

    def __init__(self, profile: LinkProfile, upstream_port: int) -> None:
        self.link = LinkEmulator(profile, ("127.0.0.1", upstream_port))
        self._ready = threading.Event()
        self._thread = threading.Thread(target=asyncio.run, args=(self._serve(),), daemon=True)

    async def _serve(self) -> None:
        self._stop = asyncio.Event()
        self._loop = asyncio.get_running_loop()
        async with self.link:
            self._ready.set()
            await self._stop.wait()

    def __enter__(self) -> LinkEmulator:
        self._thread.start()
        assert self._ready.wait(5.0), "the link did not start"
        return self.link

    def __exit__(self, *exc: object) -> None:
        self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(5.0)


@pytest.fixture
def router_factory() -> Iterator[Callable[..., subprocess.Popen[str]]]:
    """``router_factory(*argv)``: ``python -m teleassist_services.zenoh_router *argv``, stopped (SIGTERM) at
    teardown."""
    routers: list[subprocess.Popen[str]] = []

    def start(*argv: str) -> subprocess.Popen[str]:
        routers.append(subprocess.Popen([sys.executable, "-m", "teleassist_services.zenoh_router", *argv], cwd=REPO,
                                        text=True, stderr=subprocess.PIPE,
                                        env={**os.environ, "OPENBLAS_NUM_THREADS": "1"}))
        return routers[-1]

    yield start
    for router in reversed(routers):
        router.send_signal(signal.SIGTERM)
        try:
            router.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            router.kill()
            router.communicate()


def test_two_zenoh_routers_see_the_delay_and_reconnect_after_a_cut(
    free_port_factory: Callable[[], int], zenoh_session_factory: Callable[..., zenoh.Session],
    router_factory: Callable[..., subprocess.Popen[str]], listening_ports: Callable[[int], set[int]],
    tmp_path: Path,
):
    """Operator side: publisher -> router 2 -> link -> router 1 -> subscriber, robot side."""
    delay_s, cut_at_s, cut_s = 0.3, 10.0, 2.0
    robot_port, operator_port = free_port_factory(), free_port_factory()
    config = tmp_path / "operator-router.json5"

    def wait_listening(router: subprocess.Popen[str], port: int) -> None:
        deadline = time.monotonic() + 30.0
        while port not in listening_ports(router.pid):
            assert time.monotonic() < deadline and router.poll() is None, f"no router on port {port}"
            time.sleep(0.05)

    wait_listening(router_factory("--listen", f"tcp/127.0.0.1:{robot_port}"), robot_port)  # else the link
    # would reset the operator router's first connection, and Zenoh would back off before trying again
    with LinkThread(LinkProfile(delay_s=delay_s, cuts=((cut_at_s, cut_s),)), robot_port) as link:
        config.write_text(json.dumps({
            "mode": "router", "listen": {"endpoints": [f"tcp/127.0.0.1:{operator_port}"]},
            "connect": {"endpoints": [f"tcp/127.0.0.1:{link.port}"]},
            "scouting": {"multicast": {"enabled": False}},
        }))
        wait_listening(router_factory("--config", str(config)), operator_port)
        arrivals: list[tuple[float, float]] = []  # (sent, arrived) in link time
        subscriber_session = zenoh_session_factory(connect=[robot_port], mode="client")
        subscriber = subscriber_session.declare_subscriber(  # noqa: F841 (kept open)
            "test/link", lambda s: arrivals.append((float(s.payload.to_string()), link.now_s())))
        publisher = zenoh_session_factory(connect=[operator_port], mode="client").declare_publisher("test/link")
        accepted_s = []  # when the link accepted each connection, in link time
        while link.now_s() < cut_at_s + cut_s + 30.0 and sum(t > cut_at_s + cut_s for t, _ in arrivals) < 20:
            publisher.put(repr(link.now_s()))
            time.sleep(0.05)
            accepted_s += [link.now_s()] * (link.counters().connections - len(accepted_s))
        counters = link.counters()
    sent, arrived = np.array(arrivals).T
    assert sent[0] < cut_at_s - 2.0, "the routers took too long to connect through the link"
    before, after = sent < cut_at_s, sent > cut_at_s + cut_s
    delays = (arrived - sent)[before & (sent > sent[0] + 0.5)]  # once the routes have settled
    assert delays.size > 20
    assert delays.min() >= delay_s - 1e-3 and delays.mean() == pytest.approx(delay_s, abs=0.02), delays
    assert not np.any((arrived > cut_at_s + TOLERANCE_S) & (arrived < cut_at_s + cut_s))  # nothing while cut
    assert counters.reset == 1 and counters.connections == len(accepted_s) == 2
    reconnect_s = accepted_s[1] - (cut_at_s + cut_s)
    first_put_s = sent[after][0] - (cut_at_s + cut_s)  # the first put to get through after the cut
    logger.info(
        "routers connected through the link at %.2f s (first put through); after the cut, the link accepted "
        "again %.2f s and the first put got through %.2f s after it ended; delay %.4f s mean, %.4f s max over "
        "%d puts", sent[0], reconnect_s, first_put_s, delays.mean(), delays.max(), delays.size)
    assert 0 <= reconnect_s < first_put_s < 15.0
    np.testing.assert_allclose((arrived - sent)[after][5:], delay_s, atol=0.05)
