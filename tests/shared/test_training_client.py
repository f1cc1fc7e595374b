"""TrainingClient against a real HTTP server: the bearer token, and the error text of every way a request fails."""

from __future__ import annotations

import threading
from collections.abc import Iterator

import pytest
import uvicorn
from conftest import poll_until
from starlette.applications import Starlette
from starlette.requests import Request
from starlette.responses import JSONResponse, Response
from starlette.routing import Route

from teleassist.training_client import MAX_ANSWER_BYTES, TrainingApiError, TrainingClient

TOKEN = "test-training-client-token-7d1e"


async def models(request: Request) -> Response:
    if request.headers.get("authorization") != f"Bearer {TOKEN}":
        return JSONResponse({"detail": "missing or wrong token"}, status_code=401)
    return JSONResponse({"data": [{"model_id": "m"}], "count": 1})


async def training_jobs(request: Request) -> Response:  # FastAPI's 422 shape
    return JSONResponse({"detail": [{"loc": ["body", "frames"], "msg": "Field required"}]}, status_code=422)


async def files(request: Request) -> Response:  # echoes what arrived, as model-training's count
    async with request.form() as form:
        upload = form["file"]
        content = await upload.read()
        fields = {k: v for k, v in form.items() if k != "file"}
    return JSONResponse({"data": [{"name": upload.filename, "size": len(content), "type": upload.content_type,
                                   "fields": fields}], "count": 1}, status_code=201)


async def huge(request: Request) -> Response:
    return Response(b"x" * (MAX_ANSWER_BYTES + 1), media_type="application/octet-stream")


async def not_json(request: Request) -> Response:
    return Response(b"<html>", media_type="text/html")


@pytest.fixture(scope="module")
def url() -> Iterator[str]:
    app = Starlette(routes=[
        Route("/api/v1/models", models), Route("/api/v1/training-jobs", training_jobs, methods=["POST"]),
        Route("/api/v1/demonstrations/files", files, methods=["POST"]),
        Route("/api/v1/models/{model_id}", huge), Route("/api/v1/robots/{namespace}/active-model", not_json),
        Route("/api/v1/models/{model_id}/versions/{version}/plot.png", not_json),
        Route("/healthz", lambda request: JSONResponse({"status": "ok"})),
    ])
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=0, log_config=None, lifespan="off"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    poll_until(lambda: server.started, 10.0, "the HTTP server")
    yield f"http://127.0.0.1:{server.servers[0].sockets[0].getsockname()[1]}"
    server.should_exit = True
    thread.join(10.0)


def test_the_token_is_sent_and_the_answer_decoded(url):
    with TrainingClient(url, TOKEN) as client:
        assert client.models() == [{"model_id": "m"}]
        assert client.healthy()


def test_a_file_is_uploaded_as_multipart_with_its_fields(url, tmp_path):
    path = tmp_path / "session.mcap"
    path.write_bytes(bytes(range(256)) * 4096)  # 1 MiB, every byte value
    with TrainingClient(url, TOKEN) as client, path.open("rb") as f:
        answer = client.upload_file(f, "session.mcap", {"tool": "/tool_pose", "frame.surface": "/surface_pose"})
    assert answer == {"data": [{"name": "session.mcap", "size": 2**20, "type": "application/octet-stream",
                                "fields": {"tool": "/tool_pose", "frame.surface": "/surface_pose"}}], "count": 1}


@pytest.mark.parametrize(("call", "status", "message"), [
    # no token: model-training's own detail, with the request
    (lambda c: TrainingClient(c.base_url, None).models(), 401,
     r"^GET /api/v1/models: HTTP 401: missing or wrong token$"),
    # a 422 list of errors, one line
    (lambda c: c.train({}), 422, r"^POST /api/v1/training-jobs: HTTP 422: body\.frames: Field required$"),
    # an answer that is not JSON where JSON is expected
    (lambda c: c.active_model(), 502, r"^GET /api/v1/robots/default/active-model: HTTP 502: the answer is not JSON$"),
    # larger than the bound
    (lambda c: c.model_document("huge"), 502, rf"HTTP 502: the answer is larger than {MAX_ANSWER_BYTES} bytes$"),
    # not a PNG
    (lambda c: c.model_plot("m", 1), 502, r"HTTP 502: model-training answered 'text/html; charset=utf-8', not PNG$"),
])
def test_errors_name_the_request_the_status_and_why(url, call, status, message):
    with TrainingClient(url, TOKEN) as client, pytest.raises(TrainingApiError, match=message) as info:
        call(client)
    assert info.value.status == status


def test_an_unreachable_service_is_502_naming_it(free_port):
    with TrainingClient(f"http://127.0.0.1:{free_port}", TOKEN, timeout_s=2.0) as client:
        assert not client.healthy()
        with pytest.raises(TrainingApiError, match=rf"HTTP 502: model-training at http://127.0.0.1:{free_port} is "
                                                   "unreachable: ConnectError") as info:
            client.demonstrations()
    assert info.value.status == 502
