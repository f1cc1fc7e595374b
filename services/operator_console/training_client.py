"""The console's client of model-training's REST API (``/api/v1``), with the bearer token of TELEASSIST_API_TOKEN.

The routes (``services/model_training/api/routes/``):

================================================  =====================================================
``GET  /api/v1/models``                            stored task models (latest versions), no auth
``GET  /api/v1/robots/{namespace}/active-model``   the active model of a namespace, no auth
``PUT  /api/v1/robots/{namespace}/active-model``   switch it: ``{"model_id", "version"}``, auth
``DELETE /api/v1/robots/{namespace}/active-model`` clear it (operator only), auth
``GET  /api/v1/demonstrations``                    stored demonstrations, no auth
``POST /api/v1/demonstrations``                    upload one (JSON document), auth, 201
``POST /api/v1/training-jobs``                     queue a training, auth, 202
``GET  /api/v1/training-jobs/{id}``                follow it, no auth
``GET  /api/v1/models/{id}/versions/{v}/plot.png`` a figure of a version over its demonstrations (PNG)
================================================  =====================================================

Every method returns the decoded JSON answer or raises :class:`TrainingApiError` with the HTTP status (502 when
model-training cannot be reached) and model-training's own ``detail`` text.
"""

from __future__ import annotations

import json
import logging
from typing import Any

import httpx

__all__ = ["TrainingApiError", "TrainingClient", "training_parts"]

logger = logging.getLogger(__name__)

API_PREFIX = "/api/v1"

#: What GMR conditions on and predicts in each scenario (the paper's two tasks): position in, orientation out.
_PARTS = {
    "planar": (["position"], ["angle"]),
    "pose": (["position"], ["orientation"]),
}


def training_parts(space: str) -> tuple[list[str], list[str]]:
    """The ``input_parts`` and ``output_parts`` of a training request in state space ``space``.

    Raises
    ------
    ValueError
        For a space without a teleoperation task (only ``planar`` and ``pose`` have one).
    """
    try:
        inputs, outputs = _PARTS[space]
    except KeyError:
        raise ValueError(
            f"no teleoperation task is defined in state space {space!r}; training from the console needs 'planar' "
            "or 'pose' (use model-training's REST API directly for other spaces)"
        ) from None
    return list(inputs), list(outputs)


class TrainingApiError(RuntimeError):
    """model-training refused a request, or could not be reached.

    Parameters
    ----------
    status : int
        The HTTP status of the answer, or 502 when there was none.
    detail : str
        What model-training said (its ``detail``), or why the request failed.
    """

    def __init__(self, status: int, detail: str) -> None:
        super().__init__(f"HTTP {status}: {detail}")
        self.status = status
        self.detail = detail


def _detail(response: httpx.Response) -> str:
    try:
        body = response.json()
    except (json.JSONDecodeError, UnicodeDecodeError):
        return response.text[:500] or response.reason_phrase
    detail = body.get("detail", body) if isinstance(body, dict) else body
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
        The API token; mutating requests are refused (401) without it.
    namespace : str
        The robot namespace whose active model the console switches.
    timeout_s : float, default=10.0
        Per request, in s.
    """

    def __init__(self, base_url: str, token: str | None, namespace: str, timeout_s: float = 10.0) -> None:
        self.base_url = base_url.rstrip("/")
        self.namespace = namespace
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        self._client = httpx.Client(base_url=self.base_url + API_PREFIX, headers=headers, timeout=timeout_s)

    def close(self) -> None:
        self._client.close()

    def _request(self, method: str, path: str, expected: tuple[int, ...], **kwargs: Any) -> Any:
        try:
            response = self._client.request(method, path, **kwargs)
        except httpx.HTTPError as exc:
            raise TrainingApiError(502, f"model-training at {self.base_url} is unreachable: {exc}") from None
        if response.status_code not in expected:
            raise TrainingApiError(response.status_code, _detail(response))
        if response.status_code == 204 or not response.content:
            return None
        return response.json()

    # -- models -------------------------------------------------------------------------------------------------
    def models(self) -> list[dict]:
        """The stored models (``ModelPublic``: model_id, version, versions, space, frames, ...)."""
        return self._request("GET", "/models", (200,))["data"]

    def active_model(self) -> dict:
        """``{"namespace", "model_id", "version", "sha256"}``; the last three are None when no model is active."""
        return self._request("GET", f"/robots/{self.namespace}/active-model", (200,))

    def set_active_model(self, model_id: str, version: int | None = None) -> dict:
        """Make ``model_id`` (``version``, or its latest) the active model of the namespace."""
        return self._request("PUT", f"/robots/{self.namespace}/active-model", (200,),
                             json={"model_id": model_id, "version": version})

    def clear_active_model(self) -> None:
        """No active model: the fusion passes the operator's command through."""
        self._request("DELETE", f"/robots/{self.namespace}/active-model", (204,))

    # -- demonstrations -----------------------------------------------------------------------------------------
    def demonstrations(self) -> list[dict]:
        """The stored demonstrations (``DemonstrationPublic``: id, name, space, n_samples, frames, duration_s)."""
        return self._request("GET", "/demonstrations", (200,))["data"]

    def upload_demonstration(self, document: bytes) -> dict:
        """Upload a demonstration document (JSON bytes, :func:`~teleassist.demonstration_io.demonstration_to_json`).

        Returns
        -------
        demonstration : dict
            The stored demonstration's ``DemonstrationPublic``, with its ``id``.
        """
        return self._request("POST", "/demonstrations", (201,), content=document,
                             headers={"Content-Type": "application/json"})

    # -- training -----------------------------------------------------------------------------------------------
    def train(
        self,
        model_id: str,
        demonstrations: list[str],
        space: str,
        frames: list[str],
        n_components: int | None = None,
        random_state: int = 0,
    ) -> dict:
        """Queue a training of a new version of ``model_id`` from stored demonstrations.

        The input and output parts follow the scenario (:func:`training_parts`); ``n_components=None`` lets
        model-training choose K on held-out demonstrations (its default request).

        Returns
        -------
        job : dict
            ``{"id", "status"}``; follow it with :meth:`job`.
        """
        input_parts, output_parts = training_parts(space)
        body: dict[str, Any] = {
            "model_id": model_id, "demonstrations": demonstrations, "frames": frames,
            "input_parts": input_parts, "output_parts": output_parts, "random_state": random_state,
        }
        if n_components is not None:
            body["n_components"] = n_components
        return self._request("POST", "/training-jobs", (202,), json=body)

    def job(self, job_id: str) -> dict:
        """A training job (``TrainingJobPublic``: status, progress, message, model_version, result, ...)."""
        return self._request("GET", f"/training-jobs/{job_id}", (200,))

    def model_plot(self, model_id: str, version: int) -> bytes:
        """The PNG figure of ``model_id`` version ``version`` over its demonstrations (model-training draws it)."""
        try:
            response = self._client.get(f"/models/{model_id}/versions/{version}/plot.png")
        except httpx.HTTPError as exc:
            raise TrainingApiError(502, f"model-training at {self.base_url} is unreachable: {exc}") from None
        if response.status_code != 200:
            raise TrainingApiError(response.status_code, _detail(response))
        if response.headers.get("content-type") != "image/png":
            raise TrainingApiError(502, f"model-training answered {response.headers.get('content-type')!r}, not PNG")
        return response.content
