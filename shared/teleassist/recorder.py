"""Recording a demonstration from the arm's messages, for the operator console's scripted and web modes.

:class:`DemonstrationRecorder` samples the newest ``ArmState`` and ``TaskFrames`` on a fixed grid. It keeps one
state space and one set of frames: a state of another space, a state already sampled, or frames other than the
first sample's are skipped. Not thread-safe: its caller's loop owns it.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from teleassist.demonstrations import Demonstration, make_demonstration
from teleassist.messages import ArmState, TaskFrames
from teleassist.spaces import StateSpace

__all__ = ["DemonstrationRecorder"]


class DemonstrationRecorder:
    """Samples ``(t, tool state, frame poses)`` at ``rate_hz`` for the demonstration ``name`` in ``space``.

    Parameters
    ----------
    name : str
        The demonstration's name.
    space : StateSpace
        The recording's space; states of another space are skipped.
    rate_hz : float
        Sample rate, in Hz.
    """

    def __init__(self, name: str, space: StateSpace, rate_hz: float) -> None:
        self.name = name
        self.space = space
        self.rate_hz = rate_hz
        self.period = 1.0 / rate_hz  # in s
        self.next_t = 0.0  # the next slot of the grid, in s
        self.t: list[float] = []
        self.X: list[np.ndarray] = []
        self.frame_poses: list[np.ndarray] = []
        self.frame_names: list[str] = []
        self.last_state_seq = -1

    @property
    def n_samples(self) -> int:
        return len(self.t)

    def offer(self, t: float, state: ArmState | None, frames: TaskFrames | None) -> bool:
        """Sample ``state`` and ``frames`` at time ``t`` (s) if a slot of the grid has come; whether it did."""
        # A tick a little early (loop jitter) still takes its slot.
        if (t + 0.5 * self.period < self.next_t or state is None or frames is None
                or state.space != self.space.name or state.seq == self.last_state_seq):
            return False
        if self.t and list(frames.names) != self.frame_names:
            return False  # the frames changed: keep the ones the recording started with
        self.last_state_seq = state.seq
        # The grid starts at the first sample; after a gap it restarts instead of sampling a burst to catch up.
        self.next_t = t + self.period if not self.t else max(self.next_t + self.period, t - 0.5 * self.period)
        self.frame_names = list(frames.names)
        self.t.append(t)
        self.X.append(np.array(state.pose))
        self.frame_poses.append(np.array(frames.poses))
        return True

    def demonstration(self, metadata: Mapping) -> Demonstration:
        """The recording as a validated demonstration.

        Raises
        ------
        ValueError
            With fewer than 2 samples, or what :func:`~teleassist.demonstrations.make_demonstration` refuses.
        """
        if len(self.t) < 2:
            raise ValueError(f"only {len(self.t)} samples were recorded: the arm published no state of the "
                             f"{self.space.name!r} space (or no task frames) meanwhile")
        poses = np.stack(self.frame_poses)  # (n_samples, n_frames, n_ambient)
        frames = {n: poses[:, i] for i, n in enumerate(self.frame_names)}
        return make_demonstration(self.space, np.array(self.t), np.stack(self.X), frames, self.name, metadata)
