"""Shared fixtures: ``rng`` (seeded), ``free_port`` / ``free_port_factory()``, ``zenoh_config_factory(listen,
connect, mode)`` / ``zenoh_session_factory`` / ``zenoh_pair`` (isolated peers: explicit ``tcp/127.0.0.1:<port>``
endpoints, no multicast, no scouting delay), ``listening_ports(pid)`` (read from /proc). Test modules take
``poll_until`` (:func:`teleassist.timing.poll_until`) from here. The Zenoh configurations are plain dictionaries,
independent of ``teleassist.transport``, which has its own tests.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

import numpy as np
import pytest
import zenoh

from teleassist.timing import poll_until

__all__ = ["poll_until"]

CONNECT_TIMEOUT_S = 5.0


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(0)


_handed_out: set[int] = set()


def _free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on now and that this run has not handed out before."""
    for _ in range(100):
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
            sock.bind(("127.0.0.1", 0))
            port = sock.getsockname()[1]
        if port not in _handed_out:
            _handed_out.add(port)
            return port
    raise RuntimeError("could not find a free TCP port on 127.0.0.1 in 100 tries")


@pytest.fixture
def free_port_factory() -> Callable[[], int]:
    return _free_port


@pytest.fixture
def free_port() -> int:
    return _free_port()


def _endpoints(ports: Sequence[int]) -> list[str]:
    return [f"tcp/127.0.0.1:{int(port)}" for port in ports]


def make_zenoh_config(listen: Sequence[int] = (), connect: Sequence[int] = (), mode: str = "peer") -> zenoh.Config:
    """An isolated Zenoh configuration: explicit loopback endpoints, no multicast scouting."""
    settings = {
        "mode": mode,
        "listen": {"endpoints": _endpoints(listen)},
        "connect": {"endpoints": _endpoints(connect)},
        # No multicast; and no scouting delay: with explicit endpoints there is nothing to wait for, and
        # zenoh.open would otherwise often wait the full 500 ms default.
        "scouting": {"multicast": {"enabled": False}, "delay": 0},
    }
    return zenoh.Config.from_json5(json.dumps(settings))


@pytest.fixture
def zenoh_config_factory() -> Callable[..., zenoh.Config]:
    return make_zenoh_config


def wait_connected(session: zenoh.Session, n_remote: int = 1, timeout_s: float = CONNECT_TIMEOUT_S) -> None:
    """Wait until ``session`` has at least ``n_remote`` peers or routers; raise TimeoutError otherwise."""
    poll_until(lambda: len(session.info.peers_zid()) + len(session.info.routers_zid()) >= n_remote, timeout_s,
               f"the Zenoh session to connect to {n_remote} remote(s)", interval_s=0.005)


@pytest.fixture
def zenoh_session_factory() -> Iterator[Callable[..., zenoh.Session]]:
    sessions: list[zenoh.Session] = []

    def open_session(listen: Sequence[int] = (), connect: Sequence[int] = (), mode: str = "peer") -> zenoh.Session:
        session = zenoh.open(make_zenoh_config(listen, connect, mode))
        sessions.append(session)
        if connect:
            wait_connected(session)
        return session

    yield open_session
    for session in reversed(sessions):
        session.close()


@pytest.fixture
def zenoh_pair(
    zenoh_session_factory: Callable[..., zenoh.Session], free_port: int
) -> tuple[zenoh.Session, zenoh.Session]:
    """``(listener, connector)``: the first listens on a free port, the second connects to it."""
    listener = zenoh_session_factory(listen=[free_port])
    connector = zenoh_session_factory(connect=[free_port])
    wait_connected(listener)
    return listener, connector


def _listening_ports(pid: int) -> set[int]:
    """TCP ports process ``pid`` listens on: its socket descriptors that /proc/net/tcp{,6} shows in state LISTEN."""
    inodes = set()
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        try:
            target = os.readlink(fd)
        except OSError:  # closed meanwhile
            continue
        if target.startswith("socket:["):
            inodes.add(target[len("socket:["):-1])
    ports = set()
    for table in ("tcp", "tcp6"):
        for line in Path(f"/proc/{pid}/net/{table}").read_text().splitlines()[1:]:
            fields = line.split()
            if fields[3] == "0A" and fields[9] in inodes:  # 0A: TCP_LISTEN; fields[9]: the socket's inode
                ports.add(int(fields[1].rsplit(":", 1)[1], 16))
    return ports


@pytest.fixture
def listening_ports() -> Callable[[int], set[int]]:
    return _listening_ports


def non_loopback_ipv4() -> tuple[str, str] | None:
    """(interface, address) of an IPv4 address not on loopback, from ``ip -j -4 addr``; None if there is none."""
    try:
        interfaces = json.loads(subprocess.run(["ip", "-j", "-4", "addr", "show"], capture_output=True, text=True,
                                               check=True, timeout=10).stdout)
    except (OSError, subprocess.SubprocessError, json.JSONDecodeError):
        return None
    for interface in interfaces:
        if "LOOPBACK" in interface.get("flags", []):
            continue
        for address in interface.get("addr_info", []):
            if address.get("family") == "inet":
                return interface["ifname"], address["local"]
    return None
