"""The link emulator over real sockets: delay, jitter, rate cap, stall and cut measured, then two Zenoh routers.

Times are link times (``LinkEmulator.now_s``, s since the relay started), stamped in the test's own event loop
when a line is written and when the upstream server or the client reads it back.
"""

from __future__ import annotations

import asyncio
import logging
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from services.link_emulator import LinkEmulator, run
from teleassist.link import LinkProfile

REPO = Path(__file__).resolve().parents[2]
LINE_LIMIT = 1 << 22  # the longest line the test's streams read, in bytes
TOLERANCE_S = 0.02  # late wake-ups on a loaded machine: every measured time may be this much later, in s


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
        assert delays.min() >= delay_s - 1e-3, delays
        assert delays.max() <= delay_s + TOLERANCE_S, delays
        assert abs(delays.mean() - delay_s) < 5e-3, delays  # 0.3 s +- a few ms over 40 one-way trips


def test_jitter_stays_within_its_bounds_and_keeps_the_order():
    async def body(link: LinkEmulator, stamper: Stamper) -> np.ndarray:
        sent, _ = await _send_lines(link, 60, 0.02)
        return _arrived(stamper, 60) - sent  # _arrived checks the order

    delays = asyncio.run(_with_link(LinkProfile(delay_s=0.2, jitter_s=0.05, seed=1), body))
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
    assert measured_bps == pytest.approx(rate_bps, rel=0.1)
    assert queue_delay_s == pytest.approx(n_bytes / rate_bps - 0.05, abs=0.1)
    assert counters.forward.bytes_in == counters.forward.bytes_out == n_bytes
    assert counters.back.bytes_out == n_bytes  # the echo, at the same cap
    assert counters.forward.chunks >= n_bytes / 16384
    logged = [r.getMessage() for r in caplog.records if r.getMessage().startswith("link: ->")]
    assert len(logged) >= 3, logged  # once per second over 4 s
    assert f"-> {n_bytes} B" in logged[-1], logged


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
    assert np.all((arrived[held] >= release_s - 1e-3) & (arrived[held] <= release_s + TOLERANCE_S)), arrived[held]
    np.testing.assert_allclose(arrived[free] - sent[free], delay_s, atol=TOLERANCE_S)
    assert np.diff(arrived).max() == pytest.approx(stall_s, abs=0.06)  # the receiver saw nothing for ~ the stall


def test_cut_resets_connections_refuses_new_ones_then_accepts_again():
    cut_at_s, cut_s = 0.5, 1.0

    async def body(link: LinkEmulator, stamper: Stamper) -> tuple[float, list[float], list[float], float]:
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
        return reset_s, refused, accepted, round_trip_s

    stamper_resets: list[float] = []

    async def body_and_resets(link: LinkEmulator, stamper: Stamper) -> object:
        result = await body(link, stamper)
        stamper_resets.extend(stamper.resets)
        return result

    reset_s, refused, accepted, round_trip_s = asyncio.run(
        _with_link(LinkProfile(delay_s=0.05, cuts=((cut_at_s, cut_s),)), body_and_resets))
    assert cut_at_s <= reset_s <= cut_at_s + TOLERANCE_S
    assert len(stamper_resets) == 1 and cut_at_s <= stamper_resets[0] <= cut_at_s + TOLERANCE_S  # upstream too
    assert len(refused) > 20 and refused[0] <= cut_at_s + TOLERANCE_S and refused[-1] < cut_at_s + cut_s + 2e-3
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
            [sys.executable, "-m", "services.cli", "link", "--listen", f"127.0.0.1:{free_port}",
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
