"""model-training's default training through REST: held-out selection, the fit report and warnings, the plot."""

from __future__ import annotations

import io
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient
from PIL import Image

from teleassist.demonstration_io import demonstration_to_json
from teleassist.model_file import load_task_model
from teleassist.synthetic import planar_ndt_demonstrations, plug_demonstrations
from teleassist_services.model_training.api.app import create_app
from teleassist_services.model_training.config import Settings
from teleassist_services.model_training.runner import JobRunner
from teleassist_services.model_training.store import Store

TOKEN = "test-token-0123456789abcdef"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
JSON = {"Content-Type": "application/json"}


class Client:
    def __init__(self, root: Path) -> None:
        self.settings = Settings(api_token=TOKEN, models_dir=root / "models", data_dir=root / "data")
        self.store = Store(self.settings.models_dir, self.settings.data_dir)
        self.store.load()
        self.jobs = JobRunner(self.store).start()
        self.http = TestClient(create_app(self.settings, self.store, self.jobs))

    def upload(self, demos) -> list[str]:
        ids = []
        for demo in demos:
            response = self.http.post("/api/v1/demonstrations", content=demonstration_to_json(demo),
                                      headers={**AUTH, **JSON})
            assert response.status_code == 201, response.text
            ids.append(response.json()["id"])
        return ids

    def train(self, **body) -> tuple[dict, list[str]]:
        """The finished job, and the progress messages seen while it ran."""
        response = self.http.post("/api/v1/training-jobs", json=body, headers=AUTH)
        assert response.status_code == 202, response.text
        job_id = response.json()["id"]
        messages: list[str] = []
        deadline = time.monotonic() + 60.0
        while time.monotonic() < deadline:
            job = self.http.get(f"/api/v1/training-jobs/{job_id}", headers=AUTH).json()
            if not messages or messages[-1] != job["message"]:
                messages.append(job["message"])
            if job["status"] in ("succeeded", "failed"):
                return job, messages
            time.sleep(0.002)
        raise AssertionError(f"training job {job_id} did not finish")

    def close(self) -> None:
        self.http.close()
        self.jobs.stop()


@pytest.fixture
def client(tmp_path: Path) -> Iterator[Client]:
    c = Client(tmp_path)
    yield c
    c.close()


def test_the_default_request_chooses_on_held_out_demonstrations_and_reports(client: Client) -> None:
    demos = plug_demonstrations(np.random.default_rng(0), 6)
    ids = client.upload(demos)
    job, messages = client.train(model_id="plug", demonstrations=ids, frames=["base", "socket"],
                                 input_parts=["position"], output_parts=["position", "orientation"])
    assert job["status"] == "succeeded", job
    result = job["result"]
    report = result["report"]
    assert result["criterion"] == "heldout" and report["folds"] == "leave one demonstration out"
    assert report["n_demonstrations"] == 6
    n_candidates = len(report["candidates"])
    assert n_candidates >= 15  # K in 1..5, the time split and two k-means++ seeds each
    assert any(m.startswith("candidate ") and f" of {n_candidates}" in m for m in messages) or n_candidates > 15
    assert result["n_components"] == report["chosen"]["n_components"]
    assert "best held-out log-likelihood" in report["reason"]
    assert result["warnings"] == report["warnings"] == []
    # The model file carries the same report; the background component is appended by default.
    model = load_task_model(client.settings.models_dir / "plug" / "v1.json")
    assert model.training["report"] == report
    assert model.n_components == result["n_components"] + 1
    assert model.training["background"]["weight"] == pytest.approx(1e-3)
    assert [c["n_demonstrations"] for c in report["components"]] == [6] * result["n_components"]


def test_warnings_reach_the_job_result_and_its_message(client: Client) -> None:
    ids = client.upload(planar_ndt_demonstrations(np.random.default_rng(1), 1))
    job, _ = client.train(model_id="one", demonstrations=ids, frames=["surface"], input_parts=["position"],
                          output_parts=["angle"])
    assert job["status"] == "succeeded", job
    assert [w["code"] for w in job["result"]["warnings"]] == ["few_demonstrations"]
    assert "warnings: only 1 demonstration" in job["message"]


def test_every_trained_model_has_a_figure(client: Client) -> None:
    demos = planar_ndt_demonstrations(np.random.default_rng(2), 3)
    ids = client.upload(demos)
    job, _ = client.train(model_id="planar", demonstrations=ids, frames=["surface"], input_parts=["position"],
                          output_parts=["angle"], n_components=2)
    assert job["status"] == "succeeded", job
    response = client.http.get("/api/v1/models/planar/versions/1/plot.png", headers=AUTH)
    assert response.status_code == 200 and response.headers["content-type"] == "image/png"
    image = Image.open(io.BytesIO(response.content))
    assert image.format == "PNG" and image.size[0] > 2 * image.size[1]  # a frame panel and the authority panel
    pixels = np.asarray(image.convert("L"))
    assert pixels.std() > 10  # something is drawn
    missing = client.http.get("/api/v1/models/planar/versions/7/plot.png", headers=AUTH)
    assert missing.status_code == 404 and "version 7" in missing.text
    # A demonstration deleted since: the figure is drawn without it.
    assert client.http.delete(f"/api/v1/demonstrations/{ids[0]}", headers=AUTH).status_code == 204
    assert client.http.get("/api/v1/models/planar/versions/1/plot.png", headers=AUTH).status_code == 200
