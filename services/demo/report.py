"""The demo's report: metrics and the paper's figures from the files a demo run leaves in its output folder.

:func:`build_report` reads the folder written by ``teleassist demo --out DIR``:

- ``demonstrations/*.json``: the recorded demonstrations (teleassist-demonstration JSON) with the frame ``surface``;
- ``model.json``: the trained task model (one frame ``surface``, position -> angle or orientation);
- ``runs/unassisted.npz`` and ``runs/assisted.npz``: the scripted ``paper`` operator without and with assistance
  (``space``, ``surface``, ``t_state``, ``state``, ``t_command``, ``command``, ``t_reference``, ``reference``,
  ``authority``, ``reference_status``; times in s on one clock, quaternions ``(w, x, y, z)``).

It computes the metrics of :mod:`teleassist.metrics`, writes ``metrics.json`` and the figures into the folder, and
returns the metrics and a short summary. The figures follow the paper:

- planar (``planar-ndt``, Section IV): ``fig2_demonstrations.png``, ``fig2_model.png``, ``fig2_assisted_run.png``
  (Fig. 2 left, middle, right) and ``fig3_state.png`` (Fig. 3);
- pose (``ndt`` on any arm, ``baxter-ndt`` its first name on Baxter; Section V): ``fig4_training_data.png``
  (Fig. 4(b)), ``fig4_model.png`` (Fig. 4(c), (d)),
  ``fig5_orientation.png`` and ``fig5_position.png`` (Fig. 5).

Figures are drawn with matplotlib's Agg canvas on :class:`matplotlib.figure.Figure` objects (no pyplot, no global
state), so that a report can be built from any thread.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import os
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from matplotlib import colormaps
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import LineCollection
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Ellipse
from mpl_toolkits.mplot3d.art3d import Line3DCollection
from numpy.typing import NDArray

from teleassist import quaternion as quat
from teleassist.demonstration_io import demonstration_from_json
from teleassist.demonstrations import Demonstration, local_data
from teleassist.gmr import gmr
from teleassist.messages import status_text
from teleassist.metrics import (
    NDT_PROBE_TARGET,
    PLANAR_FAR_M,
    PLANAR_NEAR_M,
    PLANAR_TASK_ANGLE,
    POSE_FAR_M,
    POSE_NEAR_M,
    comparison,
    continuous_rotvecs,
    planar_ndt_metrics,
    pose_ndt_metrics,
    tracking_error,
)
from teleassist.model_file import TaskModel, load_task_model, model_sha256
from teleassist.spaces import PLANAR, POSE, StateSpace, space_from_name, wrap_angle

__all__ = ["FIGURES", "RUN_NAMES", "SCENARIOS", "ReportInputError", "Run", "build_report", "load_run"]

logger = logging.getLogger("teleassist.demo.report")

Array = NDArray[np.float64]

SCENARIOS: dict[str, StateSpace] = {"planar-ndt": PLANAR, "ndt": POSE, "baxter-ndt": POSE}
FIGURES: dict[str, tuple[str, ...]] = {
    "planar": ("fig2_demonstrations.png", "fig2_model.png", "fig2_assisted_run.png", "fig3_state.png"),
    "pose": ("fig4_training_data.png", "fig4_model.png", "fig5_orientation.png", "fig5_position.png"),
}
RUN_NAMES = ("unassisted", "assisted")
FRAME = "surface"
DPI = 120

_RUN_FIELDS = ("space", "surface", "t_state", "state", "t_command", "command", "t_reference", "reference",
               "authority", "reference_status")
# colours: the paper draws the assisted run in purple and the operator's command in grey
ASSISTED, UNASSISTED, OPERATOR, SURFACE, TASK = "tab:purple", "tab:orange", "0.55", "black", "tab:green"
AXIS_COLOURS = ("tab:red", "tab:green", "tab:blue")  # x, y, z of a triad and of a rotation vector


class ReportInputError(ValueError):
    """A file of the demo's output folder is missing or malformed; the message names the file and the field."""


# ---- inputs -------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Run:
    """One scripted run, as recorded in ``runs/<name>.npz`` (validated by :func:`load_run`).

    Attributes
    ----------
    space : StateSpace
    surface : array of shape (n_ambient,)
        The surface frame's pose during the run.
    t_state : array of shape (n_states,)
    state : array of shape (n_states, n_ambient)
        Measured tool poses, world frame.
    t_command : array of shape (n_commands,)
    command : array of shape (n_commands, n_ambient)
        The operator's commands, world frame.
    t_reference : array of shape (n_references,)
    reference : array of shape (n_references, n_ambient)
        The fused references sent to the arm, world frame.
    authority : array of shape (n_references, n_tangent)
        The learned model's share per tangent degree of freedom, in ``[0, 1]``.
    reference_status : int array of shape (n_references,)
        :class:`teleassist.messages.StatusCode` values.
    transition_s : float
        How long the console moved from the arm's pose to the script's start before playing it (0 if the file does
        not say).
    """

    space: StateSpace
    surface: Array
    t_state: Array
    state: Array
    t_command: Array
    command: Array
    t_reference: Array
    reference: Array
    authority: Array
    reference_status: NDArray[np.int64]
    transition_s: float = 0.0


def load_run(path: Path) -> Run:
    """Read and check a run file (``.npz`` without pickles); raises :class:`ReportInputError` naming the field."""
    path = Path(path)
    if not path.is_file():
        raise ReportInputError(f"{path}: no such run file; the demo writes runs/unassisted.npz and runs/assisted.npz")
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: np.array(data[k]) for k in data.files}
    except (OSError, ValueError) as exc:
        raise ReportInputError(f"{path}: not a readable .npz file ({exc})") from None
    missing = [k for k in _RUN_FIELDS if k not in arrays]
    if missing:
        raise ReportInputError(f"{path}: field {missing[0]!r} missing; a run file has {list(_RUN_FIELDS)}")
    if arrays["space"].shape != () or arrays["space"].dtype.kind != "U":
        raise ReportInputError(f"{path}: field 'space' must be a 0-d str array ('planar' or 'pose'), got dtype "
                               f"{arrays['space'].dtype} and shape {arrays['space'].shape}")
    try:
        space = space_from_name(str(arrays["space"]))
    except ValueError as exc:
        raise ReportInputError(f"{path}: field 'space': {exc}") from None
    n_a, n_t = space.n_ambient, space.n_tangent

    def numeric(name: str, shape: tuple[int | None, ...]) -> NDArray:
        a = arrays[name]
        if a.dtype.kind not in "fiu" or a.ndim != len(shape) or any(
                s is not None and s != d for s, d in zip(shape, a.shape, strict=True)):
            wanted = ", ".join("n" if s is None else str(s) for s in shape)
            raise ReportInputError(f"{path}: field {name!r} must be a numeric array of shape ({wanted}), got dtype "
                                   f"{a.dtype} and shape {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ReportInputError(f"{path}: field {name!r} contains NaN or infinite values")
        return a

    def states(name: str, X: Array) -> Array:
        try:
            return space.check_states(X, what=name) if len(X) else X
        except ValueError as exc:
            raise ReportInputError(f"{path}: field {exc}") from None

    fields: dict = {"space": space, "surface": states("surface", numeric("surface", (n_a,))[None].astype(float))[0]}
    for stream in ("state", "command", "reference"):
        t = numeric(f"t_{stream}", (None,)).astype(float)
        X = numeric(stream, (None, n_a)).astype(float)
        if len(t) != len(X):
            raise ReportInputError(f"{path}: {len(t)} times in 't_{stream}' but {len(X)} rows in {stream!r}")
        if np.any(np.diff(t) < 0.0):
            raise ReportInputError(f"{path}: field 't_{stream}' must not decrease")
        fields[f"t_{stream}"], fields[stream] = t, states(stream, X)
    if len(fields["t_state"]) < 2 or len(fields["t_command"]) < 1:
        raise ReportInputError(f"{path}: a run needs at least 2 states and 1 command, got "
                               f"{len(fields['t_state'])} and {len(fields['t_command'])}")
    n_ref = len(fields["t_reference"])
    fields["authority"] = numeric("authority", (n_ref, n_t)).astype(float)
    status = numeric("reference_status", (n_ref,))
    if status.dtype.kind not in "iu":
        raise ReportInputError(f"{path}: field 'reference_status' must hold integers, got dtype {status.dtype}")
    fields["reference_status"] = status.astype(np.int64)
    if "transition_s" in arrays:
        transition = numeric("transition_s", ())
        if float(transition) < 0.0:
            raise ReportInputError(f"{path}: field 'transition_s' must be >= 0, got {float(transition)}")
        fields["transition_s"] = float(transition)
    return Run(**fields)


def _load_demonstrations(folder: Path) -> list[Demonstration]:
    files = sorted(folder.glob("*.json")) if folder.is_dir() else []
    if not files:
        raise ReportInputError(f"{folder}: no demonstrations (*.json); the demo records them there")
    demos = []
    for f in files:
        try:
            demos.append(demonstration_from_json(f.read_bytes()))
        except ValueError as exc:
            raise ReportInputError(f"{f}: {exc}") from None
        if FRAME not in demos[-1].frames:
            raise ReportInputError(f"{f}: no frame {FRAME!r}; its frames are {list(demos[-1].frames)}")
    return demos


def _load_model(path: Path) -> TaskModel:
    if not path.is_file():
        raise ReportInputError(f"{path}: no such model file; the demo writes the trained model there")
    try:
        model = load_task_model(path)
    except ValueError as exc:
        raise ReportInputError(str(exc)) from None
    if FRAME not in model.frame_names:
        raise ReportInputError(f"{path}: the model has no frame {FRAME!r}; its frames are {list(model.frame_names)}")
    return model


# ---- the report ---------------------------------------------------------------------------------------------------
def build_report(out_dir: Path, scenario: str, robot: str | None = None) -> tuple[dict, str]:
    """Compute the metrics of a demo's output folder, write ``metrics.json`` and the figures into it.

    Parameters
    ----------
    out_dir : Path
        The folder written by ``teleassist demo --out``.
    scenario : {"planar-ndt", "ndt", "baxter-ndt"}
    robot : str, optional
        The robot the runs were made on (``metrics.json``'s ``robot``; None: not said).

    Returns
    -------
    metrics : dict
        What ``metrics.json`` holds: ``scenario``, ``robot``, ``space``, ``n_demonstrations``,
        ``n_demonstration_samples``,
        ``model`` (id, version, sha256, n_components, frames, parts, weights, training metadata), ``unassisted``
        and ``assisted`` (each: the NDT metrics of :mod:`teleassist.metrics` with their ``near`` and ``far``
        parts, ``tracking`` (the error to the fused reference), ``n_states``, ``n_commands``, ``n_references``,
        ``duration_s`` and ``reference_status`` counts), ``comparison`` (:func:`teleassist.metrics.comparison`)
        and ``figures`` (file names).
    summary : str
        About ten lines with the key numbers.

    Raises
    ------
    ReportInputError
        If the scenario is unknown or a file is missing or malformed.
    """
    out_dir = Path(out_dir)
    if scenario not in SCENARIOS:
        raise ReportInputError(f"scenario: {scenario!r} is not one of {list(SCENARIOS)}")
    space = SCENARIOS[scenario]
    demos = _load_demonstrations(out_dir / "demonstrations")
    model = _load_model(out_dir / "model.json")
    runs = {name: load_run(out_dir / "runs" / f"{name}.npz") for name in RUN_NAMES}
    for what, got in [("model.json", model.space), *((f"runs/{n}.npz", r.space) for n, r in runs.items()),
                      *((f"demonstration {d.name!r}", d.space) for d in demos)]:
        if got != space:
            raise ReportInputError(f"{what}: state space {got.name!r}, but scenario {scenario!r} is in "
                                   f"{space.name!r}")

    ndt_metrics = planar_ndt_metrics if space is PLANAR else pose_ndt_metrics
    run_docs = {}
    for name, run in runs.items():
        run_docs[name] = {
            **ndt_metrics(run.surface, run.t_state, run.state, run.t_command, run.command),
            "tracking": (tracking_error(run.t_state, run.state, run.t_reference, run.reference, space)
                         if len(run.t_reference) else {"n_samples": 0}),
            "n_states": len(run.t_state),
            "n_commands": len(run.t_command),
            "n_references": len(run.t_reference),
            "duration_s": float(run.t_state[-1] - run.t_state[0]),
            "reference_status": _status_counts(run.reference_status),
        }
    comp = comparison(run_docs["unassisted"], run_docs["assisted"])
    figures = FIGURES[space.name]
    if space is PLANAR:
        _fig2_demonstrations(demos, out_dir / figures[0])
        _fig2_model(model, demos, out_dir / figures[1])
        _fig2_assisted_run(runs["assisted"], out_dir / figures[2])
        _fig3_state(runs, model, out_dir / figures[3])
    else:
        _fig4_training_data(demos, out_dir / figures[0])
        _fig4_model(model, demos, out_dir / figures[1])
        _fig5_orientation(runs, model, out_dir / figures[2])
        _fig5_position(runs, out_dir / figures[3])
    doc = {
        "scenario": scenario,
        "robot": robot,
        "space": space.name,
        "n_demonstrations": len(demos),
        "n_demonstration_samples": int(sum(d.n_samples for d in demos)),
        "model": {
            "model_id": model.model_id,
            "version": model.version,
            "sha256": model_sha256(model),
            "n_components": model.n_components,
            "frame_names": list(model.frame_names),
            "input_parts": list(model.input_parts),
            "output_parts": list(model.output_parts),
            "weights": model.weights.tolist(),
            "training": model.training,
        },
        **run_docs,
        "comparison": comp,
        "figures": list(figures),
    }
    _write_json(out_dir / "metrics.json", doc)
    summary = _summary(doc, out_dir)
    logger.info("report of %s written to %s", scenario, out_dir)
    return doc, summary


def _status_counts(status: NDArray[np.int64]) -> dict[str, int]:
    values, counts = np.unique(status, return_counts=True)
    return {status_text(int(v)): int(c) for v, c in zip(values, counts, strict=True)}


def _write_json(path: Path, doc: dict) -> None:
    """Write ``doc`` as indented JSON, atomically (a temporary file in the folder, then ``os.replace``)."""
    data = (json.dumps(doc, indent=2, allow_nan=False) + "\n").encode("utf-8")
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def _fmt(value: float | None, scale: float = 1.0, digits: int = 2, unit: str = "") -> str:
    return "n/a" if value is None else f"{value * scale:.{digits}f}{unit}"


def _summary(doc: dict, out_dir: Path) -> str:
    u, a = doc["unassisted"], doc["assisted"]
    c, m = doc["comparison"], doc["model"]
    distance = "x2" if doc["space"] == "planar" else "height"
    what = "angle" if doc["space"] == "planar" else "orientation"
    target = "pointing at the line" if doc["space"] == "planar" else "45 deg to the surface"
    deg = 180.0 / math.pi
    lines = [
        f"teleassist demo report: {doc['scenario']} ({doc['space']}{', ' + doc['robot'] if doc['robot'] else ''}), "
        f"{doc['n_demonstrations']} demonstrations "
        f"({doc['n_demonstration_samples']} samples)",
        f"model {m['model_id']} v{m['version']} ({m['sha256'][:12]}): K={m['n_components']}, frame "
        f"{', '.join(m['frame_names'])}, {'+'.join(m['input_parts'])} -> {'+'.join(m['output_parts'])}",
        f"near the surface ({distance} < {u['near']['threshold_m']} m), {what} error to the task ({target}), RMS: "
        f"unassisted {_fmt(u['near']['angle_error_rms_deg'], unit=' deg')} (n={u['near']['n_samples']}), "
        f"assisted {_fmt(a['near']['angle_error_rms_deg'], unit=' deg')} (n={a['near']['n_samples']}), "
        f"ratio {_fmt(c['near_error_ratio'], digits=3)}",
        f"far from it ({distance} > {u['far']['threshold_m']} m), deviation from the operator's {what}, RMS: "
        f"unassisted {_fmt(u['far']['deviation_from_operator_rms_deg'], unit=' deg')} "
        f"(n={u['far']['n_samples']}), assisted {_fmt(a['far']['deviation_from_operator_rms_deg'], unit=' deg')} "
        f"(n={a['far']['n_samples']})",
    ]
    if doc["space"] == "pose":
        lines.append(f"probe axis to the surface normal near it (assisted): mean "
                     f"{_fmt(a['near']['probe_normal_angle_mean_deg'], digits=1, unit=' deg')}, range "
                     f"{_fmt(a['near']['probe_normal_angle_min_deg'], digits=1)} to "
                     f"{_fmt(a['near']['probe_normal_angle_max_deg'], digits=1, unit=' deg')} (target 45 deg)")
    lines += [
        f"assistance helps near the surface: {'yes' if c['assistance_helps_near'] else 'NO'}; "
        f"the operator is followed far from it: {'yes' if c['operator_followed_far'] else 'NO'}",
        f"position error to the operator's command, RMS: unassisted {_fmt(u['position_error_rms_m'], 1e3, 1, ' mm')}"
        f", assisted {_fmt(a['position_error_rms_m'], 1e3, 1, ' mm')}",
    ]
    for name in RUN_NAMES:
        tr = doc[name]["tracking"]
        lines.append(f"reference tracking ({name}, {tr['n_samples']} states): position RMS "
                     f"{_fmt(tr.get('position_error_rms_m'), 1e3, 1, ' mm')}, {what} RMS "
                     f"{_fmt(tr.get('orientation_error_rms_rad'), deg, 2, ' deg')}")
    lines += [f"figures: {', '.join(doc['figures'])}", f"metrics: {out_dir / 'metrics.json'}"]
    return "\n".join(lines)


# ---- drawing helpers ----------------------------------------------------------------------------------------------
def _figure(figsize: tuple[float, float]) -> Figure:
    fig = Figure(figsize=figsize, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _save(fig: Figure, path: Path) -> None:
    fig.savefig(path, dpi=DPI)
    logger.debug("wrote %s", path)


def _every(n: int, count: int) -> int:
    """A stride that picks about ``count`` of ``n`` samples."""
    return max(1, n // max(count, 1))


def _colours(n: int) -> list:
    cmap = colormaps["tab10" if n <= 10 else "tab20"]
    return [cmap(i % cmap.N) for i in range(n)]


def _direction_segments(xy: Array, angle: Array, length: float) -> Array:
    """Segments ``(n, 2, 2)`` from each position along its probe direction ``(cos a, sin a)``."""
    tip = xy + length * np.column_stack((np.cos(angle), np.sin(angle)))
    return np.stack((xy, tip), axis=1)


def _line_segment(pose: Array, half_length: float) -> Array:
    """End points ``(2, 2)`` of a line through the planar frame ``pose`` along its local ``x1`` axis."""
    d = np.array([math.cos(pose[2]), math.sin(pose[2])])
    return np.stack((pose[:2] - half_length * d, pose[:2] + half_length * d))


def _near_spans(t: Array, near: Array) -> list[tuple[float, float]]:
    """Time intervals where the boolean ``near`` holds."""
    spans, start = [], None
    for i, flag in enumerate(near):
        if flag and start is None:
            start = t[i]
        elif not flag and start is not None:
            spans.append((start, t[i]))
            start = None
    if start is not None:
        spans.append((start, t[-1]))
    return spans


def _legend_right(ax, handles: Sequence | None = None) -> None:
    """A legend outside the axes, on the right, so that it hides no curve."""
    kwargs = {} if handles is None else {"handles": handles}
    ax.legend(fontsize="x-small", loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0, **kwargs)


def _shade(ax, spans: Sequence[tuple[float, float]], label: str | None = None) -> None:
    for k, (t0, t1) in enumerate(spans):
        ax.axvspan(t0, t1, color=TASK, alpha=0.08, lw=0, label=label if k == 0 else None)


def _local(space: StateSpace, pose: Array, X: Array) -> Array:
    A, b = space.frame_from_pose(pose)
    return space.to_local(X, A, b)


def _local_demonstrations(demos: Sequence[Demonstration]) -> tuple[Array, Array]:
    X, _, groups = local_data(demos, [FRAME])
    return X[0], groups


def _frame_index(model: TaskModel) -> int:
    return model.frame_names.index(FRAME)


# ---- planar: Figs. 2 and 3 ----------------------------------------------------------------------------------------
def _fig2_demonstrations(demos: Sequence[Demonstration], path: Path) -> None:
    fig = _figure((8.0, 7.0))
    ax = fig.add_subplot()
    colours = _colours(len(demos))
    all_xy = np.concatenate([d.X[:, :2] for d in demos])
    half = 0.6 * float(np.ptp(all_xy, axis=0).max()) + 0.2
    for k, (demo, colour) in enumerate(zip(demos, colours, strict=True)):
        ax.plot(demo.X[:, 0], demo.X[:, 1], color=colour, lw=0.8, alpha=0.6, label=demo.name or f"demo {k}")
        step = _every(demo.n_samples, 40)
        ax.add_collection(LineCollection(_direction_segments(demo.X[::step, :2], demo.X[::step, 2], 0.05),
                                         colors=[colour], linewidths=1.2))
        ax.plot(*demo.X[::step, :2].T, "o", ms=2, color=colour)
    poses = np.unique(np.round(np.concatenate([d.frames[FRAME][[0, -1]] for d in demos]), 9), axis=0)
    for k, pose in enumerate(poses):
        ax.plot(*_line_segment(pose, half).T, color=SURFACE, lw=2.0, label="surface (line)" if k == 0 else None)
    ax.set_aspect("equal")
    ax.set_xlabel("x1, world (m)")
    ax.set_ylabel("x2, world (m)")
    ax.set_title("Fig. 2 (left): demonstrations in the world frame\n(segments: probe direction every "
                 f"{_every(demos[0].n_samples, 40)} samples)")
    ax.legend(fontsize="x-small", ncol=2, loc="best")
    ax.grid(alpha=0.3)
    _save(fig, path)


def _fig2_model(model: TaskModel, demos: Sequence[Demonstration], path: Path) -> None:
    j = _frame_index(model)
    X, _ = _local_demonstrations(demos)
    pos = PLANAR.ambient_indices(("position",))
    fig = _figure((13.0, 5.8))
    ax, ax_gmr = fig.subplots(1, 2, width_ratios=(1.2, 1.0))
    step = _every(len(X), 1500)
    ax.scatter(X[::step, 0], X[::step, 1], s=3, color="0.6", alpha=0.35, lw=0, label="demonstrations (local)")
    colours = _colours(model.n_components)
    for i in range(model.n_components):
        mean, cov = model.means[j, i], model.covariances[j, i][np.ix_(pos, pos)]
        vals, vecs = np.linalg.eigh(cov)
        ellipse = Ellipse(mean[pos], 2.0 * math.sqrt(vals[1]), 2.0 * math.sqrt(vals[0]),
                          angle=math.degrees(math.atan2(vecs[1, 1], vecs[0, 1])), fill=False,
                          edgecolor=colours[i], lw=2.0,
                          label=f"component {i}: pi={model.weights[i]:.2f}, angle {mean[2]:+.2f} rad")
        ax.add_patch(ellipse)
        length = 0.12
        ax.annotate("", xy=mean[pos] + length * np.array([math.cos(mean[2]), math.sin(mean[2])]), xytext=mean[pos],
                    arrowprops={"arrowstyle": "-|>", "color": colours[i], "lw": 2.0})
    ax.axhline(0.0, color=SURFACE, lw=2.0, label="surface (x2 = 0)")
    ax.set_aspect("equal")
    ax.set_xlabel("x1 along the line, surface frame (m)")
    ax.set_ylabel("x2 distance to the line, surface frame (m)")
    ax.set_title("Fig. 2 (middle): TP-GMM in the task frame\n(1-std position ellipses, arrows: mean angle)")
    ax.legend(fontsize="x-small", loc="upper right")
    ax.grid(alpha=0.3)
    # GMR (eqs. 3-7) along the normal of the line at x1 = 0
    d = np.linspace(min(0.0, float(X[:, 1].min())), float(X[:, 1].max()) * 1.1, 200)
    x_in = np.column_stack((np.zeros_like(d), d))
    res = gmr(PLANAR, model.weights, model.means[j], model.covariances[j], model.input_parts,
              model.output_parts, x_in)
    mean = PLANAR_TASK_ANGLE + wrap_angle(res.mean[:, 0] - PLANAR_TASK_ANGLE)
    std = np.sqrt(res.covariance[:, 0, 0])
    ax_gmr.scatter(X[::step, 1], PLANAR_TASK_ANGLE + wrap_angle(X[::step, 2] - PLANAR_TASK_ANGLE), s=3, color="0.6",
                   alpha=0.35, lw=0, label="demonstrations (local)")
    ax_gmr.fill_between(d, mean - std, mean + std, color="tab:blue", alpha=0.25, label="GMR mean +- 1 std")
    ax_gmr.plot(d, mean, color="tab:blue", lw=2.0)
    ax_gmr.axhline(PLANAR_TASK_ANGLE, color=TASK, ls="--", label="task angle (pointing at the line)")
    ax_gmr.set_xlabel("x2 distance to the line (m), at x1 = 0")
    ax_gmr.set_ylabel("probe angle, surface frame (rad)")
    ax_gmr.set_title("GMR (eqs. 3-7): angle given position")
    ax_gmr.legend(fontsize="x-small", loc="best")
    ax_gmr.grid(alpha=0.3)
    _save(fig, path)


def _fig2_assisted_run(run: Run, path: Path) -> None:
    fig = _figure((8.0, 7.0))
    ax = fig.add_subplot()
    X, U = run.state, run.command
    half = 0.6 * float(np.ptp(np.concatenate((X[:, :2], U[:, :2])), axis=0).max()) + 0.1
    step_u = _every(len(U), 35)
    ax.plot(U[:, 0], U[:, 1], color=OPERATOR, ls="--", lw=1.0, label="operator's command (position)")
    ax.add_collection(LineCollection(_direction_segments(U[::step_u, :2], U[::step_u, 2], 0.08), colors=[OPERATOR],
                                     linewidths=4.0, alpha=0.45, label="operator's command (direction)"))
    step = _every(len(X), 35)
    ax.plot(X[:, 0], X[:, 1], color=ASSISTED, lw=1.0, alpha=0.7, label="probe (assisted run)")
    ax.add_collection(LineCollection(_direction_segments(X[::step, :2], X[::step, 2], 0.08), colors=[ASSISTED],
                                     linewidths=1.5, label="probe direction"))
    ax.plot(X[::step, 0], X[::step, 1], "o", ms=3, color=ASSISTED)
    ax.plot(*X[0, :2], "s", ms=7, color=ASSISTED, label="start")
    ax.plot(*_line_segment(run.surface, half).T, color=SURFACE, lw=2.0, label="surface (line)")
    ax.set_aspect("equal")
    ax.set_xlabel("x1, world (m)")
    ax.set_ylabel("x2, world (m)")
    ax.set_title("Fig. 2 (right): assisted run; near the line the probe\nturns to point at it, away from it it "
                 "follows the operator")
    ax.legend(fontsize="x-small", loc="best")
    ax.grid(alpha=0.3)
    _save(fig, path)


def _fig3_state(runs: dict[str, Run], model: TaskModel, path: Path) -> None:
    fig = _figure((12.0, 10.0))
    axes = fig.subplots(4, 1, sharex=True)
    styles = {"assisted": (ASSISTED, "-"), "unassisted": (UNASSISTED, "--")}
    assisted = runs["assisted"]
    near, far = PLANAR_NEAR_M, PLANAR_FAR_M
    local_a = _local(PLANAR, assisted.surface, assisted.state)
    spans = _near_spans(assisted.t_state, local_a[:, 1] < near)
    local_u = _local(PLANAR, assisted.surface, assisted.command)
    for row, (ax, label) in enumerate(zip(axes[:3], ("x1 along the line (m)", "x2 distance to the line (m)",
                                                     "angle, surface frame (rad)"), strict=True)):
        _shade(ax, spans, label=f"assisted probe near the line (x2 < {near} m)" if row == 0 else None)
        values_u = local_u[:, row] if row < 2 else PLANAR_TASK_ANGLE + wrap_angle(local_u[:, 2] - PLANAR_TASK_ANGLE)
        ax.plot(assisted.t_command, values_u, color=OPERATOR, lw=2.5, alpha=0.7, label="operator's command")
        for name in RUN_NAMES:
            run = runs[name]
            local = _local(PLANAR, run.surface, run.state)
            values = local[:, row] if row < 2 else PLANAR_TASK_ANGLE + wrap_angle(local[:, 2] - PLANAR_TASK_ANGLE)
            colour, ls = styles[name]
            ax.plot(run.t_state, values, color=colour, ls=ls, lw=1.5, label=f"probe, {name}")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[1].axhline(near, color=TASK, ls=":", lw=1.0, label=f"near threshold ({near} m)")
    axes[1].axhline(far, color="tab:red", ls=":", lw=1.0, label=f"far threshold ({far} m)")
    axes[1].axhline(0.0, color=SURFACE, lw=1.0)
    axes[2].axhline(PLANAR_TASK_ANGLE, color=TASK, ls="--", lw=1.5, label="task angle (pointing at the line)")
    angle = PLANAR.tangent_slice(model.output_parts[0]).start
    for name in RUN_NAMES:
        run = runs[name]
        colour, ls = styles[name]
        authority = run.authority[:, angle] if len(run.t_reference) else np.zeros(0)
        axes[3].plot(run.t_reference, authority, color=colour, ls=ls, lw=1.5, label=f"model's authority, {name}")
    _shade(axes[3], spans)
    axes[3].set_ylim(-0.05, 1.05)
    axes[3].set_ylabel("model's authority on the angle")
    axes[3].set_xlabel("time (s)")
    axes[3].grid(alpha=0.3)
    for ax in axes:
        _legend_right(ax)
    fig.suptitle("Fig. 3: probe state over time in the surface frame, without and with assistance")
    _save(fig, path)


# ---- pose: Figs. 4 and 5 ------------------------------------------------------------------------------------------
def _triad_segments(p: Array, q: Array, length: float) -> list[Array]:
    """Per axis (x, y, z), segments ``(n, 2, 3)`` from the positions ``p`` along the frames' axes."""
    R = quat.matrix_from_quaternion(q)  # (n, 3, 3), columns: the axes
    return [np.stack((p, p + length * R[:, :, k]), axis=1) for k in range(3)]


def _add_triads(ax, p: Array, q: Array, length: float, lw: float = 1.0) -> None:
    for segments, colour in zip(_triad_segments(p, q, length), AXIS_COLOURS, strict=True):
        ax.add_collection3d(Line3DCollection(segments, colors=[colour], linewidths=lw))


def _surface_patch(ax, xy: Array, margin: float = 0.05) -> None:
    lo, hi = xy.min(axis=0) - margin, xy.max(axis=0) + margin
    gx, gy = np.meshgrid([lo[0], hi[0]], [lo[1], hi[1]])
    ax.plot_surface(gx, gy, np.zeros_like(gx), color="0.5", alpha=0.25, lw=0)


def _equal_3d(ax, points: Array) -> None:
    lo, hi = points.min(axis=0), points.max(axis=0)
    ax.set_box_aspect(np.maximum(hi - lo, 1e-3))


def _axis_legend_handles() -> list[Line2D]:
    return [Line2D([], [], color=c, lw=1.5, label=f"tool {a} axis") for c, a in zip(AXIS_COLOURS, "xyz", strict=True)]


def _label_3d(ax) -> None:
    ax.set_xlabel("x, surface frame (m)")
    ax.set_ylabel("y, surface frame (m)")
    ax.set_zlabel("z, height (m)")


def _fig4_training_data(demos: Sequence[Demonstration], path: Path) -> None:
    X, groups = _local_demonstrations(demos)
    fig = _figure((9.0, 8.0))
    ax = fig.add_subplot(projection="3d")
    colours = _colours(len(demos))
    n_triads = 12
    for k, colour in enumerate(colours):
        Xk = X[groups == k]
        step = _every(len(Xk), 150)
        ax.scatter(*Xk[::step, :3].T, s=4, color=colour, alpha=0.7, label=demos[k].name or f"demo {k}")
        stride = _every(len(Xk), n_triads)
        _add_triads(ax, Xk[::stride, :3], Xk[::stride, 3:], 0.03, lw=0.9)
    _surface_patch(ax, X[:, :2])
    _equal_3d(ax, np.vstack((X[:, :3], [[0.0, 0.0, 0.0]])))
    _label_3d(ax)
    ax.view_init(elev=20, azim=-60)
    handles, _ = ax.get_legend_handles_labels()
    ax.legend(handles=handles + _axis_legend_handles(), fontsize="x-small", loc="upper left", ncol=2)
    ax.set_title(f"Fig. 4(b): demonstrations in the surface frame (grey plane)\n"
                 f"orientation triads every ~{_every(len(X) // max(len(demos), 1), n_triads)} samples")
    _save(fig, path)


def _ellipsoid(mean: Array, cov: Array, n: int = 24) -> tuple[Array, Array, Array]:
    """Mesh of the 1-std ellipsoid ``{mean + L u : |u| = 1}`` with ``L L^T = cov``."""
    vals, vecs = np.linalg.eigh(cov)
    L = vecs * np.sqrt(np.maximum(vals, 0.0))
    u, v = np.meshgrid(np.linspace(0.0, 2.0 * np.pi, n), np.linspace(0.0, np.pi, n // 2))
    sphere = np.stack((np.cos(u) * np.sin(v), np.sin(u) * np.sin(v), np.cos(v)), axis=-1)
    pts = mean + sphere @ L.T
    return pts[..., 0], pts[..., 1], pts[..., 2]


def _fig4_model(model: TaskModel, demos: Sequence[Demonstration], path: Path) -> None:
    j = _frame_index(model)
    X, _ = _local_demonstrations(demos)
    pos = POSE.tangent_indices(("position",))
    fig = _figure((13.0, 6.5))
    colours = _colours(model.n_components)
    step = _every(len(X), 1200)
    for col, (elev, azim, view) in enumerate(((22, -60, "(c) perspective"), (0, -90, "(d) side view, along y"))):
        ax = fig.add_subplot(1, 2, col + 1, projection="3d")
        ax.scatter(*X[::step, :3].T, s=2, color="0.55", alpha=0.25, label="demonstrations (local)")
        for i in range(model.n_components):
            mean = model.means[j, i]
            cov = model.covariances[j, i][np.ix_(pos, pos)]
            ax.plot_surface(*_ellipsoid(mean[:3], cov), color=colours[i], alpha=0.25, lw=0)
            ax.plot_wireframe(*_ellipsoid(mean[:3], cov, 16), color=colours[i], lw=0.4, alpha=0.6)
            ax.plot([], [], color=colours[i], lw=6, alpha=0.5, label=f"component {i} (pi={model.weights[i]:.2f})")
            _add_triads(ax, mean[None, :3], mean[None, 3:], 0.06, lw=2.5)
        _surface_patch(ax, X[:, :2])
        _equal_3d(ax, np.vstack((X[:, :3], [[0.0, 0.0, 0.0]])))
        _label_3d(ax)
        ax.view_init(elev=elev, azim=azim)
        if elev == 0:  # a true side view; seen edge-on, the y axis would be a jumble of ticks
            ax.set_proj_type("ortho")
            ax.set_yticks([])
            ax.set_ylabel("")
            ax.set_zlabel("z, height (m)", labelpad=14)
        ax.set_title(f"Fig. 4{view}")
        if col == 0:
            handles, _ = ax.get_legend_handles_labels()
            ax.legend(handles=handles + _axis_legend_handles(), fontsize="x-small", loc="upper left")
    fig.suptitle("TP-GMM in the surface frame: 1-std position ellipsoids, triads: mean orientation of each component")
    _save(fig, path)


def _fig5_orientation(runs: dict[str, Run], model: TaskModel, path: Path) -> None:
    fig = _figure((12.5, 12.0))
    axes = fig.subplots(4, 1, sharex=True)
    near = POSE_NEAR_M
    orientation = POSE.tangent_indices(model.output_parts)
    surface = runs["assisted"].surface
    target = quat.multiply(surface[3:], NDT_PROBE_TARGET)  # the 45-degree orientation in the world
    start = quat.to_rotvec(runs["assisted"].command[0, 3:])
    for ax, name in zip(axes[:2], RUN_NAMES, strict=True):
        run = runs[name]
        local = _local(POSE, run.surface, run.state)
        _shade(ax, _near_spans(run.t_state, local[:, 2] < near), label=f"probe near the surface (h < {near} m)")
        v = continuous_rotvecs(run.state[:, 3:], start)
        v_cmd = continuous_rotvecs(run.command[:, 3:], start)
        v_target = continuous_rotvecs(target[None], start)[0]
        for k, colour in enumerate(AXIS_COLOURS):
            ax.plot(run.t_state, v[:, k], color=colour, lw=1.8)
            ax.plot(run.t_command, v_cmd[:, k], color=colour, ls="--", lw=1.2, alpha=0.8)
            ax.axhline(v_target[k], color=colour, ls=":", lw=1.2)
        handles = [Line2D([], [], color=c, lw=2, label=f"rotation vector {a}") for c, a in zip(AXIS_COLOURS, "xyz",
                                                                                                strict=True)]
        handles += [Line2D([], [], color="k", lw=1.8, label="measured"),
                    Line2D([], [], color="k", ls="--", lw=1.2, label="operator's command"),
                    Line2D([], [], color="k", ls=":", lw=1.2, label="45-degree target")]
        _legend_right(ax, ax.get_legend_handles_labels()[0] + handles)
        ax.set_ylabel("rotation vector, world (rad)")
        ax.set_title(f"{name} run")
        ax.grid(alpha=0.3)
    styles = {"assisted": (ASSISTED, "-"), "unassisted": (UNASSISTED, "--")}
    for name in RUN_NAMES:
        run = runs[name]
        colour, ls = styles[name]
        local = _local(POSE, run.surface, run.state)
        err = np.degrees(quat.angle_between(local[:, 3:], NDT_PROBE_TARGET))
        axes[2].plot(run.t_state, err, color=colour, ls=ls, lw=1.5, label=f"probe to 45-degree target, {name}")
        if len(run.t_reference):
            authority = run.authority[:, orientation].mean(axis=1)
        else:
            authority = np.zeros(0)
        axes[3].plot(run.t_reference, authority, color=colour, ls=ls, lw=1.5, label=f"model's authority, {name}")
    local_cmd = _local(POSE, surface, runs["assisted"].command)
    axes[2].plot(runs["assisted"].t_command, np.degrees(quat.angle_between(local_cmd[:, 3:], NDT_PROBE_TARGET)),
                 color=OPERATOR, lw=2.5, alpha=0.7, label="operator's command to target")
    axes[2].set_ylabel("angle to the target (deg)")
    axes[2].grid(alpha=0.3)
    _legend_right(axes[2])
    axes[3].set_ylim(-0.05, 1.05)
    axes[3].set_ylabel("model's authority on\nthe orientation (mean)")
    axes[3].set_xlabel("time (s)")
    axes[3].grid(alpha=0.3)
    _legend_right(axes[3])
    fig.suptitle("Fig. 5 (top): probe orientation in axis-angle (rotation vector, world frame), without and with "
                 "assistance\n(unwrapped: a curve crossing a rotation by pi continues beyond it instead of jumping)")
    _save(fig, path)


def _fig5_position(runs: dict[str, Run], path: Path) -> None:
    fig = _figure((12.5, 9.0))
    axes = fig.subplots(3, 1, sharex=True)
    near, far = POSE_NEAR_M, POSE_FAR_M
    for ax, name in zip(axes[:2], RUN_NAMES, strict=True):
        run = runs[name]
        for k, (colour, a) in enumerate(zip(AXIS_COLOURS, "xyz", strict=True)):
            ax.plot(run.t_state, run.state[:, k], color=colour, lw=1.8, label=f"{a}, measured")
            ax.plot(run.t_command, run.command[:, k], color=colour, ls="--", lw=1.2, alpha=0.8,
                    label=f"{a}, operator's command")
        ax.set_ylabel("position, world (m)")
        ax.set_title(f"{name} run")
        _legend_right(ax)
        ax.grid(alpha=0.3)
    styles = {"assisted": (ASSISTED, "-"), "unassisted": (UNASSISTED, "--")}
    assisted = runs["assisted"]
    cmd_height = _local(POSE, assisted.surface, assisted.command)[:, 2]
    axes[2].plot(assisted.t_command, cmd_height, color=OPERATOR, lw=2.5, alpha=0.7, label="operator's command")
    for name in RUN_NAMES:
        run = runs[name]
        colour, ls = styles[name]
        axes[2].plot(run.t_state, _local(POSE, run.surface, run.state)[:, 2], color=colour, ls=ls, lw=1.5,
                     label=f"probe, {name}")
    axes[2].axhline(near, color=TASK, ls=":", lw=1.0, label=f"near threshold ({near} m)")
    axes[2].axhline(far, color="tab:red", ls=":", lw=1.0, label=f"far threshold ({far} m)")
    axes[2].axhline(0.0, color=SURFACE, lw=1.0)
    axes[2].set_ylabel("height above the surface (m)")
    axes[2].set_xlabel("time (s)")
    _legend_right(axes[2])
    axes[2].grid(alpha=0.3)
    fig.suptitle("Fig. 5 (bottom): probe position over time, without and with assistance")
    _save(fig, path)
