"""Compile the numba kernels into their disk cache, so that the first start of the services is fast.

Run once after installing (``make`` and the Dockerfile do): a cold cache costs one to four minutes of compilation
(45 s of CPU) at the fusion's start-up, longer than ``teleassist up`` waits for a service, and more at the first
training. Warmed here: the messages' checks (at import), the tick's kernels of the prewarmed spaces (as the
fusion's start-up runs them) and EM's (one short fit).
"""

from __future__ import annotations

import logging
import time
import warnings

import numpy as np

from teleassist.assist import AssistConfig
from teleassist.demonstrations import local_data
from teleassist.spaces import space_from_name
from teleassist.synthetic import pose_ndt_demonstrations
from teleassist.tpgmm import TPGMM
from teleassist_services.assistance_fusion.service import PREWARMED_SPACES
from teleassist_services.assistance_fusion.state import warm_kernels


def warm_em() -> None:
    """One short EM fit: the E-step, M-step and scoring kernels (they take the space as data, so one is enough)."""
    demos = pose_ndt_demonstrations(np.random.default_rng(0), 2)
    X_local, phase, _ = local_data(demos, ["surface"])
    with warnings.catch_warnings():  # two iterations do not converge, and need not
        warnings.simplefilter("ignore")
        TPGMM(space_from_name("pose"), n_components=2, max_iter=2, random_state=0).fit(X_local, phase)


if __name__ == "__main__":
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    log = logging.getLogger("warm_numba_cache")
    t0 = time.perf_counter()
    for name in PREWARMED_SPACES:
        warm_kernels(space_from_name(name), AssistConfig())
    t1 = time.perf_counter()
    warm_em()
    log.info("numba kernels cached: the tick's for %s in %.1f s, EM's in %.1f s", ", ".join(PREWARMED_SPACES),
             t1 - t0, time.perf_counter() - t1)
