"""``teleassist record``: through a real router with the generated logins and ACL, each stream's owner puts a few
messages and the recorder, logged in as ``demo-recorder``, writes them to MCAP; the file is read back with mcap's
own reader: every message rebuilt from its JSON equals the one put, every document validates against its channel's
JSON schema (jsonschema), and the log times are the arrival times.
"""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import jsonschema
import numpy as np
import pytest
import zenoh
from mcap.reader import make_reader

from teleassist.keys import Keys
from teleassist.messages import ArmState, FusionStatus, Message, OperatorCommand, Reference, StatusCode, TaskFrames
from teleassist.security import RECORDER, grants
from teleassist.session_recording import SessionRecorder, streams
from teleassist.transport import Counters, wait_for_subscribers, zenoh_config
from teleassist_services import cli
from teleassist_services.session_recorder import record
from teleassist_services.zenoh_router.credentials import client_options, write_security

N_EACH = 3  # messages per stream
WAIT_S = 10.0


def _messages(keys: Keys, rng: np.random.Generator) -> list[tuple[str, Message]]:
    """N_EACH of each stream, in the pose space, with random arrays (unit quaternions, SPD matrices)."""

    def pose() -> np.ndarray:
        q = rng.normal(size=4)
        return np.concatenate((rng.normal(size=3), q / np.linalg.norm(q)))

    def spd() -> np.ndarray:
        A = rng.normal(size=(6, 6))
        return A @ A.T + 6.0 * np.eye(6)

    out: list[tuple[str, Message]] = []
    for i in range(N_EACH):
        header = {"seq": i, "stamp_ns": 1_700_000_000_000_000_000 + i * 10_000_000}
        out += [
            (keys.operator_command, OperatorCommand("pose", pose(), spd(), enabled=i % 2 == 0, source="test",
                                                    **header)),
            (keys.reference, Reference("pose", pose(), spd(), spd(), rng.uniform(size=6), model_id="m",
                                       model_version=2, status=StatusCode.NO_MODEL, command_seq=i, state_seq=i,
                                       **header)),
            (keys.arm_state, ArmState("pose", pose(), rng.normal(size=6), mode="hold", status_text="ok",
                                      reference_seq=i, joint_positions=rng.normal(size=7), boot_id="b1", **header)),
            (keys.task_frames, TaskFrames("pose", ["base", "surface"], np.stack((pose(), pose())), **header)),
            (keys.fusion_status, FusionStatus(StatusCode.STALE_COMMAND, status_text="stale", counters={"ticks": i},
                                              **header)),
        ]
    return out


def test_every_stream_is_written_and_reads_back_equal(tmp_path: Path, free_port: int,
                                                      rng: np.random.Generator) -> None:
    keys = Keys("left-arm")
    endpoint = f"tcp/127.0.0.1:{free_port}"
    folder = tmp_path / "security"
    router = zenoh.open(zenoh.Config.from_file(str(write_security(folder, keys, [endpoint], certificates=False))))
    owners = {key: next(s for s, g in grants(keys).items() if key in g.put) for key in streams(keys)}
    sessions = {s: zenoh.open(zenoh_config(client_options(folder, s, endpoint))) for s in set(owners.values())}
    out, stop = tmp_path / "session.mcap", threading.Event()
    counters = Counters(("received", "written", "rejected"))
    recorder = threading.Thread(target=record, args=(out, keys, client_options(folder, RECORDER, endpoint)),
                                kwargs={"stop": stop, "counters": counters})
    recorder.start()
    try:
        publishers = {key: sessions[owner].declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
                      for key, owner in owners.items()}
        assert all(wait_for_subscribers(p, timeout_s=WAIT_S) for p in publishers.values())
        sent = _messages(keys, rng)
        put_times = []
        for key, message in sent:
            put_times.append(time.time_ns())
            publishers[key].put(message.encode())
        publishers[keys.arm_state].put(b"\x01not msgpack")  # rejected: counted, not written
        deadline = time.monotonic() + WAIT_S
        while counters["written"] + counters["rejected"] < len(sent) + 1 and time.monotonic() < deadline:
            time.sleep(0.01)
        received_by = time.time_ns()
    finally:
        stop.set()
        recorder.join(WAIT_S)
        for session in [*sessions.values(), router]:
            session.close()
    assert not recorder.is_alive()
    assert counters.snapshot() == {"received": len(sent) + 1, "written": len(sent), "rejected": 1}

    with out.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics.message_count == len(sent)
        channels = {c.topic: c for c in summary.channels.values()}
        assert set(channels) == set(streams(keys))
        assert {c.message_encoding for c in channels.values()} == {"json"}
        read = list(reader.iter_messages(log_time_order=False))
    by_key: dict[str, list] = {}
    for schema, channel, record_ in read:
        assert schema.encoding == "jsonschema" and schema.name == streams(keys)[channel.topic].__name__
        document = json.loads(record_.data)
        jsonschema.validate(document, json.loads(schema.data))
        by_key.setdefault(channel.topic, []).append((record_, document))
    for key, message_cls in streams(keys).items():
        expected = [(m, t) for (k, m), t in zip(sent, put_times, strict=True) if k == key]
        got = by_key[key]
        assert len(got) == N_EACH
        log_times = [r.log_time for r, _ in got]
        assert log_times == sorted(log_times)
        for (message, put_ns), (record_, document) in zip(expected, got, strict=True):
            assert message_cls(**document) == message  # every field, arrays exactly (float64 through JSON)
            assert put_ns <= record_.log_time <= received_by  # the arrival time on the recorder's clock
            assert (record_.publish_time, record_.sequence) == (message.stamp_ns, message.seq)


def test_a_recorder_on_the_callers_session_writes_only_its_keys(tmp_path: Path, zenoh_pair,
                                                              rng: np.random.Generator) -> None:
    """:class:`SessionRecorder` as the console uses it: on a session it did not open (still usable after), only the
    keys it was given (the others are heard by nobody)."""
    listener, connector = zenoh_pair
    keys = Keys("left-arm")
    out = tmp_path / "part.mcap"
    recorder = SessionRecorder(listener, out, {keys.arm_state: ArmState}).start()
    publishers = {key: connector.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
                  for key in (keys.arm_state, keys.operator_command)}
    assert wait_for_subscribers(publishers[keys.arm_state], timeout_s=WAIT_S)
    sent = [(key, message) for key, message in _messages(keys, rng) if key in publishers]
    for key, message in sent:
        publishers[key].put(message.encode())
    deadline = time.monotonic() + WAIT_S
    while recorder.counters["written"] < N_EACH and time.monotonic() < deadline:
        time.sleep(0.01)
    assert recorder.running
    assert recorder.stop() == {"received": N_EACH, "written": N_EACH, "rejected": 0}
    assert not recorder.running
    listener.put(keys.arm_state, b"after")  # the caller's session stays open
    with out.open("rb") as f:
        reader = make_reader(f)
        assert {c.topic for c in reader.get_summary().channels.values()} == {keys.arm_state}
        got = [ArmState(**json.loads(m.data)) for _, _, m in reader.iter_messages()]
    assert got == [m for k, m in sent if k == keys.arm_state]


def test_the_command_records_for_its_duration(tmp_path: Path, free_port: int) -> None:
    """``teleassist record`` with nothing to hear: a complete, empty MCAP file after --duration-s."""
    out = tmp_path / "empty.mcap"
    started = time.monotonic()
    code = cli.main(["record", "--out", str(out), "--namespace", "left-arm", "--duration-s", "0.3",
                     "--listen", f"tcp/127.0.0.1:{free_port}", "--no-multicast-scouting"])
    assert code == 0 and time.monotonic() - started >= 0.3
    with out.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics.message_count == 0


def test_bad_flags_are_refused(tmp_path: Path) -> None:
    assert cli.main(["record", "--out", str(tmp_path / "x.mcap"), "--namespace", "a/b"]) == 2
    with pytest.raises(SystemExit):
        cli.main(["record"])  # --out is required
