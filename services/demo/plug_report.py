"""The plug demo's report: final errors at unseen sockets and the approach, from a ``teleassist demo --scenario plug``
output folder.

:func:`build_plug_report` reads what the demo writes (as :mod:`teleassist_services.demo.report` does for the NDT tasks):
``demonstrations/*.json`` (frames ``base`` and ``socket``), ``model.json`` (the virtual fixture, ``position ->
position, orientation``) and, per socket pose not seen in training, ``runs/unassisted-<i>.npz`` and
``runs/assisted-<i>.npz`` (the field ``surface`` holds the socket pose). It writes ``metrics.json`` and

- ``plug_model.png``: the demonstrations and the learned components (1-std position ellipsoids, mean orientation
  triads) in the socket frame;
- ``plug_runs.png``: per test socket, the plug's distance and angle to the goal over time, without and with
  assistance, with the operator's command and the model's position authority.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from teleassist import quaternion as quat
from teleassist.demonstration_io import demonstration_from_json
from teleassist.demonstrations import local_data
from teleassist.metrics import plug_comparison, plug_metrics, tracking_error
from teleassist.model_file import TaskModel, load_task_model, model_sha256
from teleassist.spaces import POSE
from teleassist.synthetic import plug_goal_pose
from teleassist_services.demo.report import (
    ASSISTED,
    OPERATOR,
    UNASSISTED,
    ReportInputError,
    _add_triads,
    _colours,
    _ellipsoid,
    _equal_3d,
    _every,
    _figure,
    _fmt,
    _legend_right,
    _save,
    _status_counts,
    _write_json,
    load_run,
)

__all__ = ["FIGURES", "build_plug_report"]

logger = logging.getLogger("teleassist.demo.report")

FIGURES = ("plug_model.png", "plug_runs.png")
FRAMES = ("base", "socket")


def build_plug_report(out_dir: Path) -> tuple[dict, str]:
    """Metrics, ``metrics.json``, the figures and a summary of a plug demo folder.

    Returns
    -------
    metrics : dict
        ``scenario``, ``space``, ``n_demonstrations``, ``model``, ``tests`` (per socket: ``socket``, the
        ``unassisted`` and ``assisted`` :func:`teleassist.metrics.plug_metrics` with ``tracking`` and
        ``reference_status``, and their :func:`~teleassist.metrics.plug_comparison`), ``comparison`` (the verdicts
        over every test socket: ``assistance_helps_final`` and ``approach_free`` hold for all, and the worst
        ratios) and ``figures``.
    summary : str

    Raises
    ------
    ReportInputError
        If a file is missing or malformed.
    """
    out_dir = Path(out_dir)
    demos = []
    for f in sorted((out_dir / "demonstrations").glob("*.json")):
        try:
            demos.append(demonstration_from_json(f.read_bytes()))
        except ValueError as exc:
            raise ReportInputError(f"{f}: {exc}") from None
    if not demos:
        raise ReportInputError(f"{out_dir / 'demonstrations'}: no demonstrations (*.json)")
    try:
        model = load_task_model(out_dir / "model.json")
    except (OSError, ValueError) as exc:
        raise ReportInputError(f"{out_dir / 'model.json'}: {exc}") from None
    if model.frame_names != FRAMES:
        raise ReportInputError(f"model.json: frames {list(model.frame_names)}, the plug task has {list(FRAMES)}")
    n_tests = len(sorted((out_dir / "runs").glob("assisted-*.npz")))
    if n_tests == 0:
        raise ReportInputError(f"{out_dir / 'runs'}: no assisted-<i>.npz runs")
    tests = []
    for i in range(n_tests):
        runs = {name: load_run(out_dir / "runs" / f"{name}-{i}.npz") for name in ("unassisted", "assisted")}
        docs = {}
        for name, run in runs.items():
            if run.space is not POSE:
                raise ReportInputError(f"runs/{name}-{i}.npz: state space {run.space.name!r}, expected 'pose'")
            docs[name] = {
                **plug_metrics(run.surface, run.t_state, run.state, run.t_command, run.command,
                               approach_after_s=run.transition_s),
                "tracking": (tracking_error(run.t_state, run.state, run.t_reference, run.reference, POSE)
                             if len(run.t_reference) else {"n_samples": 0}),
                "reference_status": _status_counts(run.reference_status),
            }
        tests.append({"socket": runs["assisted"].surface.tolist(), **docs,
                      "comparison": plug_comparison(docs["unassisted"], docs["assisted"]), "runs": runs})
    comparisons = [t["comparison"] for t in tests]

    def worst(key: str) -> float | None:
        values = [c[key] for c in comparisons if c[key] is not None]
        return max(values) if values else None

    overall = {
        "n_tests": n_tests,
        "assistance_helps_final": all(c["assistance_helps_final"] for c in comparisons),
        "approach_free": all(c["approach_free"] for c in comparisons),
        "worst_final_position_error_ratio": worst("final_position_error_ratio"),
        "worst_final_orientation_error_ratio": worst("final_orientation_error_ratio"),
        "worst_approach_deviation_ratio": worst("approach_deviation_ratio"),
    }
    _plug_model(model, demos, out_dir / FIGURES[0])
    _plug_runs(tests, model, out_dir / FIGURES[1])
    doc = {
        "scenario": "plug",
        "space": POSE.name,
        "n_demonstrations": len(demos),
        "n_demonstration_samples": int(sum(d.n_samples for d in demos)),
        "model": {
            "model_id": model.model_id, "version": model.version, "sha256": model_sha256(model),
            "n_components": model.n_components, "frame_names": list(model.frame_names),
            "input_parts": list(model.input_parts), "output_parts": list(model.output_parts),
            "weights": model.weights.tolist(), "training": model.training,
        },
        "tests": [{k: v for k, v in t.items() if k != "runs"} for t in tests],
        "comparison": overall,
        "figures": list(FIGURES),
    }
    _write_json(out_dir / "metrics.json", doc)
    return doc, _summary(doc, out_dir)


def _summary(doc: dict, out_dir: Path) -> str:
    m, c = doc["model"], doc["comparison"]
    lines = [
        f"teleassist demo report: plug (pose), {doc['n_demonstrations']} demonstrations "
        f"({doc['n_demonstration_samples']} samples)",
        f"model {m['model_id']} v{m['version']} ({m['sha256'][:12]}): K={m['n_components']}, frames "
        f"{', '.join(m['frame_names'])}, {'+'.join(m['input_parts'])} -> {'+'.join(m['output_parts'])} "
        "(virtual fixture)",
    ]
    for i, t in enumerate(doc["tests"]):
        u, a = t["unassisted"], t["assisted"]
        lines.append(
            f"socket {i} (not in training): final error to the goal, unassisted "
            f"{_fmt(u['final']['position_error_mean_m'], 1e3, 1, ' mm')} / "
            f"{_fmt(u['final']['orientation_error_mean_deg'], digits=1, unit=' deg')}, assisted "
            f"{_fmt(a['final']['position_error_mean_m'], 1e3, 1, ' mm')} / "
            f"{_fmt(a['final']['orientation_error_mean_deg'], digits=1, unit=' deg')} (the operator aimed "
            f"{_fmt(u['final']['operator_position_error_mean_m'], 1e3, 1, ' mm')} / "
            f"{_fmt(u['final']['operator_orientation_error_mean_deg'], digits=1, unit=' deg')} off); approach "
            f"deviation from the operator RMS {_fmt(u['approach']['deviation_from_operator_rms_m'], 1e3, 1, ' mm')}"
            f" -> {_fmt(a['approach']['deviation_from_operator_rms_m'], 1e3, 1, ' mm')}")
    lines += [
        f"assistance plugs in on every unseen socket: {'yes' if c['assistance_helps_final'] else 'NO'}; "
        f"the approach follows the operator: {'yes' if c['approach_free'] else 'NO'}",
        f"figures: {', '.join(doc['figures'])}", f"metrics: {out_dir / 'metrics.json'}",
    ]
    return "\n".join(lines)


def _plug_model(model: TaskModel, demos, path: Path) -> None:
    X, _, groups = local_data(demos, ["socket"])
    X = X[0]
    j = model.frame_names.index("socket")
    pos = POSE.tangent_indices(("position",))
    fig = _figure((9.0, 8.0))
    ax = fig.add_subplot(projection="3d")
    for k, colour in enumerate(_colours(len(demos))):
        Xk = X[groups == k]
        ax.plot(*Xk[:, :3].T, color=colour, lw=0.8, alpha=0.8)
        stride = _every(len(Xk), 6)
        _add_triads(ax, Xk[::stride, :3], Xk[::stride, 3:], 0.02, lw=0.7)
    for i, colour in enumerate(_colours(model.n_components)):
        mean, cov = model.means[j, i], model.covariances[j, i][np.ix_(pos, pos)]
        ax.plot_surface(*_ellipsoid(mean[:3], cov), color=colour, alpha=0.25, lw=0)
        ax.plot([], [], color=colour, lw=6, alpha=0.5, label=f"component {i} (pi={model.weights[i]:.2f})")
        _add_triads(ax, mean[None, :3], mean[None, 3:], 0.05, lw=2.5)
    ax.scatter([0.0], [0.0], [0.0], color="black", s=30, label="socket origin")
    _equal_3d(ax, np.vstack((X[:, :3], [[0.0, 0.0, 0.0]])))
    ax.set_xlabel("x, socket frame (m)")
    ax.set_ylabel("y, socket frame (m)")
    ax.set_zlabel("z, along the socket axis (m)")
    ax.legend(fontsize="x-small", loc="upper left")
    ax.set_title("Plug task: demonstrations and the TP-GMM in the socket frame\n(1-std position ellipsoids, mean "
                 "orientation triads; the approach component is wide, the insertion tight)")
    _save(fig, path)


def _plug_runs(tests: list[dict], model: TaskModel, path: Path) -> None:
    fig = _figure((12.0, 3.6 * len(tests) + 0.6))
    axes = fig.subplots(len(tests), 2, squeeze=False)
    pos = POSE.tangent_indices(("position",))
    for i, test in enumerate(tests):
        goal = plug_goal_pose(np.array(test["socket"]))
        ax_p, ax_o = axes[i]
        for name, colour in (("unassisted", UNASSISTED), ("assisted", ASSISTED)):
            run = test["runs"][name]
            t = run.t_state - run.t_command[0]  # each run from its operator's first command
            ax_p.plot(t, 1e3 * np.linalg.norm(run.state[:, :3] - goal[:3], axis=1), color=colour,
                      label=f"arm, {name}")
            ax_o.plot(t, np.degrees(quat.angle_between(run.state[:, 3:], goal[3:])), color=colour,
                      label=f"arm, {name}")
        run = test["runs"]["assisted"]
        t = run.t_command - run.t_command[0]
        ax_p.plot(t, 1e3 * np.linalg.norm(run.command[:, :3] - goal[:3], axis=1), color=OPERATOR,
                  ls="--", label="operator's command")
        ax_o.plot(t, np.degrees(quat.angle_between(run.command[:, 3:], goal[3:])), color=OPERATOR,
                  ls="--", label="operator's command")
        ax_p.set_yscale("log")
        ax_p.set_ylabel(f"socket {i}: distance to goal (mm)")
        ax_o.set_yscale("log")
        ax_o.set_ylabel("angle to goal (deg)")
        if len(run.t_reference):
            twin = ax_p.twinx()
            twin.plot(run.t_reference - run.t_command[0], run.authority[:, pos].mean(axis=1), color=ASSISTED,
                      alpha=0.35, lw=0.8)
            twin.set_ylim(0.0, 1.05)
            twin.set_ylabel("model authority, position", fontsize="small")
        for ax in (ax_p, ax_o):
            ax.set_xlabel("t from the operator's first command (s)")
            ax.grid(alpha=0.3)
        _legend_right(ax_o)
    fig.suptitle(f"Plug task on sockets not seen in training ({model.model_id}): the operator aims off the goal; "
                 "assisted, the fixture takes over at the socket (log scales)")
    _save(fig, path)


