"""Property-based tests of the model-training REST API with schemathesis, in-process (ASGI).

Every operation of the OpenAPI schema gets generated requests (valid and invalid, with the API token); none
may produce a server error (5xx) or a response that violates the documented schema. Bounded to a few examples
per operation so that the file runs in well under a minute.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import msgpack
import numpy as np
import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings
from schemathesis.checks import not_a_server_error
from schemathesis.generation.modes import GenerationMode
from schemathesis.specs.openapi.checks import response_schema_conformance

from teleassist.demonstration_io import demonstration_to_json
from teleassist.model_file import load_task_model, save_task_model
from teleassist.synthetic import planar_ndt_demonstrations
from teleassist_services.model_training.api.app import create_app
from teleassist_services.model_training.config import Settings
from teleassist_services.model_training.runner import JobRunner
from teleassist_services.model_training.store import Store

TOKEN = "schemathesis-token-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
SHIPPED = Path(__file__).resolve().parents[2] / "models" / "planar-ndt" / "v1.json"


@schemathesis.serializer("application/msgpack")
def _msgpack(ctx: object, value: object) -> bytes:
    try:
        return msgpack.packb(value, use_bin_type=True)
    except (OverflowError, TypeError, ValueError):  # negative cases may hold what msgpack cannot carry
        return msgpack.packb(repr(value), use_bin_type=True)


def _build_app(root: Path) -> tuple[object, JobRunner]:
    config = Settings(api_token=TOKEN, models_dir=root / "models", data_dir=root / "data", max_body_size=1 << 20)
    store = Store(config.models_dir, config.data_dir)
    jobs = JobRunner(store)
    return create_app(config, store, jobs), jobs


def _cases() -> list[tuple[str, GenerationMode]]:
    """(operation, mode) pairs: valid data for every operation, invalid data where there is something to negate."""
    # The schema does not depend on the stored data: an app over directories that are never created lists them.
    app, _ = _build_app(Path("/nonexistent/model-training"))
    schema = schemathesis.openapi.from_asgi("/openapi.json", app)
    cases = []
    for result in schema.get_all_operations():
        operation = result.ok()
        cases.append((operation.label, GenerationMode.POSITIVE))
        if list(operation.iter_parameters()) or len(operation.body):
            cases.append((operation.label, GenerationMode.NEGATIVE))
    return sorted(cases)


@pytest.fixture(scope="module")
def api_schema(tmp_path_factory: pytest.TempPathFactory) -> Iterator[schemathesis.schemas.BaseSchema]:
    root = tmp_path_factory.mktemp("model-training-schemathesis")
    app, jobs = _build_app(root)
    # Something to find: one model (active in 'default') and one demonstration.
    (root / "models" / "planar-ndt").mkdir(parents=True)
    save_task_model(load_task_model(SHIPPED), root / "models" / "planar-ndt" / "v1.json")
    store = app.state.service.store
    store.load()
    store.add_demonstration(planar_ndt_demonstrations(np.random.default_rng(0), 1)[0])
    store.set_active("default", "planar-ndt")
    jobs.start()
    yield schemathesis.openapi.from_asgi("/openapi.json", app)
    jobs.stop()


# schemathesis' own pytest loader (schemathesis.pytest.from_fixture) does not run under pytest 9; the
# operations are parametrized here and each one's hypothesis strategy is driven directly.
@pytest.mark.parametrize(("label", "mode"), _cases())
def test_api_conforms_to_its_schema(
    api_schema: schemathesis.schemas.BaseSchema, label: str, mode: GenerationMode
) -> None:
    operation = next(r.ok() for r in api_schema.get_all_operations() if r.ok().label == label)

    @given(case=operation.as_strategy(generation_mode=mode))
    @settings(max_examples=15, deadline=None, suppress_health_check=list(HealthCheck), derandomize=True,
              database=None)
    def check(case: schemathesis.Case) -> None:
        case.call_and_validate(headers=AUTH, checks=[not_a_server_error, response_schema_conformance])

    check()


def test_demonstration_json_is_what_the_schema_describes() -> None:
    """The upload schema accepts a document the library writes (the generated cases are mostly invalid)."""
    from teleassist_services.model_training.schemas import DemonstrationDocument

    demo = planar_ndt_demonstrations(np.random.default_rng(1), 1)[0]
    doc = DemonstrationDocument.model_validate_json(demonstration_to_json(demo))
    assert doc.space == "planar"
    assert len(doc.t) == demo.n_samples

