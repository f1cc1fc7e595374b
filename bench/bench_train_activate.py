"""Upload ten demonstrations, train with the default request, make the model active: the time a user waits.

Run: python bench/bench_train_activate.py             (7 rounds, about a minute)
     python bench/bench_train_activate.py --rounds 3

A real model-training service (``python -m teleassist_services.model_training``, its own Zenoh peer on a free loopback
port,
multicast scouting off, BLAS on one thread) in a temporary directory. Each round, over its REST API with the API
token:

- **default**: upload ten two-frame plug demonstrations (``teleassist.synthetic.plug_demonstrations``, a new seed
  every round), ``POST /training-jobs`` with only what the request needs (frames, parts: K and the initialisation
  chosen on held-out demonstrations), follow the job every 10 ms until it succeeds, ``PUT`` the new version active;
- **reference**, interleaved in the same loop: the same with ``n_components=3``, ``init_params="time"``,
  ``n_init=1`` (one fit, no selection: what a training cost before K was chosen on held-out demonstrations).

Timed from the first upload to the answer of the ``PUT``. Goal: the default's max at or under 3.0 s; printed with
median, p99 and max of both, and PASS or FAIL.
"""

from __future__ import annotations

import argparse
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np

from teleassist.demonstration_io import demonstration_to_json
from teleassist.synthetic import plug_demonstrations

REPO = Path(__file__).resolve().parents[1]
GOAL_S = 3.0
TOKEN = "bench-train-activate-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
N_DEMOS = 10
NAMESPACE = "bench"
REQUEST = {"frames": ["base", "socket"], "input_parts": ["position"], "output_parts": ["position", "orientation"]}
REFERENCE = {"n_components": 3, "init_params": "time", "n_init": 1}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start(root: Path) -> tuple[subprocess.Popen, str]:
    api_port, zenoh_port = _free_port(), _free_port()
    env = {**os.environ, "TELEASSIST_API_TOKEN": TOKEN, "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1",
           "PYTHONPATH": os.pathsep.join([str(REPO / "shared"), str(REPO), os.environ.get("PYTHONPATH", "")])}
    cmd = [sys.executable, "-m", "teleassist_services.model_training", "--namespace", NAMESPACE, "--port",
           str(api_port),
           "--models-dir", str(root / "models"), "--data-dir", str(root / "data"), "--log-level", "WARNING",
           "--mode", "peer", "--listen", f"tcp/127.0.0.1:{zenoh_port}", "--no-multicast-scouting"]
    process = subprocess.Popen(cmd, env=env, cwd=root)
    url = f"http://127.0.0.1:{api_port}"
    deadline = time.monotonic() + 60.0
    while time.monotonic() < deadline:
        if process.poll() is not None:
            raise SystemExit(f"model-training exited with {process.returncode}")
        try:
            if httpx.get(url + "/healthz", timeout=1.0).status_code == 200:
                return process, url
        except httpx.HTTPError:
            pass
        time.sleep(0.1)
    process.kill()
    raise SystemExit("model-training did not come up within 60 s")


def one_round(http: httpx.Client, seed: int, model_id: str, extra: dict) -> tuple[float, dict]:
    documents = [demonstration_to_json(d) for d in plug_demonstrations(np.random.default_rng(seed), N_DEMOS)]
    t0 = time.perf_counter()
    ids = []
    for document in documents:
        response = http.post("/api/v1/demonstrations", content=document, headers={"Content-Type": "application/json"})
        response.raise_for_status()
        ids.append(response.json()["id"])
    body = {"model_id": model_id, "demonstrations": ids, **REQUEST, **extra}
    response = http.post("/api/v1/training-jobs", json=body)
    response.raise_for_status()
    job_id = response.json()["id"]
    while True:
        job = http.get(f"/api/v1/training-jobs/{job_id}").json()
        if job["status"] == "succeeded":
            break
        if job["status"] == "failed":
            raise SystemExit(f"training failed: {job['message']}")
        time.sleep(0.01)
    response = http.put(f"/api/v1/robots/{NAMESPACE}/active-model",
                        json={"model_id": model_id, "version": job["model_version"]})
    response.raise_for_status()
    return time.perf_counter() - t0, job["result"]


def _stats(values: list[float]) -> str:
    a = np.asarray(values)
    return f"median {np.median(a):.2f} s, p99 {np.percentile(a, 99):.2f} s, max {a.max():.2f} s"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=7)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench-train-") as tmp:
        process, url = _start(Path(tmp))
        try:
            times: dict[str, list[float]] = {"default": [], "reference": []}
            chosen = []
            with httpx.Client(base_url=url, headers=AUTH, timeout=60.0) as http:
                for i in range(args.rounds):
                    for kind, extra in (("default", {}), ("reference", REFERENCE)):
                        elapsed, result = one_round(http, 1000 + i, f"{kind}-{i}", extra)
                        times[kind].append(elapsed)
                        if kind == "default":
                            chosen.append(result["n_components"])
                        print(f"round {i} {kind:9s} {elapsed:.2f} s  K={result['n_components']} "
                              f"({result['criterion']}, {len(result['warnings'])} warnings)", flush=True)
        finally:
            process.terminate()
            process.wait(timeout=30)
    print(f"\ngoal: upload {N_DEMOS} demonstrations -> trained (default request) -> active, max <= {GOAL_S:.1f} s; "
          f"load average {os.getloadavg()[0]:.2f}")
    print(f"default   ({args.rounds} rounds): {_stats(times['default'])}; K chosen {sorted(set(chosen))}")
    print(f"reference ({args.rounds} rounds): {_stats(times['reference'])} (K=3, one fit, no selection)")
    ratio = np.median(times["default"]) / np.median(times["reference"])
    print(f"default / reference (medians): {ratio:.1f}x")
    ok = max(times["default"]) <= GOAL_S
    print("PASS" if ok else "FAIL")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
