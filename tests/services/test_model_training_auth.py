"""model-training's tokens: every endpoint but the health check needs one; the read-only token reads and changes
nothing (the real app in-process with FastAPI's TestClient, every route of its OpenAPI schema)."""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from pydantic import ValidationError

from teleassist_services.model_training.__main__ import parse_args
from teleassist_services.model_training.api.app import create_app
from teleassist_services.model_training.config import Settings
from teleassist_services.model_training.runner import JobRunner
from teleassist_services.model_training.store import Store

TOKEN = "auth-write-token-0123456789"
READ_TOKEN = "auth-read-token-9876543210"
WRITE = {"Authorization": f"Bearer {TOKEN}"}
READ = {"Authorization": f"Bearer {READ_TOKEN}"}
GET_ROUTES = [
    "/api/v1/models",  # the stored models
    "/api/v1/models/planar-ndt",  # one model's document
    "/api/v1/models/planar-ndt/versions/1",  # one version
    "/api/v1/models/planar-ndt/versions/1/plot.png",  # its figure
    "/api/v1/demonstrations",  # the recorded demonstrations
    "/api/v1/demonstrations/" + "0" * 32,  # one of them
    "/api/v1/training-jobs/" + "0" * 32,  # a training job
    "/api/v1/robots/lab/active-model",  # a namespace's active model
]
CHANGES = [
    ("POST", "/api/v1/demonstrations", {"json": {}}),  # upload
    ("DELETE", "/api/v1/demonstrations/" + "0" * 32, {}),
    ("POST", "/api/v1/training-jobs", {"json": {}}),  # train
    ("DELETE", "/api/v1/models/planar-ndt", {}),
    ("PUT", "/api/v1/robots/lab/active-model", {"json": {"model_id": "planar-ndt"}}),  # switch the model
    ("DELETE", "/api/v1/robots/lab/active-model", {}),  # clear it
]


@pytest.fixture(autouse=True)
def _clean_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    for name in list(os.environ):
        if name.startswith("TELEASSIST_"):
            monkeypatch.delenv(name)


@pytest.fixture
def client(tmp_path: Path) -> Iterator[TestClient]:
    settings = Settings(api_token=TOKEN, api_read_token=READ_TOKEN, models_dir=tmp_path / "models",
                        data_dir=tmp_path / "data")
    store = Store(settings.models_dir, settings.data_dir)
    store.load()
    jobs = JobRunner(store).start()
    with TestClient(create_app(settings, store, jobs)) as client:
        yield client
    jobs.stop()


def test_every_route_but_health_needs_a_token(client: TestClient) -> None:
    schema = client.get("/openapi.json", headers=READ).json()
    routes = {(method.upper(), path) for path, item in schema["paths"].items() for method in item}
    open_routes = {(m, p) for m, p in routes if "security" not in schema["paths"][p][m.lower()]}
    assert open_routes == {("GET", "/api/v1/healthz")}, "only the health check is open"
    assert client.get("/healthz").status_code == 200 and client.get("/api/v1/healthz").status_code == 200
    for path in GET_ROUTES:
        missing = client.get(path)
        assert missing.status_code == 401, path
        assert missing.json()["detail"].startswith("missing or malformed Authorization header")
        wrong = client.get(path, headers={"Authorization": f"Bearer {READ_TOKEN}x"})
        assert (wrong.status_code, wrong.json()["detail"]) == (403, "wrong API token"), path


def test_the_read_token_reads_and_the_write_token_does_both(client: TestClient) -> None:
    for path in ("/api/v1/models", "/api/v1/demonstrations", "/api/v1/robots/lab/active-model"):
        assert client.get(path, headers=READ).status_code == 200, path
        assert client.get(path, headers=WRITE).status_code == 200, path
    for path in GET_ROUTES:  # past the token: 200, or 404 for what this empty store has not
        assert client.get(path, headers=READ).status_code in (200, 404), path
    for method, path, kwargs in CHANGES:
        refused = client.request(method, path, headers=READ, **kwargs)
        assert refused.status_code == 403, (method, path)
        assert "read-only token (TELEASSIST_API_READ_TOKEN) cannot change anything" in refused.json()["detail"]
        assert client.request(method, path, **kwargs).status_code == 401, (method, path)
        # The write token passes the check: what follows is the endpoint's own answer for an empty store.
        assert client.request(method, path, headers=WRITE, **kwargs).status_code in (204, 404, 422), (method, path)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"api_read_token": TOKEN}, "the read-only token equals the API token"),  # no separation
        ({"api_read_token": "short"}, "api_read_token from TELEASSIST_API_READ_TOKEN: the read-only token has 5"),
        ({"api_read_token": "changeme-changeme"}, r"well-known placeholder \('changeme'\)"),  # placeholder
        ({"api_read_token": READ_TOKEN, "api_read_token_file": "x"}, "not both"),  # ambiguous
        ({"api_read_token_file": "/nonexistent/read-token"}, "api_read_token_file: cannot read"),
    ],
)
def test_settings_refuse_weak_or_shared_read_tokens(kwargs: dict, match: str) -> None:
    with pytest.raises(ValidationError, match=match) as info:
        Settings(api_token=TOKEN, **kwargs)
    assert TOKEN not in str(info.value) and READ_TOKEN not in str(info.value)


def test_read_token_from_the_environment_or_a_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    assert Settings(api_token=TOKEN).read_token_bytes is None  # optional
    path = tmp_path / "read-token"
    path.write_text(READ_TOKEN + "\n")
    assert Settings(api_token=TOKEN, api_read_token_file=path).read_token_bytes == READ_TOKEN.encode()
    monkeypatch.setenv("TELEASSIST_API_TOKEN", TOKEN)
    monkeypatch.setenv("TELEASSIST_API_READ_TOKEN", READ_TOKEN)
    settings = parse_args([])
    assert settings.read_token_bytes == READ_TOKEN.encode() and READ_TOKEN not in repr(settings)
