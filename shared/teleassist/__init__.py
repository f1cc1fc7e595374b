"""teleassist: assistive teleoperation learned from demonstration (TP-GMM, GMR, Gaussian fusion, LQR).

``teleassist.fit(demonstrations, frames=..., inputs=..., outputs=...)`` learns a task model,
``model.predict(frame_poses, x)`` queries it, and ``teleassist.load_demonstrations(path)`` reads recordings;
the docs are in docs/ (conventions, protocol, model format, training) and docs/design/ (the modules' design notes).
"""

from __future__ import annotations

from typing import Any

__all__ = ["fit", "load_demonstrations"]


def __getattr__(name: str) -> Any:
    # Lazily, so that importing a light module (keys, messages) does not load the EM kernels.
    if name in __all__:
        from teleassist import training

        return getattr(training, name)
    raise AttributeError(f"module 'teleassist' has no attribute {name!r}")
