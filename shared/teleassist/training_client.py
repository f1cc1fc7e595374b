"""The client of model-training's REST API (``/api/v1``) for the console, the fusion's model source and the demo.

One place holds the bearer token, the timeout, the bound on an answer's size and the error text: every method
returns the decoded answer or raises :class:`TrainingApiError` (the HTTP status, 502 when model-training cannot be
reached or answers nonsense, and model-training's own ``detail``). Routes: ``docs/design/operator-console.md``.
"""

from __future__ import annotations

import json
from typing import IO, Any

import httpx

__all__ = ["API_PREFIX", "MAX_ANSWER_BYTES", "TrainingApiError", "TrainingClient"]

API_PREFIX = "/api/v1"

#: Largest answer read from model-training, in bytes (its own request limit; model files are the largest answers).
MAX_ANSWER_BYTES = 32 * 2**20


class TrainingApiError(RuntimeError):
    """model-training refused a request, could not be reached, or answered something that is not an answer.

    Parameters
    ----------
    status : int
        The HTTP status of the answer, or 502 when there was none (or no usable one).
    detail : str
        What model-training said (its ``detail``), or why the request failed.
    request : str, default=""
        The request, e.g. ``"GET /api/v1/models"``.
    """

    def __init__(self, status: int, detail: str, request: str = "") -> None:
        super().__init__(f"{request}: HTTP {status}: {detail}" if request else f"HTTP {status}: {detail}")
        self.status = status
        self.detail = detail


def _detail(body: bytes, reason: str) -> str:
    try:
        answer = json.loads(body)
    except (json.JSONDecodeError, UnicodeDecodeError):
        return body[:500].decode("utf-8", "replace") or reason
    detail = answer.get("detail", answer) if isinstance(answer, dict) else answer
    if isinstance(detail, list):  # FastAPI's 422 shape: [{"loc": [...], "msg": ...}, ...]
        return "; ".join(
            f"{'.'.join(str(p) for p in item.get('loc', []))}: {item.get('msg', item)}" if isinstance(item, dict)
            else str(item)
            for item in detail
        )
    return str(detail)


class TrainingClient:
    """Synchronous client of one model-training service (safe to share between threads).

    Parameters
    ----------
    base_url : str
        E.g. ``http://127.0.0.1:8000`` (without ``/api/v1``).
    token : str or None
        The API token (or the read-only one), sent as ``Authorization: Bearer``; every request but the health check
        is refused (401) without it. Never logged.
    namespace : str, default="default"
        The robot namespace whose active model is read and switched.
    timeout_s : float, default=10.0
        Per request, in s.
    """

    def __init__(self, base_url: str, token: str | None, namespace: str = "default", timeout_s: float = 10.0) -> None:
        self.base_url = base_url.rstrip("/")
        self.namespace = namespace
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        self._client = httpx.Client(base_url=self.base_url, headers=headers, timeout=timeout_s)

    def close(self) -> None:
        self._client.close()

    def __enter__(self) -> TrainingClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def send(self, method: str, path: str, expected: tuple[int, ...] = (200,), **kwargs: Any) -> tuple[bytes, str]:
        """The transport of every request: ``method`` ``/api/v1{path}``, read up to :data:`MAX_ANSWER_BYTES`.

        Returns
        -------
        body, content_type : bytes, str

        Raises
        ------
        TrainingApiError
            If the status is not one of ``expected``, the answer is too large, or model-training is unreachable.
        """
        request = f"{method} {API_PREFIX}{path}"
        try:
            with self._client.stream(method, API_PREFIX + path, **kwargs) as response:
                chunks, size = [], 0
                for chunk in response.iter_bytes():
                    size += len(chunk)
                    if size > MAX_ANSWER_BYTES:
                        raise TrainingApiError(502, f"the answer is larger than {MAX_ANSWER_BYTES} bytes", request)
                    chunks.append(chunk)
        except httpx.HTTPError as exc:
            raise TrainingApiError(502, f"model-training at {self.base_url} is unreachable: {type(exc).__name__}: "
                                   f"{exc}", request) from None
        body = b"".join(chunks)
        if response.status_code not in expected:
            raise TrainingApiError(response.status_code, _detail(body, response.reason_phrase), request)
        return body, response.headers.get("content-type", "")

    def _json(self, method: str, path: str, expected: tuple[int, ...] = (200,), **kwargs: Any) -> Any:
        body, _ = self.send(method, path, expected, **kwargs)
        if not body:
            return None
        try:
            return json.loads(body)
        except (json.JSONDecodeError, UnicodeDecodeError):
            raise TrainingApiError(502, "the answer is not JSON", f"{method} {API_PREFIX}{path}") from None

    def healthy(self) -> bool:
        """Whether ``/healthz`` answers 200 (no token needed)."""
        try:
            return self._client.get("/healthz").status_code == 200
        except httpx.HTTPError:
            return False

    # -- models -------------------------------------------------------------------------------------------------
    def models(self) -> list[dict]:
        """The stored models (``ModelPublic``: model_id, version, versions, space, frames, ...)."""
        return self._json("GET", "/models")["data"]

    def model_document(self, model_id: str, version: int | None = None) -> bytes:
        """The file of ``model_id`` version ``version`` (None: the latest)."""
        path = f"/models/{model_id}" if version is None else f"/models/{model_id}/versions/{version}"
        return self.send("GET", path)[0]

    def model_plot(self, model_id: str, version: int) -> bytes:
        """The PNG figure of ``model_id`` version ``version`` over its demonstrations (model-training draws it)."""
        path = f"/models/{model_id}/versions/{version}/plot.png"
        png, content_type = self.send("GET", path)
        if content_type != "image/png":
            raise TrainingApiError(502, f"model-training answered {content_type!r}, not PNG", f"GET {API_PREFIX}{path}")
        return png

    def active_model(self) -> dict:
        """``{"namespace", "model_id", "version", "sha256"}``; the last three are None when no model is active."""
        return self._json("GET", f"/robots/{self.namespace}/active-model")

    def set_active_model(self, model_id: str, version: int | None = None) -> dict:
        """Make ``model_id`` (``version``, or its latest) the active model of the namespace."""
        return self._json("PUT", f"/robots/{self.namespace}/active-model",
                          json={"model_id": model_id, "version": version})

    def clear_active_model(self) -> None:
        """No active model: the fusion passes the operator's command through."""
        self._json("DELETE", f"/robots/{self.namespace}/active-model", (204,))

    # -- demonstrations and training ------------------------------------------------------------------------------
    def demonstrations(self) -> list[dict]:
        """The stored demonstrations (``DemonstrationPublic``: id, name, space, n_samples, frames, duration_s)."""
        return self._json("GET", "/demonstrations")["data"]

    def upload_demonstration(self, document: bytes) -> dict:
        """Upload a demonstration document (JSON bytes); its ``DemonstrationPublic``, with its ``id``."""
        return self._json("POST", "/demonstrations", (201,), content=document,
                          headers={"Content-Type": "application/json"})

    def upload_file(self, file: IO[bytes], filename: str, fields: dict[str, str] | None = None,
                    content_type: str = "application/octet-stream") -> dict:
        """Upload a demonstration or ROS recording file (``POST /demonstrations/files``, multipart, read from
        ``file`` in chunks) with its form ``fields`` (``tool``, ``frame.<name>``, ``space``, ...); ``{"data":
        [DemonstrationPublic, ...], "count"}``."""
        return self._json("POST", "/demonstrations/files", (201,), data=fields or {},
                          files={"file": (filename, file, content_type)})

    def train(self, request: dict) -> dict:
        """Queue a training (a ``TrainingRequest``: model_id, demonstrations, frames, input_parts, output_parts,
        ...); ``{"id", "status"}``, to follow with :meth:`job`."""
        return self._json("POST", "/training-jobs", (202,), json=request)

    def job(self, job_id: str) -> dict:
        """A training job (``TrainingJobPublic``: status, progress, message, model_version, result, ...)."""
        return self._json("GET", f"/training-jobs/{job_id}")
