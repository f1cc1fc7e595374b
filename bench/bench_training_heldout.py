"""Held-out training benchmark: the defaults of ``teleassist.fit`` against an oracle, on tasks the models never saw.

Run: python bench/bench_training_heldout.py            (all tasks, 5 random states)
     python bench/bench_training_heldout.py --quick    (3 small tasks, 3 random states)
     python bench/bench_training_heldout.py --variants (other demonstration counts and seeds: valve 6/8/14, slot 10)

The tasks come from :mod:`teleassist.heldout_tasks` (surface constraints at 20/60/90 degrees, a two-frame valve,
a three-frame slot insertion, a planar angle wrap; 3 to 20 demonstrations, two noise levels), and every model is
scored there by the constraint itself at frame poses no demonstration used (median orientation error in degrees
over the constrained region; for goal tasks also the distance in mm of the goal component from the true goal).

For every task:

- **defaults**: ``teleassist.fit(demos, frames=..., inputs=..., outputs=..., random_state=s)`` for each state
  ``s``: the median error, the worst state and the spread (worst / best) between states;
- **oracle**: every fixed candidate, K in 1..8 x {the three time-based splits (``time``, ``time-end``, ``motion``),
  k-means++ from seeds 0..n-1}, fitted with
  ``teleassist.fit(..., n_components=K, init_params=init, n_init=1, random_state=seed)``, and the best of them by
  the ground truth (per metric);
- how the held-out log-likelihood criterion ranks the candidates the defaults scored, against the ground truth:
  the Spearman rank correlation between the criterion (higher is better) and the error (lower is better) of the
  same fixed candidates (1 = the criterion orders them as the truth does), and the truth rank of the candidate
  the criterion scored best.

Goal (issue 9): on every task the defaults' worst state is within 1.5x of the oracle's orientation error and the
spread between states is under 1.3x; on goal tasks the worst goal error is within max(1.5x oracle, 2 mm).
PASS or FAIL per task and overall. The fit time of the defaults is reported as median, p99 and max; BLAS runs
on one thread.
"""

from __future__ import annotations

import argparse
import math
import os
import time
import warnings
from dataclasses import dataclass, field

import numpy as np
from threadpoolctl import threadpool_limits

import teleassist
from teleassist import heldout_tasks as ht
from teleassist.model_file import TaskModel

ORACLE_K = range(1, 9)
RATIO_GOAL = 1.5  # the defaults' worst state against the oracle
SPREAD_GOAL = 1.3  # worst / best state of the defaults
GOAL_FLOOR_MM = 2.0  # a goal error below this passes whatever the oracle's


@dataclass
class TaskResult:
    name: str
    has_goal: bool
    oracle: dict = field(default_factory=dict)  # (K, init, seed) -> (orientation_deg, goal_mm)
    defaults: list[dict] = field(default_factory=list)
    fit_times_s: list[float] = field(default_factory=list)


def _score(task: ht.HeldoutTask, model: TaskModel) -> tuple[float, float | None]:
    mixture = (model.space, model.weights, model.means, model.covariances) if task.goal is not None else None
    s = ht.score(task, model.predict, mixture)
    return s.orientation_deg, s.goal_mm


def _fit(task: ht.HeldoutTask, **params) -> TaskModel:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return teleassist.fit(list(task.demos), frames=task.frame_names, inputs=task.inputs, outputs=task.outputs,
                              **params)


def run_task(task: ht.HeldoutTask, states: int, kmeans_seeds: int) -> TaskResult:
    result = TaskResult(task.name, task.goal is not None)
    for k in ORACLE_K:
        starts = [("time", None), ("time-end", None), ("motion", None)]
        starts += [("kmeans++", s) for s in range(kmeans_seeds)]
        for init, seed in starts:
            model = _fit(task, n_components=k, init_params=init, n_init=1, random_state=seed or 0)
            result.oracle[(k, init, seed)] = _score(task, model)
    for state in range(states):
        t0 = time.perf_counter()
        model = _fit(task, random_state=state)
        result.fit_times_s.append(time.perf_counter() - t0)
        report = model.training["report"]
        orientation, goal = _score(task, model)
        result.defaults.append({
            "state": state, "orientation_deg": orientation, "goal_mm": goal, "chosen": report["chosen"],
            "candidates": report["candidates"], "warnings": report["warnings"],
        })
    return result


def _spearman(a: list[float], b: list[float]) -> float:
    if len(a) < 3:
        return math.nan
    ra, rb = np.argsort(np.argsort(a)), np.argsort(np.argsort(b))
    return float(np.corrcoef(ra, rb)[0, 1])


def criterion_vs_truth(result: TaskResult, metric: int = 0) -> tuple[float, float]:
    """Median over states of (Spearman(criterion, -error), truth rank of the criterion's best candidate).

    ``metric``: 0 for the orientation error, 1 for the goal error.
    """
    rhos, ranks = [], []
    for run in result.defaults:
        crit, err = [], []
        for c in run["candidates"]:
            key = (c["n_components"], c["init"], c["seed"])
            if key in result.oracle and math.isfinite(c["score"]):
                crit.append(c["score"])
                err.append(-result.oracle[key][metric])
        if len(crit) >= 3:
            rhos.append(_spearman(crit, err))
            order = np.argsort(err)[::-1]  # best truth first
            ranks.append(int(np.where(order == int(np.argmax(crit)))[0][0]) + 1)
    return (float(np.median(rhos)) if rhos else math.nan, float(np.median(ranks)) if ranks else math.nan)


def _label(key: tuple) -> str:
    k, init, seed = key
    return f"K={k} {init}" + ("" if seed is None else f"#{seed}")


def _chosen(c: dict) -> str:
    return f"K={c['n_components']} {c['init']}" + ("" if c["seed"] is None else f"#{c['seed']}")


def summarise(result: TaskResult) -> dict:
    ori = np.array([r["orientation_deg"] for r in result.defaults])
    best_key = min(result.oracle, key=lambda key: result.oracle[key][0])
    out = {
        "task": result.name,
        "oracle_deg": result.oracle[best_key][0],
        "oracle_by": _label(best_key),
        "median_deg": float(np.median(ori)),
        "worst_deg": float(ori.max()),
        "spread": float(ori.max() / max(ori.min(), 1e-12)),
        "chosen": sorted({_chosen(r["chosen"]) for r in result.defaults}),
        "warnings": sorted({w if isinstance(w, str) else str(w.get("code", w)) for r in result.defaults
                            for w in r["warnings"]}),
    }
    ok = out["worst_deg"] <= RATIO_GOAL * out["oracle_deg"] and out["spread"] < SPREAD_GOAL
    if result.has_goal:
        goal = np.array([r["goal_mm"] for r in result.defaults])
        goal_key = min(result.oracle, key=lambda key: result.oracle[key][1])
        out.update(oracle_mm=result.oracle[goal_key][1], oracle_mm_by=_label(goal_key),
                   median_mm=float(np.median(goal)), worst_mm=float(goal.max()))
        ok = ok and out["worst_mm"] <= max(RATIO_GOAL * out["oracle_mm"], GOAL_FLOOR_MM)
    out["rho"], out["rank"] = criterion_vs_truth(result)
    if result.has_goal:
        out["rho_mm"], out["rank_mm"] = criterion_vs_truth(result, 1)
    # the oracle's top 3 by orientation, for choosing the defaults
    out["top3"] = [f"{_label(k)} {result.oracle[k][0]:.2f}" for k in sorted(result.oracle,
                                                                           key=lambda k: result.oracle[k][0])[:3]]
    out["pass"] = bool(ok)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="3 small tasks, 3 random states, 2 k-means++ seeds")
    parser.add_argument("--states", type=int, default=None, help="random states of the defaults (default 5)")
    parser.add_argument("--kmeans-seeds", type=int, default=None, help="k-means++ seeds per K in the oracle (3)")
    parser.add_argument("--variants", action="store_true", help="the variant suite (heldout_tasks.variant_suite)")
    parser.add_argument("--tasks", default=None, help="comma-separated task names (default: the whole suite)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the task suite")
    args = parser.parse_args()
    states = args.states if args.states is not None else (3 if args.quick else 5)
    kmeans_seeds = args.kmeans_seeds if args.kmeans_seeds is not None else (2 if args.quick else 3)
    specs = (ht.quick_suite(args.seed) if args.quick else ht.variant_suite(args.seed) if args.variants
             else ht.default_suite(args.seed))
    if args.tasks:
        wanted = set(args.tasks.split(","))
        unknown = wanted - {s.name for s in specs}
        if unknown:
            raise SystemExit(f"unknown task(s) {sorted(unknown)}; known: {[s.name for s in specs]}")
        specs = [s for s in specs if s.name in wanted]
    if states < 1 or kmeans_seeds < 0:
        raise SystemExit("--states must be >= 1 and --kmeans-seeds >= 0")
    print(f"goal: defaults' worst state <= {RATIO_GOAL}x the oracle's orientation error, spread (worst/best) < "
          f"{SPREAD_GOAL}x; goal tasks: worst goal error <= max({RATIO_GOAL}x oracle, {GOAL_FLOOR_MM} mm)")
    print(f"{states} random states, oracle K in {ORACLE_K.start}..{ORACLE_K.stop - 1} x (time, time-end, motion + "
          f"{kmeans_seeds} k-means++ seeds); load average {os.getloadavg()[0]:.2f}")
    _fit(ht.make_task(ht.quick_suite()[0]), n_components=2, init_params="time", n_init=1)  # compile the kernels
    rows, times = [], []
    for spec in specs:
        task = ht.make_task(spec)
        t0 = time.perf_counter()
        result = run_task(task, states, kmeans_seeds)
        row = summarise(result)
        rows.append(row)
        times.extend(result.fit_times_s)
        goal = (f" | goal mm: oracle {row['oracle_mm']:.2f} ({row['oracle_mm_by']}), defaults median "
                f"{row['median_mm']:.2f} worst {row['worst_mm']:.2f}, criterion vs truth rho {row['rho_mm']:.2f} "
                f"rank {row['rank_mm']:.0f}") if result.has_goal else ""
        print(f"{spec.name:15s} {len(task.demos):2d} demos {len(task.frame_names)} frames: oracle "
              f"{row['oracle_deg']:.2f} deg ({row['oracle_by']}), defaults median {row['median_deg']:.2f} worst "
              f"{row['worst_deg']:.2f} spread {row['spread']:.2f}{goal} | chosen {', '.join(row['chosen'])} | "
              f"criterion vs truth: rho {row['rho']:.2f}, its best is truth rank {row['rank']:.0f} | oracle top 3: "
              f"{'; '.join(row['top3'])} | {'PASS' if row['pass'] else 'FAIL'} ({time.perf_counter() - t0:.0f} s)",
              flush=True)
    t = np.array(times)
    print(f"default fit time: median {np.median(t):.2f} s, p99 {np.percentile(t, 99):.2f} s, max {t.max():.2f} s "
          f"({len(t)} fits)")
    print()
    print("| task | oracle deg (by) | defaults median / worst deg | spread | goal mm: oracle / worst | chosen | "
          "rho | verdict |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        goal = f"{r['oracle_mm']:.2f} / {r['worst_mm']:.2f}" if "oracle_mm" in r else "-"
        print(f"| {r['task']} | {r['oracle_deg']:.2f} ({r['oracle_by']}) | {r['median_deg']:.2f} / "
              f"{r['worst_deg']:.2f} | {r['spread']:.2f} | {goal} | {', '.join(r['chosen'])} | {r['rho']:.2f} | "
              f"{'PASS' if r['pass'] else 'FAIL'} |")
    overall = all(r["pass"] for r in rows)
    print(f"\noverall: {'PASS' if overall else 'FAIL'} ({sum(r['pass'] for r in rows)} of {len(rows)} tasks)")
    print(f"load average after: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    with threadpool_limits(1):
        main()
