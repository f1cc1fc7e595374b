"""Where the fusion gets task models from: model-training's REST API, never the announcement on Zenoh.

:class:`ModelSource` reads the namespace's active model and its file (over
:class:`~teleassist.training_client.TrainingClient`); :func:`check_announcement` and :func:`check_document` are the
pure checks of what arrives against an announcement (why and how: ``docs/protocol.md``, ActiveModel).
"""

from __future__ import annotations

import hashlib
import hmac
import json
import re
from dataclasses import dataclass
from typing import Any

from teleassist.messages import ActiveModel
from teleassist.model_file import MODEL_ID_PATTERN
from teleassist.training_client import TrainingApiError, TrainingClient

__all__ = [
    "ActiveRecord",
    "ModelFetchError",
    "ModelSource",
    "check_announcement",
    "check_document",
    "document_sha256",
]

_SHA256_HEX = re.compile(r"[0-9a-f]{64}")


class ModelFetchError(RuntimeError):
    """model-training could not be asked, refused, or answered something that is not what was asked for."""


@dataclass(frozen=True)
class ActiveRecord:
    """model-training's answer about a namespace's active model (``model_id`` "" when none)."""

    model_id: str = ""
    version: int = 0
    sha256: str = ""


def document_sha256(document: bytes) -> str:
    """The digest model-training gives a stored model file (and ``ActiveModel.sha256``): SHA-256 of its bytes."""
    return hashlib.sha256(document).hexdigest()


def check_announcement(announced: ActiveModel, active: ActiveRecord) -> str | None:
    """Why ``announced`` is not the active model model-training reports, or None if it is."""
    said = (announced.model_id, int(announced.model_version), announced.sha256.lower())
    truth = (active.model_id, active.version, active.sha256)
    if said == truth:
        return None
    name = f"{active.model_id} v{active.version}" if active.model_id else "no model"
    return (f"the announcement of {announced.model_id or 'no model'!r} v{announced.model_version} "
            f"(sha256 {announced.sha256[:12] or '-'}) is not model-training's active model ({name})")


def check_document(document: bytes, expected_sha256: str) -> str | None:
    """Why ``document`` is not the file whose digest is ``expected_sha256``, or None if it is."""
    actual = document_sha256(document)
    if hmac.compare_digest(actual, expected_sha256.lower()):
        return None
    return f"digest mismatch: the file served hashes to {actual[:12]}..., the announcement says " \
        f"{expected_sha256[:12]}..."


class ModelSource:
    """The loader thread's reads of model-training: the active model and its file (a :class:`TrainingClient`).

    Parameters
    ----------
    base_url : str
        model-training's base URL, e.g. ``http://127.0.0.1:8000``.
    token : str or None
        Bearer token sent with every request (never logged).
    namespace : str
        Robot namespace whose active model is asked for.
    timeout_s : float
        Timeout of each request, in s.
    """

    def __init__(self, base_url: str, token: str | None, namespace: str, timeout_s: float) -> None:
        self._client = TrainingClient(base_url, token, namespace, timeout_s)

    def close(self) -> None:
        self._client.close()

    def _get(self, path: str) -> bytes:
        try:
            return self._client.send("GET", path)[0]
        except TrainingApiError as exc:
            raise ModelFetchError(str(exc)) from None

    def active(self) -> ActiveRecord:
        """The namespace's active model according to model-training.

        Raises
        ------
        ModelFetchError
            If model-training cannot be reached, refuses, or answers something malformed.
        """
        body = self._get(f"/robots/{self._client.namespace}/active-model")
        try:
            data: Any = json.loads(body)
        except (json.JSONDecodeError, UnicodeDecodeError):
            raise ModelFetchError("the active-model answer is not JSON") from None
        if not isinstance(data, dict):
            raise ModelFetchError("the active-model answer is not a JSON object")
        model_id, version, sha256 = data.get("model_id"), data.get("version"), data.get("sha256")
        if model_id is None and version is None and sha256 is None:
            return ActiveRecord()
        if not (isinstance(model_id, str) and model_id and type(version) is int and version >= 1
                and isinstance(sha256, str) and _SHA256_HEX.fullmatch(sha256)):
            raise ModelFetchError(f"malformed active-model answer: model_id {model_id!r}, version {version!r}, "
                                  f"sha256 {sha256!r}")
        return ActiveRecord(model_id, version, sha256)

    def document(self, model_id: str, version: int) -> bytes:
        """The file of ``model_id`` version ``version`` (raises :class:`ModelFetchError`)."""
        if not MODEL_ID_PATTERN.fullmatch(model_id) or model_id[0] == "." or type(version) is not int \
                or version < 1:
            raise ModelFetchError(f"not a model id and version: {model_id!r} v{version!r}")
        return self._get(f"/models/{model_id}/versions/{version}")
