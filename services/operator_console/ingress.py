"""How fast the console takes the arm's 1 kHz streams.

The arm's state and the fused reference come at up to 1 kHz; the console needs far fewer (its status line, the 3D
view, recordings at ``record_rate_hz``). Zenoh's downsampling drops the rest on the way in, before any Python code
runs for them (:attr:`teleassist.transport.ZenohOptions.ingress_limits`): at 1 kHz each sample a Python callback
decodes costs about a tenth of a core.
"""

from __future__ import annotations

from dataclasses import replace

from teleassist.keys import Keys
from teleassist.transport import ZenohOptions

#: Arm states and references taken per second, at least (and at least twice the recording rate).
WATCH_RATE_HZ = 250.0


def watching(options: ZenohOptions, keys: Keys, record_rate_hz: float) -> ZenohOptions:
    """``options`` with ingress limits on ``keys.arm_state`` and ``keys.reference``."""
    rate = max(WATCH_RATE_HZ, 2.0 * record_rate_hz)
    return replace(options, ingress_limits=(*options.ingress_limits, (keys.arm_state, rate), (keys.reference, rate)))
