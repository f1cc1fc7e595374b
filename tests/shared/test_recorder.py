"""DemonstrationRecorder: the fixed grid, and what it skips (another space, a state sampled already, new frames)."""

from __future__ import annotations

import numpy as np
import pytest

from teleassist.messages import ArmState, TaskFrames
from teleassist.recorder import DemonstrationRecorder
from teleassist.spaces import PLANAR

SURFACE = np.array([0.5, 0.0, 0.0])


def state(seq: int, x: float = 0.1, space: str = "planar") -> ArmState:
    pose = np.array([x, 0.2, 0.3]) if space == "planar" else np.array([x, 0.2, 0.3, 1.0, 0.0, 0.0, 0.0])
    return ArmState(space, pose, np.zeros(3 if space == "planar" else 6), seq=seq)


def frames(*names: str) -> TaskFrames:
    return TaskFrames("planar", list(names), np.tile(SURFACE, (len(names), 1)))


def test_samples_on_the_grid_from_the_first_sample_and_builds_the_demonstration():
    recorder = DemonstrationRecorder("demo-1", PLANAR, rate_hz=10.0)
    times = [0.03, 0.06, 0.09, 0.14, 0.2, 0.23, 0.5, 0.51]
    kept = [recorder.offer(t, state(seq, x=t), frames("surface")) for seq, t in enumerate(times)]
    # 0.03 starts the grid (next slot 0.13); 0.09 is less than half a period early: it takes the slot; 0.2 takes
    # 0.23's; after the gap to 0.5 the grid restarts half a period back instead of sampling 0.33 and 0.43 in a burst.
    assert kept == [True, False, True, False, True, False, True, True]
    demo = recorder.demonstration({"source": "test"})
    assert demo.name == "demo-1" and demo.metadata["source"] == "test"
    np.testing.assert_array_equal(demo.t, [t for t, k in zip(times, kept, strict=True) if k])
    np.testing.assert_array_equal(demo.frames["surface"], np.tile(SURFACE, (demo.n_samples, 1)))


@pytest.mark.parametrize(("offered", "why"), [
    (lambda: (state(1, space="pose"), frames("surface")), "a state of another space"),
    (lambda: (state(0), frames("surface")), "the state sampled already"),
    (lambda: (state(1), frames("surface", "socket")), "frames other than the first sample's"),
    (lambda: (None, frames("surface")), "no state yet"),
    (lambda: (state(1), None), "no frames yet"),
])
def test_skips(offered, why):
    recorder = DemonstrationRecorder("demo", PLANAR, rate_hz=10.0)
    assert recorder.offer(0.0, state(0), frames("surface"))
    assert not recorder.offer(1.0, *offered()), why
    assert recorder.n_samples == 1


def test_fewer_than_two_samples_is_no_demonstration():
    recorder = DemonstrationRecorder("demo", PLANAR, rate_hz=10.0)
    recorder.offer(0.0, state(0, space="pose"), frames("surface"))
    with pytest.raises(ValueError, match=r"only 0 samples were recorded: the arm published no state of the 'planar' "
                                         r"space \(or no task frames\) meanwhile"):
        recorder.demonstration({})
