"""``POST /api/v1/demonstrations/files``: one file as multipart/form-data, as a browser's file input sends it.

Recordings written here by the real libraries (rosbags' ROS 1 and rosbag2 writers, mcap + mcap-ros2-support's)
and demonstration files in the three formats go through the real app (TestClient, the real store); the stored
documents are compared with the source poses, and every refusal (401, 413, 415, 422 naming the field or topic)
stores nothing and leaves no temporary file.
"""

from __future__ import annotations

import os
import re
import tempfile
import threading
import time
import tracemalloc
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest
import uvicorn
from fastapi.testclient import TestClient
from mcap_ros2.writer import Writer as McapWriter
from rosbags.rosbag1 import Writer as Bag1Writer
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Bag2Writer
from rosbags.typesys import Stores, get_typestore

from teleassist import ros2
from teleassist.demonstration_io import (
    demonstration_from_dict,
    demonstration_to_csv,
    demonstration_to_json,
    demonstration_to_msgpack,
)
from teleassist.demonstrations import Demonstration
from teleassist.synthetic import planar_ndt_demonstrations, pose_ndt_demonstrations
from teleassist_services.model_training.api.app import create_app
from teleassist_services.model_training.config import Settings
from teleassist_services.model_training.runner import JobRunner
from teleassist_services.model_training.store import Store

TOKEN = "test-token-0123456789abcdef"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
FILES = "/api/v1/demonstrations/files"
T0_NS = 1_700_000_000_000_000_000  # the recordings' first stamp (ns since the epoch)
GAP_S = 2.0  # between the two demonstrations of a recording
MAPPING = {"tool": "/tool_pose", "frame.surface": "/surface_pose"}
MAX_BODY_SIZE = 16 * 2**20


@pytest.fixture(scope="module")
def source() -> tuple[list[Demonstration], list[np.ndarray]]:
    """Two pose-task demonstrations and their stamps in ns, 2 s apart."""
    demos = pose_ndt_demonstrations(np.random.default_rng(0), n_demos=2, rate_hz=50.0)
    stamps, offset = [], T0_NS
    for demo in demos:
        stamps.append(offset + np.round((demo.t - demo.t[0]) * 1e9).astype(np.int64))
        offset = int(stamps[-1][-1]) + int(GAP_S * 1e9)
    return demos, stamps


def _messages(source) -> list[tuple[str, int, object]]:
    """(topic, stamp in ns, PoseStamped in ROS 2 Jazzy's types) of the tool and the surface, in time order."""
    out = []
    for demo, t_ns in zip(*source, strict=True):
        for i, stamp in enumerate(t_ns.tolist()):
            out.append(("/tool_pose", stamp, ros2.pose_stamped(demo.X[i], stamp, "world")))
            out.append(("/surface_pose", stamp, ros2.pose_stamped(demo.frames["surface"][i], stamp, "world")))
    return out


def write_bag(path: Path, messages) -> Path:
    """A ROS 1 bag of the same poses in Noetic's types."""
    ts = get_typestore(Stores.ROS1_NOETIC)
    T = ts.types
    with Bag1Writer(path) as writer:
        connections = {}
        for topic, stamp, msg in messages:
            if topic not in connections:
                connections[topic] = writer.add_connection(topic, msg.__msgtype__, typestore=ts)
            p, q = msg.pose.position, msg.pose.orientation
            ros1 = T[msg.__msgtype__](
                header=T["std_msgs/msg/Header"](seq=0, stamp=T["builtin_interfaces/msg/Time"](
                    sec=msg.header.stamp.sec, nanosec=msg.header.stamp.nanosec), frame_id=msg.header.frame_id),
                pose=T["geometry_msgs/msg/Pose"](
                    position=T["geometry_msgs/msg/Point"](x=p.x, y=p.y, z=p.z),
                    orientation=T["geometry_msgs/msg/Quaternion"](x=q.x, y=q.y, z=q.z, w=q.w)))
            writer.write(connections[topic], stamp, bytes(ts.serialize_ros1(ros1, msg.__msgtype__)))
    return path


def write_rosbag2(folder: Path, messages, storage: StoragePlugin) -> Path:
    """A rosbag2 bag; the storage file alone is returned (a single .mcap or .db3 beside metadata.yaml)."""
    with Bag2Writer(folder, version=9, storage_plugin=storage) as writer:
        connections = {}
        for topic, stamp, msg in messages:
            if topic not in connections:
                connections[topic] = writer.add_connection(topic, msg.__msgtype__, typestore=ros2.typestore())
            writer.write(connections[topic], stamp, ros2.encode(msg))
    (path,) = [p for p in folder.iterdir() if p.suffix in (".mcap", ".db3")]
    return path


def _as_dict(value: object) -> object:
    if hasattr(value, "__dataclass_fields__"):
        return {k: _as_dict(getattr(value, k)) for k in value.__dataclass_fields__}
    return [_as_dict(v) for v in value] if isinstance(value, list) else value


def write_mcap(path: Path, messages) -> Path:
    """A plain ROS 2 MCAP file by mcap-ros2-support's writer (schemas from the .msg text)."""
    with path.open("wb") as f:
        writer = McapWriter(f)
        schemas = {}
        for topic, stamp, msg in messages:
            msgtype = msg.__msgtype__
            if msgtype not in schemas:
                schemas[msgtype] = writer.register_msgdef(
                    msgtype, ros2.typestore().generate_msgdef(msgtype, ros_version=2)[0])
            writer.write_message(topic, schemas[msgtype], _as_dict(msg), log_time=stamp, publish_time=stamp)
        writer.finish()
    return path


class Api:
    """The real app over a fresh store, temporary files in a folder of their own (to see that none is left)."""

    def __init__(self, root: Path) -> None:
        self.settings = Settings(api_token=TOKEN, models_dir=root / "models", data_dir=root / "data",
                                 max_body_size=MAX_BODY_SIZE)
        self.store = Store(self.settings.models_dir, self.settings.data_dir)
        self.store.load()
        self.jobs = JobRunner(self.store).start()
        self.client = TestClient(create_app(self.settings, self.store, self.jobs))

    def post(self, name: str, content: bytes, fields: dict | None = None, content_type: str | None = None,
             headers: dict | None = None):
        files = {"file": (name, content, content_type or "application/octet-stream")}
        return self.client.post(FILES, files=files, data=fields or {}, headers=AUTH if headers is None else headers)

    def stored(self, summary: dict) -> Demonstration:
        response = self.client.get(f"/api/v1/demonstrations/{summary['id']}", headers=AUTH)
        assert response.status_code == 200, response.text
        return demonstration_from_dict(response.json())


@pytest.fixture
def api(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[Api]:
    (tmp_path / "tmp").mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path / "tmp"))
    api = Api(tmp_path)
    yield api
    api.client.close()
    api.jobs.stop()
    assert list((tmp_path / "tmp").iterdir()) == []  # every temporary file and folder removed


@pytest.mark.parametrize("kind", [
    "bag",  # a ROS 1 .bag
    "mcap",  # a plain ROS 2 .mcap file (mcap-ros2-support)
    "rosbag2-mcap",  # the .mcap storage file of a rosbag2 bag, without its metadata.yaml
    "rosbag2-db3",  # the .db3 storage file of a rosbag2 bag, without its metadata.yaml
])
def test_a_recording_gives_its_demonstrations(api: Api, tmp_path: Path, source, kind: str) -> None:
    messages = _messages(source)
    if kind == "bag":
        path = write_bag(tmp_path / "session.bag", messages)
    elif kind == "mcap":
        path = write_mcap(tmp_path / "session.mcap", messages)
    else:
        path = write_rosbag2(tmp_path / "bag", messages, StoragePlugin.MCAP if kind == "rosbag2-mcap"
                             else StoragePlugin.SQLITE3)
    response = api.post(path.name, path.read_bytes(), MAPPING)
    assert response.status_code == 201, response.text
    body = response.json()
    assert body["count"] == 2 and len({d["id"] for d in body["data"]}) == 2
    assert [d["name"] for d in body["data"]] == [f"{path.name}-0", f"{path.name}-1"]
    assert api.client.get("/api/v1/demonstrations", headers=AUTH).json()["count"] == 2
    for summary, ref, t_ns in zip(body["data"], *source, strict=True):
        demo = api.stored(summary)
        assert (summary["space"], summary["frames"], summary["n_samples"]) == ("pose", ["surface"], ref.n_samples)
        np.testing.assert_allclose(demo.t, (t_ns - T0_NS) / 1e9, rtol=0, atol=1e-12)
        for got, want in ((demo.X, ref.X), (demo.frames["surface"], ref.frames["surface"])):
            np.testing.assert_allclose(got[:, :3], want[:, :3], rtol=0, atol=1e-12)
            # the store keeps w >= 0: compare up to the quaternion's sign
            signs = np.sign(np.sum(got[:, 3:] * want[:, 3:], axis=1, keepdims=True))
            np.testing.assert_allclose(got[:, 3:], signs * want[:, 3:], rtol=0, atol=1e-12)
        assert demo.metadata["stamp_origin_ns"] == T0_NS and demo.metadata["recording"] == path.name


def test_the_mapping_fields_reach_the_reader(api: Api, tmp_path: Path, source) -> None:
    """start, end, rate_hz, planar space and a name prefix: the first demonstration's first second at 10 Hz."""
    path = write_bag(tmp_path / "session.bag", _messages(source))
    fields = {**MAPPING, "space": "planar", "start": "0.25", "end": "1.25", "rate_hz": "10", "split_gap_s": "0.5",
              "parent": "world", "name": "scan"}
    response = api.post("session.bag", path.read_bytes(), fields)
    assert response.status_code == 201, response.text
    (summary,) = response.json()["data"]
    demo = api.stored(summary)
    assert (summary["name"], summary["space"]) == ("scan-0", "planar")
    np.testing.assert_allclose(demo.t, 0.25 + 0.1 * np.arange(11), rtol=0, atol=1e-9)


@pytest.mark.parametrize("fmt", ["json", "msgpack", "csv"])
def test_a_demonstration_file_in_each_format(api: Api, fmt: str) -> None:
    demo = planar_ndt_demonstrations(np.random.default_rng(1), 1)[0]
    content, media_type, fields = {
        "json": (demonstration_to_json(demo), "application/json", {}),
        "msgpack": (demonstration_to_msgpack(demo), "application/msgpack", {}),
        "csv": (demonstration_to_csv(demo), "text/csv", {"space": "planar", "name": demo.name}),
    }[fmt]
    response = api.post(f"demo.{fmt}", content, fields, media_type)
    assert response.status_code == 201, response.text
    (summary,) = response.json()["data"]
    stored = api.stored(summary)
    assert stored.name == demo.name
    np.testing.assert_array_equal(stored.t, demo.t)
    np.testing.assert_array_equal(stored.X, demo.X)
    np.testing.assert_array_equal(stored.frames["surface"], demo.frames["surface"])


def _bag(tmp_path: Path, source) -> bytes:
    return write_bag(tmp_path / "session.bag", _messages(source)).read_bytes()


REFUSED = [
    # (file name, content(tmp_path, source), form fields, status, regex on the response text); id: the case
    pytest.param("x.bag", _bag, {"frame.surface": "/surface_pose"}, 422,
                 r'"loc":\["body","tool"\],"msg":"tool: give a topic or a tf frame', id="no-tool"),
    pytest.param("x.bag", _bag, {"tool": "/tool_pose"}, 422, r'"loc":\["body","frames"\].*at least one task frame',
                 id="no-frame"),
    pytest.param("x.bag", _bag, {**MAPPING, "frame.surface": "/nowhere"}, 422,
                 r"\"loc\":\[\"body\",\"frame.surface\"\].*frames\['surface'\]: '/nowhere' is neither a pose topic",
                 id="missing-topic"),
    pytest.param("x.bag", _bag, {**MAPPING, "rate_hz": "-1"}, 422, r'"loc":\["body","rate_hz"\]', id="bad-rate"),
    pytest.param("x.bag", _bag, {**MAPPING, "space": "euclidean-2"}, 422,
                 r"space: expected 'pose' or 'planar'", id="recording-space"),
    pytest.param("x.bag", _bag, {**MAPPING, "frame.a b": "/x"}, 422, r'"loc":\["body","frame.a b"\]',
                 id="bad-frame-name"),
    pytest.param("x.bag", _bag, {**MAPPING, "colour": "red"}, 422, r'"loc":\["body","colour"\]', id="unknown-field"),
    pytest.param("x.bag", lambda tmp_path, source: b"#ROSBAG V2.0\n" + b"\0" * 100, MAPPING, 422,
                 r"x\.bag: cannot be read", id="truncated-bag"),
    pytest.param("x.json", lambda tmp_path, source: demonstration_to_json(planar_ndt_demonstrations(
        np.random.default_rng(1), 1)[0]), {"tool": "/tool_pose"}, 422, r'"loc":\["body","tool"\].*a json file takes',
                 id="json-with-tool"),
    pytest.param("x.csv", lambda tmp_path, source: b"t,x1\n0,1\n", {}, 422, r'"loc":\["body","space"\]',
                 id="csv-without-space"),
    pytest.param("x.txt", lambda tmp_path, source: b"hello", {}, 415, r"not a demonstration .* or a recording",
                 id="unknown-type"),
    pytest.param("x.mcap", lambda tmp_path, source: b"\x89MCAP0\r\n" + b"\0" * MAX_BODY_SIZE, MAPPING, 413,
                 r"Content Too Large", id="too-large"),
]


@pytest.mark.parametrize(("name", "content", "fields", "status", "match"), REFUSED)
def test_refused_uploads_store_nothing(api: Api, tmp_path: Path, source, name, content, fields, status,
                                       match) -> None:
    response = api.post(name, content(tmp_path, source), fields)
    assert response.status_code == status, response.text
    assert re.search(match, response.text), response.text
    assert list(api.settings.data_dir.glob("*.json")) == []


def test_refused_requests(api: Api) -> None:
    """No token, another content type, no file field."""
    assert api.post("x.bag", b"", MAPPING, headers={}).status_code == 401
    response = api.client.post(FILES, content=b"{}", headers={**AUTH, "content-type": "application/json"})
    assert response.status_code == 415 and "multipart/form-data" in response.text
    response = api.client.post(FILES, data={"tool": "/tool_pose"}, files={"other": ("x", b"")}, headers=AUTH)
    assert response.status_code == 422 and '"loc":["body","file"]' in response.text, response.text


def test_a_large_upload_streams_through_uvicorn_to_disk(api: Api, tmp_path: Path, free_port: int) -> None:
    """Real uvicorn and an httpx client that streams the file: neither side holds the file in memory (Python's
    allocations, traced, stay under half of it: about 4 MiB for 15), a file over max_body_size gets 413, and no
    temporary file is left."""
    server = uvicorn.Server(uvicorn.Config(api.client.app, host="127.0.0.1", port=free_port, log_config=None,
                                           lifespan="off"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 10.0
    while not server.started and time.monotonic() < deadline:
        time.sleep(0.01)
    try:
        for n_mib, status in ((MAX_BODY_SIZE // 2**20 - 1, 415), (MAX_BODY_SIZE // 2**20 + 1, 413)):
            path = tmp_path / "large.bin"
            with path.open("wb") as f:
                for _ in range(n_mib):
                    f.write(os.urandom(2**20))  # no recording's magic: parsed to its end, then refused (415)
            tracemalloc.start()
            with path.open("rb") as f:
                response = httpx.post(f"http://127.0.0.1:{free_port}{FILES}", headers=AUTH, timeout=30.0,
                                      files={"file": ("large.bin", f, "application/octet-stream")})
            _, peak = tracemalloc.get_traced_memory()
            tracemalloc.stop()
            assert response.status_code == status, response.text
            assert peak < n_mib * 2**20 / 2, f"{peak / 2**20:.1f} MiB traced for a {n_mib} MiB upload"
    finally:
        server.should_exit = True
        thread.join(10.0)
