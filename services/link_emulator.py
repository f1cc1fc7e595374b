"""``teleassist link``: a TCP relay that behaves like a slow, lossy link (delay, jitter, rate cap, stalls, cuts).

Listens on one address (loopback by default) and forwards each connection to an upstream address, both ways,
on the schedule of :mod:`teleassist.link`; counters are logged once per second. Two Zenoh routers joined through
it see a satellite or acoustic link on one machine (docs/link.md).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import logging
import signal
import socket
import struct
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import TypeVar

from teleassist.link import LinkProfile, Schedule, parse_window, schedules

logger = logging.getLogger("teleassist.link")

CHUNK_BYTES = 16384  # the most one read takes from a socket, in bytes
QUEUE_BYTES = 4 * 1024 * 1024  # bytes in flight per direction and connection before reading pauses (a TCP window)
LOG_PERIOD_S = 1.0
T = TypeVar("T")


@dataclass
class DirectionCounters:
    bytes_in: int = 0  # read from the sender
    bytes_out: int = 0  # written to the receiver
    chunks: int = 0
    queue_delay_s: float = 0.0  # how long a byte written now waits for the link (rate backlog, stall), in s
    bytes_per_s: float = 0.0  # delivered over the last LOG_PERIOD_S, in B/s


@dataclass
class Counters:
    forward: DirectionCounters = field(default_factory=DirectionCounters)  # client -> upstream
    back: DirectionCounters = field(default_factory=DirectionCounters)  # upstream -> client
    connections: int = 0  # accepted and connected upstream
    open: int = 0
    reset: int = 0  # by a cut


def _reset(writer: asyncio.StreamWriter) -> None:
    """Close with a TCP reset (SO_LINGER 0), as a dropped link does to the connections across it."""
    sock = writer.get_extra_info("socket")
    if sock is not None:
        with contextlib.suppress(OSError):
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
    writer.transport.abort()


class LinkEmulator:
    """The relay: ``async with LinkEmulator(profile, upstream) as link:`` listens on ``link.port`` until exit.

    Parameters
    ----------
    profile : LinkProfile
        Delay, jitter, rate cap, stalls and cuts; their times count from entering the ``async with``.
    upstream : (host, port)
        Where each accepted connection is forwarded.
    listen : (host, port), default=("127.0.0.1", 0)
        Where to listen; port 0 picks a free one.
    """

    def __init__(self, profile: LinkProfile, upstream: tuple[str, int],
                 listen: tuple[str, int] = ("127.0.0.1", 0)) -> None:
        self.profile = profile
        self.upstream = upstream
        self.listen = listen
        self._counters = Counters()
        self._forward, self._back = schedules(profile)
        self._connections: dict[asyncio.Task[None], tuple[asyncio.StreamWriter, ...]] = {}
        self._server: asyncio.Server | None = None
        self._tasks: list[asyncio.Task[None]] = []
        self._t0 = 0.0

    @property
    def port(self) -> int:
        return self.listen[1]

    def now_s(self) -> float:
        """Link time: s since the relay started (the clock of the profile's stalls and cuts; any thread)."""
        return time.monotonic() - self._t0  # the event loop's clock too

    def counters(self) -> Counters:
        """A snapshot of the counters, with the current queue delays (any thread)."""
        now_s = self.now_s()
        return replace(self._counters,
                       forward=replace(self._counters.forward, queue_delay_s=self._forward.queue_delay_s(now_s)),
                       back=replace(self._counters.back, queue_delay_s=self._back.queue_delay_s(now_s)))

    async def __aenter__(self) -> LinkEmulator:
        self._t0 = time.monotonic()
        await self._open()
        self._tasks = [asyncio.create_task(self._cuts()), asyncio.create_task(self._log())]
        return self

    async def __aexit__(self, *exc: object) -> None:
        for task in self._tasks:
            task.cancel()
        self._close(reset=False)

    async def _open(self) -> None:
        # The socket is bound here, not by start_server, which would resolve the host on a thread first: after a
        # cut, the link is up again within a millisecond.
        host, port = self.listen
        sock = socket.create_server((host, port), family=socket.AF_INET6 if ":" in host else socket.AF_INET)
        self._server = await asyncio.start_server(self._handle, sock=sock)
        self.listen = host, sock.getsockname()[1]

    def _close(self, reset: bool) -> None:
        if self._server is not None:
            self._server.close()
            self._server = None
        for task, writers in list(self._connections.items()):
            for writer in writers:
                if reset:
                    _reset(writer)
                else:
                    writer.close()
            task.cancel()
        self._counters.reset += len(self._connections) if reset else 0

    async def _sleep_until(self, t_s: float) -> None:
        await asyncio.sleep(max(0.0, t_s - self.now_s()))

    async def _cuts(self) -> None:
        for at_s, duration_s in self.profile.cuts:
            await self._sleep_until(at_s)
            logger.warning("link cut for %.3g s: %d connection(s) reset, new ones refused",
                           duration_s, len(self._connections))
            self._close(reset=True)
            await self._sleep_until(at_s + duration_s)
            try:
                await self._open()
            except OSError as exc:
                logger.error("cannot listen on port %d again after the cut: %s", self.port, exc)
                return
            logger.warning("link up again on port %d", self.port)

    async def _log(self) -> None:
        """Every LOG_PERIOD_S: the bytes per second delivered in each direction since the last time, and a line."""
        then_s, then = self.now_s(), (0, 0)
        while True:
            await asyncio.sleep(LOG_PERIOD_S)
            now_s, forward, back = self.now_s(), self._counters.forward, self._counters.back
            elapsed_s = max(now_s - then_s, 1e-9)
            forward.bytes_per_s = (forward.bytes_out - then[0]) / elapsed_s
            back.bytes_per_s = (back.bytes_out - then[1]) / elapsed_s
            then_s, then = now_s, (forward.bytes_out, back.bytes_out)
            c = self.counters()
            logger.info("link: -> %d B in %d chunks, %.0f B/s (queue %.3f s), <- %d B in %d chunks, %.0f B/s "
                        "(queue %.3f s); %d connection(s) open, %d accepted, %d reset", c.forward.bytes_out,
                        c.forward.chunks, c.forward.bytes_per_s, c.forward.queue_delay_s, c.back.bytes_out,
                        c.back.chunks, c.back.bytes_per_s, c.back.queue_delay_s, c.open, c.connections, c.reset)

    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            up_reader, up_writer = await asyncio.open_connection(*self.upstream)
        except OSError as exc:
            logger.warning("cannot connect upstream to %s:%d: %s", *self.upstream, exc)
            _reset(writer)
            return
        if self._server is None:  # cut while connecting upstream
            _reset(writer)
            _reset(up_writer)
            return
        # The pipes run in a task of their own, which a cut cancels: asyncio's stream server reports a handler
        # that ends cancelled as an error.
        pipes = asyncio.create_task(self._pipes(reader, writer, up_reader, up_writer))
        self._connections[pipes] = (writer, up_writer)
        self._counters.connections += 1
        self._counters.open += 1
        try:
            with contextlib.suppress(asyncio.CancelledError):
                await pipes
        finally:
            self._counters.open -= 1
            self._connections.pop(pipes, None)
            writer.close()
            up_writer.close()

    async def _pipes(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter,
                     up_reader: asyncio.StreamReader, up_writer: asyncio.StreamWriter) -> None:
        try:
            async with asyncio.TaskGroup() as group:
                group.create_task(self._relay(reader, up_writer, self._forward, self._counters.forward))
                group.create_task(self._relay(up_reader, writer, self._back, self._counters.back))
        except* OSError:  # one side reset: so is the other
            _reset(writer)
            _reset(up_writer)

    async def _relay(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter, schedule: Schedule,
                     counters: DirectionCounters) -> None:
        """Read chunks and stamp them with their delivery time; a second task writes each on time, in order.

        Reading pauses while more than :data:`QUEUE_BYTES` wait (however small the chunks: a 1 kHz stream of small
        messages is many chunks, few bytes).
        """
        queue: asyncio.Queue[tuple[float, bytes]] = asyncio.Queue()
        in_flight = 0
        room = asyncio.Event()
        room.set()

        async def deliver() -> None:
            nonlocal in_flight
            while True:
                t_s, data = await queue.get()
                await self._sleep_until(t_s)
                if not data:  # the sender's end of stream, after everything it sent
                    if writer.can_write_eof():
                        writer.write_eof()
                    return
                writer.write(data)
                counters.bytes_out += len(data)
                in_flight -= len(data)
                if in_flight <= QUEUE_BYTES:
                    room.set()
                await writer.drain()

        async with asyncio.TaskGroup() as group:
            group.create_task(deliver())
            while data := await reader.read(CHUNK_BYTES):
                counters.bytes_in += len(data)
                counters.chunks += 1
                queue.put_nowait((schedule.deliver_at(self.now_s(), len(data)), data))
                in_flight += len(data)
                if in_flight > QUEUE_BYTES:
                    room.clear()
                    await room.wait()
            queue.put_nowait((schedule.last_delivery_s, b""))


def main(profile: LinkProfile, upstream: tuple[str, int], listen: tuple[str, int]) -> int:
    """Run the relay until SIGINT or SIGTERM; 2 if it cannot listen."""

    async def serve() -> None:
        stop = asyncio.Event()
        for sig in (signal.SIGINT, signal.SIGTERM):
            asyncio.get_running_loop().add_signal_handler(sig, stop.set)
        async with LinkEmulator(profile, upstream, listen) as link:
            logger.info("link %s:%d -> %s:%d: delay %g s (return %g s), jitter %g s, rate %s, stalls %s, cuts %s",
                        *link.listen, *upstream, profile.delay_s, profile.return_delay, profile.jitter_s,
                        f"{profile.rate_bps:g} B/s" if profile.rate_bps else "uncapped", list(profile.stalls),
                        list(profile.cuts))
            await stop.wait()

    try:
        asyncio.run(serve())
    except OSError as exc:
        logger.error("cannot listen on %s:%d: %s", *listen, exc)
        return 2
    logger.info("link stopped")
    return 0


def _address(text: str) -> tuple[str, int]:
    """``HOST:PORT`` or ``PORT`` (host 127.0.0.1)."""
    host, _, port = text.rpartition(":")
    if not port.isdigit() or not 0 <= int(port) < 65536:
        raise ValueError(f"expected HOST:PORT or PORT, e.g. 127.0.0.1:7448, got {text!r}")
    return host or "127.0.0.1", int(port)


def _typed(convert: Callable[[str], T]) -> Callable[[str], T]:
    """``convert`` for argparse's ``type=``: its ValueError's message is shown, not just "invalid value"."""

    def parse(text: str) -> T:
        try:
            return convert(text)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None
    return parse


def run(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="teleassist link", description=__doc__)
    parser.add_argument("--listen", type=_typed(_address), default=("127.0.0.1", 7448),
                        help="HOST:PORT or PORT to listen on (default 127.0.0.1:7448; host default 127.0.0.1)")
    parser.add_argument("--upstream", type=_typed(_address), required=True, help="HOST:PORT to forward to")
    parser.add_argument("--delay-s", type=float, default=0.0, help="one-way delay, client to upstream, in s")
    parser.add_argument("--return-delay-s", type=float, default=None, help="upstream to client (default --delay-s)")
    parser.add_argument("--jitter-s", type=float, default=0.0, help="delay varies within +- this, in s")
    parser.add_argument("--rate-bps", type=float, default=None, help="bandwidth cap per direction, in bytes/s")
    parser.add_argument("--stall", type=_typed(parse_window), action="append", default=[], metavar="AT_S:DURATION_S",
                        help="carry nothing for DURATION_S from AT_S s after start, then send what was held")
    parser.add_argument("--cut", type=_typed(parse_window), action="append", default=[], metavar="AT_S:DURATION_S",
                        help="reset every connection at AT_S and refuse new ones for DURATION_S (repeatable)")
    parser.add_argument("--seed", type=int, default=0, help="seeds the jitter")
    parser.add_argument("--log-level", default="INFO")
    args = parser.parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        profile = LinkProfile(delay_s=args.delay_s, jitter_s=args.jitter_s, rate_bps=args.rate_bps,
                              stalls=tuple(args.stall), cuts=tuple(args.cut), seed=args.seed,
                              return_delay_s=args.return_delay_s)
    except ValueError as exc:
        parser.error(str(exc))
    return main(profile, args.upstream, args.listen)


if __name__ == "__main__":
    sys.exit(run())
