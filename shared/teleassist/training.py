"""Training a task model from demonstrations: :func:`fit` and :func:`load_demonstrations`.

Every candidate (K, initialisation, start) is scored by the log-likelihood of demonstrations left out of its fit,
seen from their own frames; the best one is refitted on all demonstrations. With several frames, every fit's
components are widened in each frame by their spread between demonstrations. The policy and the measurements
behind the defaults are in docs/training.md.
"""

from __future__ import annotations

import math
import os
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from teleassist.background import BACKGROUND_SPREAD, with_background
from teleassist.demonstrations import Demonstration, local_data
from teleassist.gaussian import precision_cholesky
from teleassist.model_file import MAX_COMPONENTS, TaskModel
from teleassist.tpgmm import TPGMM, ConvergenceWarning

Array = NDArray[np.float64]

#: Candidate K when none is given; the range grows by :data:`EXTEND_BY` while the best K sits at its top.
DEFAULT_CANDIDATES = (1, 2, 3, 4, 5)
EXTEND_BY = 2
#: The largest K the automatic range reaches (the report says when the best K sat there).
DEFAULT_MAX_COMPONENTS = 12
#: Starts per K: the time-based split plus this many k-means++ seeds.
DEFAULT_N_INIT = 2
INIT_PARAMS = ("time", "time-end", "motion", "kmeans++")
DEFAULT_INIT_PARAMS = ("time", "time-end", "kmeans++")
#: ``time-end`` moves the time split's boundaries this many parts towards the end: the first part is 1.5 parts
#: long, the last one half a part (a component for how the demonstrations end: a goal, a hold).
TIME_END_SHIFT = 0.5
#: ``motion`` (:func:`motion_segments`): the speed is the displacement over this window (s) centred on each sample,
#: in the frame where it is lowest; each demonstration is cut on at most MOTION_POINTS points; the weights of the
#: log-speed's spread within a part and of the log-speed at a cut, against the phase's spread.
MOTION_WINDOW_S = 0.3
MOTION_POINTS = 200
MOTION_SPEED_WEIGHT = 0.15
MOTION_CUT_WEIGHT = 0.6
DEFAULT_REG_COVAR = 1e-6  # m^2, rad^2
#: Prior of the non-assistive background component appended by default (:mod:`teleassist.background`).
DEFAULT_BACKGROUND_WEIGHT = 1e-3
#: Samples per second kept for the selection's fits (consecutive teleoperation samples are nearly equal).
SELECTION_RATE_HZ = 20.0
#: EM's stopping gain (average log-likelihood per sample) in the selection's fits.
SELECTION_TOL = 1e-3
#: Folds at most: leave one demonstration out up to this many demonstrations, k-fold by demonstration beyond.
MAX_FOLDS = 10
#: Time blocks that stand in for demonstrations when there is only one.
SINGLE_DEMONSTRATION_BLOCKS = 3
#: A component drawing this share of its responsibility from one demonstration is fed by that demonstration.
SINGLE_DEMONSTRATION_SHARE = 0.8
#: A demonstration contributing at least this share of a component's responsibility supports it.
SUPPORT_SHARE = 0.05
FEW_DEMONSTRATIONS = 3
TPGMM_MIN_EIGENVALUE = TPGMM(None).min_eigenvalue  # type: ignore[arg-type]
#: A component covariance is near-singular beyond this condition number, or with a variance within 10 times the
#: eigenvalue floor (it collapsed onto fewer samples than dimensions).
MAX_CONDITION = 1e8

ProgressFn = Callable[[float, str], None]


@dataclass(frozen=True)
class Start:
    """One EM initialisation: a time-based split (``time``, ``time-end``, ``motion``), or k-means++ from ``seed``."""

    init: str
    seed: int | None = None

    @property
    def label(self) -> str:
        return self.init if self.seed is None else f"{self.init}#{self.seed}"


def _starts(init_params: str | Sequence[str], n_init: int, random_state: int) -> list[Start]:
    inits = (init_params,) if isinstance(init_params, str) else tuple(init_params)
    if not inits or any(i not in INIT_PARAMS for i in inits):
        raise ValueError(f"init_params must be 'time', 'time-end', 'motion', 'kmeans++' or a sequence of them, got "
                         f"{init_params!r}")
    if not isinstance(n_init, int | np.integer) or n_init < 1:
        raise ValueError(f"n_init must be a positive integer, got {n_init!r}")
    starts: list[Start] = []
    starts.extend(Start(i) for i in ("time", "time-end", "motion") if i in inits)
    if "kmeans++" in inits:
        starts.extend(Start("kmeans++", int(random_state) + i) for i in range(n_init))
    return starts


def _thinned(demos: Sequence[Demonstration], rate_hz: float) -> NDArray[np.bool_]:
    """Mask over the stacked samples keeping about ``rate_hz`` samples per second of each demonstration."""
    keep = []
    for demo in demos:
        dt = float(np.median(np.diff(demo.t))) if demo.n_samples > 1 else 1.0
        stride = max(1, round(1.0 / (rate_hz * dt))) if dt > 0 else 1
        mask = np.zeros(demo.n_samples, dtype=bool)
        mask[::stride] = True
        mask[-1] = True
        keep.append(mask)
    return np.concatenate(keep)


def _folds(groups: NDArray[np.int64], phase: Array, n_demos: int) -> tuple[str, NDArray[np.int64]]:
    """The fold of every sample and how the folds were made."""
    if n_demos == 1:
        blocks = np.minimum((phase * SINGLE_DEMONSTRATION_BLOCKS).astype(int), SINGLE_DEMONSTRATION_BLOCKS - 1)
        return f"{SINGLE_DEMONSTRATION_BLOCKS} time blocks of the only demonstration", blocks
    if n_demos <= MAX_FOLDS:
        return "leave one demonstration out", groups.copy()
    return f"{MAX_FOLDS}-fold by demonstration", groups % MAX_FOLDS


def _fold_phase(phase: Array, folds: NDArray[np.int64], single: bool) -> Array:
    """Phase within each time block when the blocks stand in for demonstrations (time-based starts need it)."""
    if not single:
        return phase
    out = phase.copy()
    for f in np.unique(folds):
        sel = folds == f
        lo, hi = phase[sel].min(), phase[sel].max()
        out[sel] = (phase[sel] - lo) / (hi - lo) if hi > lo else 0.0
    return out


def motion_log_speed(X: Array, t: Array, groups: NDArray[np.int64], indices: Array) -> Array:
    """Log-speed of every sample, in the frame where it is lowest, less its mean over all samples.

    The speed of sample ``n`` in frame ``j`` is the displacement of the coordinates ``indices`` of ``X[j]`` over
    :data:`MOTION_WINDOW_S` centred on it (within its demonstration ``groups[n]``), divided by the time between.
    The log of the smallest over the frames, plus 1 % of the 95th percentile so that a dwell's noise does not
    dominate (the natural log: a change by a factor e is one unit, whatever the task's scale).

    Parameters
    ----------
    X : array of shape (n_frames, n_samples, n_ambient)
        Local data (:func:`teleassist.demonstrations.local_data`).
    t : array of shape (n_samples,)
        Time of each sample (s).
    """
    speed = np.zeros(X.shape[1])
    for g in np.unique(groups):
        sel = np.flatnonzero(groups == g)
        tg = t[sel]
        lo = np.searchsorted(tg, tg - 0.5 * MOTION_WINDOW_S)
        hi = np.maximum(np.searchsorted(tg, tg + 0.5 * MOTION_WINDOW_S, side="right") - 1, lo)
        dt = tg[hi] - tg[lo]
        x = X[:, sel][:, :, indices]
        step = np.linalg.norm(x[:, hi] - x[:, lo], axis=-1).min(axis=0)
        speed[sel] = np.where(dt > 0, step / np.where(dt > 0, dt, 1.0), 0.0)
    z = np.log(speed + 0.01 * float(np.percentile(speed, 95)) + np.finfo(float).tiny)
    return z - z.mean()


def motion_segments(phase: Array, log_speed: Array, n_segments: int) -> NDArray[np.int64]:
    """Cut one demonstration into ``n_segments`` consecutive parts, at the changes of its motion.

    The cuts minimise, by an exact dynamic programme over at most :data:`MOTION_POINTS` evenly spaced samples,

    .. math:: \\sum_{\\text{parts}} \\sum_{n \\in \\text{part}} \\lVert f_n - \\bar f_{\\text{part}} \\rVert^2
              + \\frac{c\\, N}{12 K^2} \\sum_{\\text{cuts}} z_{\\text{cut}},
       \\qquad f_n = (\\text{phase}_n,\\ w\\, z_n),

    with ``z`` the log-speed (:func:`motion_log_speed`), ``w`` = :data:`MOTION_SPEED_WEIGHT`, ``c`` =
    :data:`MOTION_CUT_WEIGHT` and ``N`` samples: the parts are balanced in phase (``1 / (12 K^2)`` is the phase's
    variance within one of K equal parts) and uniform in speed, and a cut costs less where the motion is slow.
    With a uniform speed they are the equal time split; otherwise the cuts move to the speed minima between
    strokes (the end of an approach, the start of an insertion) and to the start of a dwell, which gets a part of
    its own.

    Parameters
    ----------
    phase, log_speed : arrays of shape (n,)
        Of one demonstration, in time order.

    Returns
    -------
    labels : array of shape (n,)
        Part of each sample, 0..n_segments - 1, non-decreasing.
    """
    n = len(phase)
    stride = max(1, math.ceil(n / MOTION_POINTS))
    feats = np.column_stack((phase, MOTION_SPEED_WEIGHT * log_speed))
    m = math.ceil(n / stride)
    if n_segments >= m:
        return np.minimum((np.clip(phase, 0.0, 1.0) * n_segments).astype(int), n_segments - 1)
    blocks = np.repeat(np.arange(m), stride)[:n]
    count = np.bincount(blocks, minlength=m).astype(float)
    s1 = np.zeros((m + 1, 2))
    s1[1:] = np.cumsum(np.stack([np.bincount(blocks, feats[:, c], minlength=m) for c in range(2)], axis=1), axis=0)
    s2 = np.zeros(m + 1)
    s2[1:] = np.cumsum(np.bincount(blocks, np.sum(feats**2, axis=1), minlength=m))
    c0 = np.concatenate(([0.0], np.cumsum(count)))
    width = c0[None, :] - c0[:, None]  # samples in blocks i..j-1
    with np.errstate(divide="ignore", invalid="ignore"):
        diff = s1[None, :, :] - s1[:, None, :]
        cost = (s2[None, :] - s2[:, None]) - np.sum(diff**2, axis=-1) / width
    cost[~(width > 0)] = np.inf  # (i, j) with j <= i
    zb = np.bincount(blocks, log_speed, minlength=m) / count
    cost[1:m, :] += MOTION_CUT_WEIGHT / (12.0 * n_segments**2) * n * zb[1:, None]  # a part from block i >= 1: a cut
    best = cost[0].copy()  # one part over blocks 0..j-1
    back = np.zeros((n_segments, m + 1), dtype=int)
    for k in range(1, n_segments):
        total = best[:, None] + cost
        back[k] = np.argmin(total, axis=0)
        best = total[back[k], np.arange(m + 1)]
    cuts = [m]
    for k in range(n_segments - 1, 0, -1):
        cuts.append(int(back[k, cuts[-1]]))
    edges = np.array(cuts[::-1])  # start block of parts 1..K-1, then m
    return np.searchsorted(edges[:-1], blocks, side="right").astype(np.int64)


class _Phases:
    """The phase each start's time split cuts into K equal parts, for every sample of the local data.

    ``time``: the phase itself. ``time-end``: shifted back by half a part (clipped at 0), so that the first part
    is 1.5 parts long and the last one half a part. ``motion``: ``(part + position within the part) / K`` of
    :func:`motion_segments` on each unit (a demonstration, or a time block standing in for one).
    """

    def __init__(self, phase: Array, units: NDArray[np.int64], log_speed: Array | None) -> None:
        self.phase, self.units, self.log_speed = phase, units, log_speed
        self._motion: dict[int, Array] = {}

    def __call__(self, start: Start, K: int) -> Array:
        if start.init == "time-end":
            return np.clip(self.phase - TIME_END_SHIFT / K, 0.0, 1.0)
        if start.init != "motion" or self.log_speed is None:
            return self.phase
        if K not in self._motion:
            out = np.empty_like(self.phase)
            for u in np.unique(self.units):
                sel = np.flatnonzero(self.units == u)
                sel = sel[np.argsort(self.phase[sel], kind="stable")]
                labels = motion_segments(self.phase[sel], self.log_speed[sel], K)
                pos = np.zeros(len(sel))
                for part in range(K):
                    idx = np.flatnonzero(labels == part)
                    pos[idx] = np.arange(len(idx)) / max(len(idx), 1)
                out[sel] = (labels + pos) / K
            self._motion[K] = out
        return self._motion[K]


def _em(space: Any, K: int, start: Start, X: Array, phase: Array, reg_covar: float, tol: float = 1e-5) -> TPGMM:
    """EM from ``start``; ``phase`` is the start's own (:class:`_Phases`)."""
    init = "kmeans++" if start.init == "kmeans++" else "time"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        return TPGMM(space, K, reg_covar=reg_covar, init_params=init, random_state=start.seed,
                     tol=tol).fit(X, phase)


def new_demonstration_covariances(space: Any, model: TPGMM, X: Array, groups: NDArray[np.int64]) -> None:
    """Widen every component, frame by frame, by its spread between demonstrations, for a demonstration not yet seen.

    In frame j, component i's covariance is the scatter within the demonstrations W plus the scatter B of the
    demonstrations' own (responsibility-weighted) mean residuals. B rests on n_eff demonstrations (Kish's
    effective number of their shares of the component), so its inverse over-states the precision by about
    n_eff / (n_eff - d - 1): B is scaled by n_eff / max(n_eff - d - 1, 1), in place (``covariances_`` and
    ``precisions_cholesky_``). The reasoning and what it measured are in docs/training.md.

    Parameters
    ----------
    model : TPGMM
        Fitted on ``X``.
    X : array of shape (n_frames, n_samples, n_ambient)
    groups : array of shape (n_samples,)
        Demonstration index of each sample.
    """
    resp = model.predict_proba(X)  # (N, K)
    ids, inv = np.unique(groups, return_inverse=True)
    G = len(ids)
    d = space.n_tangent
    cov = model.covariances_.copy()
    for j in range(X.shape[0]):
        R = space.log_many(model.means_[j], X[j])  # (K, d, N)
        for i in range(model.n_components):
            w = resp[:, i]
            Wg = np.bincount(inv, w, minlength=G)
            if Wg.sum() <= 0:
                continue
            sums = np.stack([np.bincount(inv, w * R[i, c], minlength=G) for c in range(d)], axis=1)  # (G, d)
            ok = Wg > 1e-12 * Wg.sum()
            mg = sums[ok] / Wg[ok, None]
            pg = Wg[ok] / Wg.sum()
            mbar = pg @ mg
            B = ((mg - mbar) * pg[:, None]).T @ (mg - mbar)
            n_eff = 1.0 / np.sum(pg**2)
            kappa = n_eff / max(n_eff - d - 1.0, 1.0)
            cov[j, i] += (kappa - 1.0) * B
    model.covariances_ = cov
    model.precisions_cholesky_ = precision_cholesky(cov)


def component_support(resp: Array, groups: NDArray[np.int64], n_demos: int) -> Array:
    """Share of each component's responsibility that comes from each demonstration.

    Parameters
    ----------
    resp : array of shape (n_samples, n_components)
    groups : array of shape (n_samples,)
        Demonstration index of each sample.

    Returns
    -------
    share : array of shape (n_components, n_demos)
        Rows sum to 1.
    """
    share = np.zeros((resp.shape[1], n_demos))
    np.add.at(share.T, groups, resp)
    return share / np.maximum(share.sum(axis=1, keepdims=True), np.finfo(float).tiny)


@dataclass
class _Candidate:
    n_components: int
    start: Start
    fold_scores: list[float]
    single_demonstration_components: int = 0

    @property
    def score(self) -> float:
        return float(np.mean(self.fold_scores))

    @property
    def score_se(self) -> float:
        n = len(self.fold_scores)
        return float(np.std(self.fold_scores, ddof=1) / math.sqrt(n)) if n > 1 else 0.0

    def as_dict(self) -> dict[str, Any]:
        return {
            "n_components": self.n_components,
            "init": self.start.init,
            "seed": self.start.seed,
            "score": self.score,
            "score_se": self.score_se,
            "fold_scores": list(self.fold_scores),
            "single_demonstration_components": self.single_demonstration_components,
        }


def _single_demonstration_components(model: TPGMM, X: Array, groups: NDArray[np.int64], n_demos: int) -> int:
    if n_demos < 2:
        return 0
    share = component_support(model.predict_proba(X), groups, n_demos)
    return int(np.sum(share.max(axis=1) >= SINGLE_DEMONSTRATION_SHARE))


def _score_heldout(
    space: Any, K: int, start: Start, X: Array, phases: _Phases, folds: NDArray[np.int64], reg_covar: float,
    groups: NDArray[np.int64] | None = None,
) -> list[float]:
    phase = phases(start, K)
    scores = []
    for f in np.unique(folds):
        train, test = folds != f, folds == f
        if int(train.sum()) < K:
            return [-math.inf]
        try:
            model = _em(space, K, start, X[:, train], phase[train], reg_covar, SELECTION_TOL)
            if groups is not None and X.shape[0] > 1:  # as the final fit (below)
                new_demonstration_covariances(space, model, X[:, train], groups[train])
            scores.append(float(np.mean(model.score_samples(X[:, test]))))
        except (ValueError, np.linalg.LinAlgError):
            return [-math.inf]
    return scores


def fit(
    demonstrations: Sequence[Demonstration],
    *,
    frames: Sequence[str],
    inputs: Sequence[str],
    outputs: Sequence[str],
    n_components: int | None = None,
    candidates: Sequence[int] | None = None,
    criterion: str = "heldout",
    init_params: str | Sequence[str] = DEFAULT_INIT_PARAMS,
    n_init: int = DEFAULT_N_INIT,
    max_components: int = DEFAULT_MAX_COMPONENTS,
    reg_covar: float = DEFAULT_REG_COVAR,
    background_weight: float = DEFAULT_BACKGROUND_WEIGHT,
    random_state: int = 0,
    model_id: str = "model",
    version: int = 1,
    training: dict | None = None,
    progress: ProgressFn | None = None,
) -> TaskModel:
    """Learn a task model from demonstrations, choosing K and the initialisation on held-out demonstrations.

    Parameters
    ----------
    demonstrations : sequence of Demonstration
        All in one state space, each with every frame of ``frames``.
    frames : sequence of str
        The task frames, in the order of the model's first axis.
    inputs, outputs : sequence of str
        Parts of the space: GMR's input and output (overlapping: a virtual fixture).
    n_components : int, optional
        K; None chooses it among ``candidates`` (default 1..5, extended by 2 while the best K sits at the top, up
        to ``max_components``).
    criterion : {"heldout", "bic"}
        ``"heldout"``: mean log-likelihood per sample of left-out demonstrations (leave-one-out up to 10
        demonstrations, 10 folds beyond; three time blocks of a single demonstration), the best candidate chosen.
        ``"bic"``: lowest BIC of the fit on all samples.
    init_params : "time", "time-end", "motion", "kmeans++" or a sequence of them
        The initialisations tried for every K: the equal time-based split (one start), the time split whose last
        part is half as long (``time-end``, one start), the split of each demonstration where its speed changes
        regime (``motion``, one start, :func:`motion_segments`; the time split in a space without a Euclidean
        part), k-means++ (``n_init`` seeds). ``motion`` is not a default (docs/training.md).
    n_init : int
        k-means++ seeds per K.
    reg_covar : float
        Variance added to every covariance diagonal, in m^2 / rad^2 (tangent units).
    background_weight : float
        Prior of the wide non-assistive component appended after EM; 0 for none.
    random_state : int
        Seeds the k-means++ starts.
    model_id, version : str, int
        The returned model's name and version.
    training : dict, optional
        More metadata for ``model.training`` (e.g. the demonstrations' ids).
    progress : callable, optional
        ``progress(fraction, message)`` between fits ("candidate i of n"); it may raise to abandon the fit.

    Returns
    -------
    TaskModel
        With ``training["report"]``: every candidate's score, the chosen one and why, the support of each
        component and the warnings (:func:`fit_warnings`).
    """
    report_progress = progress if progress is not None else (lambda fraction, message: None)
    demos = list(demonstrations)
    if not demos:
        raise ValueError("demonstrations: at least one demonstration is required")
    if criterion not in ("heldout", "bic"):
        raise ValueError(f"criterion must be 'heldout' or 'bic', got {criterion!r}")
    if not (0.0 <= background_weight < 1.0):
        raise ValueError(f"background_weight must be in [0, 1), got {background_weight!r}")
    if not (isinstance(max_components, int | np.integer) and 1 <= max_components <= MAX_COMPONENTS):
        raise ValueError(f"max_components must be an integer in [1, {MAX_COMPONENTS}], got {max_components!r}")
    space = demos[0].space
    frames, inputs, outputs = tuple(frames), tuple(inputs), tuple(outputs)
    space.ambient_indices([*inputs, *outputs])  # raises naming a part the space does not have
    X, phase, groups = local_data(demos, frames)
    n_demos, n_samples = len(demos), X.shape[1]
    starts = _starts(init_params, n_init, random_state)
    euclidean = [p.name for p in space.parts if p.kind == "R"]
    moving = [p for p in inputs if p in euclidean] or euclidean  # motion: the speed of these parts
    log_speed = None
    if moving and any(s.init == "motion" for s in starts):
        t = np.concatenate([d.t for d in demos])
        log_speed = motion_log_speed(X, t, groups, space.ambient_indices(moving))
    if n_components is not None:
        if not isinstance(n_components, int | np.integer) or not 1 <= n_components <= MAX_COMPONENTS:
            raise ValueError(f"n_components must be an integer in [1, {MAX_COMPONENTS}], got {n_components!r}")
        ks = [int(n_components)]
    else:
        ks = sorted({int(k) for k in (candidates if candidates is not None else DEFAULT_CANDIDATES)})
        if not ks or ks[0] < 1 or ks[-1] > max_components:
            raise ValueError(f"candidates must be integers in [1, {max_components}], got {candidates!r}")
    report_progress(0.02, f"{n_demos} demonstrations, {n_samples} samples, {len(frames)} frames")

    keep = _thinned(demos, SELECTION_RATE_HZ)
    Xs, phase_s, groups_s = X[:, keep], phase[keep], groups[keep]
    fold_kind, folds = _folds(groups_s, phase_s, n_demos)
    phase_f = _fold_phase(phase_s, folds, n_demos == 1)
    speed_s = None if log_speed is None else log_speed[keep]
    phases_f = _Phases(phase_f, folds if n_demos == 1 else groups_s, speed_s)
    phases_s, phases_all = _Phases(phase_s, groups_s, speed_s), _Phases(phase, groups, log_speed)
    selection = (criterion == "heldout" and len(ks) * len(starts) > 1) or (criterion == "bic" and len(ks) > 1)
    scored: list[_Candidate] = []
    tried: set[int] = set()
    cap_hit = False
    while selection:
        todo = [k for k in ks if k not in tried and k <= Xs.shape[1]]
        pairs = [(k, s) for k in todo for s in starts if not (k == 1 and s.init in ("time-end", "motion"))]  # = time
        total = len(pairs)
        for i, (k, start) in enumerate(pairs):
            report_progress(0.05 + 0.8 * i / max(total, 1), f"candidate {i + 1} of {total}: K={k}, {start.label}")
            if criterion == "heldout":
                fold_scores = _score_heldout(space, k, start, Xs, phases_f, folds, reg_covar,
                                             None if n_demos == 1 else groups_s)
            else:
                model = _em(space, k, start, X, phases_all(start, k), reg_covar)
                fold_scores = [-model.bic(X)]  # higher is better, like the held-out score
            candidate = _Candidate(k, start, fold_scores)
            if criterion == "heldout" and math.isfinite(candidate.score):
                model = _em(space, k, start, Xs, phases_s(start, k), reg_covar)
                candidate.single_demonstration_components = _single_demonstration_components(
                    model, Xs, groups_s, n_demos)
            scored.append(candidate)
        tried.update(todo)
        top = max(tried)
        best = max(scored, key=lambda c: c.score)
        if n_components is not None or best.n_components < top:
            break
        if top >= max_components:
            cap_hit = True
            break
        ks = sorted({*ks, *range(top + 1, min(top + EXTEND_BY, max_components) + 1)})

    if scored:
        finite = [c for c in scored if math.isfinite(c.score)]
        if not finite:
            raise ValueError(
                "no candidate could be scored on held-out demonstrations (every fit failed); record more "
                "demonstrations, increase reg_covar or decrease n_components"
            )
        best = max(finite, key=lambda c: c.score)
        chosen = best
        if criterion == "heldout":
            reason = (
                f"K={chosen.n_components} ({chosen.start.label}) has the best held-out log-likelihood "
                f"({best.score:.4g} +- {best.score_se:.3g} per sample; {fold_kind})"
            )
        else:
            reason = f"K={chosen.n_components} ({chosen.start.label}) has the lowest BIC ({-chosen.score:.6g})"
        k_final, start_final = chosen.n_components, chosen.start
    else:
        k_final, start_final = ks[0], starts[0]
        reason = f"K={k_final} and the {start_final.label} initialisation were given"
    report_progress(0.87, f"fitting K={k_final} ({start_final.label}) on all demonstrations")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", ConvergenceWarning)
        if scored:  # the chosen procedure on the selection's samples, then EM on every sample from its result
            coarse = _em(space, k_final, start_final, Xs, phases_s(start_final, k_final), reg_covar)
            estimator = TPGMM(
                space, k_final, reg_covar=reg_covar, weights_init=coarse.weights_, means_init=coarse.means_,
                covariances_init=coarse.covariances_,
            ).fit(X, phase)
        else:
            estimator = TPGMM(space, k_final, reg_covar=reg_covar,
                              init_params="kmeans++" if start_final.init == "kmeans++" else "time",
                              random_state=start_final.seed).fit(X, phases_all(start_final, k_final))
    if X.shape[0] > 1 and n_demos > 1:  # several frames: weigh each by its spread over the demonstrations
        new_demonstration_covariances(space, estimator, X, groups)
    numbers = [estimator.lower_bound_, estimator.bic(X)]
    if not all(math.isfinite(v) for v in numbers):
        raise ValueError(
            f"the fit gave non-finite scores (log-likelihood {numbers[0]}, BIC {numbers[1]}); "
            "increase reg_covar or decrease n_components"
        )
    share = component_support(estimator.predict_proba(X), groups, n_demos)
    components = _component_report(estimator, share, n_demos)
    parameters = (estimator.weights_, estimator.means_, estimator.covariances_)
    if background_weight > 0.0:
        parameters = with_background(space, X, *parameters, weight=background_weight, reg_covar=reg_covar)
    report: dict[str, Any] = {
        "criterion": "fixed" if n_components is not None or not scored else criterion,  # how K was chosen
        "folds": fold_kind if scored and criterion == "heldout" else None,
        "selection_rate_hz": SELECTION_RATE_HZ,
        "candidates": [c.as_dict() for c in scored],
        "chosen": {"n_components": k_final, "init": start_final.init, "seed": start_final.seed},
        "reason": reason,
        "max_components": int(max_components),
        "cap_hit": cap_hit,
        "n_demonstrations": n_demos,
        "n_samples": int(n_samples),
        "components": components,
        "log_likelihood": float(estimator.lower_bound_),
        "bic": float(numbers[1]),
        "n_iter": int(estimator.n_iter_),
        "converged": bool(estimator.converged_) and not caught,
    }
    report["warnings"] = fit_warnings(report)
    sign = -1.0 if criterion == "bic" else 1.0
    meta: dict[str, Any] = {
        "n_samples": int(n_samples),
        "n_components": k_final,
        "n_components_selection": {"criterion": "fixed"} if report["criterion"] == "fixed" else {
            "criterion": criterion,
            "candidates": sorted({c.n_components for c in scored}),
            # per K, its best start (BIC: the BIC itself, lower is better)
            "scores": {str(k): sign * max(c.score for c in scored if c.n_components == k)
                       for k in sorted({c.n_components for c in scored})},
        },
        "bic": report["bic"],
        "log_likelihood": report["log_likelihood"],
        "n_iter": report["n_iter"],
        "converged": report["converged"],
        "reg_covar": reg_covar,
        "init_params": start_final.init,
        "random_state": random_state,
        **({"background": {"weight": background_weight, "spread": BACKGROUND_SPREAD}}
           if background_weight > 0.0 else {}),
        "report": report,
        **(training or {}),
    }
    report_progress(0.95, f"fitted K={k_final} in {report['n_iter']} EM iterations")
    return TaskModel(
        model_id=model_id, version=version, space=space, frame_names=frames, input_parts=inputs,
        output_parts=outputs, weights=np.asarray(parameters[0]), means=np.asarray(parameters[1]),
        covariances=np.asarray(parameters[2]), training=meta,
    )


def _component_report(estimator: TPGMM, share: Array, n_demos: int) -> list[dict[str, Any]]:
    eig = np.linalg.eigvalsh(estimator.covariances_)  # (P, K, d)
    out = []
    for i in range(estimator.n_components):
        vals = eig[:, i]
        out.append({
            "weight": float(estimator.weights_[i]),
            "n_demonstrations": int(np.sum(share[i] >= SUPPORT_SHARE)),
            "effective_demonstrations": float(1.0 / np.sum(share[i] ** 2)),
            "largest_share": float(share[i].max()),
            "largest_share_demonstration": int(np.argmax(share[i])),
            "min_variance": float(vals.min()),
            "condition": float((vals.max(axis=-1) / vals.min(axis=-1)).max()),
        })
    return out


def fit_warnings(report: dict[str, Any]) -> list[dict[str, str]]:
    """What a user should know before trusting a fit, from its report: ``[{"code", "message"}]``.

    Codes: ``few_demonstrations``, ``k_at_cap``, ``single_demonstration_component``, ``near_singular_component``,
    ``not_converged``.
    """
    out: list[dict[str, str]] = []
    n = report["n_demonstrations"]
    if n < FEW_DEMONSTRATIONS:
        out.append({"code": "few_demonstrations", "message": (
            f"only {n} demonstration{'s' if n != 1 else ''}: the model cannot tell the task's constraints from one "
            f"operator's habits; record at least {FEW_DEMONSTRATIONS}, with the task frames in different poses")})
    if report["cap_hit"]:
        out.append({"code": "k_at_cap", "message": (
            f"the held-out score still improved at K={report['max_components']}, the most components tried; the "
            "demonstrations may disagree with each other, or max_components is too small")})
    for i, c in enumerate(report["components"]):
        if n >= 2 and c["largest_share"] >= SINGLE_DEMONSTRATION_SHARE:
            out.append({"code": "single_demonstration_component", "message": (
                f"component {i} draws {100 * c['largest_share']:.0f}% of its responsibility from demonstration "
                f"{c['largest_share_demonstration']}: it models that demonstration, not the task")})
        if c["condition"] > MAX_CONDITION or c["min_variance"] <= 10 * TPGMM_MIN_EIGENVALUE:
            out.append({"code": "near_singular_component", "message": (
                f"component {i} is near-singular (covariance condition number {c['condition']:.3g}, smallest "
                f"variance {c['min_variance']:.3g}): increase reg_covar or record more varied demonstrations")})
    if not report["converged"]:
        out.append({"code": "not_converged", "message": (
            f"EM stopped after {report['n_iter']} iterations before converging; increase reg_covar or decrease K")})
    return out


def load_demonstrations(path: str | os.PathLike) -> list[Demonstration]:
    """Demonstrations from a teleassist demonstration file (``.json``, ``.msgpack``) or a folder of them.

    A folder's files are read in name order; other files in it are ignored. Raises
    :class:`teleassist.demonstration_io.DemonstrationFormatError` naming the file and the field.
    """
    from teleassist.demonstration_io import (
        DemonstrationFormatError,
        demonstration_from_json,
        demonstration_from_msgpack,
    )

    readers = {".json": demonstration_from_json, ".msgpack": demonstration_from_msgpack}
    root = Path(path)
    if root.is_dir():
        files = sorted(p for p in root.iterdir() if p.suffix in readers and p.is_file())
        if not files:
            raise DemonstrationFormatError(f"{root}: no demonstration files (*.json, *.msgpack) in this folder")
    elif root.is_file():
        if root.suffix not in readers:
            raise DemonstrationFormatError(f"{root}: expected a .json or .msgpack demonstration file")
        files = [root]
    else:
        raise FileNotFoundError(f"{root}: no such file or folder")
    demos = []
    for file in files:
        try:
            demos.append(readers[file.suffix](file.read_bytes()))
        except DemonstrationFormatError as exc:
            raise DemonstrationFormatError(f"{file}: {exc}") from None
    return demos
