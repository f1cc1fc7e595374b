"""Start-up cost of each service: the CPU its import takes, and the router's and model-training's time to ready.

Run: python bench/bench_startup.py              (about 3 min on a loaded machine)
     python bench/bench_startup.py --rounds 3 --before 16c7bf8

The reference is the tree of commit ``--before`` (``git archive`` into a temporary folder), timed interleaved with
this checkout in the same loop, after one untimed round each (numba's caches filled). Per service and round: the
CPU time (user + system, of the child process) of ``python -c "import services.<name>.__main__"``; then the wall
time from the start of ``python -m teleassist_services.zenoh_router`` until its port accepts a connection, and of
``python -m
teleassist_services.model_training`` until ``/healthz`` answers. CPU time is what a loaded machine hides least. Goal:
the
router's import CPU at least 25 % below the reference (median); printed with p99 and max, the load average, and
PASS or FAIL.
"""

from __future__ import annotations

import argparse
import os
import resource
import socket
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np

from teleassist.timing import poll_until

ROOT = Path(__file__).resolve().parent.parent
SERVICES = ("zenoh_router", "model_training", "arm_simulation", "assistance_fusion", "operator_console")
GOAL_SERVICES, GOAL_CUT = ("zenoh_router",), 0.25
TOKEN = "bench-startup-token-0123456789"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def child_cpu_s(command: list[str], env: dict[str, str]) -> float:
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    subprocess.run(command, env=env, check=True, stdout=subprocess.DEVNULL, timeout=300)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def time_to_ready(command: list[str], env: dict[str, str], ready, cwd: str) -> float:
    start = time.perf_counter()
    process = subprocess.Popen(command, env=env, cwd=cwd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        poll_until(lambda: process.poll() is not None or ready(), 120.0, " ".join(command), interval_s=0.005)
        if process.poll() is not None:
            raise RuntimeError(f"{command} exited with {process.returncode}")
        return time.perf_counter() - start
    finally:
        process.terminate()
        process.wait(30)


def connects(port: int) -> bool:
    with socket.socket() as s:
        return s.connect_ex(("127.0.0.1", port)) == 0


def answers(url: str) -> bool:
    try:
        return httpx.get(url, timeout=1.0).status_code == 200
    except httpx.TransportError:
        return False


def one_round(tree: Path, scratch: str) -> dict[str, float]:
    env = {**os.environ, "PYTHONPATH": f"{tree}/shared:{tree}", "TELEASSIST_API_TOKEN": TOKEN,
           "TELEASSIST_DATA_DIR": scratch, "OPENBLAS_NUM_THREADS": "1"}
    out = {f"import {name}": child_cpu_s([sys.executable, "-c", f"import services.{name}.__main__"], env)
           for name in SERVICES}
    port = free_port()
    out["ready zenoh_router"] = time_to_ready([sys.executable, "-m", "teleassist_services.zenoh_router", "--listen",
                                               f"tcp/127.0.0.1:{port}"], env, lambda: connects(port), scratch)
    port, zport = free_port(), free_port()
    out["ready model_training"] = time_to_ready(
        [sys.executable, "-m", "teleassist_services.model_training", "--port", str(port), "--listen",
         f"tcp/127.0.0.1:{zport}",
         "--no-multicast-scouting"], env, lambda: answers(f"http://127.0.0.1:{port}/healthz"), scratch)
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--before", default="16c7bf8", help="the reference commit")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as before, tempfile.TemporaryDirectory() as scratch:
        archive = subprocess.run(["git", "-C", str(ROOT), "archive", args.before], check=True, capture_output=True)
        with tarfile.open(fileobj=__import__("io").BytesIO(archive.stdout)) as tar:
            tar.extractall(before, filter="data")
        trees = {"before": Path(before), "now": ROOT}
        results: dict[str, dict[str, list[float]]] = {label: {} for label in trees}
        for tree in trees.values():  # not timed: fills numba's caches and installs the shipped models
            one_round(tree, scratch)
        for _ in range(args.rounds):
            for label, tree in trees.items():  # interleaved: both see the same load
                for key, value in one_round(tree, scratch).items():
                    results[label].setdefault(key, []).append(value)
    print(f"load average {os.getloadavg()[0]:.1f} {os.getloadavg()[1]:.1f}, {args.rounds} rounds; seconds")
    print(f"{'':28} {'before median':>13} {'p99':>6} {'max':>6} {'now median':>11} {'p99':>6} {'max':>6} {'ratio':>6}")
    passed = True
    for key in results["now"]:
        stats = [(np.median(v), np.percentile(v, 99), max(v)) for v in (results["before"][key], results["now"][key])]
        ratio = stats[1][0] / stats[0][0]
        print(f"{key:28} {stats[0][0]:13.3f} {stats[0][1]:6.3f} {stats[0][2]:6.3f} {stats[1][0]:11.3f} "
              f"{stats[1][1]:6.3f} {stats[1][2]:6.3f} {ratio:6.2f}")
        if key.startswith("import") and key.split()[1] in GOAL_SERVICES:
            passed &= ratio <= 1.0 - GOAL_CUT
    print(f"goal: import CPU of {', '.join(GOAL_SERVICES)} at least {GOAL_CUT:.0%} below the reference: "
          f"{'PASS' if passed else 'FAIL'}")
    return 0 if passed else 1


if __name__ == "__main__":
    sys.exit(main())
