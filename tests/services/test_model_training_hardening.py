"""model-training against absurd input and unclean stops: demonstrations with absurd magnitudes get a 422 naming
the field (over REST, the real app in-process); the temporary files of writes killed with SIGKILL are removed
when the store opens; the real service closes half-sent requests after its header timeout and goes on answering.
"""

from __future__ import annotations

import json
import logging
import os
import re
import selectors
import signal
import socket
import subprocess
import sys
import textwrap
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import httpx
import msgpack
import numpy as np
import pytest
from fastapi.testclient import TestClient

from teleassist.demonstration_io import demonstration_to_csv, demonstration_to_dict
from teleassist.synthetic import planar_ndt_demonstrations, pose_ndt_demonstrations
from teleassist_services.model_training.api.app import create_app
from teleassist_services.model_training.config import Settings
from teleassist_services.model_training.runner import JobRunner
from teleassist_services.model_training.service import open_store
from teleassist_services.model_training.store import JOB_RECORDS_DIR, Store

REPO = Path(__file__).resolve().parents[2]
TOKEN = "hardening-token-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
BOUND_S = 30.0  # bound of every wait (a correctness bound on a busy machine, not a speed claim)


@pytest.fixture(autouse=True)
def _clean_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    for name in list(os.environ):
        if name.startswith("TELEASSIST_"):
            monkeypatch.delenv(name)


def files(*directories: Path) -> list[str]:
    return sorted(str(p) for d in directories for p in d.rglob("*") if p.is_file())


# ---- absurd demonstrations over REST ------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def api(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[TestClient, Path]]:
    root = tmp_path_factory.mktemp("absurd")
    settings = Settings(api_token=TOKEN, models_dir=root / "models", data_dir=root / "data")
    store = Store(settings.models_dir, settings.data_dir)
    store.load()
    jobs = JobRunner(store).start()
    with TestClient(create_app(settings, store, jobs)) as client:
        yield client, root
    jobs.stop()


def _planar() -> dict:
    demo = planar_ndt_demonstrations(np.random.default_rng(0), 1)[0]
    doc = demonstration_to_dict(demo)
    return json.loads(json.dumps(doc))  # plain lists


def _pose() -> dict:
    demo = pose_ndt_demonstrations(np.random.default_rng(0), 1)[0]
    return json.loads(json.dumps(demonstration_to_dict(demo)))


def _set(doc: dict, path: tuple, value: Any) -> dict:
    target = doc
    for key in path[:-1]:
        target = target[key]
    target[path[-1]] = value
    return doc


def _shift_t(doc: dict, offset: float) -> dict:
    doc["t"] = [t + offset for t in doc["t"]]
    return doc


def _stretch_t(doc: dict, factor: float) -> dict:
    doc["t"] = [t * factor for t in doc["t"]]
    return doc


ABSURD = [
    # (id, document, loc, message)
    pytest.param(lambda: _set(_planar(), ("X", 3, 0), 5e3), "X",
                 r"^X: position of sample 3 is 5000 m, beyond ±1000 m \(the limit\)$", id="position-5-km"),
    pytest.param(lambda: _set(_planar(), ("X", 0, 1), -1e300), "X",
                 r"^X: position of sample 0 is -1e\+300 m", id="position-1e300"),
    pytest.param(lambda: _set(_planar(), ("frames", "surface", 7, 1), 2e4), "frames['surface']",
                 r"^frames\['surface'\]: position of sample 7 is 20000 m", id="frame-position"),
    pytest.param(lambda: _set(_planar(), ("X", 2, 2), 1e6), "X",
                 r"^X: angle of sample 2 is 1e\+06 rad, beyond ±1000 rad", id="angle-1e6-rad"),
    pytest.param(lambda: _stretch_t(_planar(), 1e6), "t",
                 r"^t: the demonstration lasts \S+ s, more than the limit of 86400 s$", id="longer-than-a-day"),
    pytest.param(lambda: _shift_t(_planar(), 1.7e18), "t",
                 r"^t: t\[0\] = 1\.7e\+18 s is beyond ±1e\+10 s \(the limit\)$", id="nanosecond-stamps"),
    pytest.param(lambda: _set(_planar(), ("t", 5), 0.0), "t",
                 r"^t: time stamps \(s\) must be strictly increasing; t\[5\] = 0\.0 follows", id="not-increasing"),
    pytest.param(lambda: _set(_pose(), ("X", 4, 3), 1.5), "X",
                 r"^X: part 'orientation' must hold unit quaternions", id="quaternion-not-unit"),
    pytest.param(lambda: _set(_pose(), ("frames", "surface", 0), [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]),
                 "frames['surface']", r"^frames\['surface'\]: part 'orientation' must hold unit quaternions",
                 id="zero-frame-quaternion"),
    pytest.param(lambda: _set(_pose(), ("X", 1, 2), 1e4), "X", r"^X: position of sample 1 is 10000 m",
                 id="pose-position"),
]


@pytest.mark.parametrize(("make", "field", "match"), ABSURD)
def test_absurd_demonstrations_get_422_naming_the_field(
    api: tuple[TestClient, Path], make: Callable[[], dict], field: str, match: str,
) -> None:
    client, root = api
    before = files(root)
    doc = make()
    response = client.post("/api/v1/demonstrations", content=json.dumps(doc),
                           headers={**AUTH, "content-type": "application/json"})
    assert response.status_code == 422, response.text
    [error] = response.json()["detail"]
    assert error["loc"] == ["body", field], error
    assert re.search(match, error["msg"]), error["msg"]
    # the same document as msgpack
    response = client.post("/api/v1/demonstrations", content=msgpack.packb(doc, use_bin_type=True),
                           headers={**AUTH, "content-type": "application/msgpack"})
    assert response.status_code == 422, response.text
    assert response.json()["detail"][0]["loc"] == ["body", field]
    assert files(root) == before and client.get("/api/v1/demonstrations", headers=AUTH).json()["count"] == 0


def test_non_finite_time_stamps_in_msgpack_get_422(api: tuple[TestClient, Path]) -> None:
    client, _ = api
    for value in (float("nan"), float("inf")):
        doc = _set(_planar(), ("t", 2), value)
        response = client.post("/api/v1/demonstrations", content=msgpack.packb(doc, use_bin_type=True),
                               headers={**AUTH, "content-type": "application/msgpack"})
        assert response.status_code == 422, response.text
        [error] = response.json()["detail"]
        assert (error["loc"], error["msg"]) == (["body", "t"], "t: contains NaN or infinite values")
    assert client.get("/api/v1/demonstrations", headers=AUTH).json()["count"] == 0


def test_an_absurd_csv_cell_gets_422(api: tuple[TestClient, Path]) -> None:
    client, _ = api
    demo = planar_ndt_demonstrations(np.random.default_rng(1), 1)[0]
    text = demonstration_to_csv(demo).splitlines()
    header, row = text[0].split(","), text[4].split(",")
    row[header.index("surface.x2")] = "3e3"
    text[4] = ",".join(row)
    response = client.post("/api/v1/demonstrations?space=planar&name=csv", content="\n".join(text) + "\n",
                           headers={**AUTH, "content-type": "text/csv"})
    assert response.status_code == 422, response.text
    [error] = response.json()["detail"]
    assert error["loc"] == ["body", "csv"]
    assert error["msg"] == "csv: frames['surface']: position of sample 3 is 3000 m, beyond ±1000 m (the limit)"


def test_demonstrations_at_the_bounds_are_accepted(api: tuple[TestClient, Path]) -> None:
    client, _ = api
    doc = _shift_t(_set(_set(_planar(), ("X", 0, 0), -1e3), ("X", 1, 2), 999.0), 1.7e9)  # epoch-second stamps
    response = client.post("/api/v1/demonstrations", content=json.dumps(doc),
                           headers={**AUTH, "content-type": "application/json"})
    assert response.status_code == 201, response.text
    assert client.delete(f"/api/v1/demonstrations/{response.json()['id']}", headers=AUTH).status_code == 204


# ---- temporary files of killed writes -----------------------------------------------------------------------------
_KILLED_WRITE = textwrap.dedent("""
    import os, signal, sys
    from pathlib import Path
    from teleassist import model_file
    os.replace = lambda *args: os.kill(os.getpid(), signal.SIGKILL)  # killed between the write and the rename
    model_file.write_atomically(Path(sys.argv[1]), b'{"half": "written"}')
""")


def write_and_get_killed(target: Path) -> None:
    """Run :func:`write_atomically` of ``target`` in a process that gets SIGKILL before the rename."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO / "shared"), str(REPO)])}
    process = subprocess.run([sys.executable, "-c", _KILLED_WRITE, str(target)], env=env, timeout=BOUND_S,
                             capture_output=True)
    assert process.returncode == -signal.SIGKILL, process.stderr.decode()


def test_temporary_files_of_killed_writes_are_removed_when_the_store_opens(
    tmp_path: Path, caplog: pytest.LogCaptureFixture,
) -> None:
    settings = Settings(api_token=TOKEN, models_dir=tmp_path / "models", data_dir=tmp_path / "data")
    store = Store(settings.models_dir, settings.data_dir)
    store.load()
    demo = planar_ndt_demonstrations(np.random.default_rng(0), 1)[0]
    record = store.add_demonstration(demo)
    (settings.models_dir / "planar-ndt").mkdir()
    (settings.data_dir / JOB_RECORDS_DIR).mkdir()
    targets = [
        settings.models_dir / "active.json",
        settings.models_dir / "planar-ndt" / "v1.json",
        settings.data_dir / f"{'0' * 32}.json",
        settings.data_dir / JOB_RECORDS_DIR / f"{'1' * 32}.json",
        record.path,  # an overwrite of a stored file
    ]
    for target in targets:
        write_and_get_killed(target)
    orphans = sorted(p for d in {t.parent for t in targets} for p in d.iterdir() if p.name.endswith(".tmp"))
    assert len(orphans) == len(targets) and all(p.name.startswith(".") for p in orphans), orphans
    # What is not an orphan of write_atomically stays: a user's file, a hidden file, a link to a file elsewhere.
    kept = [settings.data_dir / "notes.tmp", settings.models_dir / ".keep", settings.models_dir / ".a.json.k.tmp"]
    for path in kept:
        path.write_text("mine")
    outside = tmp_path / "outside.txt"
    outside.write_text("elsewhere")
    link = settings.models_dir / ".active.json.abcdefgh.tmp"
    link.symlink_to(outside)

    caplog.set_level(logging.INFO)
    reopened = open_store(settings)
    assert [p for p in orphans if p.exists()] == []
    assert all(p.exists() for p in kept) and link.is_symlink() and outside.read_text() == "elsewhere"
    assert f"removed {len(targets)} temporary files of writes interrupted by a kill" in caplog.text
    assert f"{len(targets)} temporary files of interrupted writes removed" in caplog.text
    # the stored demonstration is intact (the killed overwrite never reached it)
    assert [r.id for r in reopened.demonstrations()] == [record.id]
    assert reopened.demonstration_document(record.id) == record.path.read_bytes()

    caplog.clear()
    again = Store(settings.models_dir, settings.data_dir)
    assert again.load().n_temporary_removed == 0 and "temporary files" not in caplog.text


# ---- the real service's header timeout ----------------------------------------------------------------------------
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_the_service_closes_half_sent_requests_and_goes_on_answering(tmp_path: Path) -> None:
    http_port, zenoh_port = _free_port(), _free_port()
    log_path = tmp_path / "service.log"
    env = {**os.environ, "TELEASSIST_API_TOKEN": TOKEN, "OPENBLAS_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1",
           "TELEASSIST_KEEP_ALIVE_TIMEOUT_S": "1"}
    command = [
        sys.executable, "-m", "teleassist_services.model_training", "--port", str(http_port), "--header-timeout-s", "1",
        "--models-dir", str(tmp_path / "models"), "--data-dir", str(tmp_path / "data"),
        "--listen", f"tcp/127.0.0.1:{zenoh_port}", "--no-multicast-scouting",
    ]
    with open(log_path, "wb") as log:
        process = subprocess.Popen(command, cwd=tmp_path, env=env, stdout=log, stderr=subprocess.STDOUT)
    url = f"http://127.0.0.1:{http_port}"
    try:
        deadline = time.monotonic() + BOUND_S * 2
        while True:
            assert process.poll() is None, log_path.read_text()
            try:
                if httpx.get(f"{url}/healthz", timeout=BOUND_S).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            assert time.monotonic() < deadline, f"the service did not answer:\n{log_path.read_text()}"
            time.sleep(0.05)

        start = time.monotonic()
        socks = [socket.create_connection(("127.0.0.1", http_port), timeout=BOUND_S) for _ in range(50)]
        try:
            for sock in socks:
                sock.sendall(b"GET /api/v1/models HTT")  # half a request line
            # meanwhile the service answers
            assert httpx.get(f"{url}/api/v1/models", headers=AUTH, timeout=BOUND_S).status_code == 200
            open_ = set(socks)
            with selectors.DefaultSelector() as selector:
                for sock in socks:
                    sock.setblocking(False)
                    selector.register(sock, selectors.EVENT_READ)
                while open_:
                    left = start + BOUND_S - time.monotonic()
                    assert left > 0, f"{len(open_)} of 50 half-sent requests still open after {BOUND_S} s"
                    for key, _ in selector.select(timeout=left):
                        try:
                            data = key.fileobj.recv(4096)
                        except BlockingIOError:
                            continue
                        except ConnectionResetError:
                            data = b""
                        assert data == b"", data  # closed without an answer
                        selector.unregister(key.fileobj)
                        open_.discard(key.fileobj)
            assert time.monotonic() - start >= 0.9  # not before the header timeout
        finally:
            for sock in socks:
                sock.close()
        assert httpx.get(f"{url}/api/v1/models", headers=AUTH, timeout=BOUND_S).status_code == 200
    finally:
        process.send_signal(signal.SIGTERM)
        try:
            process.wait(BOUND_S)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()
    assert process.returncode == 0, log_path.read_text()
