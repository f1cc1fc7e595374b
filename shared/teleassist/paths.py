"""Where teleassist keeps its files: the shipped task models and the per-user stores.

Nothing defaults to the working directory. The shipped models are read from the installed package
(``teleassist/models``, package data) or, in a source checkout, from its top-level ``models/`` folder.
"""

from __future__ import annotations

import os
from pathlib import Path

import platformdirs

APP_NAME = "teleassist"
DATA_DIR_ENV = "TELEASSIST_DATA_DIR"  # overrides the per-user data directory


def user_data_dir() -> Path:
    """The per-user data directory (``$TELEASSIST_DATA_DIR``, else e.g. ``~/.local/share/teleassist``)."""
    override = os.environ.get(DATA_DIR_ENV)
    return Path(override).expanduser() if override else Path(platformdirs.user_data_dir(APP_NAME))


def default_models_dir() -> Path:
    """Where model-training stores task models unless told otherwise."""
    return user_data_dir() / "models"


def default_demonstrations_dir() -> Path:
    """Where model-training stores uploaded demonstrations and job records unless told otherwise."""
    return user_data_dir() / "demonstrations"


def shipped_models_dir() -> Path:
    """The task models shipped with teleassist (``<model_id>/v<version>.json`` and ``active.json``)."""
    installed = Path(__file__).resolve().parent / "models"
    if installed.is_dir():
        return installed
    return Path(__file__).resolve().parents[2] / "models"  # a source checkout: shared/teleassist/paths.py
