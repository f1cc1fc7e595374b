"""teleassist.fit: held-out model selection, restarts, the fit report and its warnings, predict, loading files."""

from __future__ import annotations

import itertools
import re
from pathlib import Path

import numpy as np
import pytest
from scipy.stats import multivariate_normal

import teleassist
from teleassist import training
from teleassist.demonstration_io import DemonstrationFormatError, demonstration_to_json, demonstration_to_msgpack
from teleassist.demonstrations import make_demonstration
from teleassist.gmr import global_mixture, gmr
from teleassist.spaces import space_from_name
from teleassist.synthetic import planar_ndt_demonstrations
from teleassist.tpgmm import TPGMM

REPO = Path(__file__).resolve().parents[2]
E2 = space_from_name("euclidean-2")


def dwell_demonstrations(rng: np.random.Generator, centres: np.ndarray, n_demos: int, *, std: float = 0.02,
                         dwell_s: float = 1.0, rate_hz: float = 100.0, shift: float = 0.3) -> list:
    """Demonstrations that visit ``centres`` in order and dwell at each: the true K is ``len(centres)``.

    Each demonstration's frame sits at a different random offset, and the centres are fixed in that frame.
    """
    n = int(dwell_s * rate_hz)
    demos = []
    for i in range(n_demos):
        offset = rng.uniform(-shift, shift, size=2)
        local = np.concatenate([c + std * rng.standard_normal((n, 2)) for c in centres])
        t = np.arange(len(local)) / rate_hz
        frame = np.repeat(offset[None], len(local), axis=0)
        demos.append(make_demonstration(E2, t, local + offset, {"task": frame}, name=f"dwell-{i}"))
    return demos


def fit_e2(demos, **kwargs):
    return teleassist.fit(demos, frames=["task"], inputs=["x0"], outputs=["x1"], **kwargs)


CENTRES_3 = np.array([[0.0, 0.0], [1.0, 0.5], [2.0, -0.5]])


def test_held_out_selection_finds_the_true_number_of_components():
    demos = dwell_demonstrations(np.random.default_rng(0), CENTRES_3, 6)
    model = fit_e2(demos, background_weight=0.0)
    report = model.training["report"]
    assert report["chosen"]["n_components"] == 3, report["reason"]
    assert report["criterion"] == "heldout" and report["folds"] == "leave one demonstration out"
    assert not report["cap_hit"] and report["warnings"] == []
    # Every component is drawn from every demonstration (none models one demonstration).
    assert all(c["n_demonstrations"] == 6 for c in report["components"])
    # The fitted means are the centres (independent: the generator's own numbers).
    means = np.sort(model.means[0, :, 0])
    np.testing.assert_allclose(means, CENTRES_3[:, 0], atol=0.01)
    # Candidates K x starts, each with one score per left-out demonstration.
    assert {(c["n_components"], c["init"]) for c in report["candidates"]} >= {(k, i) for k in range(1, 6)
                                                                              for i in ("time", "kmeans++")}
    assert all(len(c["fold_scores"]) == 6 for c in report["candidates"])


def test_the_range_extends_while_the_best_k_sits_at_its_top_and_the_cap_is_reported():
    centres = np.stack([np.arange(7.0), np.where(np.arange(7) % 2, 0.5, -0.5)], axis=1)
    demos = dwell_demonstrations(np.random.default_rng(1), centres, 4, dwell_s=0.6)
    extended = fit_e2(demos, candidates=[1, 2, 3], background_weight=0.0)
    report = extended.training["report"]
    assert report["chosen"]["n_components"] == 7, report["reason"]
    assert max(c["n_components"] for c in report["candidates"]) >= 8 and not report["cap_hit"]

    capped = fit_e2(demos, candidates=[1, 2, 3], max_components=4, background_weight=0.0)
    report = capped.training["report"]
    assert report["chosen"]["n_components"] == 4 and report["cap_hit"]
    assert [w["code"] for w in report["warnings"]] == ["k_at_cap"]
    assert "K=4" in report["warnings"][0]["message"]


def test_bic_counts_correlated_samples_as_independent_and_held_out_does_not():
    # 100 Hz teleoperation-like samples of the planar task (two behaviours, near and far): BIC keeps finding
    # structure in the correlated samples, the held-out demonstrations do not.
    demos = planar_ndt_demonstrations(np.random.default_rng(2), 6)
    common = {"frames": ["surface"], "inputs": ["position"], "outputs": ["angle"], "max_components": 8,
              "background_weight": 0.0}
    bic = teleassist.fit(demos, criterion="bic", **common).training["report"]
    heldout = teleassist.fit(demos, **common).training["report"]
    assert heldout["chosen"]["n_components"] <= 3, heldout["reason"]
    assert bic["chosen"]["n_components"] >= heldout["chosen"]["n_components"] + 3, bic["reason"]


def test_a_single_short_demonstration_is_warned_about_and_fades_far_from_itself():
    demo = planar_ndt_demonstrations(np.random.default_rng(3), 1)[0]
    model = teleassist.fit([demo], frames=["surface"], inputs=["position"], outputs=["angle"])
    report = model.training["report"]
    assert report["folds"] == "3 time blocks of the only demonstration"
    codes = [w["code"] for w in report["warnings"]]
    assert "few_demonstrations" in codes
    assert "only 1 demonstration" in report["warnings"][codes.index("few_demonstrations")]["message"]
    # Held out in time blocks, one demonstration does not support a sharp model: the default is wide everywhere
    # and takes no more than a third of the angle from an operator of variance 1e-2 rad^2.
    surface, operator = np.zeros((1, 3)), 1e-2
    queries = np.array([[0.0, 0.01], [0.1, 0.3], [0.2, 0.9], [0.2, 2.0]])  # near ... 2 m up (the data: < 1 m)

    def authority(m):
        _, cov = m.predict(surface, queries)
        return operator / (operator + cov[:, 0, 0])

    assert np.all(authority(model) < 0.34), authority(model)
    # With K forced to 2 the near component is sharp; the default background component still hands the angle
    # back far from the demonstration, where the same fit without it keeps it.
    common = {"frames": ["surface"], "inputs": ["position"], "outputs": ["angle"], "n_components": 2}
    forced = authority(teleassist.fit([demo], **common))
    plain = authority(teleassist.fit([demo], **common, background_weight=0.0))
    assert forced[0] > 0.9 and forced[-1] < 0.1, forced
    assert plain[-1] > 0.9, plain


def test_a_component_fed_by_one_demonstration_is_recognised():
    rng = np.random.default_rng(4)
    demos = dwell_demonstrations(rng, CENTRES_3[:2], 5)
    # One more demonstration visits a place no other does.
    odd = dwell_demonstrations(rng, np.array([[0.0, 0.0], [1.0, 0.5], [4.0, 3.0]]), 1, shift=0.0)[0]
    model = fit_e2([*demos, odd], n_components=3, background_weight=0.0)
    warnings = model.training["report"]["warnings"]
    assert [w["code"] for w in warnings] == ["single_demonstration_component"], warnings
    assert re.search(r"draws (9\d|100)% of its responsibility from demonstration 5", warnings[0]["message"])


def test_a_near_singular_component_is_reported():
    rng = np.random.default_rng(5)
    demos = dwell_demonstrations(rng, CENTRES_3, 4)
    flat = [make_demonstration(E2, d.t, np.stack([d.X[:, 0], np.zeros(d.n_samples)], axis=1),
                               {"task": np.zeros((d.n_samples, 2))}) for d in demos]  # x1 never varies
    model = fit_e2(flat, n_components=3, reg_covar=0.0, background_weight=0.0)
    codes = [w["code"] for w in model.training["report"]["warnings"]]
    assert "near_singular_component" in codes


def test_a_fixed_k_still_chooses_among_its_starts_on_held_out_demonstrations():
    demos = dwell_demonstrations(np.random.default_rng(6), CENTRES_3, 5)
    model = fit_e2(demos, n_components=3, n_init=3, background_weight=0.0)
    report = model.training["report"]
    assert report["criterion"] == "fixed" and model.training["n_components_selection"] == {"criterion": "fixed"}
    assert [(c["init"], c["seed"]) for c in report["candidates"]] == [("time", None), ("time-end", None),
                                                                      ("kmeans++", 0), ("kmeans++", 1),
                                                                      ("kmeans++", 2)]
    best = max(report["candidates"], key=lambda c: c["score"])
    assert (report["chosen"]["init"], report["chosen"]["seed"]) == (best["init"], best["seed"])


def test_predict_is_the_frames_product_then_gmr():
    demos = planar_ndt_demonstrations(np.random.default_rng(7), 4)
    model = teleassist.fit(demos, frames=["surface"], inputs=["position"], outputs=["angle"], n_components=2,
                           init_params="time")
    frame = np.array([[0.3, -0.2, 0.7]])
    x = np.array([[0.1, 0.4], [0.5, 0.02]])
    mean, cov = model.predict(frame, x)
    mu, sigma = global_mixture(model.space, model.means, model.covariances, frame)
    expected = gmr(model.space, model.weights, mu, sigma, ("position",), ("angle",), x)
    np.testing.assert_allclose(mean, expected.mean, rtol=0, atol=1e-12)
    np.testing.assert_allclose(cov, expected.covariance, rtol=0, atol=1e-12)
    one_mean, one_cov = model.predict(frame, x[0])
    np.testing.assert_allclose(one_mean, mean[:1], atol=1e-12)
    np.testing.assert_allclose(one_cov, cov[:1], atol=1e-12)
    with pytest.raises(ValueError, match=r"frame_poses: expected shape \(1, 3\)"):
        model.predict(np.zeros((2, 3)), x)
    with pytest.raises(ValueError, match=r"x: expected shape \(2,\) or \(n_queries, 2\)"):
        model.predict(frame, np.zeros(3))


def test_predict_of_a_virtual_fixture_weighs_the_output_marginals_at_the_input():
    # Euclidean, one frame: responsibilities of the input marginal (scipy), then moment matching by hand.
    demos = dwell_demonstrations(np.random.default_rng(8), CENTRES_3, 4, std=0.1)
    model = teleassist.fit(demos, frames=["task"], inputs=["x0"], outputs=["x0", "x1"], n_components=3,
                           init_params="time", background_weight=0.0)
    frame = np.array([[0.5, -0.25]])
    x = np.array([[1.2], [0.3]])
    mean, cov = model.predict(frame, x)
    mu = model.means[0] + frame[0]
    sigma = model.covariances[0]
    for n, xn in enumerate(x):
        h = np.array([w * multivariate_normal(m[0], s[0, 0]).pdf(xn[0])
                      for w, m, s in zip(model.weights, mu, sigma, strict=True)])
        h /= h.sum()
        m_bar = h @ mu
        c = sum(hk * (sk + np.outer(mk - m_bar, mk - m_bar)) for hk, mk, sk in zip(h, mu, sigma, strict=True))
        np.testing.assert_allclose(mean[n], m_bar, atol=1e-10)
        np.testing.assert_allclose(cov[n], c, atol=1e-10)


def test_the_time_end_split_starts_em_from_a_short_last_part():
    # three dwells, the last one short (a goal held briefly): time-end's parts are 1.5, 1 and 0.5 thirds of the phase
    rng = np.random.default_rng(12)
    demos = []
    for i in range(4):
        durations = (rng.integers(90, 110), rng.integers(90, 110), rng.integers(40, 60))  # samples at 100 Hz
        local = np.concatenate([c + 0.02 * rng.standard_normal((n, 2)) for c, n in zip(CENTRES_3, durations,
                                                                                        strict=True)])
        offset = rng.uniform(-0.3, 0.3, size=2)
        demos.append(make_demonstration(E2, np.arange(len(local)) / 100.0, local + offset,
                                        {"task": np.repeat(offset[None], len(local), axis=0)}, name=f"end-{i}"))
    model = fit_e2(demos, n_components=3, init_params="time-end", n_init=1, background_weight=0.0)
    # independently: label each sample by hand, start EM from those groups' weights, means and covariances
    X = np.concatenate([d.X - d.frames["task"] for d in demos])  # the local data (a translation-only frame)
    phase = np.concatenate([(d.t - d.t[0]) / (d.t[-1] - d.t[0]) for d in demos])
    labels = np.select([phase < 1.5 / 3, phase < 2.5 / 3], [0, 1], 2)
    weights = np.bincount(labels) / len(labels)
    means = np.stack([X[labels == i].mean(axis=0) for i in range(3)])
    covs = np.stack([np.cov(X[labels == i].T, bias=True) + 1e-6 * np.eye(2) for i in range(3)])
    ref = TPGMM(E2, 3, weights_init=weights, means_init=means[None], covariances_init=covs[None]).fit(X[None], phase)
    np.testing.assert_allclose(model.weights, ref.weights_, atol=1e-6)
    np.testing.assert_allclose(model.means, ref.means_, atol=1e-6)
    np.testing.assert_allclose(model.covariances, ref.covariances_, atol=1e-6)
    # the short last part becomes the component of the end, centred on the last dwell
    np.testing.assert_allclose(model.means[0, 2], CENTRES_3[2], atol=0.01)


def test_the_motion_split_is_the_cheapest_cut_found_by_exhaustive_search():
    rng = np.random.default_rng(13)
    n = 24  # below MOTION_POINTS: every sample is a point of the programme
    phase = np.linspace(0.0, 1.0, n)
    log_speed = np.concatenate([rng.normal(1.0, 0.3, 10), rng.normal(-1.5, 0.3, 6), rng.normal(0.5, 0.3, 8)])
    feats = np.column_stack((phase, training.MOTION_SPEED_WEIGHT * log_speed))

    def cost(cuts: tuple[int, ...], k: int) -> float:
        spread = sum(float(((part - part.mean(axis=0)) ** 2).sum()) for part in np.split(feats, cuts))
        return spread + training.MOTION_CUT_WEIGHT / (12 * k**2) * n * float(np.sum(log_speed[list(cuts)]))

    for k in (1, 2, 3, 4):
        best = min(itertools.combinations(range(1, n), k - 1), key=lambda cuts: cost(cuts, k))
        expected = np.repeat(np.arange(k), np.diff([0, *best, n]))
        np.testing.assert_array_equal(training.motion_segments(phase, log_speed, k), expected)


def transit_then_dwell(rng: np.random.Generator, n_demos: int, move_s: float, dwell_s: float) -> list:
    """A straight move at constant speed (1 m over ``move_s``), then a dwell at its end, 1 mm noise, 100 Hz."""
    demos = []
    for i in range(n_demos):
        n_move, n_dwell = int(move_s * 100), int(dwell_s * 100)
        path = np.concatenate([np.linspace([0.0, 0.0], [1.0, 0.2], n_move), np.repeat([[1.0, 0.2]], n_dwell, 0)])
        offset = rng.uniform(-0.3, 0.3, size=2)
        X = path + 0.001 * rng.standard_normal(path.shape) + offset
        demos.append(make_demonstration(E2, np.arange(len(X)) / 100.0, X,
                                        {"task": np.repeat(offset[None], len(X), axis=0)}, name=f"dwell-{i}"))
    return demos


def motion_labels(demo, k: int) -> np.ndarray:
    X = (demo.X - demo.frames["task"])[None]
    groups = np.zeros(demo.n_samples, dtype=np.int64)
    log_speed = training.motion_log_speed(X, demo.t, groups, np.arange(2))
    return training.motion_segments((demo.t - demo.t[0]) / (demo.t[-1] - demo.t[0]), log_speed, k)


def test_the_motion_split_gives_a_dwell_a_part_of_its_own():
    rng = np.random.default_rng(14)
    for demo in transit_then_dwell(rng, 3, 2.0, 0.6):
        # K=2: the cut sits where the dwell begins (2.0 s; the speed window blurs it by half its 0.3 s)
        cut = demo.t[np.argmax(motion_labels(demo, 2) == 1)]
        assert abs(cut - 2.0) <= 0.5 * training.MOTION_WINDOW_S + 0.01, cut
    # with no change of speed, the equal time split (give or take the noise's speed minima: 3 % of the samples)
    for demo in transit_then_dwell(rng, 2, 3.0, 0.0):
        phase = (demo.t - demo.t[0]) / (demo.t[-1] - demo.t[0])
        equal = np.minimum((phase * 3).astype(int), 2)
        assert np.mean(motion_labels(demo, 3) != equal) <= 0.03


def test_the_motion_start_is_em_from_its_parts():
    demos = transit_then_dwell(np.random.default_rng(15), 4, 2.0, 0.6)
    model = fit_e2(demos, n_components=2, init_params="motion", n_init=1, background_weight=0.0)
    # independently: EM started from the weights, means and covariances of the parts of motion_segments
    X = np.concatenate([d.X - d.frames["task"] for d in demos])
    labels = np.concatenate([motion_labels(d, 2) for d in demos])
    weights = np.bincount(labels) / len(labels)
    means = np.stack([X[labels == i].mean(axis=0) for i in range(2)])
    covs = np.stack([np.cov(X[labels == i].T, bias=True) + 1e-6 * np.eye(2) for i in range(2)])
    ref = TPGMM(E2, 2, weights_init=weights, means_init=means[None], covariances_init=covs[None]).fit(X[None])
    np.testing.assert_allclose(model.weights, ref.weights_, atol=1e-6)
    np.testing.assert_allclose(model.means, ref.means_, atol=1e-6)
    np.testing.assert_allclose(model.covariances, ref.covariances_, atol=1e-6)
    np.testing.assert_allclose(model.means[0, 1], [1.0, 0.2], atol=0.005)  # the dwell's component


def test_a_new_demonstration_widens_each_frame_by_the_spread_between_demonstrations():
    # two frames: "task" fixed to the data, "other" somewhere else in every demonstration; one component
    rng = np.random.default_rng(16)
    demos = []
    for i in range(6):
        n = 80 + 10 * i
        offset, other = rng.uniform(-0.3, 0.3, size=2), rng.uniform(-1.0, 1.0, size=2)
        X = offset + 0.02 * rng.standard_normal((n, 2))
        demos.append(make_demonstration(E2, np.arange(n) / 100.0, X, {"task": np.repeat(offset[None], n, 0),
                                                                       "other": np.repeat(other[None], n, 0)}))
    model = teleassist.fit(demos, frames=["task", "other"], inputs=["x0"], outputs=["x1"], n_components=1,
                           init_params="time", background_weight=0.0)
    # independently: in each frame, the scatter of all samples plus (kappa - 1) times that of the demonstrations'
    # means weighted by their sample counts, kappa = n_eff / (n_eff - d - 1) with Kish's n_eff
    counts = np.array([d.n_samples for d in demos], dtype=float)
    p = counts / counts.sum()
    n_eff = 1.0 / np.sum(p**2)
    kappa = n_eff / (n_eff - 2 - 1)
    for j, frame in enumerate(["task", "other"]):
        local = [d.X - d.frames[frame] for d in demos]
        allx = np.concatenate(local)
        scatter = np.cov(allx.T, bias=True) + 1e-6 * np.eye(2)
        means = np.stack([x.mean(axis=0) for x in local])
        between = (means - p @ means).T @ np.diag(p) @ (means - p @ means)
        np.testing.assert_allclose(model.means[j, 0], allx.mean(axis=0), atol=1e-9)
        np.testing.assert_allclose(model.covariances[j, 0], scatter + (kappa - 1) * between, rtol=1e-6, atol=1e-12)
    # the frame the data does not follow widens the most: a new demonstration's "other" frame may be anywhere
    assert np.linalg.det(model.covariances[1, 0]) > 10 * np.linalg.det(model.covariances[0, 0])


def test_bad_arguments_get_a_clear_error():
    demos = dwell_demonstrations(np.random.default_rng(9), CENTRES_3, 2)
    for kwargs, match in (
        ({"criterion": "aic"}, "criterion must be 'heldout' or 'bic'"),
        ({"init_params": "random"}, "init_params must be 'time', 'time-end', 'motion', 'kmeans\\+\\+'"),
        ({"n_init": 0}, "n_init must be a positive integer"),
        ({"background_weight": 1.0}, r"background_weight must be in \[0, 1\)"),
        ({"candidates": [0, 1]}, r"candidates must be integers in \[1, 12\]"),
        ({"n_components": 99}, r"n_components must be an integer in \[1, 64\]"),
    ):
        with pytest.raises(ValueError, match=match):
            fit_e2(demos, **kwargs)
    with pytest.raises(ValueError, match="has no part 'x9'"):
        teleassist.fit(demos, frames=["task"], inputs=["x0"], outputs=["x9"])
    with pytest.raises(ValueError, match="at least one demonstration"):
        fit_e2([])


def test_load_demonstrations_reads_files_and_folders(tmp_path: Path):
    demos = planar_ndt_demonstrations(np.random.default_rng(10), 2)
    (tmp_path / "a.json").write_bytes(demonstration_to_json(demos[0]))
    (tmp_path / "b.msgpack").write_bytes(demonstration_to_msgpack(demos[1]))
    (tmp_path / "notes.txt").write_text("not a demonstration")
    loaded = teleassist.load_demonstrations(tmp_path)
    assert [d.name for d in loaded] == [demos[0].name, demos[1].name]
    np.testing.assert_array_equal(loaded[1].X, demos[1].X)
    assert teleassist.load_demonstrations(tmp_path / "a.json")[0].name == demos[0].name
    (tmp_path / "c.json").write_text('{"format": "something else"}')
    with pytest.raises(DemonstrationFormatError, match=r"c\.json: "):
        teleassist.load_demonstrations(tmp_path)
    with pytest.raises(FileNotFoundError, match="no such file or folder"):
        teleassist.load_demonstrations(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DemonstrationFormatError, match=r"no demonstration files"):
        teleassist.load_demonstrations(tmp_path / "empty")


def test_the_readme_example_runs(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    text = (REPO / "README.md").read_text()
    block = re.search(r"## Train in a notebook\n.*?```python\n(.*?)```", text, re.S)
    assert block, "README.md has no '## Train in a notebook' section with a python block"
    folder = tmp_path / "demonstrations"
    folder.mkdir()
    for i, demo in enumerate(planar_ndt_demonstrations(np.random.default_rng(11), 4)):
        (folder / f"{i}.json").write_bytes(demonstration_to_json(demo))
    monkeypatch.chdir(tmp_path)
    namespace: dict = {}
    exec(compile(block.group(1), "README.md", "exec"), namespace)
    mean, cov = namespace["mean"], namespace["cov"]
    assert mean.shape == (1, 1) and cov.shape == (1, 1, 1)
    assert abs(mean[0, 0] + np.pi / 2) < 0.05  # the planar task's near-surface angle, -pi/2 in the frame


def test_defaults_are_the_documented_ones():
    # docs/training.md states these; a change must be measured again (bench/bench_training_heldout.py).
    assert training.DEFAULT_INIT_PARAMS == ("time", "time-end", "kmeans++")
    assert training.DEFAULT_CANDIDATES == (1, 2, 3, 4, 5)
    doc = (REPO / "docs" / "training.md").read_text()
    assert f"n_init = {training.DEFAULT_N_INIT}" in doc
    assert f"background_weight = {training.DEFAULT_BACKGROUND_WEIGHT:g}" in doc
