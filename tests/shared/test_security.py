"""The router's access-control list (teleassist.security) against the real publishers and a real router.

A router opened with the configuration ``teleassist certs`` writes admits only sessions that log in (or, with
mutual TLS, present a certificate of the CA), and forwards a put only when it comes from the key's owner.
"""

from __future__ import annotations

import json
import re
import stat
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh
from conftest import poll_until

from teleassist.keys import SERVICES, Keys
from teleassist.messages import ActiveModel, ArmModeCommand, FrameCommand, Message, Reference
from teleassist.security import (
    LAUNCHER,
    OPERATOR_ROUTER,
    RECORDER,
    ROBOT_ROUTER,
    ROBOT_ROUTER_ZID,
    SUBJECTS,
    Grants,
    acl_config,
    acl_table,
    grants,
    router_config,
    site_tables,
    union,
)
from teleassist.transport import ZenohOptions, read_credentials, zenoh_config
from teleassist_services.cli import main as cli_main
from teleassist_services.zenoh_router import __main__ as router_main
from teleassist_services.zenoh_router.credentials import client_options, write_security

ROOT = Path(__file__).resolve().parents[2]
WAIT_S = 5.0  # bound of every wait for the network; reached only when something is broken
SETTLE_S = 0.5  # after the legitimate samples arrived: time for forged ones to arrive too, if the router let them


def open_session(options: ZenohOptions, timeout_ms: int = 2000) -> zenoh.Session:
    config = zenoh_config(options)
    config.insert_json5("connect/timeout_ms", str(timeout_ms))
    config.insert_json5("scouting/delay", "0")
    return zenoh.open(config)


@pytest.fixture
def keys(free_port):
    return Keys(namespace=f"sec-{free_port}")


# Who may put on each key, written out by hand (the table of docs/security.md), independently of grants().
OWNERS = {
    "operator_command": {"operator-console", "ros2-bridge"},
    "arm_mode": {"operator-console"},
    "reference": {"assistance-fusion"},
    "fusion_status": {"assistance-fusion"},
    "arm_state": {"arm-simulation", "ros2-bridge"},  # the bridge: a real robot's state, from ROS
    "task_frames": {"arm-simulation", "ros2-bridge"},
    "active_model": {"model-training"},
    "frame_command": {RECORDER},
}
# Who may receive each key, by hand likewise: the subjects that consume it in the stack.
READERS = {
    "operator_command": {"assistance-fusion", RECORDER},
    "arm_mode": {"arm-simulation"},
    "reference": {"arm-simulation", "operator-console", RECORDER, "ros2-bridge"},
    "fusion_status": {"operator-console", RECORDER},
    "arm_state": {"assistance-fusion", "operator-console", RECORDER, "ros2-bridge"},
    "task_frames": {"assistance-fusion", "operator-console", RECORDER},
    "active_model": {"assistance-fusion"},
    "frame_command": {"arm-simulation"},
}


# ------------------------------------------------------------------------------------------------------------
# The list itself
# ------------------------------------------------------------------------------------------------------------


def test_acl_denies_by_default_and_gives_every_subject_a_policy(keys):
    acl = acl_config(keys)
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    assert [s["id"] for s in acl["subjects"]] == list(SUBJECTS)
    assert all(s["usernames"] == [s["id"]] for s in acl["subjects"])
    assert all(r["permission"] == "allow" for r in acl["rules"])  # denials come from the default only
    rule_ids = {r["id"] for r in acl["rules"]}
    assert len(rule_ids) == len(acl["rules"])
    for policy in acl["policies"]:
        assert set(policy["rules"]) <= rule_ids
    by_cn = acl_config(keys, "cert_common_names", subjects={"arm-simulation": "arm.lab.example"})
    assert {"id": "arm-simulation", "cert_common_names": ["arm.lab.example"]} in by_cn["subjects"]
    with pytest.raises(ValueError, match=r"subject_kind must be 'usernames' or 'cert_common_names', got 'zid'"):
        acl_config(keys, "zid")
    with pytest.raises(ValueError, match=r"name of ACL subject 'launcher' .* contains '/'"):
        acl_config(keys, subjects={LAUNCHER: "a/b"})


def test_every_key_is_put_by_its_owner_only(keys):
    table = grants(keys)
    for attr, owners in OWNERS.items():
        key = getattr(keys, attr)
        puts = {s for s, g in table.items() if any(zenoh.KeyExpr(p).includes(zenoh.KeyExpr(key)) for p in g.put)}
        assert puts == owners, attr
        readers = {s for s, g in table.items()
                   if any(zenoh.KeyExpr(p).includes(zenoh.KeyExpr(key)) for p in g.subscribe)}
        assert readers == READERS[attr], attr
    assert table[LAUNCHER].put == ()
    for service in SERVICES:  # each its own token and health, nobody else's
        assert table[service].token == (keys.alive(service),)
        assert keys.health(service) in table[service].serve
    assert all(not table[s].token for s in (LAUNCHER, RECORDER))
    assert table["ros2-bridge"].token == (keys.alive("ros2-bridge"), "@ros2_lv/0/**")


# Service package -> subject; the demo's recorder is the only other Zenoh client in services/.
PACKAGES = {
    "operator_console": "operator-console", "assistance_fusion": "assistance-fusion",
    "arm_simulation": "arm-simulation", "model_training": "model-training", "demo": RECORDER,
}
_KEY_EXPR = r"\s*((?:Keys\([^)]*\)|[\w.]+)(?:\.\w+)*)"  # keys.reference, self.keys.arm_state, Keys(n, p).active_model
_PUBLISHER = re.compile(r"publisher_(?:latest|reliable)\(\s*(?:self\.)?session," + _KEY_EXPR)
_SUBSCRIBER = re.compile(r"(?:subscribe_latest\(\s*(?:self\.)?session,|session\.declare_subscriber\()" + _KEY_EXPR)


def _key_attrs(pattern: re.Pattern[str], package: str) -> set[str]:
    text = "\n".join(p.read_text() for p in (ROOT / "services" / package).rglob("*.py"))
    return {expr.strip().rsplit(".", 1)[-1] for expr in pattern.findall(text)}


@pytest.mark.parametrize("package", sorted(PACKAGES))
def test_grants_cover_what_the_services_actually_publish_and_subscribe(package, keys):
    grant = grants(keys)[PACKAGES[package]]
    source = "\n".join(p.read_text() for p in (ROOT / "services" / package).rglob("*.py"))
    assert "session.put(" not in source  # every put goes through a declared publisher, found below
    published = _key_attrs(_PUBLISHER, package)
    assert published, package
    for attr in published:
        key = getattr(keys, attr)
        assert any(zenoh.KeyExpr(p).includes(zenoh.KeyExpr(key)) for p in grant.put), (package, attr)
    for attr in _key_attrs(_SUBSCRIBER, package):
        key = getattr(keys, attr)
        assert any(zenoh.KeyExpr(p).includes(zenoh.KeyExpr(key)) for p in grant.subscribe), (package, attr)
    # And nothing more: each key granted for putting is published by this package.
    assert {k for k in grant.put} <= {getattr(keys, a) for a in published} | {"teleassist/*/model/active"} | (
        {keys.arm_mode} if package == "operator_console" else set())


@pytest.mark.parametrize(
    ("listen", "tls", "match"),
    [
        (["tcp/0.0.0.0:7447"], None, r"'tcp/0.0.0.0:7447' is reachable from other hosts without encryption"),
        (["tcp/192.168.1.2:7447"], None, r"use 'tls/192.168.1.2:7447'"),  # a LAN address
        (["tcp/[::]:7447"], None, r"reachable from other hosts"),  # every IPv6 interface
        (["tls/0.0.0.0:7447"], None, r"'tls/0.0.0.0:7447' needs TLS settings"),  # no certificate
        ([], None, r"a router needs at least one listen endpoint"),
    ],
)
def test_router_config_refuses_unencrypted_links_off_loopback(listen, tls, match):
    with pytest.raises(ValueError, match=match):
        router_config(listen, None, None, tls)


def test_router_config_accepts_loopback_and_tls():
    config = router_config(["tcp/127.0.0.1:7447", "tcp/localhost:7448", "tcp/[::1]:7449", "tls/0.0.0.0:7450"],
                           {"enabled": True}, "/users.txt", {"listen_certificate": "c", "listen_private_key": "k"})
    assert config["transport"]["auth"]["usrpwd"]["dictionary_file"] == "/users.txt"
    zenoh.Config.from_json5(json.dumps(config))  # Zenoh knows every key


def test_docs_hold_the_acl_table():
    docs = (ROOT / "docs" / "security.md").read_text()
    assert acl_table(Keys()) in docs, "regenerate the table: python -c 'from teleassist.security import *; " \
        "from teleassist.keys import Keys; print(acl_table(Keys()))'"


# ------------------------------------------------------------------------------------------------------------
# A real router with the generated configuration
# ------------------------------------------------------------------------------------------------------------


@pytest.fixture
def secured(tmp_path, free_port, keys):
    """A router from ``write_security`` (logins + ACL) on loopback: (folder, endpoint, router session)."""
    endpoint = f"tcp/127.0.0.1:{free_port}"
    path = write_security(tmp_path / "sec", keys, [endpoint], certificates=False)
    router = zenoh.open(zenoh.Config.from_file(str(path)))
    yield tmp_path / "sec", endpoint, router
    router.close()


def test_a_client_without_a_valid_login_cannot_connect(secured):
    folder, endpoint, _ = secured
    with pytest.raises(zenoh.ZError, match=r"Unable to connect"):
        open_session(ZenohOptions(mode="client", connect=(endpoint,), multicast_scouting=False))
    user, _ = read_credentials(folder / "arm-simulation" / "credentials")
    with pytest.raises(zenoh.ZError, match=r"Unable to connect"):
        open_session(ZenohOptions(mode="client", connect=(endpoint,), multicast_scouting=False, user=user,
                                  password="not-the-password"))
    open_session(client_options(folder, "arm-simulation", endpoint)).close()
    # A peer is no better than a client: it opens (a peer starts alone) but the router never admits it.
    peer = open_session(ZenohOptions(mode="peer", connect=(endpoint,), listen=("tcp/127.0.0.1:0",),
                                     multicast_scouting=False))
    try:
        time.sleep(SETTLE_S)
        assert peer.info.routers_zid() == [] and peer.info.peers_zid() == []
    finally:
        peer.close()


def test_only_each_keys_owner_can_put_on_it_and_only_its_readers_receive_it(secured, keys):
    """Every subject puts on every key and subscribes to every key: only the owners' puts reach only the readers."""
    folder, endpoint, _ = secured
    sessions = {s: open_session(client_options(folder, s, endpoint)) for s in SUBJECTS}
    # The receivers in sessions of their own: a session delivers its own puts to its own subscribers locally.
    receivers = {s: open_session(client_options(folder, s, endpoint)) for s in SUBJECTS}
    try:
        received: dict[tuple[str, str], list[str]] = {(s, a): [] for s in SUBJECTS for a in OWNERS}
        subscribers = [
            receivers[s].declare_subscriber(
                getattr(keys, a), lambda sample, k=(s, a): received[k].append(sample.payload.to_bytes().decode()))
            for s, a in received
        ]
        publishers = {(s, attr): sessions[s].declare_publisher(getattr(keys, attr))
                      for s in SUBJECTS for attr in OWNERS}
        for (subject, attr), publisher in publishers.items():
            if subject in OWNERS[attr]:
                poll_until(lambda p=publisher: p.matching_status.matching,
                           WAIT_S, f"{subject} to see a {attr} subscriber")
        for _ in range(3):  # a few rounds: a put before the declaration propagated may be lost
            for (subject, _attr), publisher in publishers.items():
                publisher.put(subject.encode())
            time.sleep(0.05)
        poll_until(lambda: all(received[r, a] for a, readers in READERS.items() for r in readers),
                   WAIT_S, "the owners' samples at every reader")
        time.sleep(SETTLE_S)
        expected = {(s, a): OWNERS[a] if s in READERS[a] else set() for s, a in received}
        assert {k: set(got) for k, got in received.items()} == expected
        del subscribers
    finally:
        for session in [*sessions.values(), *receivers.values()]:
            session.close()


GENUINE_SEQ, PEER_SEQ, CONSOLE_SEQ = 1, 666, 777


def _messages() -> dict[str, Message]:
    """One message of each kind an intruder would want to forge, by key attribute."""
    return {
        "reference": Reference("planar", np.array([0.3, 0.1, 0.0]), 100.0 * np.eye(3), 20.0 * np.eye(3),
                               np.ones(3)),
        "arm_mode": ArmModeCommand("free"),
        "frame_command": FrameCommand("planar", "surface", np.array([0.5, 0.5, 0.0])),
        "active_model": ActiveModel.from_document("forged", 99, b'{"not": "a model"}'),
    }


def test_forged_commands_and_liveliness_reach_no_service(secured, keys, free_port_factory):
    """An unauthenticated peer, and the operator console's own login, forge what moves the arm: nothing arrives.

    The genuine senders (each with its own login) send the same messages, which do arrive: the test sees
    deliveries when there are some.
    """
    folder, endpoint, _ = secured
    arm = open_session(client_options(folder, "arm-simulation", endpoint))
    fusion = open_session(client_options(folder, "assistance-fusion", endpoint))
    launcher = open_session(client_options(folder, LAUNCHER, endpoint))
    genuine = {"reference": open_session(client_options(folder, "assistance-fusion", endpoint)),
               "arm_mode": open_session(client_options(folder, "operator-console", endpoint)),
               "frame_command": open_session(client_options(folder, RECORDER, endpoint)),
               "active_model": open_session(client_options(folder, "model-training", endpoint))}
    peer = open_session(ZenohOptions(mode="peer", connect=(endpoint,), listen=(f"tcp/127.0.0.1:{free_port_factory()}",),
                                     multicast_scouting=False))
    console = open_session(client_options(folder, "operator-console", endpoint))
    sessions = [arm, fusion, launcher, *genuine.values(), peer, console]
    try:
        messages = _messages()
        receiver = {"reference": arm, "arm_mode": arm, "frame_command": arm, "active_model": fusion}
        got: dict[str, list[int]] = {attr: [] for attr in messages}

        def on_sample(attr: str, sample: zenoh.Sample) -> None:
            got[attr].append(type(messages[attr]).decode(sample.payload.to_bytes()).seq)

        subscribers = [receiver[a].declare_subscriber(getattr(keys, a), lambda s, a=a: on_sample(a, s))
                       for a in messages]
        tokens_seen: list[str] = []
        watcher = launcher.liveliness().declare_subscriber(
            keys.alive_any, lambda s: tokens_seen.append(f"{s.kind} {s.key_expr}"))
        # The forgers: every message from the peer; from the console all but its own (the arm mode).
        forgers = [(peer, PEER_SEQ, list(messages)), (console, CONSOLE_SEQ, [a for a in messages if a != "arm_mode"])]
        tokens = [peer.liveliness().declare_token(keys.alive("arm-simulation")),
                  console.liveliness().declare_token(keys.alive("arm-simulation"))]
        forged = [(s.declare_publisher(getattr(keys, a)), a, seq) for s, seq, attrs in forgers for a in attrs]
        real = [(genuine[a].declare_publisher(getattr(keys, a)), a, GENUINE_SEQ) for a in messages]
        for publisher, attr, _ in real:
            poll_until(lambda p=publisher: p.matching_status.matching,
                       WAIT_S, f"the genuine {attr} to see its subscriber")
        for _ in range(3):
            for publisher, attr, seq in [*forged, *real]:
                message = messages[attr]
                message.seq = seq
                publisher.put(message.encode())
            time.sleep(0.05)
        poll_until(lambda: all(got.values()), WAIT_S, "the genuine messages")
        time.sleep(SETTLE_S)
        assert {a: set(seqs) for a, seqs in got.items()} == {a: {GENUINE_SEQ} for a in messages}
        assert [p.matching_status.matching for p, _, _ in forged] == [False] * len(forged)
        # Nobody sees the forged tokens; the arm's own token shows up.
        assert tokens_seen == []
        assert [r.ok for r in launcher.liveliness().get(keys.alive_any, timeout=1.0) if r.ok] == []
        tokens.append(arm.liveliness().declare_token(keys.alive("arm-simulation")))
        poll_until(lambda: tokens_seen == [f"{zenoh.SampleKind.PUT} {keys.alive('arm-simulation')}"],
                   WAIT_S, "the arm's token")
        del subscribers, watcher, tokens
    finally:
        for session in sessions:
            session.close()


def test_a_service_cannot_take_another_ones_liveliness_token_or_answer_its_health(secured, keys):
    folder, endpoint, _ = secured
    arm = open_session(client_options(folder, "arm-simulation", endpoint))
    console = open_session(client_options(folder, "operator-console", endpoint))
    launcher = open_session(client_options(folder, LAUNCHER, endpoint))
    try:
        tokens = [console.liveliness().declare_token(keys.alive("arm-simulation")),  # forged first
                  console.liveliness().declare_token(keys.alive("model-training"))]
        health = keys.health("arm-simulation")
        queryables = [console.declare_queryable(health, lambda q: q.reply(health, b"forged")),
                      arm.declare_queryable(health, lambda q: q.reply(health, b"arm"))]
        tokens.append(arm.liveliness().declare_token(keys.alive("arm-simulation")))

        def alive() -> list[str]:
            return [str(r.ok.key_expr) for r in launcher.liveliness().get(keys.alive_any, timeout=1.0) if r.ok]

        poll_until(lambda: alive() == [keys.alive("arm-simulation")], WAIT_S, "the arm's token")
        replies = [r.ok.payload.to_bytes() for r in launcher.get(keys.health_any, timeout=1.0) if r.ok]
        assert replies == [b"arm"]
        # The launcher may look, not talk.
        got = []
        sub = arm.declare_subscriber(keys.reference, lambda s: got.append(s))
        launcher.put(keys.reference, b"launcher")
        console.put(keys.alive("x"), b"")
        time.sleep(SETTLE_S)
        assert got == []
        del tokens, queryables, sub
    finally:
        for session in (arm, console, launcher):
            session.close()


def test_fusion_queries_the_active_model_and_others_cannot(secured, keys):
    folder, endpoint, _ = secured
    training = open_session(client_options(folder, "model-training", endpoint))
    fusion = open_session(client_options(folder, "assistance-fusion", endpoint))
    console = open_session(client_options(folder, "operator-console", endpoint))
    try:
        wildcard = "teleassist/*/model/active"
        queryable = training.declare_queryable(wildcard, lambda q: q.reply(keys.active_model, b"model"))

        def answers(session: zenoh.Session) -> list[bytes]:
            return [r.ok.payload.to_bytes() for r in session.get(keys.active_model, timeout=1.0) if r.ok]

        poll_until(lambda: answers(fusion) == [b"model"], WAIT_S, "model-training's reply to the fusion")
        assert answers(console) == []
        del queryable
    finally:
        for session in (training, fusion, console):
            session.close()


def test_the_router_process_takes_the_configuration_file(tmp_path, free_port, keys):
    endpoint = f"tcp/127.0.0.1:{free_port}"
    path = write_security(tmp_path / "sec", keys, [endpoint], certificates=False)
    stop = threading.Event()
    codes: list[int] = []
    thread = threading.Thread(target=lambda: codes.append(router_main.main((), stop, str(path))))
    thread.start()
    try:
        deadline = time.monotonic() + WAIT_S
        while True:
            try:
                session = open_session(client_options(tmp_path / "sec", "arm-simulation", endpoint), 500)
                break
            except zenoh.ZError:
                if time.monotonic() > deadline:
                    raise
        session.close()
        with pytest.raises(zenoh.ZError, match=r"Unable to connect"):
            open_session(ZenohOptions(mode="client", connect=(endpoint,), multicast_scouting=False), 500)
    finally:
        stop.set()
        thread.join(timeout=WAIT_S)
    assert codes == [0]
    bad = tmp_path / "bad.json5"
    bad.write_text('{ access_control: { enabled: "maybe" } }')
    result = subprocess.run([sys.executable, "-m", "teleassist_services.zenoh_router", "--config", str(bad)], cwd=ROOT,
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 2
    assert "cannot load the Zenoh configuration file" in result.stderr


def test_certs_writes_private_files_and_rotation_changes_the_passwords(tmp_path, keys):
    out = tmp_path / "sec"
    write_security(out, keys, ["tls/0.0.0.0:7447"], hosts=["robot.lab", "10.0.0.5"])
    files = [p for p in out.rglob("*") if p.is_file()]
    assert files and all(stat.S_IMODE(p.stat().st_mode) == 0o600 for p in files)
    assert all(stat.S_IMODE(p.stat().st_mode) == 0o700 for p in [out, *(p for p in out.rglob("*") if p.is_dir())])
    before = {s: read_credentials(out / s / "credentials") for s in SUBJECTS}
    assert [u for u, _ in before.values()] == list(SUBJECTS)
    assert len({p for _, p in before.values()}) == len(SUBJECTS)
    users = (out / "router" / "users.txt").read_text().split()
    assert users == [f"{u}:{p}" for u, p in before.values()]
    config = (out / "router" / "router.json5").read_text()
    assert not any(p in config for _, p in before.values())  # the router's file names the dictionary only
    text = subprocess.run(["openssl", "x509", "-in", str(out / "router" / "cert.pem"), "-noout", "-text"],
                          capture_output=True, text=True, check=True).stdout
    for name in ("DNS:localhost", "IP Address:127.0.0.1", "DNS:zenoh", "DNS:robot.lab", "IP Address:10.0.0.5"):
        assert name in text
    subject = subprocess.run(["openssl", "x509", "-in", str(out / "arm-simulation" / "cert.pem"), "-noout",
                              "-subject"], capture_output=True, text=True, check=True).stdout
    assert "CN = arm-simulation" in subject
    ca = (out / "ca" / "ca.pem").read_bytes()
    write_security(out, keys, ["tls/0.0.0.0:7447"])  # again: everything kept
    assert {s: read_credentials(out / s / "credentials") for s in SUBJECTS} == before
    write_security(out, keys, ["tls/0.0.0.0:7447"], rotate=True)
    after = {s: read_credentials(out / s / "credentials") for s in SUBJECTS}
    assert all(after[s][1] != before[s][1] for s in SUBJECTS)
    assert (out / "ca" / "ca.pem").read_bytes() == ca


# ------------------------------------------------------------------------------------------------------------
# TLS: the link for two hosts
# ------------------------------------------------------------------------------------------------------------


def _put_arrives(sender: zenoh.Session, receiver: zenoh.Session, key: str) -> bool:
    got: list[bytes] = []
    sub = receiver.declare_subscriber(key, lambda s: got.append(s.payload.to_bytes()))
    publisher = sender.declare_publisher(key)
    deadline = time.monotonic() + WAIT_S
    while not publisher.matching_status.matching and time.monotonic() < deadline:
        time.sleep(0.005)
    for _ in range(3):
        publisher.put(b"x")
        time.sleep(0.05)
    deadline = time.monotonic() + SETTLE_S
    while not got and time.monotonic() < deadline:
        time.sleep(0.005)
    publisher.undeclare()
    sub.undeclare()
    return bool(got)


def test_tls_link_with_logins(tmp_path, free_port, keys):
    endpoint = f"tls/localhost:{free_port}"
    out = tmp_path / "sec"
    path = write_security(out, keys, [endpoint])
    with zenoh.open(zenoh.Config.from_file(str(path))):
        arm = open_session(client_options(out, "arm-simulation", endpoint))
        fusion = open_session(client_options(out, "assistance-fusion", endpoint))
        assert arm.info.routers_zid() and fusion.info.routers_zid()
        assert _put_arrives(arm, fusion, keys.arm_state)
        assert not _put_arrives(fusion, arm, keys.task_frames)  # the ACL holds on TLS links too
        arm.close()
        fusion.close()
        user, password = read_credentials(out / "arm-simulation" / "credentials")
        refused = [
            ZenohOptions(mode="client", connect=(endpoint,), multicast_scouting=False, user=user, password=password),
            ZenohOptions(mode="client", connect=(f"tcp/localhost:{free_port}",), multicast_scouting=False,
                         user=user, password=password),  # plain TCP to the TLS port
            ZenohOptions(mode="client", connect=(endpoint,), multicast_scouting=False,
                         tls_root_ca=str(out / "arm-simulation" / "ca.pem")),  # TLS but no login
        ]
        for options in refused:
            with pytest.raises(zenoh.ZError, match=r"Unable to connect"):
                open_session(options, 1000)


def test_mutual_tls_identifies_services_by_their_certificate(tmp_path, free_port, keys):
    endpoint = f"tls/localhost:{free_port}"
    out = tmp_path / "sec"
    path = write_security(out, keys, [endpoint], mtls=True)
    config = json.loads(path.read_text().split("\n", 1)[1])
    assert "auth" not in config["transport"] and config["transport"]["link"]["tls"]["enable_mtls"] is True

    def mtls(subject: str) -> ZenohOptions:
        folder = out / subject
        return ZenohOptions(mode="client", connect=(endpoint,), multicast_scouting=False,
                            tls_root_ca=str(folder / "ca.pem"), tls_certificate=str(folder / "cert.pem"),
                            tls_private_key=str(folder / "key.pem"))

    with zenoh.open(zenoh.Config.from_file(str(path))):
        arm, fusion, console = (open_session(mtls(s)) for s in ("arm-simulation", "assistance-fusion",
                                                                "operator-console"))
        assert _put_arrives(arm, fusion, keys.arm_state)
        assert not _put_arrives(console, fusion, keys.arm_state)
        assert _put_arrives(console, fusion, keys.operator_command)
        for session in (arm, fusion, console):
            session.close()
        with pytest.raises(zenoh.ZError, match=r"Unable to connect"):  # no client certificate
            open_session(ZenohOptions(mode="client", connect=(endpoint,), multicast_scouting=False,
                                      tls_root_ca=str(out / "arm-simulation" / "ca.pem")), 1000)


def test_grants_dataclass_is_complete():
    # Every kind of grant has its Zenoh messages; a new kind without them would silently grant nothing.
    from teleassist.security import _MESSAGES

    assert set(_MESSAGES) == set(Grants.__dataclass_fields__)


@pytest.mark.parametrize(("mtls", "login"), [(False, "login user/password"),
                                             (True, "login client certificate (mutual TLS)")])
def test_the_router_says_how_sessions_log_in(tmp_path, free_port, keys, caplog, mtls, login):
    path = write_security(tmp_path / "sec", keys, [f"tls/localhost:{free_port}"], mtls=mtls)
    stop = threading.Event()
    stop.set()  # open, log, close
    with caplog.at_level("INFO", logger="teleassist"):
        assert router_main.main((), stop, str(path)) == 0
    assert f"access control on, {len(acl_config(keys)['rules'])} rules; {login})" in caplog.text
    assert "not authenticated" not in caplog.text
    open_path = tmp_path / "open.json5"
    open_path.write_text(json.dumps(router_config([f"tcp/127.0.0.1:{free_port}"], None)))
    with caplog.at_level("INFO", logger="teleassist"):
        assert router_main.main((), stop, str(open_path)) == 0
    assert "no user/password dictionary and no mutual TLS: sessions are not authenticated" in caplog.text


def test_the_documented_two_host_setup(tmp_path, free_port, keys):
    """docs/security.md, "Two hosts": certs on one machine, the router's folder copied to the robot, a service
    started with the documented flags connecting over TLS by the robot's address."""
    import argparse
    import shutil

    from teleassist.transport import add_zenoh_arguments, zenoh_options_from_args

    made, robot = tmp_path / "secrets", tmp_path / "robot" / "router"
    assert cli_main(["certs", "--out", str(made), "--namespace", keys.namespace, "--listen",
                     f"tls/0.0.0.0:{free_port}", "--host", "127.0.0.1", "--mount-dir", str(robot)]) == 0
    shutil.copytree(made / "router", robot)
    shutil.rmtree(made / "router")  # the router runs from its copy only

    def service(name: str, address: str) -> zenoh.Session:
        parser = add_zenoh_arguments(argparse.ArgumentParser())
        args = parser.parse_args(["--mode", "client", "--connect", f"tls/{address}:{free_port}",
                                  "--no-multicast-scouting", "--credentials", str(made / name / "credentials"),
                                  "--tls-root-ca", str(made / name / "ca.pem")])
        return open_session(zenoh_options_from_args(args, environ={}), 5000)

    with zenoh.open(zenoh.Config.from_file(str(robot / "router.json5"))):
        arm, fusion = service("arm-simulation", "localhost"), service("assistance-fusion", "127.0.0.1")
        try:
            assert _put_arrives(arm, fusion, keys.arm_state)
            assert not _put_arrives(fusion, arm, keys.arm_state)
        finally:
            arm.close()
            fusion.close()


# ------------------------------------------------------------------------------------------------------------
# Two sites: the operator's router a subject of the robot's (docs/sites.md)
# ------------------------------------------------------------------------------------------------------------


def test_the_site_routers_may_do_what_their_sites_services_may(keys):
    robot, operator = site_tables(keys, ("operator-console",))
    assert list(robot) == [*SUBJECTS, OPERATOR_ROUTER] and list(operator) == ["operator-console", LAUNCHER,
                                                                             ROBOT_ROUTER]
    for attr, owners in OWNERS.items():  # by the hand-written tables above
        key = zenoh.KeyExpr(getattr(keys, attr))
        puts = any(zenoh.KeyExpr(p).includes(key) for p in robot[OPERATOR_ROUTER].put)
        reads = any(zenoh.KeyExpr(p).includes(key) for p in robot[OPERATOR_ROUTER].subscribe)
        assert puts == ("operator-console" in owners) and reads == ("operator-console" in READERS[attr]), attr
        robot_puts = any(zenoh.KeyExpr(p).includes(key) for p in operator[ROBOT_ROUTER].put)
        assert robot_puts == bool(owners & {"assistance-fusion", "arm-simulation", "model-training"}), attr
    assert robot[OPERATOR_ROUTER] == grants(keys)["operator-console"]  # one service: exactly its grants
    assert union([Grants(put=("a", "b")), Grants(put=("b", "c"), watch=("w",))]) == Grants(put=("a", "b", "c"),
                                                                                          watch=("w",))
    acl = acl_config(keys, table=operator, zids={ROBOT_ROUTER: ROBOT_ROUTER_ZID})
    assert {"id": ROBOT_ROUTER, "zids": [ROBOT_ROUTER_ZID]} in acl["subjects"]


@pytest.mark.parametrize("protocol", ["tcp", "tls"])  # as `teleassist up --site` writes them; as `certs` does
def test_two_routers_carry_the_operators_keys_only(tmp_path, free_port_factory, keys, protocol):
    """The robot's router and the operator's, joined on loopback."""
    host = "127.0.0.1" if protocol == "tcp" else "localhost"  # a name of both routers' certificates
    robot_endpoint, operator_endpoint = (f"{protocol}/{host}:{free_port_factory()}" for _ in range(2))
    out, tls = tmp_path / "sec", protocol == "tls"
    robot_path = write_security(out, keys, [robot_endpoint], certificates=tls, operator_site=("operator-console",))
    operator_path = write_security(out, keys, [operator_endpoint], certificates=tls,
                                   operator_site=("operator-console",), peer_router=robot_endpoint)
    assert operator_path.parent.name == OPERATOR_ROUTER
    assert RECORDER not in operator_path.with_name("users.txt").read_text()  # it logs in at the robot site only
    with zenoh.open(zenoh.Config.from_file(str(robot_path))), zenoh.open(zenoh.Config.from_file(str(operator_path))):
        with pytest.raises(zenoh.ZError, match=r"Unable to connect"):
            open_session(client_options(out, RECORDER, operator_endpoint))
        console = open_session(client_options(out, "operator-console", operator_endpoint))
        fusion = open_session(client_options(out, "assistance-fusion", robot_endpoint))
        arm = open_session(client_options(out, "arm-simulation", robot_endpoint))
        with console, fusion, arm:
            poll_until(lambda: _put_arrives(console, fusion, keys.operator_command), 15.0, "a command across")
            assert _put_arrives(arm, console, keys.arm_state)  # and the arm's state back
            assert not _put_arrives(console, arm, keys.reference)  # the console may not forge a reference
            assert not _put_arrives(console, arm, keys.frame_command)
