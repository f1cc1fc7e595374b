"""The Zenoh shell against real Zenoh sessions: two peers on loopback, multicast scouting off."""

import argparse
import json
import math
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh
from conftest import poll_until

from teleassist.keys import Keys
from teleassist.messages import ArmModeCommand, Health, OperatorCommand, Reference, StatusCode
from teleassist.transport import (
    Counters,
    LatestSlot,
    ZenohOptions,
    add_zenoh_arguments,
    declare_health,
    publisher_latest,
    publisher_reliable,
    query_all,
    query_latest,
    read_credentials,
    serve_message,
    subscribe_latest,
    wait_for_subscribers,
    zenoh_config,
    zenoh_options_from_args,
    zenoh_settings,
)

ROOT = Path(__file__).resolve().parents[2]
WAIT_S = 5.0  # bound of every wait for the network; reached only when something is broken


def command(seq, x=0.0):
    return OperatorCommand("planar", np.array([x, 0.0, 0.0]), np.eye(3), seq=seq)


@pytest.fixture
def keys(free_port):
    # A namespace per test keeps any stray traffic of one test out of the next.
    return Keys(namespace=f"test-{free_port}")


# ------------------------------------------------------------------------------------------------------------
# Options, flags, environment, configuration
# ------------------------------------------------------------------------------------------------------------


def parse(argv, environ=None):
    parser = add_zenoh_arguments(argparse.ArgumentParser())
    return zenoh_options_from_args(parser.parse_args(argv), environ={} if environ is None else environ)


def test_flags():
    options = parse(
        [
            "--mode",
            "peer",
            "--connect",
            "tcp/127.0.0.1:7447",
            "--connect",
            "tcp/127.0.0.1:7448",
            "--listen",
            "tcp/127.0.0.1:0",
            "--no-multicast-scouting",
        ]
    )
    assert options == ZenohOptions(
        mode="peer",
        connect=("tcp/127.0.0.1:7447", "tcp/127.0.0.1:7448"),
        listen=("tcp/127.0.0.1:0",),
        multicast_scouting=False,
    )


def test_defaults_without_flags_or_environment():
    assert parse([]) == ZenohOptions(mode="peer", connect=(), listen=(), multicast_scouting=True)


def test_environment_fallback_and_flags_win():
    environ = {
        "TELEASSIST_ZENOH_MODE": "router",
        "TELEASSIST_ZENOH_CONNECT": "tcp/router:7447, tcp/other:7447",
        "TELEASSIST_ZENOH_LISTEN": "tcp/0.0.0.0:7448",
    }
    options = parse([], environ)
    assert options.mode == "router"
    assert options.connect == ("tcp/router:7447", "tcp/other:7447")
    assert options.listen == ("tcp/0.0.0.0:7448",)
    options = parse(["--mode", "peer", "--connect", "tcp/127.0.0.1:1"], environ)
    assert (options.mode, options.connect, options.listen) == ("peer", ("tcp/127.0.0.1:1",), ("tcp/0.0.0.0:7448",))


def test_config_file_leaves_unset_settings_to_the_file(tmp_path):
    path = tmp_path / "zenoh.json5"
    path.write_text('{ mode: "client", connect: { endpoints: ["tcp/127.0.0.1:7447"] } }')
    options = parse([], {"ZENOH_CONFIG": str(path)})
    assert options == ZenohOptions(mode=None, multicast_scouting=None, config_file=str(path))
    config = zenoh_config(options)
    assert json.loads(config.get_json("mode")) == "client"
    assert json.loads(config.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7447"]
    # Explicit flags override the file.
    config = zenoh_config(parse(["--config", str(path), "--mode", "peer", "--no-multicast-scouting"]))
    assert json.loads(config.get_json("mode")) == "peer"
    assert json.loads(config.get_json("scouting/multicast/enabled")) is False
    assert json.loads(config.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7447"]


def test_zenoh_config_applies_every_setting():
    options = ZenohOptions(
        mode="peer", connect=["tcp/127.0.0.1:7001"], listen=["tcp/127.0.0.1:7002"], multicast_scouting=False
    )
    assert zenoh_settings(options) == {
        "mode": "peer",
        "connect/endpoints": ["tcp/127.0.0.1:7001"],
        "listen/endpoints": ["tcp/127.0.0.1:7002"],
        "scouting/multicast/enabled": False,
    }
    config = zenoh_config(options)
    assert json.loads(config.get_json("mode")) == "peer"
    assert json.loads(config.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7001"]
    assert json.loads(config.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7002"]
    assert json.loads(config.get_json("scouting/multicast/enabled")) is False


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"mode": "server"}, r"Zenoh mode must be one of peer, client, router, got 'server'"),  # unknown mode
        ({"connect": "tcp/127.0.0.1:7447"}, r"connect must be a sequence of endpoints, got the string"),  # bare str
        ({"listen": ["7447"]}, r"listen: each endpoint must look like 'tcp/127.0.0.1:7447', got '7447'"),  # no proto
        ({"ingress_limits": [("a/b", 0.0)]}, r"ingress_limits: each limit must be \(key_expr, positive Hz\)"),
        ({"ingress_limits": [("", 10.0)]}, r"ingress_limits: each limit must be \(key_expr, positive Hz\)"),
        ({"ingress_limits": [("a/b", math.nan)]}, r"ingress_limits: each limit must be"),
    ],
)
def test_options_validation(kwargs, match):
    with pytest.raises(ValueError, match=match):
        ZenohOptions(**kwargs)


def test_a_client_listens_on_nothing(tmp_path):
    with pytest.raises(ValueError, match=r"a Zenoh client only connects and listens on nothing, got listen="):
        ZenohOptions(mode="client", connect=["tcp/127.0.0.1:7447"], listen=["tcp/127.0.0.1:7448"])
    with pytest.raises(ValueError, match=r"a Zenoh client only connects"):  # the environment is no way around
        parse(["--mode", "client"], {"TELEASSIST_ZENOH_LISTEN": "tcp/0.0.0.0:7448"})
    path = tmp_path / "zenoh.json5"
    path.write_text('{ mode: "client", listen: { endpoints: ["tcp/127.0.0.1:7448"] } }')
    with pytest.raises(ValueError, match=r"makes a Zenoh client listen on \['tcp/127.0.0.1:7448'\]"):
        zenoh_config(ZenohOptions(mode=None, multicast_scouting=None, config_file=str(path)))
    with pytest.raises(ValueError, match=r"makes a Zenoh client listen"):  # a client by the flag, a file's listen
        path.write_text('{ listen: { endpoints: ["tcp/127.0.0.1:7448"] } }')
        zenoh_config(ZenohOptions(mode="client", config_file=str(path)))
    # Zenoh's own default for a client is no listener; a peer's file may listen.
    config = zenoh_config(ZenohOptions(mode="client", connect=["tcp/127.0.0.1:7447"]))
    assert json.loads(config.get_json("listen/endpoints")).get("client", []) == []
    zenoh_config(ZenohOptions(mode="peer", config_file=str(path)))


def test_a_client_session_opens_no_port(free_port, listening_ports):
    """A service process in client mode, connected to a router in another process, listens on no TCP port."""
    endpoint = f"tcp/127.0.0.1:{free_port}"
    router = subprocess.Popen([sys.executable, "-m", "teleassist_services.zenoh_router", "--listen", endpoint],
                              cwd=ROOT,
                              env=_child_env(), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    client = None
    try:
        client = subprocess.Popen(
            [sys.executable, "-c", CLIENT_SCRIPT, endpoint], cwd=ROOT, env=_child_env(),
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
        )
        assert client.stdout.readline().strip() == "connected"
        assert listening_ports(client.pid) == set()
        assert free_port in listening_ports(router.pid)  # the check sees a listener when there is one
    finally:
        for process in (client, router):
            if process is not None:
                process.terminate()
                process.wait(timeout=WAIT_S * 4)


# A client as the services open it (teleassist.transport, client mode), waiting for its router.
CLIENT_SCRIPT = """
import sys, time, zenoh
from teleassist.transport import ZenohOptions, zenoh_config
options = ZenohOptions(mode="client", connect=(sys.argv[1],), multicast_scouting=False)
config = zenoh_config(options)
config.insert_json5("connect/timeout_ms", "20000")  # bounded: a missing router fails the test
session = zenoh.open(config)
while not session.info.routers_zid():
    time.sleep(0.01)
print("connected", flush=True)
sys.stdin.read()
"""


def _child_env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT / "shared"), str(ROOT)])}


def test_credentials_from_a_file_or_the_environment_and_tls_files(tmp_path):
    cred = tmp_path / "credentials"
    cred.write_text("arm-simulation:s3cret-pw\n")
    options = parse(["--credentials", str(cred), "--tls-root-ca", "ca.pem", "--tls-cert", "c.pem",
                     "--tls-key", "k.pem"])
    assert (options.user, options.password) == ("arm-simulation", "s3cret-pw")
    assert (options.tls_root_ca, options.tls_certificate, options.tls_private_key) == ("ca.pem", "c.pem", "k.pem")
    assert "s3cret-pw" not in repr(options)  # the password never reaches a log through the options
    assert zenoh_settings(options) == {
        "mode": "peer",
        "scouting/multicast/enabled": True,
        "transport/auth/usrpwd/user": "arm-simulation",
        "transport/auth/usrpwd/password": "s3cret-pw",
        "transport/link/tls/root_ca_certificate": "ca.pem",
        "transport/link/tls/connect_certificate": "c.pem",
        "transport/link/tls/connect_private_key": "k.pem",
        "transport/link/tls/enable_mtls": True,
    }
    config = zenoh_config(options)  # Zenoh knows every key
    assert json.loads(config.get_json("transport/auth/usrpwd/user")) == "arm-simulation"
    assert json.loads(config.get_json("transport/link/tls/enable_mtls")) is True
    assert parse([], {"TELEASSIST_ZENOH_CREDENTIALS": str(cred)}).user == "arm-simulation"
    env = parse([], {"TELEASSIST_ZENOH_USER": "launcher", "TELEASSIST_ZENOH_PASSWORD": "pw-from-env",
                     "TELEASSIST_ZENOH_TLS_ROOT_CA": "/ca.pem"})
    assert (env.user, env.password, env.tls_root_ca) == ("launcher", "pw-from-env", "/ca.pem")


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("no-colon\n", r"must hold exactly one 'user:password' line"),  # no separator
        ("a:b\nc:d\n", r"must hold exactly one 'user:password' line"),  # two logins
        (":pw\n", r"must hold exactly one 'user:password' line"),  # no user
        ("user:\n", r"must hold exactly one 'user:password' line"),  # no password
    ],
)
def test_bad_credentials_files_are_refused_without_quoting_them(tmp_path, text, match):
    path = tmp_path / "credentials"
    path.write_text(text)
    with pytest.raises(ValueError, match=match) as info:
        read_credentials(path)
    assert "pw" not in str(info.value).replace("password", "")
    with pytest.raises(ValueError, match=r"cannot read the Zenoh credentials file .*missing"):
        read_credentials(tmp_path / "missing")


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"user": "a"}, r"user and password go together"),  # no password
        ({"password": "p"}, r"user and password go together"),  # no user
        ({"user": "a:b", "password": "p"}, r"user must be a non-empty name without ':'"),  # ':' in the name
        ({"tls_certificate": "c.pem"}, r"tls_certificate and tls_private_key go together"),  # no key
    ],
)
def test_login_options_validation(kwargs, match):
    with pytest.raises(ValueError, match=match):
        ZenohOptions(**kwargs)


def test_refused_settings_never_show_the_password():
    options = ZenohOptions(connect=["tcp/"], user="u", password="do-not-print-me")
    with pytest.raises(ValueError, match=r"Zenoh refused the settings .*<redacted>") as info:
        zenoh_config(options)
    assert "do-not-print-me" not in str(info.value)


def test_zenoh_refusals_become_value_errors(tmp_path):
    with pytest.raises(ValueError, match=r"Zenoh refused the settings .*Endpoints must be of the form"):
        zenoh_config(ZenohOptions(connect=["tcp/"]))
    with pytest.raises(ValueError, match=r"cannot load the Zenoh configuration file '.*missing\.json5'"):
        zenoh_config(ZenohOptions(config_file=str(tmp_path / "missing.json5")))


def test_ingress_limits_are_added_to_the_downsampling_of_the_file(tmp_path):
    path = tmp_path / "zenoh.json5"
    path.write_text('{ downsampling: [{ flows: ["egress"], messages: ["put"],'
                    ' rules: [{ key_expr: "x/y", freq: 5 }] }] }')
    options = ZenohOptions(config_file=str(path), ingress_limits=[("a/**", 250)])
    items = json.loads(zenoh_config(options).get_json("downsampling"))
    assert [item["flows"] for item in items] == [["egress"], ["ingress"]]
    assert items[1]["rules"] == [{"key_expr": "a/**", "freq": 250.0}]


def test_ingress_limits_drop_samples_before_the_callback(free_port_factory):
    # A 1 kHz stream limited to 50 Hz on the way in: about 50 callbacks a second; another key passes untouched.
    port = free_port_factory()
    sender = ZenohOptions(listen=[f"tcp/127.0.0.1:{port}"], multicast_scouting=False)
    receiver = ZenohOptions(connect=[f"tcp/127.0.0.1:{port}"], multicast_scouting=False,
                            ingress_limits=[("test/limited", 50.0)])
    counts = {"test/limited": 0, "test/free": 0}

    def on_sample(sample: zenoh.Sample) -> None:
        counts[str(sample.key_expr)] += 1

    with zenoh.open(zenoh_config(sender)) as a, zenoh.open(zenoh_config(receiver)) as b:
        subscribers = [b.declare_subscriber(key, on_sample) for key in counts]
        publishers = {key: a.declare_publisher(key) for key in counts}
        for publisher in publishers.values():
            assert wait_for_subscribers(publisher, 5.0)
        start = time.monotonic()
        for i in range(500):
            for publisher in publishers.values():
                publisher.put(b"x" * 200)
            time.sleep(max(0.0, start + (i + 1) * 1e-3 - time.monotonic()))
        elapsed = time.monotonic() - start
        poll_until(lambda: counts["test/free"] >= 450, WAIT_S, "the samples of the free key")
        for subscriber in subscribers:
            subscriber.undeclare()
    assert 2 <= counts["test/limited"] <= 50.0 * elapsed + 2, (counts, elapsed)


def test_config_opens_an_isolated_session(free_port_factory):
    port_a, port_b = free_port_factory(), free_port_factory()
    a = ZenohOptions(listen=[f"tcp/127.0.0.1:{port_a}"], multicast_scouting=False)
    b = ZenohOptions(connect=[f"tcp/127.0.0.1:{port_a}"], listen=[f"tcp/127.0.0.1:{port_b}"], multicast_scouting=False)
    with zenoh.open(zenoh_config(a)) as session_a, zenoh.open(zenoh_config(b)) as session_b:
        poll_until(lambda: session_a.info.peers_zid() and session_b.info.peers_zid(),
                   WAIT_S, "the two peers to connect")
        assert str(session_b.info.peers_zid()[0]) == str(session_a.info.zid())


# ------------------------------------------------------------------------------------------------------------
# Counters and LatestSlot without the network
# ------------------------------------------------------------------------------------------------------------


def test_counters_are_thread_safe():
    counters = Counters(["ticks"])
    assert counters.snapshot() == {"ticks": 0}

    def work():
        for _ in range(10_000):
            counters.increment("ticks")
            counters.increment("other", 2)

    threads = [threading.Thread(target=work) for _ in range(4)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert counters.snapshot() == {"ticks": 40_000, "other": 80_000}
    assert counters["missing"] == 0


def test_latest_slot_keeps_the_newest_and_counts():
    clock = iter(range(100)).__next__  # 1 s per offer: no silence counts as one here
    slot = LatestSlot(OperatorCommand, clock=clock, restart_after_s=1000.0)
    assert slot.take() is None and slot.peek() is None
    assert slot.offer(command(5).encode())
    assert slot.offer(command(6, x=1.0).encode())
    assert not slot.offer(command(6).encode())  # duplicate
    assert not slot.offer(command(5).encode())  # late
    assert not slot.offer(b"\x00garbage")
    assert not slot.offer(ArmModeCommand("hold").encode())  # another message type
    message, recv_time = slot.peek()
    assert (message.seq, message.pose[0], recv_time) == (6, 1.0, 1)
    assert slot.take() == (message, recv_time)
    assert slot.take() is None
    assert slot.counters.snapshot() == {
        "received": 6,
        "accepted": 2,
        "rejected": 2,
        "duplicates": 1,
        "out_of_order": 1,
        "restarts": 0,
        "jumps": 0,
        "foreign": 0,
        "takeovers": 0,
        "ignored": 0,
        "callback_errors": 0,
    }
    # A sender restart (seq back to 0) is accepted and counted.
    assert slot.offer(command(0).encode())
    assert slot.counters["restarts"] == 1


def test_latest_slot_starts_a_key_afresh_after_a_silence():
    # A sender that took over the key (or restarted) after a pause, its seq 0 lost: its small seqs are kept once
    # the key was silent for restart_after_s, not dropped as late for its first 1000 messages.
    t = [0.0]
    slot = LatestSlot(OperatorCommand, clock=lambda: t[0], restart_after_s=1.0)
    offers = [  # (receive time, seq, kept, what)
        (0.0, 500, True, "the first sender"),
        (0.5, 3, False, "late within the second: out of order"),
        (0.9, 500, False, "a duplicate within the second"),
        (2.0, 4, True, "after 2 s of silence: a restart"),
        (2.1, 5, True, "the new sender goes on"),
        (10.0, 6000, True, "newer after a silence: kept, no restart"),
        (10.5, 5990, False, "late again"),
        (11.2, 5990, True, "1.2 s after the last kept one (the reject does not count): a restart"),
    ]
    kept = []
    for recv_time, seq, _, _ in offers:
        t[0] = recv_time
        kept.append(slot.offer(command(seq).encode(), "teleassist/x/operator/command"))
    assert kept == [row[2] for row in offers], [row[3] for row, k in zip(offers, kept, strict=True) if k != row[2]]
    counts = slot.counters.snapshot()
    assert (counts["accepted"], counts["restarts"], counts["out_of_order"], counts["duplicates"]) == (5, 2, 2, 1)
    assert slot.take()[0].seq == 5990
    # Other keys are unaffected by one key's silence.
    assert slot.offer(command(1).encode(), "teleassist/y/operator/command")


def test_latest_slot_validate_hook_and_unordered_mode():
    def planar_only(message):
        if message.space != "planar":
            raise ValueError(f"expected the planar space, got {message.space!r}")

    slot = LatestSlot(OperatorCommand, validate=planar_only, ordered=False)
    pose = OperatorCommand("pose", np.r_[0.0, 0, 0, 1, 0, 0, 0], np.eye(6), seq=9)
    assert not slot.offer(pose.encode())
    assert slot.offer(command(5).encode()) and slot.offer(command(3).encode())  # order not enforced
    assert slot.take()[0].seq == 3
    assert slot.counters["rejected"] == 1


def test_subscribe_latest_checks_the_slot(zenoh_pair):
    with pytest.raises(ValueError, match=r"slot holds OperatorCommand messages, not Reference"):
        subscribe_latest(zenoh_pair[0], "a/b", Reference, LatestSlot(OperatorCommand))


# ------------------------------------------------------------------------------------------------------------
# Real Zenoh traffic
# ------------------------------------------------------------------------------------------------------------


def test_qos_of_the_publishers(zenoh_pair, keys):
    session = zenoh_pair[0]
    latest = publisher_latest(session, keys.reference)
    reliable = publisher_reliable(session, keys.active_model)
    assert latest.congestion_control == zenoh.CongestionControl.DROP
    assert latest.priority == zenoh.Priority.REAL_TIME
    assert reliable.congestion_control == zenoh.CongestionControl.BLOCK
    assert reliable.priority == zenoh.Priority.DATA
    assert publisher_latest(session, keys.arm_state, zenoh.Priority.INTERACTIVE_HIGH).priority == (
        zenoh.Priority.INTERACTIVE_HIGH
    )
    assert str(latest.key_expr) == keys.reference


def test_reliable_publisher_delivers_exactly_n(zenoh_pair, keys):
    listener, connector = zenoh_pair
    n = 200
    received = []
    lock = threading.Lock()

    def on_sample(sample):
        message = ArmModeCommand.decode(sample.payload.to_bytes())
        with lock:
            received.append(message.seq)

    subscriber = listener.declare_subscriber(keys.arm_mode, on_sample)
    publisher = publisher_reliable(connector, keys.arm_mode)
    assert wait_for_subscribers(publisher, WAIT_S), "the subscriber never matched the publisher"
    for seq in range(n):
        publisher.put(ArmModeCommand(("track", "free", "hold")[seq % 3], seq=seq).encode())
    poll_until(lambda: len(received) >= n, WAIT_S, f"{n} messages (got {len(received)})")
    time.sleep(0.1)  # a grace period in which duplicates would show up
    assert received == list(range(n))
    subscriber.undeclare()


def test_latest_slot_over_zenoh(zenoh_pair, keys):
    listener, connector = zenoh_pair
    slot = LatestSlot(OperatorCommand)
    subscriber = subscribe_latest(listener, keys.operator_command, OperatorCommand, slot)
    publisher = publisher_reliable(connector, keys.operator_command)  # reliable here, so the counts are exact
    assert wait_for_subscribers(publisher, WAIT_S)
    n = 50
    for seq in range(n):
        publisher.put(command(seq, x=float(seq)).encode())
        if seq % 10 == 0:
            publisher.put(b"\x93garbage")  # a msgpack array head, then junk
    publisher.put(Reference("euclidean-1", [0.0], [[1.0]], [[1.0]], [0.5]).encode())  # wrong message type
    publisher.put(command(3).encode())  # late
    publisher.delete()  # a delete sample is ignored
    expected = {"received": n + 5 + 1 + 1, "ignored": 1}
    poll_until(lambda: slot.counters["received"] == expected["received"] and slot.counters["ignored"] == 1,
               WAIT_S, f"{expected} samples (got {slot.counters.snapshot()})")
    counts = slot.counters.snapshot()
    assert counts == {
        "received": n + 7,
        "accepted": n,
        "rejected": 6,
        "duplicates": 0,
        "out_of_order": 1,
        "restarts": 0,
        "jumps": 0,
        "foreign": 0,
        "takeovers": 0,
        "ignored": 1,
        "callback_errors": 0,
    }
    message, recv_time = slot.take()
    assert message.seq == n - 1 and message.pose[0] == n - 1
    assert recv_time <= time.monotonic()
    assert slot.take() is None
    subscriber.undeclare()


def test_health_queryable_and_liveliness(zenoh_pair, keys):
    listener, connector = zenoh_pair
    started = time.monotonic()
    events = []
    lock = threading.Lock()

    def on_liveliness(sample):
        with lock:
            events.append((str(sample.key_expr), sample.kind))

    def health():
        return Health("arm-simulation", "ok", "tracking", time.monotonic() - started, {"ticks": 7})

    watcher = connector.liveliness().declare_subscriber(keys.alive_any, on_liveliness, history=True)
    handle = declare_health(listener, keys, "arm-simulation", health)
    alive = keys.alive("arm-simulation")
    poll_until(lambda: (alive, zenoh.SampleKind.PUT) in events, WAIT_S, "the liveliness token")

    first = query_latest(connector, keys.health("arm-simulation"), Health, timeout_s=WAIT_S)
    second = query_latest(connector, keys.health("arm-simulation"), Health, timeout_s=WAIT_S)
    assert first is not None and second is not None
    assert (first.service, first.status, first.detail, first.counters) == (
        "arm-simulation",
        "ok",
        "tracking",
        {"ticks": 7},
    )
    assert 0.0 <= first.uptime_s <= second.uptime_s
    assert (first.seq, second.seq) == (0, 1)
    replies = query_all(connector, keys.health_any, Health, timeout_s=WAIT_S)
    assert [key for key, _ in replies] == [keys.health("arm-simulation")]

    # A late liveliness subscriber with history sees the token already declared.
    late = []
    late_watcher = connector.liveliness().declare_subscriber(
        keys.alive_any, lambda s: late.append(str(s.key_expr)), history=True
    )
    poll_until(lambda: late == [alive], WAIT_S, "the token in a late subscriber's history")

    handle.undeclare()
    handle.undeclare()  # idempotent
    poll_until(lambda: (alive, zenoh.SampleKind.DELETE) in events, WAIT_S, "the token to vanish after undeclare")
    assert query_latest(connector, keys.health("arm-simulation"), Health, timeout_s=WAIT_S) is None
    late_watcher.undeclare()
    watcher.undeclare()


def test_liveliness_token_vanishes_when_its_session_closes(zenoh_pair, zenoh_session_factory, free_port, keys):
    listener, _ = zenoh_pair
    events = []
    watcher = listener.liveliness().declare_subscriber(
        keys.alive_any, lambda s: events.append((str(s.key_expr), s.kind)), history=True
    )
    third = zenoh_session_factory(connect=[free_port])
    with declare_health(third, keys, "operator-console", lambda: Health("operator-console")):
        alive = keys.alive("operator-console")
        poll_until(lambda: (alive, zenoh.SampleKind.PUT) in events, WAIT_S, "the liveliness token")
        third.close()  # the process goes away without undeclaring
        poll_until(lambda: (alive, zenoh.SampleKind.DELETE) in events, WAIT_S, "the token to vanish after close")
    watcher.undeclare()


def test_query_latest_without_a_server_returns_none_at_once(zenoh_pair, keys):
    _, connector = zenoh_pair
    assert query_latest(connector, keys.active_model, ArmModeCommand, timeout_s=WAIT_S) is None
    assert query_all(connector, keys.health_any, Health, timeout_s=WAIT_S) == []


def test_query_latest_skips_bad_replies_and_picks_the_latest(zenoh_pair, keys, caplog):
    listener, connector = zenoh_pair
    key = keys.active_model
    good_old = ArmModeCommand("free", seq=1, stamp_ns=100)
    good_new = ArmModeCommand("hold", seq=2, stamp_ns=200)

    class Garbage:
        def encode(self):
            return b"\xc1"

    def failing():
        raise RuntimeError("model store unavailable")

    queryables = [
        serve_message(listener, key, lambda: good_old),
        serve_message(connector, key, lambda: good_new),  # the querier's own queryable answers too
        serve_message(listener, key, Garbage),
        serve_message(listener, key, failing),
        serve_message(listener, key, lambda: None),  # no reply at all
    ]
    with caplog.at_level("WARNING", logger="teleassist.transport"):
        latest = query_latest(connector, key, ArmModeCommand, timeout_s=WAIT_S)
        replies = query_all(connector, key, ArmModeCommand, timeout_s=WAIT_S)
    assert latest == good_new
    assert sorted(message.seq for _, message in replies) == [1, 2]
    logged = caplog.text
    assert "undecodable reply to a ArmModeCommand query" in logged
    assert "RuntimeError: model store unavailable" in logged
    for queryable in queryables:
        queryable.undeclare()


def test_latest_slot_hands_over_across_threads(zenoh_pair, keys):
    # The loop thread takes while the Zenoh thread offers: every taken message is newer than the previous one.
    listener, connector = zenoh_pair
    slot = LatestSlot(Reference)
    subscriber = subscribe_latest(listener, keys.reference, Reference, slot)
    publisher = publisher_reliable(connector, keys.reference)  # so that the last one surely arrives
    assert wait_for_subscribers(publisher, WAIT_S)
    n = 300
    taken = []
    done = threading.Event()

    def loop():
        while not done.is_set():
            item = slot.take()
            if item is not None:
                taken.append(item[0].seq)
            time.sleep(0.0005)

    thread = threading.Thread(target=loop)
    thread.start()
    for seq in range(n):
        publisher.put(
            Reference(
                "planar", [0.0, 0.0, 0.0], np.eye(3), np.eye(3), [1.0, 1.0, 1.0], status=StatusCode.NO_MODEL, seq=seq
            ).encode()
        )
    poll_until(lambda: taken and taken[-1] == n - 1, WAIT_S, "the loop to take the last reference")
    done.set()
    thread.join()
    assert taken == sorted(set(taken))
    assert slot.counters["rejected"] == 0 and slot.counters["callback_errors"] == 0
    subscriber.undeclare()


# ------------------------------------------------------------------------------------------------------------
# Per-sender sequence gates
# ------------------------------------------------------------------------------------------------------------


def test_latest_slot_gates_per_sender_and_one_sender_owns_a_key():
    t = [0.0]
    slot = LatestSlot(OperatorCommand, clock=lambda: t[0], restart_after_s=1.0)
    key = "teleassist/x/operator/command"
    offers = [  # (receive time, sender, seq, kept, what)
        (0.00, "a", 100, True, "the first sender owns the key"),
        (0.01, "b", 10**12, False, "another sender with a huge seq: foreign"),
        (0.02, "a", 101, True, "the owner goes on: its gate is untouched"),
        (0.03, "", 102, False, "a sample without source info is another sender"),
        (0.04, "a", 10**12, False, "the owner's own absurd jump"),
        (0.05, "a", 102, True, "the owner's next message after the refused jump"),
        (0.06, "a", 102 + 100_000, True, "the largest accepted jump"),
        (0.07, "b", 0, False, "a restart of the other sender does not take over either"),
        (1.50, "b", 5, True, "after 1 s of silence of the owner: the other sender takes over"),
        (1.51, "a", 100_103, False, "now the first sender is the foreign one"),
    ]
    kept = []
    for recv_time, sender, seq, _, _ in offers:
        t[0] = recv_time
        kept.append(slot.offer(command(seq).encode(), key, sender))
    assert kept == [row[3] for row in offers], [row[4] for row, k in zip(offers, kept, strict=True) if k != row[3]]
    counts = slot.counters.snapshot()
    assert (counts["foreign"], counts["jumps"], counts["takeovers"], counts["accepted"]) == (4, 1, 1, 5)
    assert slot.take()[0].seq == 5


def test_a_second_session_cannot_capture_a_stream_over_zenoh(zenoh_session_factory, free_port, keys):
    listener = zenoh_session_factory(listen=[free_port])
    owner_session = zenoh_session_factory(connect=[free_port])
    intruder_session = zenoh_session_factory(connect=[free_port])
    slot = LatestSlot(OperatorCommand)
    subscriber = subscribe_latest(listener, keys.operator_command, OperatorCommand, slot)
    owner = publisher_reliable(owner_session, keys.operator_command)
    intruder = publisher_reliable(intruder_session, keys.operator_command)
    bare = intruder_session.declare_publisher(keys.operator_command)  # no source info
    for publisher in (owner, intruder, bare):
        assert wait_for_subscribers(publisher, WAIT_S)
    owner.put(command(0, x=1.0).encode())
    poll_until(lambda: slot.peek() is not None, WAIT_S, "the owner's first message")
    n = 40
    for seq in range(1, n):
        intruder.put(command(10**12 + seq, x=-1.0).encode())
        bare.put(command(10**12 + seq, x=-2.0).encode())
        owner.put(command(seq, x=1.0).encode())
        poll_until(lambda s=seq: slot.peek()[0].seq == s, WAIT_S, f"the owner's seq {seq}")
        assert slot.peek()[0].pose[0] == 1.0
    poll_until(lambda: slot.counters["received"] == 3 * n - 2, WAIT_S, "every sample")
    counts = slot.counters.snapshot()
    assert (counts["accepted"], counts["foreign"], counts["takeovers"]) == (n, 2 * (n - 1), 0), counts
    subscriber.undeclare()
    bare.undeclare()
