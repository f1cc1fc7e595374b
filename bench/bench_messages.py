"""Cost of a message on the 1 kHz control path: decode + validate, encode, against the previous implementation.

Run: python bench/bench_messages.py            (about 20 s)
     python bench/bench_messages.py --rounds 3

Three cases in the pose space (the Baxter tasks): decode and validate an ``OperatorCommand`` (covariance 6 x 6:
symmetry and Cholesky), encode a ``Reference`` (pose, two 6 x 6 gains, authority), decode an ``ArmState`` (with 7
joint positions). The reference is ``teleassist.messages`` as it was before its fields were declared once
(commit ``BEFORE``, read with ``git show`` into a temporary file and imported from there), timed interleaved in the
same loop, on the same payloads; both must give the same bytes and the same fields. Every call is timed on its
own (``time.perf_counter_ns``). Goals, on the medians: decode + validate an ``OperatorCommand`` <= 5 us, encode a
``Reference`` <= 3 us; printed with p99 and max of both implementations, the ratio of the medians, the load
average (the machine is shared: compare ratios), and PASS or FAIL.
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from types import ModuleType

import numpy as np

from teleassist import messages

ROOT = Path(__file__).resolve().parent.parent
BEFORE = "8eace88"  # the last commit with the previous messages.py (one dataclass, _put_fields, _from_reader each)
GOALS_US = {"decode OperatorCommand": 5.0, "encode Reference": 3.0}  # on the median
N_CALLS = 2000  # timed calls per implementation and round


def load_before() -> ModuleType:
    """The previous ``teleassist.messages``, from git, as the module ``_messages_before``."""
    source = subprocess.run(["git", "-C", str(ROOT), "show", f"{BEFORE}:shared/teleassist/messages.py"],
                            check=True, capture_output=True, text=True).stdout
    with tempfile.TemporaryDirectory(prefix="bench-messages-") as tmp:
        path = Path(tmp) / "_messages_before.py"
        path.write_text(source)
        spec = importlib.util.spec_from_file_location("_messages_before", path)
        module = importlib.util.module_from_spec(spec)
        sys.modules["_messages_before"] = module
        spec.loader.exec_module(module)
    return module


def cases(module: ModuleType) -> dict[str, Callable[[], object]]:
    """The three timed calls with ``module``'s classes, on the same seeded content for both implementations."""
    rng = np.random.default_rng(0)
    q = rng.normal(size=4)
    pose = np.r_[0.4, -0.2, 0.3, q / np.linalg.norm(q)]
    A = rng.normal(size=(6, 6))
    covariance = A @ A.T + 6.0 * np.eye(6)
    covariance = 0.5 * (covariance + covariance.T)  # exactly symmetric, as the operator console sends it
    header = {"seq": 123_456, "stamp_ns": 1_766_000_000_000_000_000}
    command = module.OperatorCommand("pose", pose, covariance, source="spacemouse", **header).encode()
    reference = module.Reference("pose", pose, 100.0 * np.eye(6) + rng.normal(size=(6, 6)), 20.0 * np.eye(6),
                                 rng.uniform(size=6), model_id="baxter-ndt", model_version=3, status=0,
                                 command_seq=17, state_seq=41, **header)
    state = module.ArmState("pose", pose, rng.normal(size=6), status_text="", reference_seq=16,
                            joint_positions=rng.normal(size=7), boot_id="3f2a9c1e", **header).encode()
    return {
        "decode OperatorCommand": lambda: module.OperatorCommand.decode(command),
        "encode Reference": reference.encode,
        "decode ArmState": lambda: module.ArmState.decode(state),
    }


def check_same(new: dict[str, Callable[[], object]], old: dict[str, Callable[[], object]]) -> None:
    """Both implementations give the same bytes and the same fields."""
    assert new["encode Reference"]() == old["encode Reference"](), "the encoders differ"
    for name in ("decode OperatorCommand", "decode ArmState"):
        a, b = new[name](), old[name]()
        for key, value in vars(b).items():
            assert np.array_equal(getattr(a, key), value), (name, key)


def stats(values_ns: list[int]) -> str:
    us = np.asarray(values_ns) * 1e-3
    return f"median {np.median(us):6.2f}  p99 {np.percentile(us, 99):6.2f}  max {us.max():8.1f}"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=7)
    args = parser.parse_args()
    new, old = cases(messages), cases(load_before())
    check_same(new, old)
    times = {(impl, name): [] for impl in ("new", "before") for name in new}
    clock = time.perf_counter_ns
    for fn in (*new.values(), *old.values()):  # warm-up
        for _ in range(200):
            fn()
    for _ in range(args.rounds):
        for name in new:
            for impl, fn in (("new", new[name]), ("before", old[name])):
                samples = times[impl, name]
                for _ in range(N_CALLS):
                    t0 = clock()
                    fn()
                    samples.append(clock() - t0)
    print(f"messages, pose space, {args.rounds} rounds x {N_CALLS} calls, interleaved; in us; "
          f"load average {os.getloadavg()[0]:.2f}")
    ok = True
    for name in new:
        median_new = float(np.median(times["new", name])) * 1e-3
        median_old = float(np.median(times["before", name])) * 1e-3
        goal = GOALS_US.get(name)
        verdict = "" if goal is None else f"   goal <= {goal:.0f} us: {'PASS' if median_new <= goal else 'FAIL'}"
        ok &= goal is None or median_new <= goal
        print(f"\n{name}{verdict}")
        print(f"  now     {stats(times['new', name])}")
        print(f"  before  {stats(times['before', name])}   before / now {median_old / median_new:4.1f}x")
    print("\nPASS" if ok else "\nFAIL")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
