"""The robot site's router thins the 1 kHz streams toward the link (``--link-interface``): a subscriber whose link is
on that interface gets the arm state and the references at ``--link-state-hz``, one on loopback gets them all, and
the other keys cross unthinned. The real router process, real Zenoh sessions."""

from __future__ import annotations

import subprocess
import sys
import threading
import time

import pytest
import zenoh
from conftest import non_loopback_ipv4, poll_until

from teleassist.keys import Keys
from teleassist.transport import ZenohOptions, zenoh_config

RATE_HZ = 1000.0
THIN_HZ = 20.0
PUT_S = 3.0


def client(endpoint: str) -> zenoh.Session:
    return zenoh.open(zenoh_config(ZenohOptions(mode="client", connect=[endpoint], multicast_scouting=False)))


def test_the_link_interface_gets_the_fast_streams_thinned(free_port_factory) -> None:
    found = non_loopback_ipv4()
    if found is None:
        pytest.skip("this machine has no IPv4 address off loopback to put the link on")
    interface, address = found
    local, remote = f"tcp/127.0.0.1:{free_port_factory()}", f"tcp/{address}:{free_port_factory()}"
    router = subprocess.Popen(
        [sys.executable, "-m", "teleassist_services.zenoh_router", "--listen", local, "--listen", remote,
         "--link-interface", interface, "--link-state-hz", str(THIN_HZ)],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    keys = Keys("link-test")
    sessions = []
    try:
        sessions = [client(local), client(local), client(remote)]
        publisher_session, here, across = sessions
        counts = {(who, key): 0 for who in ("here", "across") for key in (keys.arm_state, keys.reference,
                                                                          keys.task_frames)}
        lock = threading.Lock()

        def counter(who: str, key: str):
            def on_sample(_: zenoh.Sample) -> None:
                with lock:
                    counts[who, key] += 1
            return on_sample

        subscribers = [session.declare_subscriber(key, counter(who, key))
                       for who, session in (("here", here), ("across", across))
                       for key in (keys.arm_state, keys.reference, keys.task_frames)]
        publishers = {key: publisher_session.declare_publisher(key) for key in (keys.arm_state, keys.reference)}
        frames = publisher_session.declare_publisher(keys.task_frames)
        poll_until(lambda: all(p.matching_status.matching for p in publishers.values()), 30.0,
                   "the subscribers behind the router")
        time.sleep(0.5)  # both subscribers' routes declared at the router
        t0 = time.monotonic()
        n = 0
        while time.monotonic() - t0 < PUT_S:
            for publisher in publishers.values():
                publisher.put(b"x" * 200)
            if n % 10 == 0:
                frames.put(b"y" * 200)  # 100 Hz: not thinned
            n += 1
            time.sleep(max(0.0, t0 + n / RATE_HZ - time.monotonic()))
        elapsed = time.monotonic() - t0
        time.sleep(0.5)
        with lock:
            got = dict(counts)
        del subscribers
    finally:
        for session in sessions:
            session.close()
        router.terminate()
        output = router.communicate(timeout=30)[0]
    print(f"\n{n} puts of each stream in {elapsed:.2f} s; received {got}")
    assert f"toward interface {interface}" in output
    for key in (keys.arm_state, keys.reference):
        assert got["here", key] == n  # loopback: every one
        assert 0.6 * THIN_HZ * elapsed <= got["across", key] <= 1.2 * THIN_HZ * elapsed + 2, got
    frames_sent = (n + 9) // 10
    assert got["here", keys.task_frames] == got["across", keys.task_frames] == frames_sent
