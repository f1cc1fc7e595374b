"""Tests of teleassist.model_file: exact round trips, the byte-level sha256 rule, validation and atomic saving."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import re
from pathlib import Path

import numpy as np
import pytest

from teleassist import model_file
from teleassist.model_file import (
    ModelFormatError,
    TaskModel,
    load_task_model,
    model_sha256,
    save_task_model,
    task_model_from_json,
    task_model_to_json,
)
from teleassist.spaces import PLANAR, POSE, euclidean

DOCS = Path(__file__).resolve().parents[2] / "docs" / "model-format.md"
ZEROS = "0" * 64


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(42)


def make_model(rng: np.random.Generator, space=POSE, n_frames: int = 2, n_components: int = 3, **kw) -> TaskModel:
    """A hand-made model: random canonical means and SPD covariances ``B B^T + 0.1 I``."""
    means = rng.standard_normal((n_frames, n_components, space.n_ambient))
    for part in space.parts:
        sa = space.ambient_slice(part.name)
        if part.kind == "S3":
            q = means[..., sa]
            means[..., sa] = q / np.linalg.norm(q, axis=-1, keepdims=True)
        elif part.kind == "S1":
            means[..., sa] = rng.uniform(-np.pi, np.pi, means[..., sa].shape)
    B = rng.standard_normal((n_frames, n_components, space.n_tangent, space.n_tangent))
    cov = B @ np.swapaxes(B, -1, -2) + 0.1 * np.eye(space.n_tangent)
    w = rng.random(n_components)
    parts = {"planar": (("position",), ("angle",)), "pose": (("position",), ("orientation",))}
    inp, out = parts.get(space.name, (tuple(space.part_names[:-1]), (space.part_names[-1],)))
    args = dict(model_id="pose-ndt_v1.2", version=3, space=space,
                frame_names=tuple(f"frame{j}" for j in range(n_frames)), input_parts=inp, output_parts=out,
                weights=w / w.sum(), means=means, covariances=cov,
                training={"n_components": n_components, "bic": -1234.5, "converged": True, "reg_covar": 1e-6,
                          "demonstrations": ["a", "b"], "created_at": "2025-01-01T00:00:00Z", "note": "café"})
    return TaskModel(**(args | kw))


def assert_models_equal(a: TaskModel, b: TaskModel) -> None:
    for name in ("model_id", "version", "space", "frame_names", "input_parts", "output_parts", "training"):
        assert getattr(a, name) == getattr(b, name), name
    for name in ("weights", "means", "covariances"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))


def sign(doc: dict) -> bytes:
    """Serialise ``doc`` and set its sha256 by the documented rule (independent of the module's writer)."""
    blank = (json.dumps(dict(doc, sha256=ZEROS), sort_keys=True, separators=(",", ":")) + "\n").encode()
    digest = hashlib.sha256(blank).hexdigest()
    return blank.replace(f'"{ZEROS}"'.encode(), f'"{digest}"'.encode())


# ---- round trips ----------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("space", [PLANAR, POSE, euclidean(4)])
def test_round_trip_is_exact(rng, space, tmp_path):
    m = make_model(rng, space)
    data = task_model_to_json(m)
    back = task_model_from_json(data)
    assert_models_equal(m, back)
    assert task_model_to_json(back) == data  # deterministic, canonical
    assert model_sha256(back) == model_sha256(m) == json.loads(data)["sha256"]
    path = save_task_model(m, tmp_path / "m.json")
    assert path.read_bytes() == data
    assert_models_equal(load_task_model(path), m)
    assert_models_equal(task_model_from_json(data.decode()), m)


def test_file_layout_is_canonical_and_sha_follows_the_documented_rule(rng):
    m = make_model(rng, PLANAR, 1, 2)
    data = task_model_to_json(m)
    assert data.endswith(b"\n") and data.count(b"\n") == 1 and data.isascii()
    doc = json.loads(data)
    assert list(doc) == sorted(doc)
    assert doc["format"] == "teleassist-task-model" and doc["format_version"] == 1
    assert (doc["n_frames"], doc["n_components"], doc["n_ambient"], doc["n_tangent"]) == (1, 2, 3, 3)
    assert doc["space"] == {"name": "planar", "parts": [{"kind": "R", "name": "position", "size": 2},
                                                        {"kind": "S1", "name": "angle", "size": 1}]}
    # an independent writer following docs/model-format.md produces the same bytes
    assert sign({k: v for k, v in doc.items() if k != "sha256"}) == data
    # and the sed-style check of the docs: zero the digest, hash the bytes
    zeroed = re.sub(rb'"sha256":"[0-9a-f]{64}"', f'"sha256":"{ZEROS}"'.encode(), data)
    assert hashlib.sha256(zeroed).hexdigest() == doc["sha256"] == model_sha256(m)


def test_docs_example_is_a_valid_file():
    text = DOCS.read_text()
    example = re.search(r"```json\n(\{.*?\})\n```", text, re.S).group(1) + "\n"
    m = task_model_from_json(example)
    assert (m.model_id, m.space, m.frame_names, m.n_components) == ("planar-ndt", PLANAR, ("surface",), 2)
    assert task_model_to_json(m) == example.encode()
    np.testing.assert_allclose(np.sqrt(m.covariances[0, :, 2, 2]), [0.02, 0.5])


def test_equal_content_gives_equal_digests_and_changes_change_it(rng):
    m = make_model(rng)
    same = TaskModel(m.model_id, m.version, m.space, m.frame_names, m.input_parts, m.output_parts,
                     m.weights.copy(), m.means.copy(), m.covariances.copy(), dict(reversed(m.training.items())))
    assert model_sha256(same) == model_sha256(m)
    bumped = TaskModel(m.model_id, m.version + 1, m.space, m.frame_names, m.input_parts, m.output_parts,
                       m.weights, m.means, m.covariances, m.training)
    assert model_sha256(bumped) != model_sha256(m)


def test_construction_canonicalises_means_and_symmetrises(rng):
    m = make_model(rng, POSE, 1, 2)
    means = m.means.copy()
    means[0, 0, 3:] *= -1.0  # the other sign of the same rotation
    means[0, 1, 3:] *= 1.0 + 5e-7  # off-unit within the 1e-6 tolerance
    cov = m.covariances.copy()
    cov[0, 0, 0, 1] += 1e-12  # asymmetric within the tolerance
    m2 = TaskModel(m.model_id, 1, POSE, m.frame_names, ("position",), ("orientation",), m.weights, means, cov)
    assert np.all(m2.means[..., 3] >= 0.0)
    np.testing.assert_array_equal(m2.means[0, 0], m.means[0, 0])
    np.testing.assert_allclose(np.linalg.norm(m2.means[0, 1, 3:]), 1.0, atol=1e-15)
    np.testing.assert_array_equal(m2.covariances, np.swapaxes(m2.covariances, -1, -2))
    assert m2.training == {} and m2.n_frames == 1
    with pytest.raises(ValueError, match="read-only"):
        m2.weights[0] = 1.0


# ---- damaged and malformed files ------------------------------------------------------------------------------
def test_any_flipped_byte_is_rejected(rng):
    data = task_model_to_json(make_model(rng, PLANAR, 1, 2))
    positions = rng.choice(len(data), size=60, replace=False)
    for pos in positions:
        damaged = bytearray(data)
        damaged[pos] ^= 0x01
        with pytest.raises(ModelFormatError):
            task_model_from_json(bytes(damaged))


def test_flipped_digit_in_a_number_is_a_sha_mismatch(rng):
    data = task_model_to_json(make_model(rng, PLANAR, 1, 2))
    pos = data.index(b'"weights":[0.') + len(b'"weights":[0.')
    damaged = bytearray(data)
    damaged[pos] = ord("1") if damaged[pos] != ord("1") else ord("2")
    with pytest.raises(ModelFormatError, match=r"sha256: mismatch, the file says [0-9a-f]{12}\.\.\. but its content "
                                               r"hashes to [0-9a-f]{12}\.\.\.; the file is damaged"):
        task_model_from_json(bytes(damaged))


def test_reformatted_file_is_rejected(rng):
    data = task_model_to_json(make_model(rng, PLANAR, 1, 2))
    pretty = json.dumps(json.loads(data), indent=2)
    with pytest.raises(ModelFormatError, match=r"sha256: mismatch"):
        task_model_from_json(pretty)


def good_doc(rng) -> dict:
    doc = json.loads(task_model_to_json(make_model(rng, POSE, 1, 2)))
    del doc["sha256"]
    return doc


def _cov_not_pd(doc):
    doc["covariances"][0][1][2][2] = -1.0


def _cov_asymmetric(doc):
    doc["covariances"][0][0][0][1] += 0.5


def _quat_not_unit(doc):
    doc["means"][0][1][3] += 1e-4


def _weights_off(doc):
    doc["weights"][0] += 1e-3


@pytest.mark.parametrize(
    ("edit", "match"),
    [
        (_cov_not_pd, r"covariances\[0\]\[1\] \(frame 'frame0', component 1\): not positive definite \(smallest "
                      r"eigenvalue -?[0-9.e+-]+\); fit with a larger reg_covar"),
        (_cov_asymmetric, r"covariances\[0\]\[0\] \(frame 'frame0', component 0\): not symmetric"),
        (_quat_not_unit, r"means: part 'orientation' of means\[0\]\[1\] is not a unit quaternion"),
        (_weights_off, r"weights: must sum to 1 \(within 1e-06\)"),
        (lambda d: d.update(weights=[1.5, -0.5]), r"weights: must be >= 0"),  # negative weight
        (lambda d: d.update(weights=[0.5, True]), r"weights: expected numbers, found True \(bool\)"),  # bool
        (lambda d: d.update(weights=[0.5, "0.5"]), r"weights: expected numbers, found '0.5'"),  # string
        (lambda d: d.update(format_version=2), r"format_version: 2 is newer than this reader supports \(1\); "
                                               r"upgrade teleassist"),
        (lambda d: d.update(format_version="1"), r"format_version: expected a positive int, got '1'"),
        (lambda d: d.update(format="teleassist-demonstration"), r"format: expected 'teleassist-task-model'"),
        (lambda d: d.update(output_parts=["velocity"]), r"output_parts: 'velocity' is not a part of state space "
                                                        r"'pose'; its parts are \['position', 'orientation'\]"),
        (lambda d: d.update(output_parts=["position", "position"]), r"output_parts: 'position' appears more than"),
        (lambda d: d.update(input_parts=[]), r"input_parts: at least one part is required"),
        (lambda d: d.update(input_parts=["position", "position"]), r"input_parts: 'position' appears more than"),
        (lambda d: d.update(input_parts="position"), r"input_parts: expected a list of str, got str"),
        (lambda d: d.update(frame_names=["bad name"]), r"frame_names: 'bad name' is not a valid frame name"),
        (lambda d: d.update(model_id="../etc"), r"model_id: '\.\./etc' is not valid"),
        (lambda d: d.update(model_id=".hidden"), r"model_id: '\.hidden' is not valid"),
        (lambda d: d.update(model_id="x" * 65), r"model_id: 'x+' is not valid"),
        (lambda d: d.update(version=0), r"version: expected an int in \[1, 2147483647\], got 0"),
        (lambda d: d.update(version=1.0), r"version: expected an int in \[1, 2147483647\], got 1.0"),
        (lambda d: d.update(means=d["means"][0][:1]), r"means: expected a list at depth 3, got float"),
        (lambda d: d.update(means=[d["means"][0][:1]]), r"means: expected shape \(n_frames, n_components, "
                                                        r"n_ambient\) = \(1, 2, 7\), got \(1, 1, 7\)"),
        (lambda d: d.update(means=[[m[:6] for m in d["means"][0]]]), r"means: expected shape .* got \(1, 2, 6\)"),
        (lambda d: d["covariances"][0][0].pop(), r"covariances: ragged nesting at depth 3"),
        (lambda d: d.update(n_components=3), r"n_components: 3 does not match the 2 entries of weights"),
        (lambda d: d.update(n_frames=2), r"n_frames: 2 does not match the 1 entries of frame_names"),
        (lambda d: d.update(n_tangent=7), r"n_ambient, n_tangent: expected 7, 6 for 'pose', got 7, 7"),
        (lambda d: d.update(n_ambient=True), r"n_ambient: expected an int, got True"),
        (lambda d: d["space"].update(name="planar"), r"space.parts: do not match the layout of 'planar'"),
        (lambda d: d["space"].update(name="sphere"), r"space.name: unknown state space 'sphere'"),
        (lambda d: d["space"].update(name="euclidean-33"), r"space.name: 'euclidean-33' has more than 32"),
        (lambda d: d["space"]["parts"][1].update(kind="S1"), r"space.parts: do not match the layout of 'pose'"),
        (lambda d: d.update(space="pose"), r"space: expected an object with 'name' and 'parts'"),
        (lambda d: d.update(training=[]), r"training: expected an object, got list"),
        (lambda d: d.update(training={"blob": "x" * 2**20}), r"training: \d+ bytes once encoded, more than"),
        (lambda d: d.update(extra=1), r"extra: unknown field in format_version 1"),
        (lambda d: d.pop("weights"), r"weights: missing"),
    ],
)
def test_malformed_but_correctly_signed_files_are_rejected(rng, edit, match):
    doc = good_doc(rng)
    edit(doc)
    with pytest.raises(ModelFormatError, match=match):
        task_model_from_json(sign(doc))


def test_too_many_components_and_frames(rng):
    doc = json.loads(task_model_to_json(make_model(rng, PLANAR, 1, 64)))
    del doc["sha256"]
    doc["weights"] = [1.0 / 65] * 65
    doc["means"][0].append(doc["means"][0][0])
    doc["covariances"][0].append(doc["covariances"][0][0])
    doc["n_components"] = 65
    with pytest.raises(ModelFormatError, match=r"weights: more than 64 numbers \(the limit\)"):
        task_model_from_json(sign(doc))
    m = make_model(rng, PLANAR, 1, 64)
    with pytest.raises(ModelFormatError, match=r"weights: expected shape \(n_components,\) with 1 <= n_components "
                                               r"<= 64, got \(65,\)"):
        dataclasses.replace(m, weights=np.full(65, 1.0 / 65))
    with pytest.raises(ModelFormatError, match=r"frame_names: expected 1 to 8 frames, got 9"):
        make_model(rng, PLANAR, 9, 1)


@pytest.mark.parametrize(
    ("data", "match"),
    [
        (b'{"format": "teleassist-task-model", "format_version": 1, "weights": [0.5,',  # truncated
         r"model file: not valid JSON"),
        (b'{"weights": [NaN]}', r"model file: NaN is not allowed"),  # NaN literal
        (b'{"weights": [Infinity]}', r"model file: Infinity is not allowed"),  # infinity literal
        (b'{"a": 1, "a": 2}', r"model file: the key 'a' appears more than once"),  # duplicate key
        (b"[]", r"model file: expected a JSON object, got list"),  # not an object
        (b"\xff", r"model file: not valid UTF-8"),  # binary garbage
        (b"", r"model file: not valid JSON"),  # empty file
    ],
)
def test_unreadable_files_are_rejected(data, match):
    with pytest.raises(ModelFormatError, match=match):
        task_model_from_json(data)


def test_sha_field_rejections(rng):
    data = task_model_to_json(make_model(rng, PLANAR, 1, 2))
    digest = json.loads(data)["sha256"]
    with pytest.raises(ModelFormatError, match=r"sha256: expected 64 lowercase hex characters, got 'abc'"):
        task_model_from_json(data.replace(digest.encode(), b"abc"))
    with pytest.raises(ModelFormatError, match=r"sha256: expected 64 lowercase hex characters"):
        task_model_from_json(data.replace(digest.encode(), digest.upper().encode()))
    doc = json.loads(data)
    doc["training"]["copy"] = digest
    with pytest.raises(ModelFormatError, match=r"sha256: the digest must appear exactly once in the file"):
        task_model_from_json(json.dumps(doc, sort_keys=True, separators=(",", ":")))
    with pytest.raises(ModelFormatError, match=r"model file: \d+ bytes, more than the limit of 100"):
        task_model_from_json(data, max_bytes=100)


@pytest.mark.parametrize(
    ("change", "match"),
    [
        ({"weights": np.array([0.5, np.nan, 0.5])}, r"weights: contains NaN or infinite values"),  # NaN
        ({"means": np.full((2, 3, 7), np.inf)}, r"means: contains NaN or infinite values"),  # inf
        ({"covariances": np.zeros((2, 3, 6, 6))}, r"covariances\[0\]\[0\] .*: not positive definite"),  # zero
        ({"space": POSE.subspace(["position"])}, r"space: 'pose\[position\]' is not 'planar', 'pose'"),
        ({"space": "pose"}, r"space: expected a StateSpace, got str"),  # a name instead of a space
        ({"frame_names": ("a", "a")}, r"frame_names: 'a' appears more than once"),  # duplicate frames
        ({"frame_names": ("a", 1)}, r"frame_names: expected a list of str, found 1"),  # non-str frame
        ({"version": True}, r"version: expected an int"),  # bool is not a version
        ({"training": {"x": np.int64(1)}}, r"training: not JSON-serialisable"),  # numpy int
        ({"training": {"x": float("nan")}}, r"training: not JSON-serialisable"),  # NaN
        ({"training": {"x": ZEROS}}, None),  # accepted here, refused when written (below)
    ],
)
def test_constructor_rejections(rng, change, match):
    m = make_model(rng)
    if match is None:
        with pytest.raises(ModelFormatError, match=r"training: must not contain the string '0{64}'"):
            task_model_to_json(dataclasses.replace(m, **change))
        return
    with pytest.raises(ModelFormatError, match=match):
        dataclasses.replace(m, **change)


def test_numpy_version_is_accepted(rng):
    assert make_model(rng, version=np.int64(4)).version == 4


# ---- atomic save -----------------------------------------------------------------------------------------------
def test_save_leaves_no_temporary_file(rng, tmp_path):
    m = make_model(rng)
    target = tmp_path / "pose-ndt.json"
    save_task_model(m, target)
    save_task_model(make_model(rng, version=4), target)  # replaces
    assert [p.name for p in tmp_path.iterdir()] == ["pose-ndt.json"]
    assert load_task_model(target).version == 4
    assert target.stat().st_mode & 0o777 == 0o644


def test_encoding_failure_leaves_the_old_file_intact(rng, tmp_path):
    target = tmp_path / "m.json"
    old = make_model(rng)
    save_task_model(old, target)
    before = target.read_bytes()
    broken = make_model(rng)
    object.__setattr__(broken, "training", {"x": object()})  # bypasses validation, fails in json.dumps
    with pytest.raises(ModelFormatError, match=r"training: cannot be encoded as JSON"):
        save_task_model(broken, target)
    assert target.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["m.json"]


@pytest.mark.parametrize("failing", ["fsync", "replace"])
def test_failure_while_writing_leaves_the_old_file_intact(rng, tmp_path, monkeypatch, failing):
    target = tmp_path / "m.json"
    save_task_model(make_model(rng), target)
    before = target.read_bytes()
    seen = []
    real = getattr(os, failing)

    def fail(*args, **kwargs):
        seen.append([p.name for p in tmp_path.iterdir()])  # the temporary file exists at this point
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(model_file.os, failing, fail)
    with pytest.raises(OSError, match="No space left on device"):
        save_task_model(make_model(rng, version=9), target)
    monkeypatch.setattr(model_file.os, failing, real)
    assert target.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["m.json"]
    assert any(re.fullmatch(r"\.m\.json\..+\.tmp", n) for n in seen[0])


def test_load_errors_name_the_path(rng, tmp_path):
    path = tmp_path / "bad.json"
    path.write_bytes(b'{"format": "x"}')
    with pytest.raises(ModelFormatError, match=r"bad\.json: format: expected 'teleassist-task-model', got 'x'"):
        load_task_model(path)
    path.write_bytes(b" " * 200)
    with pytest.raises(ModelFormatError, match=r"bad\.json: larger than the limit of 100 bytes"):
        load_task_model(path, max_bytes=100)
    with pytest.raises(FileNotFoundError):
        load_task_model(tmp_path / "missing.json")
