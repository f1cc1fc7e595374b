"""A trained model over its demonstrations, as a PNG: the Gaussians in each task frame, the authority along the data."""

from __future__ import annotations

import io
from collections.abc import Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.patches import Ellipse

from teleassist.demonstrations import Demonstration, local_data
from teleassist.fusion import fuse
from teleassist.model_file import TaskModel

#: The operator's variance per degree of freedom the authority is shown against (the console's default weight).
OPERATOR_VARIANCE = 1e-2  # m^2 or rad^2
MAX_POINTS = 4000  # samples drawn per panel


def _axes(model: TaskModel) -> tuple[np.ndarray, list[str]]:
    """Ambient indices of the two position coordinates drawn, and their labels."""
    if model.space.name == "planar":
        return np.array([0, 1]), ["x (m)", "y (m)"]
    if model.space.name == "pose":
        return np.array([0, 2]), ["x (m)", "z (m)"]  # along the surface and its normal
    n = model.space.n_ambient
    return np.array([0, min(1, n - 1)]), [f"x{0}", f"x{min(1, n - 1)}"]


def _ellipse(mean: np.ndarray, cov: np.ndarray, colour: str, dashed: bool) -> Ellipse:
    vals, vecs = np.linalg.eigh(cov)
    angle = float(np.degrees(np.arctan2(vecs[1, 1], vecs[0, 1])))
    w, h = 2 * 2.0 * np.sqrt(np.maximum(vals[::-1], 0.0))  # 2 standard deviations
    return Ellipse(tuple(mean), w, h, angle=angle, fill=False, lw=1.6, color=colour, ls="--" if dashed else "-")


def authority_along(model: TaskModel, demo: Demonstration) -> np.ndarray:
    """The model's share of each output degree of freedom at every sample of ``demo`` (its own frames), against an
    operator of variance :data:`OPERATOR_VARIANCE`; shape (n_samples, n_tangent_out)."""
    space, ai = model.space.subspace(model.output_parts), model.space.ambient_indices(model.input_parts)
    out = []
    for n in range(demo.n_samples):
        poses = np.stack([demo.frames[f][n] for f in model.frame_names])
        mean, cov = model.predict(poses, demo.X[n, ai])
        operator = OPERATOR_VARIANCE * np.eye(len(cov[0]))  # commanding what the model predicts
        out.append(fuse(space, mean[0], cov[0], mean[0], operator).authority)
    return np.array(out)


def model_png(model: TaskModel, demos: Sequence[Demonstration], *, dpi: int = 90) -> bytes:
    """The figure as PNG bytes: one panel per task frame (the demonstrations seen from it and each component's
    position Gaussian, 2 standard deviations; the background component dashed), and the authority along every
    demonstration against the time within it."""
    if demos:
        X, _, groups = local_data(demos, model.frame_names)
    else:
        X, groups = np.zeros((model.n_frames, 0, model.space.n_ambient)), np.zeros(0, dtype=int)
    idx, labels = _axes(model)
    n_panels = model.n_frames + 1
    fig, axes = plt.subplots(1, n_panels, figsize=(4.2 * n_panels, 3.8), squeeze=False)
    colours = plt.get_cmap("tab10").colors
    background = "background" in model.training
    stride = max(1, X.shape[1] // MAX_POINTS)
    for j, frame in enumerate(model.frame_names):
        ax = axes[0, j]
        ax.scatter(X[j, ::stride, idx[0]], X[j, ::stride, idx[1]], s=2, c=groups[::stride] % 10, cmap="tab10",
                   alpha=0.35, linewidths=0)
        for i in range(model.n_components):
            is_background = background and i == model.n_components - 1
            cov = model.covariances[j, i][np.ix_(idx, idx)]  # position tangents are the ambient coordinates
            ax.add_patch(_ellipse(model.means[j, i, idx], cov, "grey" if is_background else colours[i % 10],
                                  is_background))
        ax.set_title(f"frame '{frame}': {model.n_components} components")
        ax.set_xlabel(labels[0])
        ax.set_ylabel(labels[1])
        ax.set_aspect("equal", adjustable="datalim")
    ax = axes[0, -1]
    out_names = [f"{p}[{k}]" for p in model.output_parts
                 for k in range(model.space.tangent_slice(p).stop - model.space.tangent_slice(p).start)]
    for g, demo in enumerate(demos):
        step = max(1, demo.n_samples // 100)
        sub = Demonstration(demo.space, demo.t[::step], demo.X[::step], {f: p[::step] for f, p in demo.frames.items()})
        share = authority_along(model, sub)
        phase = (sub.t - sub.t[0]) / max(sub.t[-1] - sub.t[0], 1e-9)
        for d in range(share.shape[1]):
            ax.plot(phase, share[:, d], lw=0.8, color=colours[d % 10], alpha=0.7,
                    label=out_names[d] if g == 0 and d < len(out_names) else None)
    ax.set_ylim(-0.02, 1.02)
    ax.set_xlabel("time in the demonstration (normalised)")
    ax.set_ylabel(f"model's authority (operator {OPERATOR_VARIANCE:g})")
    ax.set_title("authority along the demonstrations")
    ax.legend(fontsize=7, loc="lower right")
    warnings = model.training.get("report", {}).get("warnings", [])
    fig.suptitle(f"{model.model_id} v{model.version}" + (f"  -  {len(warnings)} warning(s)" if warnings else ""))
    fig.tight_layout()
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=dpi)
    plt.close(fig)
    return buffer.getvalue()
