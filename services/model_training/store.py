"""Storage of demonstrations, task models and the active-model mapping: atomic writes, validated reads.

Every file is validated when the store opens and a damaged one is skipped, never trusted; writes are atomic; one
lock serialises every change. The layout, the shipped models' installation and the policy are in docs/rest.md.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
import re
import threading
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from pydantic import ValidationError

from teleassist.demonstration_io import (
    DemonstrationFormatError,
    Limits,
    demonstration_from_json,
    demonstration_to_json,
    strict_json_loads,
)
from teleassist.demonstrations import Demonstration
from teleassist.keys import Keys
from teleassist.model_file import (
    MAX_FILE_BYTES,
    MODEL_ID_PATTERN,
    ModelFormatError,
    TaskModel,
    fsync_directory,
    remove_temporary_files,
    save_task_model,
    task_model_from_json,
    task_model_to_json,
    write_atomically,
)

from .schemas import ActiveModelRecord

__all__ = [
    "ACTIVE_FILE",
    "ConflictError",
    "DemonstrationRecord",
    "LoadReport",
    "ModelRecord",
    "NotFoundError",
    "Store",
    "StoreError",
    "install_shipped_models",
]

logger = logging.getLogger(__name__)

ACTIVE_FILE = "active.json"
MAX_ACTIVE_FILE_BYTES = 4 * 2**20
_VERSION_FILE = re.compile(r"v([1-9][0-9]{0,9})\.json")
_DEMONSTRATION_FILE = re.compile(r"([0-9a-f]{32})\.json")


#: The folder of ``data_dir`` that holds the training-job records (:mod:`.job_records`).
JOB_RECORDS_DIR = "training-jobs"


class StoreError(Exception):
    """Base of the store's errors."""


class NotFoundError(StoreError, LookupError):
    """No such demonstration, model or version."""


class ConflictError(StoreError):
    """The change would break something in use (e.g. deleting an active model)."""


@dataclass(frozen=True)
class DemonstrationRecord:
    """A stored demonstration: its summary, and the digest of the file as validated."""

    id: str
    name: str
    space: str
    n_samples: int
    frames: tuple[str, ...]
    duration_s: float
    sha256: str
    path: Path


@dataclass(frozen=True)
class ModelRecord:
    """One validated version of a task model, with its file's bytes (what ``ActiveModel`` carries)."""

    model: TaskModel
    document: bytes
    sha256: str
    path: Path

    @property
    def model_id(self) -> str:
        return self.model.model_id

    @property
    def version(self) -> int:
        return self.model.version

    @property
    def created_at(self) -> str | None:
        value = self.model.training.get("created_at")
        return value if isinstance(value, str) else None


@dataclass
class LoadReport:
    """What :meth:`Store.load` found: counts, and one line per file it skipped."""

    n_models: int = 0
    n_demonstrations: int = 0
    n_active: int = 0
    n_temporary_removed: int = 0
    skipped: list[str] = field(default_factory=list)


#: Called with (namespace, record or None) after every change of an active model, under the store's lock.
ActiveListener = Callable[[str, "ModelRecord | None"], None]


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _is_model_id(value: str) -> bool:
    return bool(MODEL_ID_PATTERN.fullmatch(value)) and not value.startswith(".")


def install_shipped_models(models_dir: Path, shipped_dir: Path) -> list[str]:
    """Copy the shipped models (and their ``active.json``) into ``models_dir`` if it has no model yet.

    Nothing is written when ``models_dir`` is ``shipped_dir`` itself or already holds a model folder or an
    ``active.json``; a shipped file is copied only once its digest and contents are checked. Returns what was
    installed, as ``"<model_id> v<version>"``.
    """
    models_dir, shipped_dir = Path(models_dir), Path(shipped_dir)
    if not shipped_dir.is_dir() or (models_dir.is_dir() and (models_dir.samefile(shipped_dir) or any(
            p.name == ACTIVE_FILE or (p.is_dir() and _is_model_id(p.name)) for p in models_dir.iterdir()))):
        return []
    installed = []
    for path in sorted(shipped_dir.glob("*/v*.json")):
        try:
            data = path.read_bytes()
            model = task_model_from_json(data)
        except (ModelFormatError, OSError) as exc:
            logger.error("shipped model %s is damaged, not installed: %s", path, exc)
            continue
        if path.relative_to(shipped_dir).as_posix() != f"{model.model_id}/v{model.version}.json":
            logger.error("shipped model %s holds %s v%d, not installed", path, model.model_id, model.version)
            continue
        (models_dir / model.model_id).mkdir(parents=True, exist_ok=True)
        write_atomically(models_dir / model.model_id / path.name, data)
        installed.append(f"{model.model_id} v{model.version}")
    if installed and (shipped_dir / ACTIVE_FILE).is_file():
        write_atomically(models_dir / ACTIVE_FILE, (shipped_dir / ACTIVE_FILE).read_bytes())  # checked by load()
    return installed


class Store:
    """Demonstrations, task models and active models on disk, with a validated in-memory index.

    Parameters
    ----------
    models_dir : path
        Created if missing.
    data_dir : path
        Created if missing.
    limits : teleassist.demonstration_io.Limits, optional
        Applied when demonstration files are read back.
    """

    def __init__(self, models_dir: str | os.PathLike, data_dir: str | os.PathLike, limits: Limits | None = None):
        self.models_dir = Path(models_dir)
        self.data_dir = Path(data_dir)
        self.limits = limits if limits is not None else Limits()
        self._lock = threading.RLock()
        self._demonstrations: dict[str, DemonstrationRecord] = {}
        self._models: dict[str, dict[int, ModelRecord]] = {}
        self._reserved: dict[str, set[int]] = {}  # version numbers of files that exist but were skipped
        self._active: dict[str, ModelRecord] = {}
        self._listeners: list[ActiveListener] = []

    # ---- start-up ---------------------------------------------------------------------------------------------
    def load(self) -> LoadReport:
        """Create the directories if needed and read every file, skipping (and reporting) damaged ones."""
        report = LoadReport()
        with self._lock:
            self.models_dir.mkdir(parents=True, exist_ok=True)
            self.data_dir.mkdir(parents=True, exist_ok=True)
            self._demonstrations.clear()
            self._models.clear()
            self._reserved.clear()
            self._active.clear()
            report.n_temporary_removed = self._remove_temporary_files()
            self._load_models(report)
            self._load_demonstrations(report)
            self._load_active(report)
        report.n_models = sum(len(v) for v in self._models.values())
        report.n_demonstrations = len(self._demonstrations)
        report.n_active = len(self._active)
        return report

    def _remove_temporary_files(self) -> int:
        """Remove the temporary files of writes interrupted by a kill (every directory the store writes to)."""
        directories = [self.models_dir, self.data_dir, self.data_dir / JOB_RECORDS_DIR]
        directories += [d for d in sorted(self.models_dir.iterdir()) if _is_model_id(d.name) and d.is_dir()]
        removed = [path for d in directories if d.is_dir() and not d.is_symlink() for path in remove_temporary_files(d)]
        if removed:
            logger.warning("removed %d temporary files of writes interrupted by a kill: %s", len(removed),
                           ", ".join(str(path) for path in removed[:10]) + (", ..." if len(removed) > 10 else ""))
        return len(removed)

    def _skip(self, report: LoadReport, path: Path, reason: object) -> None:
        line = f"{path}: {reason}"
        report.skipped.append(line)
        logger.error("skipped a damaged or unexpected file, not trusted: %s", line)

    def _load_models(self, report: LoadReport) -> None:
        for directory in sorted(self.models_dir.iterdir()):
            if directory.name.startswith(".") or not directory.is_dir():
                continue
            model_id = directory.name
            if not _is_model_id(model_id):
                self._skip(report, directory, "the directory name is not a model id")
                continue
            for path in sorted(directory.iterdir()):
                if path.name.startswith("."):
                    continue  # temporary files of interrupted writes
                match = _VERSION_FILE.fullmatch(path.name)
                if match is None or not path.is_file():
                    self._skip(report, path, "not a model file name (expected v<version>.json)")
                    continue
                version = int(match.group(1))
                self._reserved.setdefault(model_id, set()).add(version)
                try:
                    # One read: the bytes validated are the bytes kept and served.
                    with open(path, "rb") as f:
                        document = f.read(MAX_FILE_BYTES + 1)
                    model = task_model_from_json(document)
                except (ModelFormatError, OSError) as exc:
                    self._skip(report, path, exc)
                    continue
                if model.model_id != model_id or model.version != version:
                    self._skip(
                        report, path, f"holds {model.model_id!r} version {model.version}, not {model_id!r} version "
                        f"{version} as its path says"
                    )
                    continue
                record = ModelRecord(model, document, _sha256(document), path)
                self._models.setdefault(model_id, {})[version] = record

    def _load_demonstrations(self, report: LoadReport) -> None:
        for path in sorted(self.data_dir.iterdir()):
            if path.name.startswith(".") or (path.name == JOB_RECORDS_DIR and path.is_dir()):
                continue
            match = _DEMONSTRATION_FILE.fullmatch(path.name)
            if match is None or not path.is_file():
                self._skip(report, path, "not a demonstration file name (expected <32 hex digits>.json)")
                continue
            try:
                data = path.read_bytes()
                demo = demonstration_from_json(data, self.limits)
            except (DemonstrationFormatError, OSError) as exc:
                self._skip(report, path, exc)
                continue
            self._demonstrations[match.group(1)] = self._demonstration_record(match.group(1), demo, data, path)

    def _load_active(self, report: LoadReport) -> None:
        path = self.models_dir / ACTIVE_FILE
        if not path.exists():
            return
        try:
            doc = strict_json_loads(path.read_bytes(), ACTIVE_FILE, MAX_ACTIVE_FILE_BYTES, error=ValueError)
        except (ValueError, OSError) as exc:
            self._skip(report, path, exc)
            return
        if not isinstance(doc, dict):
            expected = "an object of namespace to {model_id, version}"
            self._skip(report, path, f"expected {expected}, got {type(doc).__name__}")
            return
        for namespace, value in doc.items():
            try:
                Keys(namespace)
                entry = ActiveModelRecord.model_validate(value)
            except (ValueError, ValidationError) as exc:
                self._skip(report, path, f"entry {namespace!r}: {exc}")
                continue
            record = self._models.get(entry.model_id, {}).get(entry.version)
            if record is None:
                self._skip(
                    report, path, f"entry {namespace!r}: model {entry.model_id!r} version {entry.version} is not "
                    "available (missing or damaged)"
                )
                continue
            self._active[namespace] = record

    # ---- demonstrations ---------------------------------------------------------------------------------------
    @staticmethod
    def _demonstration_record(demo_id: str, demo: Demonstration, data: bytes, path: Path) -> DemonstrationRecord:
        return DemonstrationRecord(
            id=demo_id,
            name=demo.name,
            space=demo.space.name,
            n_samples=demo.n_samples,
            frames=demo.frame_names,
            duration_s=demo.duration,
            sha256=_sha256(data),
            path=path,
        )

    def add_demonstration(self, demo: Demonstration) -> DemonstrationRecord:
        """Store a validated demonstration under a new id."""
        data = demonstration_to_json(demo)
        with self._lock:
            demo_id = uuid.uuid4().hex
            path = self.data_dir / f"{demo_id}.json"
            write_atomically(path, data)
            record = self._demonstration_record(demo_id, demo, data, path)
            self._demonstrations[demo_id] = record
        logger.info("stored demonstration %s (%r, %s, %d samples)", demo_id, demo.name, demo.space.name, demo.n_samples)
        return record

    def demonstrations(self) -> list[DemonstrationRecord]:
        with self._lock:
            return list(self._demonstrations.values())

    def demonstration(self, demo_id: str) -> DemonstrationRecord:
        with self._lock:
            record = self._demonstrations.get(demo_id)
        if record is None:
            raise NotFoundError(f"no demonstration with id {demo_id!r}")
        return record

    def _read_verified(self, record: DemonstrationRecord) -> bytes:
        try:
            data = record.path.read_bytes()
        except OSError as exc:
            raise StoreError(f"demonstration {record.id}: cannot read {record.path}: {exc}") from exc
        if _sha256(data) != record.sha256:
            raise StoreError(f"demonstration {record.id}: {record.path} changed since it was validated; not trusted")
        return data

    def demonstration_document(self, demo_id: str) -> bytes:
        """The stored JSON document, checked against the digest taken when it was validated."""
        return self._read_verified(self.demonstration(demo_id))

    def load_demonstrations(self, demo_ids: list[str]) -> list[Demonstration]:
        """Read and validate the demonstrations ``demo_ids``, in this order."""
        demos = []
        for demo_id in demo_ids:
            data = self._read_verified(self.demonstration(demo_id))
            demos.append(demonstration_from_json(data, self.limits))
        return demos

    def delete_demonstration(self, demo_id: str) -> None:
        with self._lock:
            record = self.demonstration(demo_id)
            with contextlib.suppress(FileNotFoundError):
                record.path.unlink()
            fsync_directory(self.data_dir)
            del self._demonstrations[demo_id]
        logger.info("deleted demonstration %s (%r)", demo_id, record.name)

    # ---- models -----------------------------------------------------------------------------------------------
    def model_ids(self) -> list[str]:
        with self._lock:
            return sorted(self._models)

    def versions(self, model_id: str) -> list[int]:
        with self._lock:
            versions = sorted(self._models.get(model_id, {}))
        if not versions:
            raise NotFoundError(f"no model with id {model_id!r}")
        return versions

    def model(self, model_id: str, version: int | None = None) -> ModelRecord:
        """A version of a model (the latest if ``version`` is None)."""
        with self._lock:
            versions = self._models.get(model_id)
            if not versions:
                raise NotFoundError(f"no model with id {model_id!r}")
            if version is None:
                return versions[max(versions)]
            record = versions.get(version)
        if record is None:
            raise NotFoundError(f"model {model_id!r} has no version {version}; it has {sorted(versions)}")
        return record

    def next_version(self, model_id: str) -> int:
        """The version the next training of ``model_id`` gets: one more than any stored or reserved one."""
        with self._lock:
            used = set(self._models.get(model_id, {})) | self._reserved.get(model_id, set())
            return max(used, default=0) + 1

    def add_model_version(self, model_id: str, build: Callable[[int], TaskModel]) -> ModelRecord:
        """Write ``build(version)`` as the next version of ``model_id``, atomically; return its record.

        ``build`` runs under the store's lock, so two trainings of one model never get the same version.
        """
        with self._lock:
            version = self.next_version(model_id)
            model = build(version)
            if model.model_id != model_id or model.version != version:
                raise ValueError(f"build({version}) returned {model.model_id!r} version {model.version}")
            document = task_model_to_json(model)
            directory = self.models_dir / model_id
            directory.mkdir(parents=True, exist_ok=True)
            path = save_task_model(model, directory / f"v{version}.json")
            record = ModelRecord(model, document, _sha256(document), path)
            self._models.setdefault(model_id, {})[version] = record
            self._reserved.setdefault(model_id, set()).add(version)
        return record

    def delete_model(self, model_id: str) -> list[int]:
        """Delete every version of ``model_id``; refused while it is active in any namespace.

        Returns
        -------
        versions : list of int
            The versions deleted.

        Raises
        ------
        NotFoundError, ConflictError
        """
        with self._lock:
            versions = self.versions(model_id)
            users = sorted(ns for ns, record in self._active.items() if record.model_id == model_id)
            if users:
                raise ConflictError(
                    f"model {model_id!r} is active in robot namespace(s) {', '.join(users)}; switch them to another "
                    "model or clear them (DELETE /api/v1/robots/<namespace>/active-model) first"
                )
            for version in versions:
                path = self._models[model_id][version].path
                with contextlib.suppress(FileNotFoundError):
                    path.unlink()
                self._reserved.get(model_id, set()).discard(version)
            directory = self.models_dir / model_id
            fsync_directory(directory)
            with contextlib.suppress(OSError):
                directory.rmdir()  # left in place if it still holds skipped files
            del self._models[model_id]
        logger.info("deleted model %s (versions %s)", model_id, versions)
        return versions

    # ---- active models ----------------------------------------------------------------------------------------
    def add_active_listener(self, listener: ActiveListener) -> None:
        """Call ``listener(namespace, record_or_None)`` after every change (under the lock, in order)."""
        with self._lock:
            self._listeners.append(listener)

    def active(self, namespace: str) -> ModelRecord | None:
        with self._lock:
            return self._active.get(namespace)

    def active_all(self) -> dict[str, ModelRecord]:
        with self._lock:
            return dict(self._active)

    def _write_active(self, mapping: dict[str, ModelRecord]) -> None:
        doc = {ns: {"model_id": r.model_id, "version": r.version} for ns, r in sorted(mapping.items())}
        write_atomically(self.models_dir / ACTIVE_FILE, (json.dumps(doc, indent=2, sort_keys=True) + "\n").encode())

    def set_active(self, namespace: str, model_id: str, version: int | None = None) -> ModelRecord:
        """Make ``model_id`` (``version``, or the latest now) the active model of ``namespace``.

        Raises
        ------
        ValueError
            If ``namespace`` is not a valid key chunk.
        NotFoundError
            If the model or version does not exist.
        """
        Keys(namespace)
        with self._lock:
            record = self.model(model_id, version)
            mapping = dict(self._active)
            mapping[namespace] = record
            self._write_active(mapping)
            self._active = mapping
            self._notify(namespace, record)
        logger.info("active model of %r: %s v%d (%s)", namespace, model_id, record.version, record.sha256[:12])
        return record

    def clear_active(self, namespace: str) -> ModelRecord | None:
        """Clear the active model of ``namespace``; return the one it had (None if none)."""
        Keys(namespace)
        with self._lock:
            mapping = dict(self._active)
            previous = mapping.pop(namespace, None)
            if previous is not None:
                self._write_active(mapping)
                self._active = mapping
            self._notify(namespace, None)
        logger.info("active model of %r cleared (was %s)", namespace,
                    "none" if previous is None else f"{previous.model_id} v{previous.version}")
        return previous

    def _notify(self, namespace: str, record: ModelRecord | None) -> None:
        for listener in self._listeners:
            try:
                listener(namespace, record)
            except Exception:  # a failing announcement must not undo a change already on disk
                logger.exception("active-model listener failed for namespace %r", namespace)

    # ---- misc -------------------------------------------------------------------------------------------------
    def counts(self) -> dict[str, int]:
        with self._lock:
            return {
                "models": len(self._models),
                "model_versions": sum(len(v) for v in self._models.values()),
                "demonstrations": len(self._demonstrations),
                "active": len(self._active),
            }

