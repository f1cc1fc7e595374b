"""Tests of teleassist_services.demo.report: a demo output folder built from real parts, the figures and metrics.json.

The folder is what ``teleassist demo`` leaves behind, made here without the services: demonstrations from
``teleassist.synthetic`` (written as teleassist-demonstration JSON), a TP-GMM fitted on them (written with
``save_task_model``) and two runs of the ``paper`` operator script. In the unassisted run the probe does exactly
what the operator commands; in the assisted run the model takes over the orientation near the surface: the angle
(planar) or orientation (pose) is blended from the command to the task's by ``w = 1 - smoothstep(d, near, far)``
of the distance ``d`` to the surface, which is also recorded as the model's authority.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from matplotlib.image import imread

from teleassist import quaternion as quat
from teleassist.demonstration_io import demonstration_to_json
from teleassist.demonstrations import local_data
from teleassist.model_file import TaskModel, save_task_model
from teleassist.operator_scripts import PAPER_PLANAR_ANGLE_OFFSET, paper_script
from teleassist.spaces import PLANAR, POSE, wrap_angle
from teleassist.synthetic import ndt_probe_orientation, planar_ndt_demonstrations, pose_ndt_demonstrations
from teleassist.tpgmm import TPGMM
from teleassist_services.demo.report import DPI, FIGURES, ReportInputError, build_report, load_run

PLANAR_SURFACE = np.array([0.1, -0.2, 0.3])  # m, m, rad
POSE_SURFACE = np.concatenate(([0.75, -0.1, 0.15], quat.from_rotvec(np.array([0.25, 0.1, -0.3]))))
# (width, height) in pixels of each figure at DPI, from the figure sizes in report.py
FIGURE_SIZES = {
    "fig2_demonstrations.png": (8.0, 7.0), "fig2_model.png": (13.0, 5.8), "fig2_assisted_run.png": (8.0, 7.0),
    "fig3_state.png": (12.0, 10.0), "fig4_training_data.png": (9.0, 8.0), "fig4_model.png": (13.0, 6.5),
    "fig5_orientation.png": (12.5, 12.0), "fig5_position.png": (12.5, 9.0),
}


def smoothstep(x, lo, hi):
    u = np.clip((x - lo) / (hi - lo), 0.0, 1.0)
    return u * u * (3.0 - 2.0 * u)


def planar_run(assisted: bool) -> dict:
    t, U = paper_script(PLANAR, PLANAR_SURFACE)
    c, s = math.cos(PLANAR_SURFACE[2]), math.sin(PLANAR_SURFACE[2])
    distance = -s * (U[:, 0] - PLANAR_SURFACE[0]) + c * (U[:, 1] - PLANAR_SURFACE[1])  # local x2, by hand
    w = 1.0 - smoothstep(distance, 0.1, 0.4) if assisted else np.zeros(len(t))
    task = PLANAR_SURFACE[2] - math.pi / 2  # pointing at the line, world frame
    X = U.copy()
    X[:, 2] = wrap_angle(U[:, 2] + w * wrap_angle(task - U[:, 2]))
    authority = np.zeros((len(t), 3))
    authority[:, 2] = w
    return run_arrays("planar", PLANAR_SURFACE, t, X, U, authority)


def pose_run(assisted: bool) -> dict:
    t, U = paper_script(POSE, POSE_SURFACE)
    R_s = quat.matrix_from_quaternion(POSE_SURFACE[3:])
    height = (U[:, :3] - POSE_SURFACE[:3]) @ R_s[:, 2]  # local z, by hand
    w = 1.0 - smoothstep(height, 0.05, 0.25) if assisted else np.zeros(len(t))
    task = quat.multiply(POSE_SURFACE[3:], ndt_probe_orientation())  # 45 degrees to the surface, world frame
    X = U.copy()
    step = quat.to_rotvec(quat.multiply(quat.conjugate(U[:, 3:]), task))
    X[:, 3:] = quat.multiply(U[:, 3:], quat.from_rotvec(w[:, None] * step))
    authority = np.zeros((len(t), 6))
    authority[:, 3:] = w[:, None]
    return run_arrays("pose", POSE_SURFACE, t, X, U, authority)


def run_arrays(space: str, surface, t, X, U, authority) -> dict:
    return {"space": np.array(space), "surface": surface, "t_state": t, "state": X, "t_command": t, "command": U,
            "t_reference": t.copy(), "reference": X.copy(), "authority": authority,
            "reference_status": np.zeros(len(t), dtype=np.int64)}


def make_demo_dir(root: Path, scenario: str) -> Path:
    """A demo output folder for ``scenario`` (see the module docstring)."""
    rng = np.random.default_rng(3)
    if scenario == "planar-ndt":
        space, demos, output, make_run = PLANAR, planar_ndt_demonstrations(rng, 4), "angle", planar_run
    else:
        space, demos, output, make_run = POSE, pose_ndt_demonstrations(rng, 4), "orientation", pose_run
    out = root / scenario
    (out / "demonstrations").mkdir(parents=True)
    (out / "runs").mkdir()
    for demo in demos:
        (out / "demonstrations" / f"{demo.name}.json").write_bytes(demonstration_to_json(demo))
    X, phase, _ = local_data(demos, ["surface"])
    gmm = TPGMM(space, 2, init_params="time", random_state=0).fit(X, phase=phase)  # first half far, second near
    model = TaskModel(
        model_id=scenario, version=1, space=space, frame_names=("surface",), input_parts=("position",),
        output_parts=(output,), weights=gmm.weights_, means=gmm.means_, covariances=gmm.covariances_,
        training={"n_components": 2, "demonstrations": [d.name for d in demos], "n_iter": gmm.n_iter_,
                  "converged": bool(gmm.converged_)},
    )
    save_task_model(model, out / "model.json")
    for name, assisted in (("unassisted", False), ("assisted", True)):
        np.savez(out / "runs" / f"{name}.npz", **make_run(assisted))
    return out


@pytest.fixture(scope="module")
def reports(tmp_path_factory) -> dict[str, tuple[Path, dict, str]]:
    root = tmp_path_factory.mktemp("demo")
    out = {}
    for scenario in ("planar-ndt", "baxter-ndt"):
        folder = make_demo_dir(root, scenario)
        metrics, summary = build_report(folder, scenario)
        out[scenario] = (folder, metrics, summary)
    return out


@pytest.mark.parametrize(
    ("scenario", "space"),
    [
        ("planar-ndt", "planar"),  # Section IV: Figs. 2 and 3
        ("baxter-ndt", "pose"),  # Section V: Figs. 4 and 5
    ],
)
def test_every_figure_is_a_real_image_of_the_declared_size(reports, scenario, space):
    folder, metrics, _ = reports[scenario]
    assert metrics["figures"] == list(FIGURES[space])
    for name in FIGURES[space]:
        path = folder / name
        assert path.is_file(), f"{name} was not written"
        image = imread(path)
        width, height = FIGURE_SIZES[name]
        assert image.shape[:2] == (round(height * DPI), round(width * DPI)), name
        assert image.shape[2] in (3, 4)
        rgb = image[..., :3].reshape(-1, 3)
        assert np.ptp(rgb, axis=0).max() > 0.5, f"{name} is (nearly) a single colour"
        assert len(np.unique(rgb[:: max(1, len(rgb) // 20000)], axis=0)) > 30, f"{name} has too few colours"
        # not mostly blank: a plot covers a good share of the canvas with something other than white
        assert np.mean(np.any(rgb < 0.95, axis=1)) > 0.02, f"{name} is almost empty"


@pytest.mark.parametrize("scenario", ["planar-ndt", "baxter-ndt"])
def test_metrics_json_says_assistance_helps_and_operator_is_followed(reports, scenario):
    folder, metrics, _ = reports[scenario]
    on_disk = json.loads((folder / "metrics.json").read_text(),
                         parse_constant=lambda c: pytest.fail(f"non-standard JSON constant {c}"))
    assert on_disk == metrics
    comp = on_disk["comparison"]
    assert comp["assistance_helps_near"] is True
    assert comp["operator_followed_far"] is True
    assert comp["near_error_ratio"] < 1e-6  # the assisted probe takes the task orientation exactly near the surface
    assert on_disk["n_demonstrations"] == 4
    model = on_disk["model"]
    assert model["model_id"] == scenario and model["version"] == 1 and model["n_components"] == 2
    assert model["training"]["demonstrations"] == [f"{'planar' if scenario == 'planar-ndt' else 'pose'}-ndt-0{i}"
                                                   for i in range(4)]
    for name in ("unassisted", "assisted"):
        run = on_disk[name]
        assert run["n_states"] == run["n_commands"] == run["n_references"] == 801  # 8 s at 100 Hz, both ends
        assert run["reference_status"] == {"ok": 801}
        assert run["tracking"]["position_error_max_m"] == 0.0  # state == reference in this fake folder
        assert run["tracking"]["orientation_error_max_rad"] == pytest.approx(0.0, abs=1e-9)


def test_planar_numbers_match_the_script(reports):
    _, metrics, summary = reports["planar-ndt"]
    u, a = metrics["unassisted"], metrics["assisted"]
    # the paper script holds its angle PAPER_PLANAR_ANGLE_OFFSET away from pointing at the line
    assert u["near"]["angle_error_rms_rad"] == pytest.approx(PAPER_PLANAR_ANGLE_OFFSET, abs=1e-12)
    assert a["near"]["angle_error_rms_rad"] == pytest.approx(0.0, abs=1e-12)
    # w = 0 beyond the far threshold
    assert u["far"]["deviation_from_operator_rms_rad"] == a["far"]["deviation_from_operator_rms_rad"] == 0.0
    assert u["near"]["n_samples"] == a["near"]["n_samples"] > 0 and u["far"]["n_samples"] > 0
    lines = summary.splitlines()
    assert 8 <= len(lines) <= 14
    assert "assistance helps near the surface: yes" in summary
    assert "45.84 deg" in summary  # 0.8 rad unassisted near error


def test_pose_numbers_match_the_script(reports):
    _, metrics, summary = reports["baxter-ndt"]
    u, a = metrics["unassisted"], metrics["assisted"]
    assert a["near"]["angle_error_rms_rad"] == pytest.approx(0.0, abs=1e-9)
    assert a["near"]["probe_normal_angle_mean_deg"] == pytest.approx(45.0, abs=1e-6)
    assert u["near"]["angle_error_rms_deg"] > 10.0  # the operator's "downward" orientation is not the task's
    assert a["far"]["deviation_from_operator_rms_rad"] == pytest.approx(0.0, abs=1e-9)
    assert "probe axis to the surface normal" in summary and "(target 45 deg)" in summary


def test_the_ndt_report_names_the_robot_it_ran_on(reports, tmp_path):
    metrics, summary = build_report(make_demo_dir(tmp_path, "ndt"), "ndt", "panda")
    assert (metrics["scenario"], metrics["robot"], metrics["space"]) == ("ndt", "panda", "pose")
    assert summary.splitlines()[0].startswith("teleassist demo report: ndt (pose, panda), 4 demonstrations")
    baxter = reports["baxter-ndt"][1]  # the same task under its first name: the same numbers
    assert baxter["robot"] is None and metrics["comparison"] == baxter["comparison"]


def test_load_run_round_trip(tmp_path):
    arrays = planar_run(True)
    np.savez(tmp_path / "run.npz", **arrays)
    run = load_run(tmp_path / "run.npz")
    assert run.space == PLANAR
    np.testing.assert_array_equal(run.t_state, arrays["t_state"])
    np.testing.assert_allclose(run.state, arrays["state"], rtol=0, atol=1e-15)
    np.testing.assert_array_equal(run.authority, arrays["authority"])
    assert run.reference_status.dtype == np.int64


@pytest.mark.parametrize(
    ("change", "match"),
    [
        (lambda d: d.pop("authority"), r"field 'authority' missing"),  # a field left out
        (lambda d: d.update(space=np.array(["planar"])), r"field 'space' must be a 0-d str array"),  # 1-d space
        (lambda d: d.update(space=np.array("spherical")), r"field 'space': unknown state space 'spherical'"),
        (lambda d: d.update(state=d["state"][:, :2]), r"field 'state' must be a numeric array of shape \(n, 3\)"),
        (lambda d: d.update(t_state=d["t_state"][:-1]), r"800 times in 't_state' but 801 rows in 'state'"),
        (lambda d: d.update(t_command=d["t_command"][::-1].copy()), r"field 't_command' must not decrease"),
        (lambda d: d["reference"].__setitem__((3, 0), np.nan), r"field 'reference' contains NaN"),
        (lambda d: d.update(reference_status=np.zeros(801)), r"'reference_status' must hold integers"),
        (lambda d: d.update(authority=d["authority"][:, :2]), r"'authority' must be a numeric array of shape "
                                                               r"\(801, 3\)"),
        (lambda d: d.update(surface=np.zeros(7)), r"field 'surface' must be a numeric array of shape \(3\)"),
    ],
)
def test_load_run_refuses_malformed_files(tmp_path, change, match):
    arrays = planar_run(True)
    change(arrays)
    np.savez(tmp_path / "run.npz", **arrays)
    with pytest.raises(ReportInputError, match=match):
        load_run(tmp_path / "run.npz")


def test_load_run_refuses_a_missing_or_unreadable_file(tmp_path):
    with pytest.raises(ReportInputError, match=r"no such run file"):
        load_run(tmp_path / "absent.npz")
    (tmp_path / "bad.npz").write_bytes(b"not a zip file")
    with pytest.raises(ReportInputError, match=r"not a readable .npz file"):
        load_run(tmp_path / "bad.npz")


def test_build_report_refuses_bad_folders(tmp_path):
    with pytest.raises(ReportInputError,
                       match=r"scenario: 'mars-ndt' is not one of \['planar-ndt', 'ndt', 'baxter-ndt'\]"):
        build_report(tmp_path, "mars-ndt")
    with pytest.raises(ReportInputError, match=r"no demonstrations \(\*\.json\)"):
        build_report(tmp_path, "planar-ndt")
    folder = make_demo_dir(tmp_path, "planar-ndt")
    with pytest.raises(ReportInputError, match=r"model.json: state space 'planar', but scenario 'baxter-ndt' is in "
                                               r"'pose'"):
        build_report(folder, "baxter-ndt")
    (folder / "runs" / "assisted.npz").unlink()
    with pytest.raises(ReportInputError, match=r"assisted.npz: no such run file"):
        build_report(folder, "planar-ndt")
    (folder / "model.json").write_text("{}")
    with pytest.raises(ReportInputError, match=r"model.json: format: expected 'teleassist-task-model'"):
        build_report(folder, "planar-ndt")
    (folder / "model.json").unlink()
    with pytest.raises(ReportInputError, match=r"no such model file"):
        build_report(folder, "planar-ndt")


def test_a_run_without_references_is_reported_with_no_tracking(tmp_path):
    folder = make_demo_dir(tmp_path, "planar-ndt")
    arrays = planar_run(False)
    arrays.update(t_reference=np.zeros(0), reference=np.zeros((0, 3)), authority=np.zeros((0, 3)),
                  reference_status=np.zeros(0, dtype=np.int64))
    np.savez(folder / "runs" / "unassisted.npz", **arrays)
    metrics, summary = build_report(folder, "planar-ndt")
    run = metrics["unassisted"]
    assert run["tracking"] == {"n_samples": 0}
    assert run["n_references"] == 0 and run["reference_status"] == {}
    assert "reference tracking (unassisted, 0 states): position RMS n/a" in summary
    assert metrics["comparison"]["assistance_helps_near"] is True
    for name in FIGURES["planar"]:
        assert (folder / name).stat().st_size > 10_000
