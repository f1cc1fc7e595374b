"""Tests of the model-training service.

- Settings: the API token is required, and refused when short or a known placeholder.
- The REST API in-process (FastAPI TestClient; the real app, store and training worker): uploads in the three
  formats, training with a fixed K and with BIC over candidates (checked against a closed-form single-Gaussian
  BIC), the trained model's behaviour (GMR near/far from the line against the generator's known task angle),
  and a table of bad requests that must each give a 4xx naming the field and store nothing.
- The store: damaged files are reported and skipped, ``--default-active-model``.
- The real service as a subprocess (uvicorn over HTTP with httpx, Zenoh peers with exact counts): active-model
  announcements and queries, SIGTERM, and a restart on the same directories.
- The shipped models: ``scripts/train_shipped_models.py`` reproduces them, and they show the task's behaviour.
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib.metadata
import importlib.util
import json
import logging
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
from collections.abc import Callable, Iterator
from datetime import datetime
from pathlib import Path
from typing import Any

import httpx
import msgpack
import numpy as np
import pytest
import zenoh
from conftest import poll_until
from fastapi.testclient import TestClient
from pydantic import ValidationError
from scipy.spatial.transform import Rotation
from scipy.stats import multivariate_normal

from teleassist.demonstration_io import (
    demonstration_from_dict,
    demonstration_to_csv,
    demonstration_to_dict,
    demonstration_to_json,
    demonstration_to_msgpack,
)
from teleassist.demonstrations import Demonstration, make_demonstration
from teleassist.gmr import global_mixture, gmr
from teleassist.keys import Keys, active_model_any, namespace_from_active_model_key
from teleassist.messages import ActiveModel, Health
from teleassist.model_file import TaskModel, load_task_model, model_sha256, save_task_model, task_model_from_json
from teleassist.spaces import PLANAR
from teleassist.synthetic import planar_ndt_demonstrations, pose_ndt_demonstrations
from teleassist.transport import query_all, query_latest
from teleassist_services.model_training.__main__ import parse_args, run
from teleassist_services.model_training.api.app import create_app
from teleassist_services.model_training.config import Settings
from teleassist_services.model_training.job_records import (
    RESTARTED,
    JobRecords,
    RecordError,
    job_document,
    job_from_document,
)
from teleassist_services.model_training.jobs import TrainingParams, TrainingPlan
from teleassist_services.model_training.runner import JobRunner
from teleassist_services.model_training.service import open_store
from teleassist_services.model_training.store import JOB_RECORDS_DIR, Store, install_shipped_models

REPO = Path(__file__).resolve().parents[2]
SHIPPED_DIR = REPO / "models"
TOKEN = "test-token-0123456789abcdef"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
JSON = {"content-type": "application/json"}
MSGPACK = {"content-type": "application/msgpack"}
CSV = {"content-type": "text/csv"}
MAX_BODY = 1 << 20  # the in-process app's limit, small enough to exceed cheaply
WAIT_S = 60.0  # bound on every wait; a healthy run needs a fraction of it (training is slow on a loaded machine)


@pytest.fixture(autouse=True)
def _clean_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    """Settings read TELEASSIST_* variables: tests start without any."""
    for name in list(os.environ):
        if name.startswith("TELEASSIST_"):
            monkeypatch.delenv(name)




def snapshot(*directories: Path) -> dict[str, str]:
    """Every file under the directories (hidden ones too) with its SHA-256."""
    out = {}
    for directory in directories:
        for path in sorted(directory.rglob("*")):
            if path.is_file():
                out[str(path)] = hashlib.sha256(path.read_bytes()).hexdigest()
    return out


def planar_local(demo: Demonstration, frame: str = "surface") -> np.ndarray:
    """Eq. (1) for the planar space written out here: ``R(theta)^T (p - b)`` and the wrapped angle offset."""
    pose = demo.frames[frame]
    c, s = np.cos(pose[:, 2]), np.sin(pose[:, 2])
    d = demo.X[:, :2] - pose[:, :2]
    x1 = c * d[:, 0] + s * d[:, 1]
    x2 = -s * d[:, 0] + c * d[:, 1]
    angle = (demo.X[:, 2] - pose[:, 2] + np.pi) % (2 * np.pi) - np.pi
    return np.column_stack((x1, x2, angle))


def gmr_angle(model: TaskModel, surface_pose: np.ndarray, local_position: np.ndarray) -> tuple[float, float]:
    """GMR (eqs. 2-7) of the angle at a position given in the surface frame; returns (angle, std) in rad."""
    c, s = math.cos(surface_pose[2]), math.sin(surface_pose[2])
    world = surface_pose[:2] + np.array([[c, -s], [s, c]]) @ local_position
    means, covariances = global_mixture(model.space, model.means, model.covariances, surface_pose[None])
    result = gmr(model.space, model.weights, means, covariances, model.input_parts, model.output_parts, world)
    return float(result.mean[0, 0]), float(math.sqrt(result.covariance[0, 0, 0]))


def angle_difference(a: float, b: float) -> float:
    return abs((a - b + math.pi) % (2 * math.pi) - math.pi)


# ---- settings -----------------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({}, "no API token"),  # nothing set
        ({"api_token": "changeme"}, "8 characters, fewer than 16"),  # short
        ({"api_token": "changemechangeme"}, r"well-known placeholder \('changeme'\)"),  # placeholder, repeated
        ({"api_token": "Secret-Secret-Secret"}, r"well-known placeholder \('secret'\)"),  # case and dashes ignored
        ({"api_token": "x" * 24}, "one character repeated"),
        ({"api_token": "has spaces in the token 123"}, "visible ASCII"),
        ({"api_token": TOKEN, "api_token_file": "token.txt"}, "not both"),  # ambiguous
        ({"api_token_file": "/nonexistent/token"}, "cannot read"),
    ],
)
def test_settings_refuse_missing_or_weak_tokens(kwargs: dict, match: str) -> None:
    with pytest.raises(ValidationError, match=match) as info:
        Settings(**kwargs)
    secret = kwargs.get("api_token")
    if secret:
        assert secret not in str(info.value)  # the error never echoes the token


def test_settings_token_from_file_and_environment(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "token"
    path.write_text(TOKEN + "\n")
    assert Settings(api_token_file=path).token_bytes == TOKEN.encode()
    monkeypatch.setenv("TELEASSIST_API_TOKEN", TOKEN)
    monkeypatch.setenv("TELEASSIST_PORT", "8123")
    monkeypatch.setenv("TELEASSIST_DATA_DIR", str(tmp_path / "root"))  # the root of both stores, not --data-dir
    settings = parse_args([])
    assert (settings.token_bytes, settings.port) == (TOKEN.encode(), 8123)
    root = tmp_path / "root"
    assert (settings.models_dir, settings.data_dir) == (root / "models", root / "demonstrations")
    assert TOKEN not in repr(settings)
    settings = parse_args(["--port", "8124", "--data-dir", str(tmp_path / "data"), "--connect", "tcp/127.0.0.1:1"])
    assert (settings.port, settings.data_dir, settings.zenoh.connect) == (8124, tmp_path / "data", ("tcp/127.0.0.1:1",))


def test_run_refuses_to_start_without_a_token(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit, match="2"):
        run(["--port", "0", "--duration-s", "0.1"])
    assert "model-training: error: api_token: no API token" in capsys.readouterr().err


def test_active_model_keys_come_from_keys() -> None:
    keys = Keys("left-arm")
    wildcard = active_model_any(keys.prefix)
    assert zenoh.KeyExpr(wildcard).intersects(zenoh.KeyExpr(keys.active_model))
    assert not zenoh.KeyExpr(wildcard).intersects(zenoh.KeyExpr(keys.arm_state))
    assert namespace_from_active_model_key(keys.active_model, keys.prefix) == "left-arm"
    assert namespace_from_active_model_key(wildcard, keys.prefix) is None
    assert namespace_from_active_model_key(keys.arm_state, keys.prefix) is None


# ---- the API in-process -------------------------------------------------------------------------------------------
class Api:
    """The real app over temporary directories, with its training worker running."""

    def __init__(self, root: Path, **overrides: Any) -> None:
        self.settings = Settings(
            api_token=TOKEN, models_dir=root / "models", data_dir=root / "data", max_body_size=MAX_BODY,
            **overrides,
        )
        self.store = Store(self.settings.models_dir, self.settings.data_dir)
        self.report = self.store.load()
        self.records = JobRecords(self.settings.data_dir / JOB_RECORDS_DIR)
        self.jobs = JobRunner(self.store, records=self.records).start()
        self.client = TestClient(create_app(self.settings, self.store, self.jobs))

    def get(self, url: str, **kwargs: Any) -> httpx.Response:
        """A read with the API token (every endpoint but /healthz needs one)."""
        return self.client.get(url, headers=AUTH, **kwargs)

    def files(self) -> dict[str, str]:
        return snapshot(self.settings.models_dir, self.settings.data_dir)

    def upload(self, demo: Demonstration, fmt: str = "json") -> dict:
        if fmt == "json":
            response = self.client.post("/api/v1/demonstrations", content=demonstration_to_json(demo),
                                        headers={**AUTH, **JSON})
        elif fmt == "msgpack":
            response = self.client.post("/api/v1/demonstrations", content=demonstration_to_msgpack(demo),
                                        headers={**AUTH, **MSGPACK})
        else:
            response = self.client.post(f"/api/v1/demonstrations?space={demo.space.name}&name={demo.name}",
                                        content=demonstration_to_csv(demo), headers={**AUTH, **CSV})
        assert response.status_code == 201, response.text
        return response.json()

    def train(self, **body: Any) -> dict:
        response = self.client.post("/api/v1/training-jobs", json=body, headers=AUTH)
        assert response.status_code == 202, response.text
        job_id = response.json()["id"]
        assert response.headers["location"] == f"/api/v1/training-jobs/{job_id}"

        def finished() -> dict | None:
            job = self.get(f"/api/v1/training-jobs/{job_id}").json()
            return job if job["status"] in ("succeeded", "failed") else None

        return poll_until(finished, WAIT_S, f"training job {job_id}")

    def close(self) -> None:
        self.client.close()
        self.jobs.stop()


@pytest.fixture
def api(tmp_path: Path) -> Iterator[Api]:
    api = Api(tmp_path)
    yield api
    api.close()


@pytest.fixture(scope="module")
def planar_demos() -> list[Demonstration]:
    return planar_ndt_demonstrations(np.random.default_rng(0), 8)


@pytest.mark.parametrize("page", ["/docs", "/redoc"])
def test_the_api_docs_work_offline(api: Api, page: str) -> None:
    html = api.client.get(page).text
    assert not re.search(r"https?://|//[A-Za-z0-9]", html), html  # no other host, not even scheme-relative
    urls = set(re.findall(r'(?:src|href|spec-url)="([^"]+)"', html)) | set(re.findall(r"url: '([^']+)'", html))
    assert "/openapi.json" in urls and any(url.endswith(".js") for url in urls), urls
    for url in urls:
        response = api.get(url)
        assert response.status_code == 200 and response.content, url
    if page == "/docs":
        assert '"validatorUrl": null' in html  # Swagger UI would fetch a badge from its online validator


def test_upload_list_fetch_delete_in_three_formats(api: Api, planar_demos: list[Demonstration]) -> None:
    uploaded = [api.upload(demo, fmt) for demo, fmt in zip(planar_demos[:3], ("json", "msgpack", "csv"), strict=True)]
    for demo, summary in zip(planar_demos, uploaded, strict=False):
        assert summary["name"] == demo.name
        assert (summary["space"], summary["n_samples"], summary["frames"]) == ("planar", 500, ["surface"])
        assert summary["duration_s"] == pytest.approx(4.99, abs=1e-12)
    listing = api.get("/api/v1/demonstrations").json()
    assert listing["count"] == 3
    assert {d["id"] for d in listing["data"]} == {u["id"] for u in uploaded}
    for demo, summary in zip(planar_demos, uploaded, strict=False):
        document = api.get(f"/api/v1/demonstrations/{summary['id']}").json()
        stored = demonstration_from_dict(document)
        # JSON floats, msgpack float64 and CSV repr() all carry the values exactly
        np.testing.assert_array_equal(stored.t, demo.t)
        np.testing.assert_array_equal(stored.X, demo.X)
        np.testing.assert_array_equal(stored.frames["surface"], demo.frames["surface"])
    assert len(list(api.settings.data_dir.glob("*.json"))) == 3

    gone = uploaded[1]["id"]
    assert api.client.delete(f"/api/v1/demonstrations/{gone}", headers=AUTH).status_code == 204
    assert not (api.settings.data_dir / f"{gone}.json").exists()
    response = api.get(f"/api/v1/demonstrations/{gone}")
    assert response.status_code == 404
    assert response.json()["detail"] == f"no demonstration with id {gone!r}"
    assert api.client.delete(f"/api/v1/demonstrations/{gone}", headers=AUTH).status_code == 404
    assert api.get("/api/v1/demonstrations").json()["count"] == 2


def test_train_fixed_k_and_bic_candidates(api: Api, planar_demos: list[Demonstration]) -> None:
    ids = [api.upload(demo)["id"] for demo in planar_demos]
    common = {"model_id": "planar-ndt", "demonstrations": ids, "frames": ["surface"], "input_parts": ["position"],
              "output_parts": ["angle"], "background_weight": 0.0}

    job = api.train(**common, n_components=2)
    assert (job["status"], job["progress"], job["model_version"]) == ("succeeded", 1.0, 1), job
    assert job["result"]["n_components"] == 2 and job["result"]["criterion"] == "fixed"
    assert job["result"]["n_samples"] == 4000 and job["result"]["scores"] is None

    job = api.train(**common, n_components_candidates=[1, 2, 3], max_components=3, criterion="bic")
    assert job["status"] == "succeeded" and job["model_version"] == 2, job
    scores = {int(k): v for k, v in job["result"]["scores"].items()}
    assert set(scores) == {1, 2, 3}
    assert job["result"]["n_components"] == min(scores, key=scores.__getitem__)
    # BIC falls all the way on correlated 100 Hz samples: the best K sits at the cap, and the result says so.
    assert job["result"]["n_components"] == 3 and job["result"]["report"]["cap_hit"]
    assert "k_at_cap" in [w["code"] for w in job["result"]["warnings"]]

    # Independent reference: with K = 1 the TP-GMM is one Gaussian whose maximum-likelihood fit is the sample
    # mean and the (biased) sample covariance plus reg_covar; BIC = -2 log L + 9 log N (3 mean + 6 covariance).
    job = api.train(**common, n_components=1, reg_covar=1e-4)
    assert job["status"] == "succeeded" and job["model_version"] == 3, job
    X = np.concatenate([planar_local(demo) for demo in planar_demos])
    covariance = np.cov(X.T, bias=True) + 1e-4 * np.eye(3)
    log_likelihood = multivariate_normal(X.mean(axis=0), covariance).logpdf(X).sum()
    bic = -2.0 * log_likelihood + 9 * math.log(len(X))
    assert job["result"]["bic"] == pytest.approx(bic, rel=1e-9)
    assert job["result"]["log_likelihood"] == pytest.approx(log_likelihood / len(X), rel=1e-9)

    # The stored files: versions 1..3, each loads and matches what the API serves.
    listing = api.get("/api/v1/models").json()
    assert listing["count"] == 1
    entry = listing["data"][0]
    assert (entry["model_id"], entry["version"], entry["versions"]) == ("planar-ndt", 3, [1, 2, 3])
    assert (entry["space"], entry["frames"], entry["n_components"]) == ("planar", ["surface"], 1)
    path = api.settings.models_dir / "planar-ndt" / "v1.json"
    model = load_task_model(path)
    assert api.get("/api/v1/models/planar-ndt/versions/1").content == path.read_bytes()
    latest = api.get("/api/v1/models/planar-ndt")
    assert latest.content == (api.settings.models_dir / "planar-ndt" / "v3.json").read_bytes()
    assert entry["sha256"] == hashlib.sha256(latest.content).hexdigest()
    assert latest.json()["sha256"] == model_sha256(task_model_from_json(latest.content))

    training = model.training
    assert [d["id"] for d in training["demonstrations"]] == ids
    assert [d["name"] for d in training["demonstrations"]] == [d.name for d in planar_demos]
    assert training["n_components"] == 2 and training["n_components_selection"] == {"criterion": "fixed"}
    assert training["library_version"] == importlib.metadata.version("teleassist")
    assert datetime.fromisoformat(training["created_at"]).tzinfo is not None
    assert task_model_from_json(latest.content).training["n_components_selection"]["criterion"] == "fixed"
    v2 = load_task_model(api.settings.models_dir / "planar-ndt" / "v2.json").training["n_components_selection"]
    assert v2["criterion"] == "bic" and v2["candidates"] == [1, 2, 3]

    # The behaviour (Section IV): near the line the probe points at it, angle = frame angle - pi/2 (the task
    # the demonstrations were generated from); far from it the angle is loose.
    surface = np.array([0.3, -0.2, 0.4])
    angle, std = gmr_angle(model, surface, np.array([0.0, 0.05]))
    assert angle_difference(angle, surface[2] - math.pi / 2) < 0.05
    assert std < 0.05
    _, std_far = gmr_angle(model, surface, np.array([0.0, 0.6]))
    assert std_far > 0.25


def test_training_jobs_outlive_a_restart_and_unfinished_ones_come_back_failed(
    api: Api, planar_demos: list[Demonstration], caplog: pytest.LogCaptureFixture
) -> None:
    ids = [api.upload(demo)["id"] for demo in planar_demos[:4]]
    body = {"model_id": "planar-ndt", "demonstrations": ids, "frames": ["surface"], "input_parts": ["position"],
            "output_parts": ["angle"], "n_components": 2}
    done = api.train(**body)
    tampered = api.upload(planar_demos[4])["id"]  # changed on disk after the upload: its job fails when it runs
    path = api.settings.data_dir / f"{tampered}.json"
    path.write_bytes(path.read_bytes().replace(b'"planar-ndt-04"', b'"tampered-ndt"'))
    failed = api.train(**{**body, "demonstrations": [tampered]})
    assert (done["status"], failed["status"]) == ("succeeded", "failed"), (done, failed)
    # A job that was running when the process died: its record says "running".
    interrupted_id = "0" * 32
    api.records.write(dataclasses.replace(api.jobs.get(done["id"]), id=interrupted_id, status="running",
                                          finished_at=None, progress=0.4, model_version=None, result=None))
    plans = {job["id"]: api.jobs.get(job["id"]).plan for job in (done, failed)}
    api.jobs.stop()
    # The store's own load passes over the records' folder without a word.
    assert not any(JOB_RECORDS_DIR in line for line in Store(api.settings.models_dir, api.settings.data_dir)
                   .load().skipped)

    # Garbage beside the records: skipped with a reason, never fatal.
    folder = api.records.directory
    (folder / "notes.json").write_text("{ not json")
    renamed = dataclasses.replace(api.jobs.get(done["id"]), id="2" * 32)
    (folder / ("1" * 32 + ".json")).write_bytes(job_document(renamed))
    (folder / ("3" * 32 + ".json")).write_text('{"format": "teleassist-training-job", "format_version": 9}')
    with caplog.at_level(logging.WARNING, logger="teleassist_services.model_training.job_records"):
        restarted = JobRunner(api.store, records=JobRecords(folder)).start()
    try:
        skipped = [r.getMessage() for r in caplog.records if "skipping training-job record" in r.getMessage()]
        assert len(skipped) == 3, skipped
        assert any("not JSON" in m for m in skipped) and any("does not match the job id" in m for m in skipped)
        assert any("of version 2" in m for m in skipped)
        for job in (done, failed):
            back = restarted.get(job["id"])
            assert (back.status, back.message, back.model_version, back.result, back.finished_at) == (
                job["status"], job["message"], job["model_version"], job["result"], job["finished_at"])
            assert back.plan == plans[job["id"]]
        interrupted = restarted.get(interrupted_id)
        assert (interrupted.status, interrupted.message) == ("failed", RESTARTED)
        assert interrupted.finished_at is not None
        # ... and recorded so: the file says "failed" now.
        assert json.loads((folder / f"{interrupted_id}.json").read_text())["status"] == "failed"
    finally:
        restarted.stop()


@pytest.mark.parametrize(
    ("change", "match"),
    [
        ({"status": "paused"}, r"field 'status': Input should be 'queued', 'running', 'succeeded' or 'failed'"),
        ({"progress": 1.5}, r"field 'progress': Input should be less than or equal to 1"),
        ({"id": "XYZ"}, r"field 'id': String should match pattern '\^\[0-9a-f\]\{32\}\$'"),
        ({"model_version": True}, r"field 'model_version': Input should be a valid integer"),  # no bool for an int
        ({"message": None}, r"field 'message': Input should be a valid string"),
        ({"plan": {"model_id": "m"}}, r"field 'plan.params': Field required"),
        ({"surprise": 1}, r"field 'surprise': Unexpected keyword argument"),  # a closed format
    ],
)
def test_a_job_record_is_checked_field_by_field(api: Api, planar_demos: list[Demonstration], change, match) -> None:
    ids = [api.upload(demo)["id"] for demo in planar_demos[:2]]
    job = api.train(model_id="m", demonstrations=ids, frames=["surface"], input_parts=["position"],
                    output_parts=["angle"], n_components=1)
    stored = api.jobs.get(job["id"])
    assert job_from_document(job_document(stored)) == stored  # the record round-trips
    document = {**json.loads(job_document(stored)), **change}
    with pytest.raises(RecordError, match=match):
        job_from_document(json.dumps(document).encode())


def test_stopping_fails_the_queued_jobs(tmp_path: Path) -> None:
    store = Store(tmp_path / "models", tmp_path / "data")
    store.load()
    runner = JobRunner(store, records=JobRecords(tmp_path / "records"))
    plan = TrainingPlan("m", ("0" * 32,), TrainingParams(("surface",), ("position",), ("angle",)), "planar", 10)
    queued = [runner.submit(plan) for _ in range(2)]
    runner.stop()  # before the worker took any
    assert runner.start().stop()
    for job in queued:
        back = runner.get(job.id)
        assert (back.status, back.message) == ("failed", "the service stopped before the job ran")
        assert job_from_document(runner.records.path(job.id).read_bytes()) == back


def test_forgotten_jobs_lose_their_records(tmp_path: Path, planar_demos: list[Demonstration]) -> None:
    api = Api(tmp_path)
    try:
        api.jobs.stop()
        api.jobs = JobRunner(api.store, records=api.records, max_kept=1).start()
        api.client = TestClient(create_app(api.settings, api.store, api.jobs))
        ids = [api.upload(demo)["id"] for demo in planar_demos[:2]]
        body = {"model_id": "planar-ndt", "demonstrations": ids, "frames": ["surface"],
                "input_parts": ["position"], "output_parts": ["angle"], "n_components": 1}
        first, second = api.train(**body), api.train(**body)
        names = sorted(path.stem for path in api.records.directory.glob("*.json"))
        assert names == [second["id"]], (names, first["id"], second["id"])
        assert api.get(f"/api/v1/training-jobs/{first['id']}").status_code == 404
    finally:
        api.close()


def test_a_background_component_makes_assistance_fade_far_from_the_demonstrations(
    api: Api, planar_demos: list[Demonstration]
) -> None:
    ids = [api.upload(demo)["id"] for demo in planar_demos]
    body = {"model_id": "planar-ndt", "demonstrations": ids, "frames": ["surface"], "input_parts": ["position"],
            "output_parts": ["angle"], "n_components": 2, "init_params": "time", "background_weight": 0.0}
    for bad in (1.0, -0.1, True, "0.1"):
        response = api.client.post("/api/v1/training-jobs", json={**body, "background_weight": bad}, headers=AUTH)
        assert response.status_code == 422, (bad, response.text)
    plain = api.train(**body)
    background = api.train(**{**body, "background_weight": 0.001})
    assert (plain["status"], background["status"]) == ("succeeded", "succeeded")
    assert background["result"]["n_components"] == 2  # the learned K; the file holds one more component
    models = [load_task_model(api.settings.models_dir / "planar-ndt" / f"v{v}.json") for v in (1, 2)]
    assert [m.weights.shape for m in models] == [(2,), (3,)]
    np.testing.assert_allclose(models[1].weights, [*(0.999 * models[0].weights), 0.001], rtol=1e-12)
    assert models[1].training["background"] == {"weight": 0.001, "spread": 3.0}
    assert "background" not in models[0].training
    surface = np.array([0.3, -0.2, 0.4])
    (near_angle, near_std), (bg_near_angle, bg_near_std) = (gmr_angle(m, surface, np.array([0.0, 0.05]))
                                                            for m in models)
    assert angle_difference(near_angle, bg_near_angle) < 1e-3 and bg_near_std < 1.2 * near_std
    far = [gmr_angle(m, surface, np.array([0.0, 4.0]))[1] for m in models]  # far beyond the demonstrations
    assert far[1] > 2.0 * far[0], far


def test_a_failing_job_reports_why_and_writes_no_model(api: Api, planar_demos: list[Demonstration]) -> None:
    summary = api.upload(planar_demos[0])
    path = api.settings.data_dir / f"{summary['id']}.json"
    path.write_bytes(path.read_bytes().replace(b'"planar-ndt-00"', b'"tampered-ndt"'))
    job = api.train(model_id="m", demonstrations=[summary["id"]], frames=["surface"], input_parts=["position"],
                    output_parts=["angle"], n_components=2)
    assert job["status"] == "failed"
    assert "changed since it was validated; not trusted" in job["message"]
    assert job["model_version"] is None and job["result"] is None
    assert not (api.settings.models_dir / "m").exists()
    assert api.get("/api/v1/models").json()["count"] == 0
    response = api.get(f"/api/v1/demonstrations/{summary['id']}")  # never served either
    assert response.status_code == 500
    assert response.json()["detail"].endswith("changed since it was validated; not trusted")


def test_active_model_and_delete_conflict(api: Api, planar_demos: list[Demonstration]) -> None:
    ids = [api.upload(demo)["id"] for demo in planar_demos[:2]]
    for _ in range(2):
        api.train(model_id="planar-ndt", demonstrations=ids, frames=["surface"], input_parts=["position"],
                  output_parts=["angle"], n_components=2)
    empty = {"namespace": "left-arm", "model_id": None, "version": None, "sha256": None}
    assert api.get("/api/v1/robots/left-arm/active-model").json() == empty
    response = api.client.put("/api/v1/robots/left-arm/active-model", json={"model_id": "planar-ndt", "version": 1},
                              headers=AUTH)
    assert response.status_code == 200
    v1 = api.settings.models_dir / "planar-ndt" / "v1.json"
    assert response.json() == {"namespace": "left-arm", "model_id": "planar-ndt", "version": 1,
                               "sha256": hashlib.sha256(v1.read_bytes()).hexdigest()}
    # version null: the latest now
    response = api.client.put("/api/v1/robots/right-arm/active-model", json={"model_id": "planar-ndt"},
                              headers=AUTH)
    assert response.json()["version"] == 2
    assert json.loads((api.settings.models_dir / "active.json").read_text()) == {
        "left-arm": {"model_id": "planar-ndt", "version": 1},
        "right-arm": {"model_id": "planar-ndt", "version": 2},
    }
    response = api.client.delete("/api/v1/models/planar-ndt", headers=AUTH)
    assert response.status_code == 409
    assert "is active in robot namespace(s) left-arm, right-arm" in response.json()["detail"]
    for namespace in ("left-arm", "right-arm"):
        assert api.client.delete(f"/api/v1/robots/{namespace}/active-model", headers=AUTH).status_code == 204
    assert api.get("/api/v1/robots/left-arm/active-model").json() == empty
    assert json.loads((api.settings.models_dir / "active.json").read_text()) == {}
    assert api.client.delete("/api/v1/models/planar-ndt", headers=AUTH).status_code == 204
    assert not (api.settings.models_dir / "planar-ndt").exists()
    assert api.get("/api/v1/models/planar-ndt").status_code == 404


# ---- bad requests: 4xx naming the problem, nothing stored ---------------------------------------------------------
def _tiny_demo() -> Demonstration:
    t = np.arange(3) * 0.01
    return make_demonstration(PLANAR, t, np.zeros((3, 3)), {"surface": np.zeros(3)}, "tiny")


def _doc(demo: Demonstration, **changes: Any) -> bytes:
    doc = demonstration_to_dict(demo)
    doc.update(changes)
    return json.dumps(doc).encode()


def _msgpack_with_nan(demo: Demonstration) -> bytes:
    doc = msgpack.unpackb(demonstration_to_msgpack(demo))
    X = demo.X.copy()
    X[3, 1] = np.nan
    doc["X"] = {"shape": list(X.shape), "dtype": "<f8", "data": X.astype("<f8").tobytes()}
    return msgpack.packb(doc, use_bin_type=True)


def _csv_with_nan(demo: Demonstration) -> bytes:
    lines = demonstration_to_csv(demo).splitlines()
    cells = lines[3].split(",")
    cells[1] = "nan"
    lines[3] = ",".join(cells)
    return ("\n".join(lines) + "\n").encode()


def _job(ids: dict[str, str], **changes: Any) -> dict:
    body = {"model_id": "m", "demonstrations": [ids["planar0"], ids["planar1"]], "frames": ["surface"],
            "input_parts": ["position"], "output_parts": ["angle"], "n_components": 2}
    body.update(changes)
    return body


def _chunks(n_bytes: int) -> Iterator[bytes]:
    for _ in range(n_bytes // 65536 + 1):
        yield b" " * 65536


PLANAR_0 = planar_ndt_demonstrations(np.random.default_rng(5), 1)[0]
UPLOAD = "/api/v1/demonstrations"
JOBS = "/api/v1/training-jobs"
ACTIVE = "/api/v1/robots/left-arm/active-model"

def bad(case: str, method: str, url: str, request: Callable[[dict], dict], status: int, match: str) -> Any:
    """One row: ``request(ids)`` gives the httpx keyword arguments; ``match`` is a regex on the response text."""
    return pytest.param(method, url, request, status, match, id=case)


def _json(content: bytes, headers: dict | None = None) -> Callable[[dict], dict]:
    return lambda ids: {"content": content, "headers": {**AUTH, **JSON} if headers is None else headers}


def _job_request(**changes: Any) -> Callable[[dict], dict]:
    return lambda ids: {"json": _job(ids, **changes), "headers": AUTH}


_X_2_COLUMNS = [r[:2] for r in PLANAR_0.X.tolist()]
_DOCUMENT = demonstration_to_json(PLANAR_0)

BAD_REQUESTS = [
    # -- demonstrations: shapes, NaN, types, formats, size
    bad("x-wrong-shape", "POST", UPLOAD, _json(_doc(PLANAR_0, X=_X_2_COLUMNS)), 422,
        r'"loc": \["body", "X"\].*X: expected shape \(n_samples, 3\) for state space .planar., got \(500, 2\)'),
    bad("nan-in-msgpack-binary-array", "POST", UPLOAD,
        lambda ids: {"content": _msgpack_with_nan(PLANAR_0), "headers": {**AUTH, **MSGPACK}},
        422, r"X: contains NaN or infinite values"),
    bad("nan-literal-in-json", "POST", UPLOAD, _json(_doc(PLANAR_0).replace(b'"t": [0.0,', b'"t": [NaN,', 1)),
        422, r"document: NaN is not allowed; every number must be finite"),
    bad("nan-in-csv", "POST", UPLOAD + "?space=planar",
        lambda ids: {"content": _csv_with_nan(PLANAR_0), "headers": {**AUTH, **CSV}},
        422, r"csv: line 4, column 'x1': 'nan' is not a finite decimal number"),
    bad("bool-for-a-time-stamp", "POST", UPLOAD, _json(_doc(PLANAR_0, t=[True, *PLANAR_0.t.tolist()[1:]])),
        422, r"t: expected numbers, found True \(bool\)"),
    bad("bad-frame-name", "POST", UPLOAD, _json(_doc(PLANAR_0, frames={"bad frame": PLANAR_0.X.tolist()})),
        422, r"'bad frame' is not a valid frame name"),
    bad("unknown-document-field", "POST", UPLOAD, _json(_doc(PLANAR_0, colour="red")),
        422, r"colour: unknown field"),
    bad("csv-without-space", "POST", UPLOAD, _json(demonstration_to_csv(PLANAR_0).encode(), {**AUTH, **CSV}),
        422, r'"loc": \["query", "space"\].*a CSV upload needs the query parameter space'),
    bad("space-query-for-json", "POST", UPLOAD + "?space=planar", _json(_DOCUMENT),
        422, r"the query parameter space is only for CSV uploads"),
    bad("unknown-space", "POST", UPLOAD + "?space=sphere", _json(b"t", {**AUTH, **CSV}),
        422, r'"loc": \["query", "space"\].*String should match pattern'),
    bad("unsupported-content-type", "POST", UPLOAD, _json(b"hello", {**AUTH, "content-type": "text/plain"}),
        415, r"Content-Type 'text/plain' is not supported; send application/json, application/msgpack or text/csv"),
    bad("too-large-with-content-length", "POST", UPLOAD, _json(b"x" * (MAX_BODY + 1)),
        413, r"Content Too Large"),
    bad("too-large-chunked", "POST", UPLOAD,
        lambda ids: {"content": _chunks(MAX_BODY + 1), "headers": {**AUTH, **JSON}},
        413, r"Content Too Large"),
    # -- auth
    bad("no-token", "POST", UPLOAD, _json(_DOCUMENT, JSON),
        401, r"missing or malformed Authorization header; send 'Authorization: Bearer <API token>'"),
    bad("not-bearer", "POST", UPLOAD, _json(_DOCUMENT, {"Authorization": f"Token {TOKEN}", **JSON}),
        401, r"missing or malformed Authorization header"),
    bad("bearer-without-token", "POST", UPLOAD, _json(_DOCUMENT, {"Authorization": "Bearer", **JSON}),
        401, r"missing or malformed Authorization header"),
    bad("wrong-token", "POST", UPLOAD, _json(_DOCUMENT, {"Authorization": f"Bearer {TOKEN}x", **JSON}),
        403, r"wrong API token"),
    bad("job-without-token", "POST", JOBS, lambda ids: {"json": _job(ids)},
        401, r"missing or malformed Authorization header"),
    bad("active-wrong-token", "PUT", ACTIVE,
        lambda ids: {"json": {"model_id": "planar-ndt"}, "headers": {"Authorization": "Bearer nope"}},
        403, r"wrong API token"),
    bad("delete-model-without-token", "DELETE", "/api/v1/models/planar-ndt", lambda ids: {},
        401, r"missing or malformed Authorization header"),
    bad("delete-demonstration-without-token", "DELETE", "/api/v1/demonstrations/{planar0}", lambda ids: {},
        401, r"missing or malformed Authorization header"),
    # -- training jobs
    bad("unknown-frame", "POST", JOBS, _job_request(frames=["table"]),
        422, r'"loc": \["body", "frames", 0\].*frame .table. is missing from demonstration'),
    bad("unknown-demonstration", "POST", JOBS,
        lambda ids: {"json": _job(ids, demonstrations=[ids["planar0"], "0" * 32]), "headers": AUTH},
        422, r'"loc": \["body", "demonstrations", 1\].*no demonstration with id .0{32}.'),
    bad("mixed-spaces", "POST", JOBS,
        lambda ids: {"json": _job(ids, demonstrations=[ids["planar0"], ids["pose0"]]), "headers": AUTH},
        422, r"is in state space .pose., demonstration \w+ \('planar-ndt-00'\) in .planar."),
    bad("part-not-in-space", "POST", JOBS, _job_request(input_parts=["orientation"]),
        422, r'"loc": \["body", "input_parts", 0\].*.orientation. is not a part of state space .planar.'),
    bad("repeated-parts", "POST", JOBS, _job_request(output_parts=["angle", "angle"]),
        422, r"part names must be unique; .angle. appears more than once"),
    bad("no-output-parts", "POST", JOBS, _job_request(output_parts=[]),
        422, r'"loc": \["body", "output_parts"\].*at least 1 item'),
    bad("bool-for-reg-covar", "POST", JOBS, _job_request(reg_covar=False),
        422, r'"loc": \["body", "reg_covar"\].*Input should be a valid number'),
    bad("string-for-n-components", "POST", JOBS, _job_request(n_components="2"),
        422, r'"loc": \["body", "n_components"\].*Input should be a valid integer'),
    bad("negative-reg-covar", "POST", JOBS, _job_request(reg_covar=-1.0),
        422, r"Input should be greater than or equal to 0"),
    bad("nan-literal-reg-covar", "POST", JOBS,
        lambda ids: {"content": json.dumps(_job(ids)).replace('"n_components": 2', '"reg_covar": NaN'),
                     "headers": {**AUTH, **JSON}},
        422, r'"loc": \["body", "reg_covar"\].*Input should be a finite number'),
    bad("unknown-job-field", "POST", JOBS, _job_request(colour="red"),
        422, r'"loc": \["body", "colour"\].*Extra inputs are not permitted'),
    bad("bad-model-id", "POST", JOBS, _job_request(model_id=".hidden"),
        422, r'"loc": \["body", "model_id"\].*String should match pattern'),
    bad("repeated-demonstration", "POST", JOBS,
        lambda ids: {"json": _job(ids, demonstrations=[ids["planar0"], ids["planar0"]]), "headers": AUTH},
        422, r"demonstration ids must be unique"),
    bad("more-components-than-samples", "POST", JOBS,
        lambda ids: {"json": _job(ids, demonstrations=[ids["tiny"]], n_components=8), "headers": AUTH},
        422, r'"loc": \["body", "n_components"\].*8 components for 3 samples'),
    bad("candidates-beyond-max-components", "POST", JOBS,
        lambda ids: {"json": _job(ids, n_components=None, n_components_candidates=[2, 9], max_components=8),
                     "headers": AUTH},
        422, r'"loc": \["body", "n_components_candidates"\].*exceeds max_components=8'),
    bad("unknown-job", "GET", "/api/v1/training-jobs/" + "0" * 32, lambda ids: {"headers": AUTH},
        404, r"no training job with id"),
    bad("malformed-job-id", "GET", "/api/v1/training-jobs/not-an-id", lambda ids: {"headers": AUTH},
        422, r"String should match pattern"),
    # -- models and active models
    bad("unknown-model", "GET", "/api/v1/models/nope", lambda ids: {"headers": AUTH}, 404, r"no model with id 'nope'"),
    bad("unknown-version", "GET", "/api/v1/models/planar-ndt/versions/9", lambda ids: {"headers": AUTH},
        404, r"has no version 9; it has \[1\]"),
    bad("delete-unknown-model", "DELETE", "/api/v1/models/nope", lambda ids: {"headers": AUTH},
        404, r"no model with id 'nope'"),
    bad("activate-unknown-model", "PUT", ACTIVE, lambda ids: {"json": {"model_id": "nope"}, "headers": AUTH},
        422, r'"loc": \["body", "model_id"\].*no model with id .nope.'),
    bad("activate-unknown-version", "PUT", ACTIVE,
        lambda ids: {"json": {"model_id": "planar-ndt", "version": 7}, "headers": AUTH},
        422, r'"loc": \["body", "version"\].*has no version 7'),
    bad("bool-for-version", "PUT", ACTIVE,
        lambda ids: {"json": {"model_id": "planar-ndt", "version": True}, "headers": AUTH},
        422, r"Input should be a valid integer"),
    bad("wildcard-namespace", "PUT", "/api/v1/robots/a*b/active-model",
        lambda ids: {"json": {"model_id": "planar-ndt"}, "headers": AUTH},
        422, r'"loc": \["path", "namespace"\]'),
    bad("unknown-demonstration-document", "GET", "/api/v1/demonstrations/" + "0" * 32, lambda ids: {"headers": AUTH},
        404, r"no demonstration with id"),
]


@pytest.fixture(scope="module")
def loaded_api(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Api, dict[str, str]]]:
    root = tmp_path_factory.mktemp("bad-requests")
    (root / "models" / "planar-ndt").mkdir(parents=True)
    save_task_model(load_task_model(SHIPPED_DIR / "planar-ndt" / "v1.json"),
                    root / "models" / "planar-ndt" / "v1.json")
    api = Api(root)
    demos = planar_ndt_demonstrations(np.random.default_rng(0), 2)
    ids = {f"planar{i}": api.upload(d)["id"] for i, d in enumerate(demos)}
    ids["pose0"] = api.upload(pose_ndt_demonstrations(np.random.default_rng(0), 1)[0], "msgpack")["id"]
    ids["tiny"] = api.upload(_tiny_demo())["id"]
    yield api, ids
    api.close()


@pytest.mark.parametrize(("method", "url", "request_kwargs", "status", "match"), BAD_REQUESTS)
def test_bad_requests_get_4xx_and_store_nothing(
    loaded_api: tuple[Api, dict[str, str]], method: str, url: str, request_kwargs: Callable, status: int,
    match: str,
) -> None:
    api, ids = loaded_api
    before = api.files()
    listings = api.get("/api/v1/demonstrations").json(), api.get("/api/v1/models").json()
    response = api.client.request(method, url.format(**ids), **request_kwargs(ids))
    assert response.status_code == status, response.text
    text = json.dumps(response.json()) if response.headers.get("content-type") == "application/json" else response.text
    assert re.search(match, text), text
    if status == 401:
        assert response.headers["www-authenticate"] == "Bearer"
    assert api.files() == before
    assert (api.get("/api/v1/demonstrations").json(), api.get("/api/v1/models").json()) == listings
    assert api.jobs.counts()["submitted"] == 0


# ---- the store on start-up ----------------------------------------------------------------------------------------
def test_store_reports_and_skips_damaged_files(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    models, data = tmp_path / "models", tmp_path / "data"
    (models / "planar-ndt").mkdir(parents=True)
    good = (SHIPPED_DIR / "planar-ndt" / "v1.json").read_bytes()
    (models / "planar-ndt" / "v1.json").write_bytes(good)
    # v2: one flipped digit (the digest no longer matches); a file that is not a model; a temporary file
    damaged = good.replace(b'"version":1', b'"version":2').replace(b"0.0", b"0.1", 1)
    (models / "planar-ndt" / "v2.json").write_bytes(damaged)
    (models / "planar-ndt" / "notes.txt").write_text("hello")
    (models / "planar-ndt" / ".v3.json.abc.tmp").write_text("{")
    (models / "baxter-ndt").mkdir()
    (models / "baxter-ndt" / "v1.json").write_bytes((SHIPPED_DIR / "baxter-ndt" / "v1.json").read_bytes())
    (models / "active.json").write_text(json.dumps({
        "left-arm": {"model_id": "planar-ndt", "version": 2},  # the damaged version
        "right-arm": {"model_id": "baxter-ndt", "version": 1},
        "bad*ns": {"model_id": "baxter-ndt", "version": 1},
        "head": {"model_id": "baxter-ndt", "version": "1"},
    }))
    data.mkdir()
    demo = planar_ndt_demonstrations(np.random.default_rng(0), 1)[0]
    (data / ("a" * 32 + ".json")).write_bytes(demonstration_to_json(demo))
    (data / ("b" * 32 + ".json")).write_bytes(demonstration_to_json(demo)[:-10])  # truncated
    (data / "c.json").write_text("{}")
    with caplog.at_level(logging.ERROR, logger="teleassist_services.model_training.store"):
        store = Store(models, data)
        report = store.load()
    assert (report.n_models, report.n_demonstrations, report.n_active) == (2, 1, 1)
    assert len(report.skipped) == 7, report.skipped
    expected = [
        r"planar-ndt/notes.txt: not a model file name",
        r"planar-ndt/v2.json: .*sha256: mismatch.*the file is damaged",
        r"active.json: entry 'left-arm': model 'planar-ndt' version 2 is not available",
        r"active.json: entry 'bad\*ns': namespace 'bad\*ns' contains '\*'",
        r"active.json: entry 'head': 1 validation error for ActiveModelRecord",
        r"b{32}.json: document: not valid JSON",
        r"c.json: not a demonstration file name",
    ]
    for pattern in expected:
        assert any(re.search(pattern, line) for line in report.skipped), pattern
        assert re.search(pattern, caplog.text), pattern
    assert store.versions("planar-ndt") == [1]
    assert store.next_version("planar-ndt") == 3  # the damaged v2 keeps its number: it is never overwritten
    assert store.active("right-arm").model_id == "baxter-ndt" and store.active("left-arm") is None


def test_store_skips_an_unreadable_active_file(tmp_path: Path) -> None:
    (tmp_path / "models").mkdir()
    (tmp_path / "models" / "active.json").write_text('{"left-arm": ')
    store = Store(tmp_path / "models", tmp_path / "data")
    report = store.load()
    assert report.n_active == 0
    assert len(report.skipped) == 1 and "active.json: not valid JSON" in report.skipped[0]


def test_default_active_model_applies_when_none_or_another_setup_is_recorded(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    models = tmp_path / "models"
    for model_id in ("planar-ndt", "baxter-ndt", "plug"):
        (models / model_id).mkdir(parents=True)
        (models / model_id / "v1.json").write_bytes((SHIPPED_DIR / model_id / "v1.json").read_bytes())
    # a model of the baxter-ndt setup (pose space, frame surface) trained since
    mine = load_task_model(SHIPPED_DIR / "baxter-ndt" / "v1.json")
    (models / "my-ndt").mkdir()
    save_task_model(dataclasses.replace(mine, model_id="my-ndt"), models / "my-ndt" / "v1.json")

    def settings(**kwargs: Any) -> Settings:
        return Settings(api_token=TOKEN, models_dir=models, data_dir=tmp_path / "data", namespace="robot", **kwargs)

    def active() -> str:
        return open_store(settings()).active("robot").model_id  # as recorded on disk

    store = open_store(settings(default_active_model="planar-ndt"))
    assert store.active("robot").model_id == "planar-ndt"
    assert json.loads((models / "active.json").read_text()) == {"robot": {"model_id": "planar-ndt", "version": 1}}
    with caplog.at_level(logging.WARNING):
        open_store(settings(default_active_model="baxter-ndt"))  # planar space: another setup, replaced
    assert active() == "baxter-ndt" and "is for another task setup" in caplog.text
    open_store(settings(default_active_model="plug")).set_active("robot", "my-ndt")
    assert open_store(settings(default_active_model="baxter-ndt")).active("robot").model_id == "my-ndt"  # kept
    assert open_store(settings(default_active_model="plug")).active("robot").model_id == "plug"  # other frames
    (models / "active.json").unlink()
    caplog.clear()
    with caplog.at_level(logging.ERROR):
        store = open_store(settings(default_active_model="missing"))
    assert store.active("robot") is None
    assert "--default-active-model 'missing': no such model" in caplog.text


def test_a_new_store_gets_the_shipped_models_wherever_the_service_runs(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    monkeypatch.chdir(tmp_path)  # nothing is relative to the working directory
    monkeypatch.setenv("TELEASSIST_DATA_DIR", str(tmp_path / "home"))
    shipped = snapshot(SHIPPED_DIR)
    settings = Settings(api_token=TOKEN, namespace="robot", default_active_model="plug")
    assert (settings.models_dir, settings.data_dir) == (tmp_path / "home" / "models",
                                                        tmp_path / "home" / "demonstrations")
    with caplog.at_level(logging.INFO):
        store = open_store(settings)
    assert store.model_ids() == ["baxter-ndt", "planar-ndt", "plug"] and store.active("robot").model_id == "plug"
    for model_id in store.model_ids():
        assert store.model(model_id).path.read_bytes() == (SHIPPED_DIR / model_id / "v1.json").read_bytes()
    assert "installed the shipped models into" in caplog.text
    assert "serving 3 models from" in caplog.text and "the active model of 'robot' is plug v1" in caplog.text
    assert snapshot(SHIPPED_DIR) == shipped  # never written back
    assert list(tmp_path.iterdir()) == [tmp_path / "home"]
    # A store with models of its own gets none: a deleted shipped model stays deleted.
    store.delete_model("planar-ndt")
    assert open_store(settings).model_ids() == ["baxter-ndt", "plug"]
    assert install_shipped_models(SHIPPED_DIR, SHIPPED_DIR) == []  # the shipped folder as the store, as it is


def test_a_damaged_shipped_model_is_not_installed_and_no_active_model_is_a_warning(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    shipped = tmp_path / "shipped"
    shutil.copytree(SHIPPED_DIR, shipped)
    path = shipped / "plug" / "v1.json"
    path.write_bytes(path.read_bytes().replace(b'"plug"', b'"pluh"', 1))
    with caplog.at_level(logging.ERROR):
        assert install_shipped_models(tmp_path / "models", shipped) == ["baxter-ndt v1", "planar-ndt v1"]
    assert "shipped model" in caplog.text and "sha256: mismatch" in caplog.text
    caplog.clear()
    with caplog.at_level(logging.WARNING):
        store = open_store(Settings(api_token=TOKEN, models_dir=tmp_path / "models", data_dir=tmp_path / "data"))
    assert store.active("default") is None
    assert "no task model is active in 'default' (2 models in" in caplog.text


# ---- the shipped models -------------------------------------------------------------------------------------------
def _script_module() -> Any:
    spec = importlib.util.spec_from_file_location("train_shipped_models", REPO / "scripts" / "train_shipped_models.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


def test_shipped_models_are_reproduced_by_the_script(tmp_path: Path) -> None:
    assert _script_module().main(["--output-dir", str(tmp_path)]) == 0
    for model_id, frames in (("planar-ndt", ("surface",)), ("baxter-ndt", ("surface",)), ("plug", ("base", "socket"))):
        shipped = load_task_model(SHIPPED_DIR / model_id / "v1.json")
        fresh = load_task_model(tmp_path / model_id / "v1.json")
        assert (fresh.model_id, fresh.version, fresh.frame_names) == (shipped.model_id, shipped.version, frames)
        assert fresh.n_components == (3 if model_id == "plug" else 2)
        assert (fresh.input_parts, fresh.output_parts) == (shipped.input_parts, shipped.output_parts)
        for name in ("weights", "means", "covariances"):
            np.testing.assert_allclose(getattr(fresh, name), getattr(shipped, name), rtol=1e-9, atol=1e-12,
                                       err_msg=f"{model_id}.{name}: rerun scripts/train_shipped_models.py")
        assert set(fresh.training) == set(shipped.training)
        for key, value in shipped.training.items():
            if key in ("created_at", "library_version"):
                continue
            _assert_close_tree(fresh.training[key], value, key)


def _assert_close_tree(fresh: Any, shipped: Any, where: str) -> None:
    """Equal structure, equal strings and ints, floats to 1e-9 (the last digits differ between CPUs)."""
    if isinstance(shipped, dict):
        assert isinstance(fresh, dict) and set(fresh) == set(shipped), where
        for key, value in shipped.items():
            _assert_close_tree(fresh[key], value, f"{where}.{key}")
    elif isinstance(shipped, list):
        assert isinstance(fresh, list) and len(fresh) == len(shipped), where
        for i, (a, b) in enumerate(zip(fresh, shipped, strict=True)):
            _assert_close_tree(a, b, f"{where}[{i}]")
    elif isinstance(shipped, float):
        assert fresh == pytest.approx(shipped, rel=1e-9, abs=1e-12), where
    else:
        assert fresh == shipped, where


def test_shipped_planar_model_points_at_the_line() -> None:
    model = load_task_model(SHIPPED_DIR / "planar-ndt" / "v1.json")
    assert (model.space.name, model.input_parts, model.output_parts) == ("planar", ("position",), ("angle",))
    for surface in (np.array([0.0, 0.0, 0.0]), np.array([-0.4, 0.7, -2.5])):
        for along in (-0.2, 0.0, 0.3):
            angle, std = gmr_angle(model, surface, np.array([along, 0.04]))
            assert angle_difference(angle, surface[2] - math.pi / 2) < 0.05
            assert std < 0.05
        assert gmr_angle(model, surface, np.array([0.0, 0.6]))[1] > 0.25


def test_shipped_pose_model_meets_the_surface_at_45_degrees() -> None:
    model = load_task_model(SHIPPED_DIR / "baxter-ndt" / "v1.json")
    assert (model.space.name, model.input_parts, model.output_parts) == ("pose", ("position",), ("orientation",))
    surface_rotation = Rotation.from_rotvec([0.3, -0.2, 0.5])
    p_surface = np.array([0.7, -0.1, 0.1])
    surface = np.concatenate((p_surface, surface_rotation.as_quat(scalar_first=True)))
    # The task (Section V): the probe's z axis 45 degrees from the inward normal, leaning towards +y of the
    # surface frame: a rotation of pi + pi/4 about the surface x axis, written here with scipy.
    expected = surface_rotation * Rotation.from_rotvec([math.pi + math.pi / 4, 0.0, 0.0])
    means, covariances = global_mixture(model.space, model.means, model.covariances, surface[None])
    for local in ([0.0, 0.0, 0.02], [0.1, -0.05, 0.03]):
        world = p_surface + surface_rotation.apply(local)
        result = gmr(model.space, model.weights, means, covariances, model.input_parts, model.output_parts, world)
        predicted = Rotation.from_quat(result.mean[0], scalar_first=True)
        error_deg = math.degrees((predicted * expected.inv()).magnitude())
        assert error_deg < 3.0, error_deg


# ---- the real service: uvicorn over HTTP, Zenoh ------------------------------------------------------------------
class ServiceProcess:
    """``python -m teleassist_services.model_training`` with its log in a file; stopped with SIGTERM."""

    def __init__(self, tmp_path: Path, http_port: int, zenoh_port: int, *args: str, name: str = "service") -> None:
        self.base_url = f"http://127.0.0.1:{http_port}"
        self.log_path = tmp_path / f"{name}.log"
        env = {**os.environ, "TELEASSIST_API_TOKEN": TOKEN, "OPENBLAS_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
        command = [
            sys.executable, "-m", "teleassist_services.model_training", "--port", str(http_port),
            "--models-dir", str(tmp_path / "models"), "--data-dir", str(tmp_path / "data"),
            "--listen", f"tcp/127.0.0.1:{zenoh_port}", "--no-multicast-scouting", *args,
        ]
        with open(self.log_path, "wb") as log:
            self.process = subprocess.Popen(command, cwd=tmp_path, env=env, stdout=log, stderr=subprocess.STDOUT)
        self.client = httpx.Client(base_url=self.base_url, timeout=10.0, headers=AUTH)
        poll_until(self._ready, 60.0, f"the service to answer /healthz (log: {self.log_path})", interval_s=0.05)

    def _ready(self) -> bool:
        if self.process.poll() is not None:
            pytest.fail(f"the service exited with {self.process.returncode}:\n{self.log_path.read_text()}")
        try:
            return self.client.get("/healthz").status_code == 200
        except httpx.TransportError:
            return False

    def stop(self) -> int:
        self.client.close()
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGTERM)
            try:
                self.process.wait(WAIT_S)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()
                pytest.fail(f"the service did not stop on SIGTERM:\n{self.log_path.read_text()}")
        return self.process.returncode


@pytest.fixture
def service_factory(tmp_path: Path) -> Iterator[Callable[..., ServiceProcess]]:
    started: list[ServiceProcess] = []

    def start(*args: str, **kwargs: Any) -> ServiceProcess:
        service = ServiceProcess(tmp_path, *args, **kwargs)
        started.append(service)
        return service

    yield start
    for service in started:
        if service.process.poll() is None:
            service.process.kill()
            service.process.wait()


class Collector:
    """Subscriber callback keeping every decoded ActiveModel, in arrival order."""

    def __init__(self) -> None:
        self.messages: list[ActiveModel] = []
        self.errors: list[str] = []
        self._lock = threading.Lock()

    def __call__(self, sample: zenoh.Sample) -> None:
        try:
            message = ActiveModel.decode(sample.payload.to_bytes())
        except ValueError as exc:
            with self._lock:
                self.errors.append(str(exc))
            return
        with self._lock:
            self.messages.append(message)

    def wait(self, n: int) -> list[ActiveModel]:
        poll_until(lambda: len(self.messages) >= n, WAIT_S, f"{n} ActiveModel messages")
        with self._lock:
            return list(self.messages)


def _query(session: zenoh.Session, key: str) -> list[tuple[str, ActiveModel]]:
    return query_all(session, key, ActiveModel, timeout_s=5.0)


@pytest.mark.slow
def test_service_end_to_end_over_http_and_zenoh(
    tmp_path: Path, service_factory: Callable[..., ServiceProcess], free_port_factory: Callable[[], int],
    zenoh_session_factory: Callable[..., zenoh.Session], planar_demos: list[Demonstration],
) -> None:
    http_port, zenoh_port = free_port_factory(), free_port_factory()
    service = service_factory(http_port, zenoh_port, "--namespace", "robot-a")
    session = zenoh_session_factory(connect=[zenoh_port])
    robot_a, robot_b = Keys("robot-a"), Keys("robot-b")
    collector = Collector()
    session.declare_subscriber(robot_a.active_model, collector)
    # Barrier: the reply comes back over the same link after the subscriber's declaration reached the service.
    [(key, message)] = _query(session, robot_a.active_model)
    assert (key, message.document, message.model_id, message.seq) == (robot_a.active_model, b"", "", 0)
    health = query_latest(session, robot_a.health("model-training"), Health, timeout_s=5.0)
    assert health is not None and (health.service, health.status) == ("model-training", "ok")
    assert len(list(session.liveliness().get(robot_a.alive("model-training"), timeout=5.0))) == 1

    http = service.client
    shipped = ["baxter-ndt", "planar-ndt", "plug"]  # installed into the new models folder, none active
    assert [m["model_id"] for m in http.get("/api/v1/models").json()["data"]] == shipped
    ids = []
    for demo in planar_demos:
        response = http.post("/api/v1/demonstrations", content=demonstration_to_json(demo), headers={**AUTH, **JSON})
        assert response.status_code == 201, response.text
        ids.append(response.json()["id"])
    response = http.post("/api/v1/training-jobs", headers=AUTH, json={
        "model_id": "planar-ndt", "demonstrations": ids, "frames": ["surface"], "input_parts": ["position"],
        "output_parts": ["angle"], "n_components": 2})
    assert response.status_code == 202, response.text
    job_url = response.headers["location"]
    job = poll_until(lambda: (j := http.get(job_url).json())["status"] in ("succeeded", "failed") and j, WAIT_S,
                     "training")
    assert job["status"] == "succeeded", job
    document = http.get("/api/v1/models/planar-ndt").content
    assert task_model_from_json(document).version == 2  # after the shipped v1
    assert http.put(ACTIVE, json={"model_id": "planar-ndt"}, headers={"Authorization": "Bearer wrong"}
                    ).status_code == 403
    assert collector.messages == []

    # PUT: one announcement with the model file's bytes
    response = http.put("/api/v1/robots/robot-a/active-model", json={"model_id": "planar-ndt", "version": None},
                        headers=AUTH)
    assert response.status_code == 200, response.text
    [announced] = collector.wait(1)
    assert (announced.model_id, announced.model_version, announced.seq) == ("planar-ndt", 2, 1)
    assert announced.document == document
    assert announced.sha256 == hashlib.sha256(document).hexdigest() == response.json()["sha256"]
    # a query returns the same message; another namespace has none; a wildcard finds the one active
    [(_, queried)] = _query(session, robot_a.active_model)
    assert (queried.document, queried.seq, queried.stamp_ns) == (document, 1, announced.stamp_ns)
    [(_, other)] = _query(session, robot_b.active_model)
    assert (other.document, other.model_id, other.model_version) == (b"", "", 0)
    assert [key for key, _ in _query(session, active_model_any(robot_a.prefix))] == [robot_a.active_model]

    # DELETE: an empty document (the fusion then passes the operator through)
    assert http.delete("/api/v1/robots/robot-a/active-model", headers=AUTH).status_code == 204
    cleared = collector.wait(2)[1]
    assert (cleared.document, cleared.model_id, cleared.model_version, cleared.seq) == (b"", "", 0, 2)
    assert _query(session, robot_a.active_model)[0][1].document == b""
    assert http.put("/api/v1/robots/robot-a/active-model", json={"model_id": "planar-ndt"},
                    headers=AUTH).status_code == 200
    assert collector.wait(3)[2].document == document
    _query(session, robot_a.active_model)  # barrier: anything sent before this reply has arrived
    assert len(collector.messages) == 3 and collector.errors == []

    assert service.stop() == 0
    log = service.log_path.read_text()
    assert "received SIGTERM, stopping" in log and "model-training stopped" in log

    # Restart on the same directories, with a default model for a namespace that has none recorded.
    service = service_factory(http_port, zenoh_port, "--namespace", "robot-c", "--default-active-model",
                              "planar-ndt", name="restarted")
    session = zenoh_session_factory(connect=[zenoh_port])
    http = service.client
    assert [m["model_id"] for m in http.get("/api/v1/models").json()["data"]] == shipped
    assert http.get("/api/v1/demonstrations").json()["count"] == len(planar_demos)
    assert http.get("/api/v1/robots/robot-a/active-model").json()["version"] == 2
    [(_, restored)] = _query(session, robot_a.active_model)
    assert (restored.document, restored.seq) == (document, 0)  # the start-up state of the stream
    [(_, default)] = _query(session, Keys("robot-c").active_model)
    assert default.document == document
    assert service.stop() == 0



def test_a_request_can_add_the_time_end_start(api: Api, planar_demos: list[Demonstration]) -> None:
    ids = [api.upload(demo)["id"] for demo in planar_demos[:3]]
    body = {"model_id": "planar-ndt", "demonstrations": ids, "frames": ["surface"], "input_parts": ["position"],
            "output_parts": ["angle"], "n_components": 2}
    for bad in (["time", "time"], ["time", "time-end", "kmeans++", "time"], "time-begin",
                ["time", "time-end", "motion", "kmeans++", "time"]):
        response = api.client.post("/api/v1/training-jobs", json={**body, "init_params": bad}, headers=AUTH)
        assert response.status_code == 422, (bad, response.text)
    job = api.train(**body, init_params=["time", "time-end", "motion", "kmeans++"])
    assert job["status"] == "succeeded", job
    inits = {c["init"] for c in job["result"]["report"]["candidates"]}
    assert {"time-end", "time", "motion", "kmeans++"} <= inits, inits
