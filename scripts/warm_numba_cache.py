"""Compile the fusion's numba kernels into their disk cache, so that the first start of assistance-fusion is fast.

Run once after installing (``make`` and the Dockerfile do): a cold cache costs a minute or more of compilation
at the fusion's start-up, longer than ``teleassist up`` waits for a service.
"""

from __future__ import annotations

import logging
import time

from services.assistance_fusion.service import PREWARMED_SPACES
from services.assistance_fusion.state import warm_kernels
from teleassist.assist import AssistConfig
from teleassist.spaces import space_from_name

if __name__ == "__main__":
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    t0 = time.perf_counter()
    for name in PREWARMED_SPACES:
        warm_kernels(space_from_name(name), AssistConfig())
    logging.getLogger("warm_numba_cache").info("numba kernels of %s cached in %.1f s", ", ".join(PREWARMED_SPACES),
                                               time.perf_counter() - t0)
