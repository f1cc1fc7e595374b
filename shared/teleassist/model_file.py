"""The versioned task-model file: language-neutral JSON with a SHA-256 over its bytes, never pickle.

:class:`TaskModel`, :func:`task_model_to_json` / :func:`task_model_from_json`, :func:`save_task_model` (atomic) /
:func:`load_task_model` and :func:`model_sha256`; every problem is a :class:`ModelFormatError` naming the field.
The format, its integrity rule and the checks are in docs/model-format.md.
"""

from __future__ import annotations

import contextlib
import hashlib
import hmac
import json
import logging
import math
import os
import re
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

from teleassist.demonstration_io import Limits, float_array, parse_space_name, strict_json_loads
from teleassist.demonstrations import canonical_states, check_frame_name, check_json_object
from teleassist.spaces import MAX_EUCLIDEAN_DIM, UNIT_TOLERANCE, StateSpace, space_from_name

__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "MAX_COMPONENTS",
    "MAX_DIMENSION",
    "MAX_FILE_BYTES",
    "MAX_FRAMES",
    "MODEL_ID_PATTERN",
    "ModelFormatError",
    "TaskModel",
    "load_task_model",
    "model_sha256",
    "save_task_model",
    "task_model_from_json",
    "task_model_to_json",
]

logger = logging.getLogger(__name__)

Array = NDArray[np.float64]

FORMAT = "teleassist-task-model"
FORMAT_VERSION = 1
MAX_COMPONENTS = 64
MAX_FRAMES = 8
MAX_DIMENSION = MAX_EUCLIDEAN_DIM  # largest n of a euclidean-<n> space in a model
MAX_FILE_BYTES = 16 * 2**20
MAX_TRAINING_BYTES = 2**20  # size of the training metadata once encoded
MAX_VERSION = 2**31 - 1
WEIGHT_SUM_TOLERANCE = 1e-6  # largest accepted |sum(weights) - 1|
SYMMETRY_RTOL = 1e-8  # largest accepted max|S - S^T| relative to max|S|, per covariance

#: Model identifiers: 1 to 64 letters, digits, ``_``, ``.`` or ``-``, not starting with ``.``.
MODEL_ID_PATTERN = re.compile(r"[A-Za-z0-9_.-]{1,64}")

_FIELDS = (
    "format", "format_version", "model_id", "version", "space", "n_frames", "n_components", "n_ambient",
    "n_tangent", "frame_names", "input_parts", "output_parts", "weights", "means", "covariances", "training",
    "sha256",
)
_ZERO_DIGEST = "0" * 64
_HEX_DIGEST = re.compile(r"[0-9a-f]{64}")


class ModelFormatError(ValueError):
    """A task model, or a model file, is malformed or damaged; the message names the field."""


@dataclass(frozen=True, eq=False)
class TaskModel:
    """A learned task-parameterised GMM, validated on construction (raises :class:`ModelFormatError`).

    Attributes
    ----------
    model_id : str
        :data:`MODEL_ID_PATTERN`.
    version : int
        ``>= 1``; a new training of the same task gets a new version.
    space : StateSpace
        ``planar``, ``pose`` or ``euclidean-<n>``.
    frame_names : tuple of str
        The ``n_frames`` task frames, in the order of the first axis of ``means`` and ``covariances``.
    input_parts, output_parts : tuple of str
        Non-empty sets of parts of ``space``. Disjoint: GMR conditions ``output_parts`` on ``input_parts``
        (planar: ``("position",) -> ("angle",)``; pose: ``("position",) -> ("orientation",)``). Overlapping: a
        virtual fixture, the input parts weigh the components and the output parts follow their marginals
        (:mod:`teleassist.gmr`; the plug task: ``("position",) -> ("position", "orientation")``).
    weights : ndarray of shape (n_components,)
        Mixing weights ``pi_i``: non-negative, summing to 1 (within 1e-6).
    means : ndarray of shape (n_frames, n_components, n_ambient)
        Local means ``mu_i^(j)`` in each frame, on the manifold, canonical (angles in ``[-pi, pi)``, unit
        quaternions ``(w, x, y, z)`` with ``w >= 0``).
    covariances : ndarray of shape (n_frames, n_components, n_tangent, n_tangent)
        ``Sigma_i^(j)``, symmetric positive definite, in the tangent space at ``means[j, i]`` (units m^2, rad^2
        and m rad; orientation tangents are body-frame rotation vectors of the mean, ``docs/conventions.md``).
    training : dict
        JSON metadata of the fit (demonstrations used, n_components, bic, log_likelihood, n_iter, converged,
        reg_covar, library version, created_at, ...).

    Notes
    -----
    Construction copies the arrays (read-only), canonicalises the means without changing canonical values and
    symmetrises the covariances as ``(S + S^T) / 2`` (a no-op for a symmetric matrix), so that a model written
    and read back is equal bit for bit.
    """

    model_id: str
    version: int
    space: StateSpace
    frame_names: tuple[str, ...]
    input_parts: tuple[str, ...]
    output_parts: tuple[str, ...]
    weights: Array
    means: Array
    covariances: Array
    training: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        for name, value in _validated(self).items():
            object.__setattr__(self, name, value)

    @property
    def n_frames(self) -> int:
        return len(self.frame_names)

    @property
    def n_components(self) -> int:
        return int(self.weights.shape[0])

    def predict(self, frame_poses: ArrayLike, x: ArrayLike) -> tuple[Array, Array]:
        """The model's Gaussian over the output parts at input ``x``, with the frames at ``frame_poses``.

        The frames' product (:func:`teleassist.gmr.global_mixture`) then GMR, eqs. (2)-(7); for a virtual fixture
        (overlapping parts) the components are weighed at ``x`` and keep their output marginals.

        Parameters
        ----------
        frame_poses : array-like of shape (n_frames, n_ambient)
            World poses of the frames, in the order of ``frame_names``.
        x : array-like of shape (n_ambient_in,) or (n_queries, n_ambient_in)
            Input parts, in the world frame.

        Returns
        -------
        mean : ndarray of shape (n_queries, n_ambient_out)
        covariance : ndarray of shape (n_queries, n_tangent_out, n_tangent_out)
            In the tangent space at ``mean``.
        """
        from teleassist.gmr import predict_world

        return predict_world(self, frame_poses, x)


# ---- validation ---------------------------------------------------------------------------------------------------
def _validated(m: TaskModel) -> dict:
    if not isinstance(m.model_id, str) or not MODEL_ID_PATTERN.fullmatch(m.model_id) or m.model_id[0] == ".":
        raise ModelFormatError(
            f"model_id: {m.model_id!r} is not valid; use 1 to 64 letters, digits, '_', '.' or '-', "
            "not starting with '.'"
        )
    if isinstance(m.version, bool) or not isinstance(m.version, int | np.integer) \
            or not 1 <= m.version <= MAX_VERSION:
        raise ModelFormatError(f"version: expected an int in [1, {MAX_VERSION}], got {m.version!r}")
    space = m.space
    if not isinstance(space, StateSpace):
        raise ModelFormatError(f"space: expected a StateSpace, got {type(space).__name__}")
    try:
        known = space_from_name(space.name) == space
    except ValueError:
        known = False
    if not known:
        raise ModelFormatError(f"space: {space.name!r} is not 'planar', 'pose' or 'euclidean-<n>'")
    if space.n_ambient > MAX_DIMENSION:
        raise ModelFormatError(f"space: {space.name!r} has more than {MAX_DIMENSION} dimensions (the limit)")
    frame_names = _names(m.frame_names, "frame_names")
    if not 1 <= len(frame_names) <= MAX_FRAMES:
        raise ModelFormatError(f"frame_names: expected 1 to {MAX_FRAMES} frames, got {len(frame_names)}")
    for f in frame_names:
        try:
            check_frame_name(f, "frame_names")
        except ValueError as exc:
            raise ModelFormatError(str(exc)) from None
    input_parts = _parts(m.input_parts, "input_parts", space)
    output_parts = _parts(m.output_parts, "output_parts", space)

    n_frames, n_a, n_t = len(frame_names), space.n_ambient, space.n_tangent
    weights = _array(m.weights, "weights")
    if weights.ndim != 1 or not 1 <= weights.shape[0] <= MAX_COMPONENTS:
        raise ModelFormatError(f"weights: expected shape (n_components,) with 1 <= n_components <= "
                               f"{MAX_COMPONENTS}, got {weights.shape}")
    n_comp = weights.shape[0]
    if np.any(weights < 0.0):
        raise ModelFormatError(f"weights: must be >= 0, got min {weights.min()!r}")
    if abs(math.fsum(weights) - 1.0) > WEIGHT_SUM_TOLERANCE:
        raise ModelFormatError(f"weights: must sum to 1 (within {WEIGHT_SUM_TOLERANCE}), sum is {math.fsum(weights)!r}")

    means = _array(m.means, "means")
    if means.shape != (n_frames, n_comp, n_a):
        raise ModelFormatError(f"means: expected shape (n_frames, n_components, n_ambient) = "
                               f"{(n_frames, n_comp, n_a)}, got {means.shape}")
    flat = means.reshape(-1, n_a)
    for part in space.parts:
        if part.kind == "S3":
            err = np.abs(np.linalg.norm(flat[:, space.ambient_slice(part.name)], axis=1) - 1.0)
            if np.any(err > UNIT_TOLERANCE):
                j, i = divmod(int(np.argmax(err)), n_comp)
                raise ModelFormatError(
                    f"means: part {part.name!r} of means[{j}][{i}] is not a unit quaternion: | |q| - 1 | = "
                    f"{err.max():.3g} > {UNIT_TOLERANCE}"
                )
    means = canonical_states(space, flat, "means").reshape(means.shape)

    cov = _array(m.covariances, "covariances")
    if cov.shape != (n_frames, n_comp, n_t, n_t):
        raise ModelFormatError(f"covariances: expected shape (n_frames, n_components, n_tangent, n_tangent) = "
                               f"{(n_frames, n_comp, n_t, n_t)}, got {cov.shape}")
    asym = np.max(np.abs(cov - np.swapaxes(cov, -1, -2)), axis=(-2, -1))
    scale = np.max(np.abs(cov), axis=(-2, -1))
    bad = asym > SYMMETRY_RTOL * scale
    if np.any(bad):
        j, i = (int(v) for v in np.argwhere(bad)[0])
        raise ModelFormatError(
            f"covariances[{j}][{i}] (frame {frame_names[j]!r}, component {i}): not symmetric, max|S - S^T| = "
            f"{asym[j, i]:.3g} with max|S| = {scale[j, i]:.3g} (relative tolerance {SYMMETRY_RTOL})"
        )
    cov = 0.5 * (cov + np.swapaxes(cov, -1, -2))
    for j in range(n_frames):
        for i in range(n_comp):
            try:
                np.linalg.cholesky(cov[j, i])
            except np.linalg.LinAlgError:
                lam = np.linalg.eigvalsh(cov[j, i])[0]
                raise ModelFormatError(
                    f"covariances[{j}][{i}] (frame {frame_names[j]!r}, component {i}): not positive definite "
                    f"(smallest eigenvalue {lam:.3g}); fit with a larger reg_covar"
                ) from None
    try:
        training = check_json_object(m.training, "training", MAX_TRAINING_BYTES)
    except ValueError as exc:
        raise ModelFormatError(str(exc)) from None
    for a in (weights, means, cov):
        a.setflags(write=False)
    return {
        "version": int(m.version), "frame_names": frame_names, "input_parts": input_parts, "output_parts": output_parts,
        "weights": weights, "means": means, "covariances": cov, "training": training,
    }


def _names(value: object, what: str) -> tuple[str, ...]:
    if isinstance(value, str) or not isinstance(value, Sequence):
        raise ModelFormatError(f"{what}: expected a list of str, got {type(value).__name__}")
    names = tuple(value)
    for v in names:
        if not isinstance(v, str):
            raise ModelFormatError(f"{what}: expected a list of str, found {v!r}")
    dup = sorted({v for v in names if names.count(v) > 1})
    if dup:
        raise ModelFormatError(f"{what}: {dup[0]!r} appears more than once")
    return names


def _parts(value: object, what: str, space: StateSpace) -> tuple[str, ...]:
    parts = _names(value, what)
    if not parts:
        raise ModelFormatError(f"{what}: at least one part is required")
    for p in parts:
        if p not in space.part_names:
            raise ModelFormatError(
                f"{what}: {p!r} is not a part of state space {space.name!r}; its parts are {list(space.part_names)}"
            )
    return parts


def _array(value: object, what: str) -> Array:
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ModelFormatError(f"{what}: not an array of numbers ({exc})") from None
    if not np.all(np.isfinite(arr)):
        raise ModelFormatError(f"{what}: contains NaN or infinite values")
    return arr


# ---- encoding -----------------------------------------------------------------------------------------------------
def _document(model: TaskModel, digest: str) -> dict:
    return {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "model_id": model.model_id,
        "version": model.version,
        "space": model.space.to_dict(),
        "n_frames": model.n_frames,
        "n_components": model.n_components,
        "n_ambient": model.space.n_ambient,
        "n_tangent": model.space.n_tangent,
        "frame_names": list(model.frame_names),
        "input_parts": list(model.input_parts),
        "output_parts": list(model.output_parts),
        "weights": model.weights.tolist(),
        "means": model.means.tolist(),
        "covariances": model.covariances.tolist(),
        "training": model.training,
        "sha256": digest,
    }


def _encode(model: TaskModel) -> tuple[bytes, str]:
    try:
        text = json.dumps(_document(model, _ZERO_DIGEST), sort_keys=True, separators=(",", ":"),
                          ensure_ascii=True, allow_nan=False)
    except (TypeError, ValueError) as exc:
        raise ModelFormatError(f"training: cannot be encoded as JSON ({exc})") from exc
    blank = (text + "\n").encode("ascii")
    placeholder = f'"{_ZERO_DIGEST}"'.encode("ascii")
    if blank.count(placeholder) != 1:
        raise ModelFormatError(f"training: must not contain the string {_ZERO_DIGEST!r} (the sha256 placeholder)")
    digest = hashlib.sha256(blank).hexdigest()
    return blank.replace(placeholder, f'"{digest}"'.encode("ascii")), digest


def task_model_to_json(model: TaskModel) -> bytes:
    """The canonical file content: compact JSON, sorted keys, ASCII, one line ending in ``\\n``.

    Floats are written in their shortest round-trip form, so :func:`task_model_from_json` returns the same
    arrays bit for bit. ``sha256`` follows the byte-level rule of docs/model-format.md.
    """
    return _encode(model)[0]


def model_sha256(model: TaskModel) -> str:
    """The ``sha256`` (64 hex characters) that :func:`task_model_to_json` writes for ``model``.

    Two models with equal content have the same digest; it identifies a model's content across services.
    """
    return _encode(model)[1]


def task_model_from_json(data: bytes | str, *, max_bytes: int = MAX_FILE_BYTES) -> TaskModel:
    """Read and validate a model file's content.

    Checks, in order: size, UTF-8 and JSON (no NaN, no duplicate keys), ``format``, ``format_version`` (newer
    versions are refused), the set of fields, ``sha256`` against the bytes, then every field (see
    :class:`TaskModel` and ``docs/model-format.md``).

    Parameters
    ----------
    data : bytes or str
    max_bytes : int

    Returns
    -------
    TaskModel

    Raises
    ------
    ModelFormatError
        Naming what is wrong.
    """
    if isinstance(data, str):
        data = data.encode("utf-8")
    if not isinstance(data, bytes | bytearray | memoryview):
        raise ModelFormatError(f"model file: expected bytes or str, got {type(data).__name__}")
    raw = bytes(data)
    doc = strict_json_loads(raw, "model file", max_bytes, error=ModelFormatError)
    if not isinstance(doc, dict):
        raise ModelFormatError(f"model file: expected a JSON object, got {type(doc).__name__}")
    if doc.get("format") != FORMAT:
        raise ModelFormatError(f"format: expected {FORMAT!r}, got {doc.get('format')!r}")
    version = doc.get("format_version")
    if type(version) is not int or version < 1:
        raise ModelFormatError(f"format_version: expected a positive int, got {version!r}")
    if version > FORMAT_VERSION:
        raise ModelFormatError(
            f"format_version: {version} is newer than this reader supports ({FORMAT_VERSION}); upgrade teleassist"
        )
    missing = [k for k in _FIELDS if k not in doc]
    if missing:
        raise ModelFormatError(f"{missing[0]}: missing")
    unknown = sorted(k for k in doc if k not in _FIELDS)
    if unknown:
        raise ModelFormatError(f"{unknown[0]}: unknown field in format_version {FORMAT_VERSION}")
    _check_digest(raw, doc["sha256"])

    space_doc = doc["space"]
    if not isinstance(space_doc, dict) or set(space_doc) != {"name", "parts"}:
        raise ModelFormatError("space: expected an object with 'name' and 'parts'")
    space = parse_space_name(space_doc["name"], "space.name", Limits(max_dimension=MAX_DIMENSION),
                             error=ModelFormatError)
    if space_doc != space.to_dict():
        raise ModelFormatError(f"space.parts: do not match the layout of {space.name!r}: expected "
                               f"{space.to_dict()['parts']}")
    for key in ("n_frames", "n_components", "n_ambient", "n_tangent"):
        if type(doc[key]) is not int:
            raise ModelFormatError(f"{key}: expected an int, got {doc[key]!r}")
    for key, listed in (("n_frames", "frame_names"), ("n_components", "weights")):
        if not isinstance(doc[listed], list):
            raise ModelFormatError(f"{listed}: expected a list, got {type(doc[listed]).__name__}")
        if doc[key] != len(doc[listed]):
            raise ModelFormatError(f"{key}: {doc[key]} does not match the {len(doc[listed])} entries of {listed}")
    if (doc["n_ambient"], doc["n_tangent"]) != (space.n_ambient, space.n_tangent):
        raise ModelFormatError(f"n_ambient, n_tangent: expected {space.n_ambient}, {space.n_tangent} for "
                               f"{space.name!r}, got {doc['n_ambient']}, {doc['n_tangent']}")
    n_f, n_c = min(doc["n_frames"], MAX_FRAMES), min(doc["n_components"], MAX_COMPONENTS)
    weights = float_array(doc["weights"], "weights", 1, MAX_COMPONENTS, ModelFormatError, allow_binary=False)
    means = float_array(doc["means"], "means", 3, n_f * n_c * space.n_ambient, ModelFormatError, allow_binary=False)
    cov = float_array(doc["covariances"], "covariances", 4, n_f * n_c * space.n_tangent**2, ModelFormatError,
                      allow_binary=False)
    for key in ("frame_names", "input_parts", "output_parts"):
        if not isinstance(doc[key], list):
            raise ModelFormatError(f"{key}: expected a list of str, got {type(doc[key]).__name__}")
    if not isinstance(doc["training"], dict):
        raise ModelFormatError(f"training: expected an object, got {type(doc['training']).__name__}")
    return TaskModel(
        model_id=doc["model_id"], version=doc["version"], space=space, frame_names=tuple(doc["frame_names"]),
        input_parts=tuple(doc["input_parts"]), output_parts=tuple(doc["output_parts"]), weights=weights,
        means=means, covariances=cov, training=doc["training"],
    )


def _check_digest(raw: bytes, digest: object) -> None:
    if not isinstance(digest, str) or not _HEX_DIGEST.fullmatch(digest):
        raise ModelFormatError(f"sha256: expected 64 lowercase hex characters, got {digest!r}")
    quoted = f'"{digest}"'.encode("ascii")
    if raw.count(quoted) != 1:
        raise ModelFormatError("sha256: the digest must appear exactly once in the file")
    computed = hashlib.sha256(raw.replace(quoted, f'"{_ZERO_DIGEST}"'.encode("ascii"))).hexdigest()
    if not hmac.compare_digest(computed, digest):
        raise ModelFormatError(
            f"sha256: mismatch, the file says {digest[:12]}... but its content hashes to {computed[:12]}...; "
            "the file is damaged or was edited by hand"
        )


# ---- files --------------------------------------------------------------------------------------------------------
def save_task_model(model: TaskModel, path: str | os.PathLike) -> Path:
    """Write ``model`` to ``path`` atomically and return the path.

    The content is encoded first (an encoding error touches no file), written to a temporary file in the same
    directory (``.<name>.<random>.tmp``), flushed and ``fsync`` ed, then moved over ``path`` with ``os.replace``
    and the directory is ``fsync`` ed. A reader sees the old file or the new one, never a part; on any error the
    temporary file is removed and the old file is left as it was.
    """
    path = Path(path)
    write_atomically(path, task_model_to_json(model))
    logger.info("saved task model %s v%d (%s) to %s", model.model_id, model.version, model_sha256(model)[:12], path)
    return path


#: Names of :func:`write_atomically`'s temporary files: ``.<target name>.<mkstemp's 8 characters>.tmp``.
_TEMPORARY_FILE = re.compile(r"\..+\.[A-Za-z0-9_]{8}\.tmp")


def write_atomically(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file in the same directory, ``fsync`` and ``os.replace``.

    A reader sees the old file or the new one, never a part; on any error the temporary file is removed (a
    process killed mid-write leaves it: :func:`remove_temporary_files`).
    """
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            os.fchmod(f.fileno(), 0o644)
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    fsync_directory(path.parent)


def remove_temporary_files(directory: Path) -> list[Path]:
    """Remove the temporary files :func:`write_atomically` left in ``directory`` when its process was killed.

    Only for start-up, by the directory's one writer: a write in progress elsewhere would lose its file.

    Returns
    -------
    removed : list of Path
        The files removed (those that vanished meanwhile or could not be removed are logged and left out).
    """
    removed = []
    for path in sorted(directory.iterdir()):
        if not _TEMPORARY_FILE.fullmatch(path.name) or path.is_symlink() or not path.is_file():
            continue
        try:
            path.unlink()
        except FileNotFoundError:
            continue
        except OSError as exc:
            logger.warning("could not remove the temporary file %s: %s", path, exc)
            continue
        removed.append(path)
    return removed


def fsync_directory(directory: Path) -> None:
    # Makes the rename durable on POSIX; not possible (nor needed) on every platform.
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def load_task_model(path: str | os.PathLike, *, max_bytes: int = MAX_FILE_BYTES) -> TaskModel:
    """Read and validate a model file (:func:`task_model_from_json`).

    Raises
    ------
    ModelFormatError
        With the path in the message, if the content is malformed or damaged.
    OSError
        If the file cannot be read.
    """
    path = Path(path)
    with open(path, "rb") as f:
        data = f.read(max_bytes + 1)
    if len(data) > max_bytes:
        raise ModelFormatError(f"{path}: larger than the limit of {max_bytes} bytes")
    try:
        return task_model_from_json(data, max_bytes=max_bytes)
    except ModelFormatError as exc:
        raise ModelFormatError(f"{path}: {exc}") from None
