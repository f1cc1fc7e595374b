"""What the console asks model-training to train: the scenario's input and output parts, and the request.

The client itself is :class:`teleassist.training_client.TrainingClient` (the token, timeouts and error text).
"""

from __future__ import annotations

from typing import Any

__all__ = ["training_parts", "training_request"]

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


def training_request(
    model_id: str, demonstrations: list[str], space: str, frames: list[str], n_components: int | None = None,
    random_state: int = 0,
) -> dict[str, Any]:
    """A training of a new version of ``model_id`` from stored demonstrations, with the parts of the scenario
    (:func:`training_parts`); ``n_components=None`` lets model-training choose K on held-out demonstrations."""
    input_parts, output_parts = training_parts(space)
    request: dict[str, Any] = {
        "model_id": model_id, "demonstrations": demonstrations, "frames": frames,
        "input_parts": input_parts, "output_parts": output_parts, "random_state": random_state,
    }
    if n_components is not None:
        request["n_components"] = n_components
    return request
