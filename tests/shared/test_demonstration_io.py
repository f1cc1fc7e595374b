"""Tests of teleassist.demonstration_io: JSON, msgpack and CSV round trips and every rejection path."""

from __future__ import annotations

import json

import msgpack
import numpy as np
import pytest

from teleassist.demonstration_io import (
    DemonstrationFormatError,
    Limits,
    demonstration_from_csv,
    demonstration_from_dict,
    demonstration_from_json,
    demonstration_from_msgpack,
    demonstration_to_csv,
    demonstration_to_dict,
    demonstration_to_json,
    demonstration_to_msgpack,
    state_columns,
)
from teleassist.demonstrations import Demonstration, make_demonstration
from teleassist.spaces import PLANAR, POSE, euclidean


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(7)


def random_demo(rng: np.random.Generator, space=PLANAR, n: int = 25, frames=("surface",)) -> Demonstration:
    def states():
        if space is PLANAR:
            return np.column_stack((rng.standard_normal((n, 2)), rng.uniform(-4, 4, n)))
        if space is POSE:
            q = rng.standard_normal((n, 4))
            return np.column_stack((rng.standard_normal((n, 3)), q / np.linalg.norm(q, axis=1, keepdims=True)))
        return rng.standard_normal((n, space.n_ambient))

    t = np.cumsum(rng.uniform(0.001, 0.02, n))
    return make_demonstration(space, t, states(), {f: states() for f in frames}, "run 7 (é)",
                              {"operator": "ana", "rate_hz": 100, "tags": ["a", "b"], "nested": {"x": None}})


def assert_same(a: Demonstration, b: Demonstration) -> None:
    assert a.space == b.space and a.name == b.name and a.metadata == b.metadata
    np.testing.assert_array_equal(a.t, b.t)
    np.testing.assert_array_equal(a.X, b.X)
    assert list(a.frames) == list(b.frames)
    for k in a.frames:
        np.testing.assert_array_equal(a.frames[k], b.frames[k])


SPACES = [PLANAR, POSE, euclidean(2)]


# ---- round trips -----------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("space", SPACES)
def test_dict_json_msgpack_round_trips_are_exact(rng, space):
    d = random_demo(rng, space, frames=("surface", "base"))
    assert_same(demonstration_from_dict(demonstration_to_dict(d)), d)
    assert_same(demonstration_from_json(demonstration_to_json(d)), d)
    assert_same(demonstration_from_json(demonstration_to_json(d).decode()), d)
    assert_same(demonstration_from_msgpack(demonstration_to_msgpack(d)), d)


@pytest.mark.parametrize("space", SPACES)
def test_csv_round_trip_is_exact(rng, space):
    d = random_demo(rng, space, frames=("surface", "tool-rack"))
    back = demonstration_from_csv(demonstration_to_csv(d), space.name, d.name)
    np.testing.assert_array_equal(back.t, d.t)
    np.testing.assert_array_equal(back.X, d.X)
    assert list(back.frames) == ["surface", "tool-rack"]
    for k in d.frames:
        np.testing.assert_array_equal(back.frames[k], d.frames[k])
    assert back.metadata == {}


def test_input_forms_are_equivalent(rng):
    """Nested lists in JSON, nested lists in msgpack and the binary form give the same demonstration."""
    d = random_demo(rng, POSE)
    doc = demonstration_to_dict(d)
    from_lists = demonstration_from_msgpack(msgpack.packb(doc, use_bin_type=True))
    mixed = dict(doc, t={"shape": [d.n_samples], "dtype": "<f8", "data": d.t.astype("<f8").tobytes()})
    from_mixed = demonstration_from_msgpack(msgpack.packb(mixed, use_bin_type=True))
    for other in (from_lists, from_mixed, demonstration_from_json(json.dumps(doc))):
        assert_same(other, d)


def test_binary_form_is_little_endian_row_major(rng):
    d = random_demo(rng, PLANAR, n=4)
    doc = msgpack.unpackb(demonstration_to_msgpack(d), raw=False)
    assert doc["X"]["shape"] == [4, 3] and doc["X"]["dtype"] == "<f8"
    np.testing.assert_array_equal(np.frombuffer(doc["X"]["data"], "<f8"), d.X.ravel(order="C"))


def test_parsing_canonicalises_and_accepts_ints(rng):
    doc = {"format": "teleassist-demonstration", "format_version": 1, "space": "pose", "t": [0, 1],
           "X": [[0, 0, 0, -1, 0, 0, 0], [1, 2, 3, 0, 0, 0, -1]], "frames": {"f": [[0, 0, 0, 1, 0, 0, 0]] * 2}}
    d = demonstration_from_dict(doc)
    np.testing.assert_array_equal(d.X, [[0, 0, 0, 1, 0, 0, 0], [1, 2, 3, 0, 0, 0, -1]])  # w = 0 kept
    assert d.name == "" and d.metadata == {}


def test_csv_accepts_quotes_spaces_blank_lines_bom_and_any_column_order():
    text = ('\ufeff surface.angle , t,x1,"x2",angle,surface.x1,surface.x2\r\n'
            "0.5, 0.0 ,1,2,3.5,10,20\r\n"
            "\r\n"
            '0.25,1e-2,-1,"-2",-0.5,+1.5e1,.5\r\n')
    d = demonstration_from_csv(text.encode(), "planar", "sheet")
    np.testing.assert_array_equal(d.t, [0.0, 0.01])
    np.testing.assert_allclose(d.X, [[1, 2, 3.5 - 2 * np.pi], [-1, -2, -0.5]], rtol=0, atol=1e-15)
    np.testing.assert_array_equal(d.frames["surface"], [[10, 20, 0.5], [15, 0.5, 0.25]])
    assert d.name == "sheet"


def test_state_columns():
    assert state_columns(PLANAR) == ("x1", "x2", "angle")
    assert state_columns(POSE) == ("px", "py", "pz", "qw", "qx", "qy", "qz")
    assert state_columns(euclidean(3)) == ("x0", "x1", "x2")
    with pytest.raises(ValueError, match=r"no CSV columns are defined for state space 'pose\[position\]'"):
        state_columns(POSE.subspace(["position"]))


def test_writing_a_subspace_demonstration_is_refused(rng):
    sub = PLANAR.subspace(["position"])
    d = make_demonstration(sub, [0.0, 1.0], np.zeros((2, 2)), {"f": np.zeros(2)})
    with pytest.raises(DemonstrationFormatError, match=r"space: 'planar\[position\]' cannot be written"):
        demonstration_to_dict(d)


# ---- rejections: documents -------------------------------------------------------------------------------------
def good_doc() -> dict:
    return {"format": "teleassist-demonstration", "format_version": 1, "name": "a", "space": "planar",
            "t": [0.0, 0.01, 0.02], "X": [[0.0, 0.0, 0.0]] * 3, "frames": {"line": [[1.0, 2.0, 0.5]] * 3},
            "metadata": {"k": 1}}


BIN_OK = {"shape": [3], "dtype": "<f8", "data": np.array([0.0, 0.01, 0.02]).tobytes()}


@pytest.mark.parametrize(
    ("change", "match"),
    [
        ({"format": "teleassist-model"}, r"format: expected 'teleassist-demonstration', got 'teleassist-model'"),
        ({"format_version": 2}, r"format_version: 2 is newer than this reader supports \(1\)"),  # newer
        ({"format_version": True}, r"format_version: expected a positive int, got True"),  # bool, not int
        ({"format_version": 0}, r"format_version: expected a positive int, got 0"),  # zero
        ({"extra": 1}, r"extra: unknown field"),  # unknown field
        ({"space": "spherical"}, r"space: unknown state space 'spherical'"),  # unknown space
        ({"space": "euclidean-0"}, r"space: unknown state space 'euclidean-0'"),  # zero dimensions
        ({"space": "euclidean-33"}, r"space: 'euclidean-33' has more than 32 dimensions"),  # over the limit
        ({"space": 3}, r"space: expected a state-space name \(str\), got int"),  # not a name
        ({"name": 5}, r"name: expected a str, got int"),  # non-str name
        ({"name": "x" * 257}, r"name: 257 characters, more than the limit of 256"),  # long name
        ({"name": "a\nb"}, r"name: must not contain control characters"),  # newline in a name
        ({"t": [0.0, True, 0.02]}, r"t: expected numbers, found True \(bool\)"),  # bool among numbers
        ({"t": [0.0, "0.01", 0.02]}, r"t: expected numbers, found '0.01' \(str\)"),  # string number
        ({"t": [0.0, None, 0.02]}, r"t: expected numbers, found None"),  # null
        ({"t": 0.5}, r"t: expected nested lists of numbers \(depth 1\), got float"),  # scalar
        ({"t": [0.0, 0.02, 0.01]}, r"t: time stamps \(s\) must be strictly increasing"),  # decreasing
        ({"t": [0.0, 10**400, 1.0]}, r"t: an integer is too large for float64"),  # huge int
        ({"X": [[0.0, 0.0, 0.0], [0.0, 0.0], [0.0, 0.0, 0.0]]}, r"X: ragged nesting at depth 2"),  # ragged
        ({"X": [[0.0, 0.0, 0.0], 1.0, [0.0, 0.0, 0.0]]}, r"X: expected a list at depth 2, got float"),  # mixed
        ({"X": [[0.0, 0.0]] * 3}, r"X: expected shape \(n_samples, 3\) for state space 'planar', got \(3, 2\)"),
        ({"X": [[0.0, 0.0, 0.0]] * 2}, r"X: expected shape \(3, 3\) \(one state per time stamp\), got \(2, 3\)"),
        ({"frames": []}, r"frames: expected an object of frame name to poses, got list"),  # not an object
        ({"frames": {}}, r"frames: at least one task frame is required"),  # no frame
        ({"frames": {f"f{i}": [[0.0] * 3] * 3 for i in range(9)}}, r"frames: 9 frames, more than the limit of 8"),
        ({"frames": {"a b": [[0.0] * 3] * 3}}, r"frames: 'a b' is not a valid frame name"),  # space in a name
        ({"frames": {"line": [[0.0, 0.0, float("inf")]] * 3}}, r"frames\['line'\]: contains NaN or infinite"),
        ({"metadata": [1]}, r"metadata: expected an object, got list"),  # not an object
        ({"metadata": {"blob": "x" * 70_000}}, r"metadata: \d+ bytes once encoded, more than the limit of 65536"),
        ({"t": dict(BIN_OK, dtype=">f8")}, r"t: dtype must be '<f8' \(little-endian float64\), got '>f8'"),
        ({"t": dict(BIN_OK, data=b"\0" * 16)}, r"t: data holds 16 bytes, shape \[3\] needs 24"),  # short data
        ({"t": dict(BIN_OK, shape=[3, 1])}, r"t: shape must be a list of 1 non-negative ints, got \[3, 1\]"),
        ({"t": dict(BIN_OK, shape=[-3])}, r"t: shape must be a list of 1 non-negative ints"),  # negative size
        ({"t": dict(BIN_OK, data="AAAA")}, r"t: data must be bytes \(msgpack bin\), got str"),  # base64 text
        ({"t": {"shape": [3], "data": b""}}, r"t: a binary array has exactly the keys 'shape', 'dtype' and 'data'"),
    ],
)
def test_document_rejections(change, match):
    doc = good_doc() | change
    with pytest.raises(DemonstrationFormatError, match=match):
        demonstration_from_dict(doc)


@pytest.mark.parametrize("field", ["format", "format_version", "space", "t", "X", "frames"])
def test_missing_required_field(field):
    doc = good_doc()
    del doc[field]
    with pytest.raises(DemonstrationFormatError, match=rf"{field}: missing; a demonstration needs"):
        demonstration_from_dict(doc)


def test_sample_limit_is_checked_before_conversion():
    limits = Limits(max_samples=2)
    with pytest.raises(DemonstrationFormatError, match=r"t: more than 2 numbers \(the limit\)"):
        demonstration_from_dict(good_doc(), limits)
    big = dict(BIN_OK, shape=[10**12])
    with pytest.raises(DemonstrationFormatError, match=r"t: shape must be a list of 1 non-negative ints"):
        demonstration_from_dict(good_doc() | {"t": big}, limits)


@pytest.mark.parametrize(
    ("data", "match"),
    [
        (b'{"format": "teleassist-demonstration", "t": [0.0, 0.1', r"document: not valid JSON"),  # truncated
        (b"\xff\xfe{}", r"document: not valid UTF-8"),  # not UTF-8
        (b'{"t": NaN}', r"document: NaN is not allowed; every number must be finite"),  # NaN literal
        (b'{"t": -Infinity}', r"document: -Infinity is not allowed"),  # infinity literal
        (b'{"t": [0], "t": [1]}', r"document: the key 't' appears more than once"),  # duplicate key
        (b"[1, 2]", r"document: expected an object, got list"),  # not an object
        (b"[" * 100_000, r"document: nested too deeply"),  # deep nesting
    ],
)
def test_json_rejections(data, match):
    with pytest.raises(DemonstrationFormatError, match=match):
        demonstration_from_json(data)


def test_json_size_limit():
    with pytest.raises(DemonstrationFormatError, match=r"document: \d+ bytes, more than the limit of 10"):
        demonstration_from_json(json.dumps(good_doc()), Limits(max_bytes=10))


def test_msgpack_rejections(rng):
    packed = demonstration_to_msgpack(random_demo(rng))
    with pytest.raises(DemonstrationFormatError, match=r"document: not valid msgpack"):
        demonstration_from_msgpack(packed[: len(packed) // 2])  # truncated
    with pytest.raises(DemonstrationFormatError, match=r"document: extra bytes after the msgpack map"):
        demonstration_from_msgpack(packed + b"\x00")
    with pytest.raises(DemonstrationFormatError, match=r"document: expected an object, got int"):
        demonstration_from_msgpack(msgpack.packb(3))
    with pytest.raises(DemonstrationFormatError, match=r"document: not valid msgpack"):
        demonstration_from_msgpack(msgpack.packb({1: 2}))  # non-str key
    with pytest.raises(DemonstrationFormatError, match=r"document: expected bytes, got str"):
        demonstration_from_msgpack("text")
    with pytest.raises(DemonstrationFormatError, match=r"document: \d+ bytes, more than the limit of 100"):
        demonstration_from_msgpack(packed, Limits(max_bytes=100))
    bad = msgpack.unpackb(packed, raw=False)
    bad["metadata"] = {"when": b"\x00"}  # bytes are not JSON
    with pytest.raises(DemonstrationFormatError, match=r"metadata: not JSON-serialisable"):
        demonstration_from_msgpack(msgpack.packb(bad, use_bin_type=True))


# ---- rejections: CSV -------------------------------------------------------------------------------------------
CSV_HEADER = "t,x1,x2,angle,line.x1,line.x2,line.angle\n"


@pytest.mark.parametrize(
    ("text", "match"),
    [
        (CSV_HEADER + "0,1,2,3,4,5,6\n0.1,1,2,3,4,5\n", r"csv: line 3 has 6 cells, the header \(line 1\) has 7"),
        (CSV_HEADER + "0,1,2,3,4,5,6\n0.1,1,two,3,4,5,6\n", r"csv: line 3, column 'x2': 'two' is not a finite"),
        (CSV_HEADER + "0,1,2,3,4,5,6\n0.1,1,2,nan,4,5,6\n", r"csv: line 3, column 'angle': 'nan' is not a finite"),
        (CSV_HEADER + "0,1,2,3,4,5,6\n0.1,1,2,3,4,1_0,6\n", r"csv: line 3, column 'line.x2': '1_0' is not a finite"),
        (CSV_HEADER + "0,1,2,3,4,5,6\n0.1,1,2,,4,5,6\n", r"csv: line 3, column 'angle': '' is not a finite"),
        (CSV_HEADER + "0,1,2,3,4,5,6\n0.1,1,2,3,4,5,1e999\n", r"csv: line 3, column 'line.angle': '1e999' overflows"),
        (CSV_HEADER + "0,1,2,3,4,5,6\n0.1,1,2,3,4,5,1.2.3\n", r"csv: line 3, column 'line.angle': '1.2.3' is not"),
        ("t,x1,angle,line.x1,line.x2,line.angle\n0,1,2,3,4,5\n", r"csv: missing header column 'x2'"),
        ("t,x1,x2,angle,line.x1,line.angle\n0,1,2,3,4,5\n", r"csv: missing header column 'line.x2' of frame 'line'"),
        ("x1,x2,angle,line.x1,line.x2,line.angle\n1,2,3,4,5,6\n", r"csv: missing header column 't'"),
        ("t,x1,x2,angle\n0,1,2,3\n0.1,1,2,3\n", r"csv: no frame columns; add '<frame>.x1'"),
        ("t,x1,x2,angle,z,line.x1,line.x2,line.angle\n", r"csv: unknown header column 'z' \(column 5\)"),
        ("t,x1,x2,angle,line.qw,line.x1,line.x2,line.angle\n", r"csv: unknown header column 'line.qw'"),
        ("t,x1,x2,angle,.x1,line.x1,line.x2,line.angle\n", r"csv: unknown header column '.x1'"),
        ("t,x1,x2,x2,angle,line.x1,line.x2,line.angle\n", r"csv: header column 'x2' appears twice \(columns 3 and 4\)"),
        ("", r"csv: no header row"),  # empty
        ("\n\n", r"csv: no header row"),  # blank lines only
        (CSV_HEADER, r"csv: t: a demonstration needs at least 2 samples, got 0"),  # header only
        (CSV_HEADER + "0,1,2,3,4,5,6\n0,1,2,3,4,5,6\n", r"csv: t: time stamps \(s\) must be strictly increasing"),
        (CSV_HEADER + '0,1,2,3,4,5,"6\n', r"csv: line \d+: unexpected end of data"),  # open quote
        (CSV_HEADER.replace("line.", "a.b.") + "0,1,2,3,4,5,6\n", r"csv: unknown header column 'a.b.x1'"),
    ],
)
def test_csv_rejections(text, match):
    with pytest.raises(DemonstrationFormatError, match=match):
        demonstration_from_csv(text, "planar")


def test_csv_limits_and_arguments():
    rows = "".join(f"{i * 0.01},0,0,0,0,0,0\n" for i in range(5))
    with pytest.raises(DemonstrationFormatError, match=r"csv: more than 4 rows \(the limit\)"):
        demonstration_from_csv(CSV_HEADER + rows, "planar", limits=Limits(max_samples=4))
    frames9 = ",".join(f"f{i}.{c}" for i in range(9) for c in ("x1", "x2", "angle"))
    with pytest.raises(DemonstrationFormatError, match=r"csv: 9 frames, more than the limit of 8"):
        demonstration_from_csv(f"t,x1,x2,angle,{frames9}\n", "planar")
    with pytest.raises(DemonstrationFormatError, match=r"space_name: unknown state space 'plane'"):
        demonstration_from_csv(CSV_HEADER + rows, "plane")
    with pytest.raises(DemonstrationFormatError, match=r"csv: not valid UTF-8"):
        demonstration_from_csv(b"t,\xff\n", "planar")
    with pytest.raises(DemonstrationFormatError, match=r"name: 300 characters, more than the limit of 256"):
        demonstration_from_csv(CSV_HEADER + rows, "planar", "n" * 300)
    with pytest.raises(DemonstrationFormatError, match=r"csv: \d+ bytes, more than the limit of 50"):
        demonstration_from_csv((CSV_HEADER + rows).encode(), "planar", limits=Limits(max_bytes=50))


def test_csv_pose_rejects_non_unit_quaternion():
    text = "t,px,py,pz,qw,qx,qy,qz,s.px,s.py,s.pz,s.qw,s.qx,s.qy,s.qz\n" \
           "0,0,0,0,1,0,0,0,0,0,0,1,0,0,0\n0.1,0,0,0,2,0,0,0,0,0,0,1,0,0,0\n"
    with pytest.raises(DemonstrationFormatError, match=r"csv: X: part 'orientation' must hold unit quaternions"):
        demonstration_from_csv(text, "pose")


def test_every_error_is_a_value_error():
    assert issubclass(DemonstrationFormatError, ValueError)
