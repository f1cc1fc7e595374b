"""operator-console: publishes the operator's command at a fixed rate and records teleoperation sessions.

Scripted (the default): a scripted operator or a trajectory file drives the arm, optionally recorded as a
demonstration and uploaded over REST. Web (``web=True``): a person teleoperates from a web page
(:mod:`teleassist_services.operator_console.web`). The two modes in detail: docs/design/services.md.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from pathlib import Path
from typing import Any, Literal

import numpy as np
import zenoh
from pydantic import Field, field_validator, model_validator

from teleassist import operator_scripts
from teleassist.demonstration_io import demonstration_from_json, demonstration_to_json
from teleassist.keys import Keys
from teleassist.messages import ArmState, FusionStatus, Health, OperatorCommand, Reference, TaskFrames
from teleassist.recorder import DemonstrationRecorder
from teleassist.robots import ROBOT_NAMES
from teleassist.service_kit import ServiceRuntime, UrdfArmSettings, setting
from teleassist.spaces import StateSpace, space_from_name
from teleassist.training_client import TrainingApiError, TrainingClient
from teleassist.transport import (
    Counters,
    LatestSlot,
    ZenohOptions,
    declare_health,
    publisher_latest,
    subscribe_latest,
)
from teleassist_services.operator_console.ingress import watching
from teleassist_services.operator_console.twin import HISTORY_S as TWIN_HISTORY_S
from teleassist_services.operator_console.twin import TWIN_COUNTERS, twin_runner

logger = logging.getLogger("teleassist.operator_console")
SERVICE = "operator-console"


_POSITIVE = {"gt": 0.0, "allow_inf_nan": False}
_MAGNITUDE = {"ge": 0.0, "allow_inf_nan": False}


def _flag(default: Any, help: str = "", **kwargs: Any) -> Any:
    """A setting with a flag and no environment variable."""
    return setting(default, help, env=False, **kwargs)


class Config(UrdfArmSettings):
    """Settings of the operator console: ``python -m teleassist_services.operator_console --help`` lists them."""

    zenoh: ZenohOptions = Field(default_factory=ZenohOptions)
    namespace: str = setting("default", "robot namespace of the keys")
    script: Literal[(*operator_scripts.SCRIPTS, "file")] = _flag("paper", "scripted operator (not with --web)")
    trajectory: str | None = _flag(None, 'JSON file {"t": [...], "commands": [[...], ...]} (script "file")')
    frame: str = _flag("surface", "task frame the scripts are relative to")
    rate_hz: float = _flag(100.0, "command rate, in Hz", **_POSITIVE)
    position_variance: float = _flag(1e-2, "the operator's Gaussian (inverse weight of the input), in m^2",
                                     **_POSITIVE)
    orientation_variance: float = _flag(1e-2, "the same for the orientation, in rad^2", **_POSITIVE)
    script_duration_s: float = _flag(8.0, "duration of the paper script, in s", **_POSITIVE)
    transition_s: float = _flag(1.5, "smooth move from the arm's pose to the script's start, in s", **_MAGNITUDE)
    settle_s: float = _flag(0.5, "the last command is held this long before the dead-man is released, in s",
                            **_MAGNITUDE)
    seed: int = _flag(0, "seed of the scripts")
    record: str | None = _flag(None, "record the session as a demonstration named NAME", metavar="NAME")
    record_rate_hz: float = _flag(100.0, "recording rate, in Hz", **_POSITIVE)
    upload_url: str | None = setting(None, "model-training base URL, e.g. http://127.0.0.1:8000; the API token "
                                     "comes from TELEASSIST_API_TOKEN", flag=("--upload-url", "--api-url"),
                                     env="TELEASSIST_API_URL")
    api_token: str | None = setting(None, flag=False, env="TELEASSIST_API_TOKEN", repr=False)
    output: str | None = _flag(None, "also write the recorded demonstration to this JSON file")
    wait_s: float = _flag(10.0, "how long to wait for the arm's state and frames, in s", **_MAGNITUDE)
    repeat: bool = _flag(False, "play the script again and again")
    status_period_s: float = _flag(1.0, flag=False, **_POSITIVE)
    duration_s: float | None = setting(None, "run this long, then exit 0, in s", default_text="until the script "
                                       "ends (web: until SIGTERM)", **_MAGNITUDE)
    # -- web mode ---------------------------------------------------------------------------------------------------
    web: bool = setting(False, "serve the operator's page (3D view, jogging, assistance, models, recording) instead "
                        "of playing a script")
    web_host: str = setting("127.0.0.1", "address the page is served on")
    web_port: int = setting(8080, "port of the page", ge=0, le=65535)
    robot: Literal[("auto", *ROBOT_NAMES)] = setting("auto", "3D view: auto picks it from the arm's state")
    twin: bool = setting(False, "run a twin of the arm beside the real one, under the same assistance, to show at "
                         "once where it takes the tool (the operator's site across a slow link; needs --robot)")
    linear_speed: float = _flag(0.1, "jog speed at full deflection, in m/s", **_MAGNITUDE)
    angular_speed: float = _flag(0.5, "jog speed at full deflection, in rad/s", **_MAGNITUDE)
    max_lead: float | None = _flag(0.25, "largest distance of the command's position from the arm's, in m (0: no "
                                   "leash)", **_MAGNITUDE)
    state_timeout_s: float = _flag(0.5, "an older arm state is stale: the dead-man is ignored, in s", **_POSITIVE)
    input_timeout_s: float = _flag(0.5, "a page's input older than this counts as a released dead-man, in s",
                                   **_POSITIVE)

    @field_validator("max_lead")
    @classmethod
    def _no_leash(cls, value: float | None) -> float | None:
        return value or None

    @model_validator(mode="after")
    def _check(self) -> Config:
        Keys(self.namespace)
        if self.web and "script" in self.model_fields_set:
            raise ValueError("--web and --script exclude each other: the page's operator is a person")
        if self.web and self.record:
            raise ValueError("--record is for scripted runs; on the page, record with its Record button")
        if self.twin and self.robot == "auto":
            raise ValueError("--twin needs the arm: give --robot (the robot site's arm-simulation's)")
        problem = self.urdf_problem(self.robot, self.robot == "urdf")
        if problem is not None:
            raise ValueError(problem)
        return self


def operator_covariance(space: StateSpace, config: Config) -> np.ndarray:
    """Diagonal covariance of the operator's Gaussian in tangent coordinates."""
    variances = []
    for part in space.parts:
        v = config.position_variance if part.kind == "R" else config.orientation_variance
        variances += [v] * part.n_tangent
    return np.diag(variances)


class Console:
    """The imperative shell: Zenoh in and out, the script's clock, recording and upload."""

    def __init__(self, config: Config, stop: threading.Event) -> None:
        self.config = config
        self.stop = stop
        self.keys = Keys(config.namespace)
        self.counters = Counters(["commands", "states_rejected", "frames_rejected", *TWIN_COUNTERS])
        self.states: LatestSlot[ArmState] = LatestSlot(ArmState)
        self.frames: LatestSlot[TaskFrames] = LatestSlot(TaskFrames)
        self.fusion: LatestSlot[FusionStatus] = LatestSlot(FusionStatus)
        self.references: LatestSlot[Reference] = LatestSlot(Reference)
        self.started = time.monotonic()
        self.phase = "waiting"
        self.twin = twin_runner(config, self.counters)

    def health(self) -> Health:
        counters = self.counters.snapshot()
        if self.twin is not None:
            counters |= self.twin.health_counters()
        return Health(service=SERVICE, status="ok", detail=self.phase, uptime_s=time.monotonic() - self.started,
                      counters=counters)

    def run(self, session: zenoh.Session) -> int:
        subs = [
            subscribe_latest(session, self.keys.arm_state, ArmState, self.states),
            subscribe_latest(session, self.keys.task_frames, TaskFrames, self.frames),
            subscribe_latest(session, self.keys.fusion_status, FusionStatus, self.fusion),
            subscribe_latest(session, self.keys.reference, Reference, self.references),
        ]
        publisher = publisher_latest(session, self.keys.operator_command)
        try:
            with declare_health(session, self.keys, SERVICE, self.health):
                while True:
                    rc = self._play(publisher)
                    if not self.config.repeat or self.stop.is_set():
                        return rc
                    self.stop.wait(1.0)
        finally:
            for s in subs:
                s.undeclare()
            publisher.undeclare()

    def _wait_inputs(self) -> tuple[ArmState, TaskFrames] | None:
        deadline = time.monotonic() + self.config.wait_s
        got = None
        while time.monotonic() < deadline and not self.stop.is_set():
            state, frames = self.states.peek(), self.frames.peek()
            if state is not None and frames is not None:
                got = state[0], frames[0]
                fusion = self.fusion.peek()
                if self.twin is None or self.twin.ready(fusion and fusion[0]):
                    return got
            time.sleep(0.01)
        if got is not None:
            logger.warning("the twin has not got the fusion's task model within %.1f s: it starts without it",
                           self.config.wait_s)
        return got

    def _play(self, publisher: zenoh.Publisher) -> int:
        cfg = self.config
        got = self._wait_inputs()
        if got is None:
            logger.error("no arm state and task frames on %s / %s within %.1f s: is arm-simulation running?",
                         self.keys.arm_state, self.keys.task_frames, cfg.wait_s)
            return 2
        state, frames = got
        space = space_from_name(state.space)
        if cfg.frame not in frames.names:
            logger.error("task frame %r is not published (frames: %s)", cfg.frame, frames.names)
            return 2
        surface = np.asarray(frames.poses[frames.names.index(cfg.frame)])
        try:
            t_script, commands = self._script(space, surface)
        except (ValueError, OSError) as exc:
            logger.error("cannot build the %r script: %s", cfg.script, exc)
            return 2
        covariance = operator_covariance(space, cfg)
        start = np.asarray(state.pose)
        logger.info("playing the %r script (%.1f s) on %s, %s space, frame %r at %s",
                    cfg.script, t_script[-1], self.keys.operator_command, space.name, cfg.frame,
                    np.round(surface, 3).tolist())
        recorder = DemonstrationRecorder(cfg.record, space, cfg.record_rate_hz) if cfg.record else None
        dt = 1.0 / cfg.rate_hz
        total = cfg.transition_s + t_script[-1] + cfg.settle_s
        seq = 0
        t0 = time.monotonic()
        next_t = t0
        next_status = t0
        while not self.stop.is_set():
            now = time.monotonic()
            elapsed = now - t0
            if elapsed > total:
                break
            if elapsed < cfg.transition_s:
                self.phase = "transition"
                alpha = 0.5 - 0.5 * np.cos(np.pi * elapsed / cfg.transition_s)
                command = space.exp(start, alpha * space.log(start, commands[0]))
            else:
                self.phase = "script"
                script_t = elapsed - cfg.transition_s
                command = operator_scripts.sample(t_script, commands, space, script_t)
                if recorder is not None and script_t <= t_script[-1]:
                    state_item, frames_item = self.states.peek(), self.frames.peek()
                    recorder.offer(script_t, state_item and state_item[0], frames_item and frames_item[0])
            publisher.put(OperatorCommand(
                seq=seq, space=space.name, pose=command, covariance=covariance, enabled=True, source=cfg.script,
            ).encode())
            seq += 1
            self.counters.increment("commands")
            self._twin_tick(now, True, command, covariance, seq - 1)
            if now >= next_status:
                self._log_status(elapsed, command)
                next_status += cfg.status_period_s
            next_t += dt
            if next_t < time.monotonic() - 5 * dt:
                next_t = time.monotonic()
            time.sleep(max(0.0, next_t - time.monotonic()))
        # Release the dead-man switch: the fusion holds the arm where it is.
        for _ in range(5):
            publisher.put(OperatorCommand(
                seq=seq, space=space.name, pose=command, covariance=covariance, enabled=False, source=cfg.script,
            ).encode())
            seq += 1
            self._twin_tick(time.monotonic(), False, command, covariance, seq - 1)
            time.sleep(dt)
        self.phase = "done"
        errors = None if self.twin is None else self.twin.errors()
        if errors is not None:
            logger.info("twin: position error RMS %.1f mm against the arm's (the delayed arm state shown: %.1f mm), "
                        "over %d arm states of the last %.0f s", 1e3 * errors[0], 1e3 * errors[1], errors[2],
                        TWIN_HISTORY_S)
        if self.stop.is_set():
            logger.info("stopped")
            return 0
        if recorder is not None:
            return self._finish_recording(recorder, space)
        return 0

    def _twin_tick(self, now: float, engaged: bool, command: np.ndarray, covariance: np.ndarray, seq: int) -> None:
        if self.twin is None:
            return
        state, frames, fusion, reference = (slot.peek() for slot in (self.states, self.frames, self.fusion,
                                                                      self.references))
        self.twin.on_tick(now, state and state[0], frames and frames[0], fusion and fusion[0], engaged, command,
                          covariance, seq, reference and reference[0])

    def _script(self, space: StateSpace, surface: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        cfg = self.config
        if cfg.script == "file":
            if not cfg.trajectory:
                raise ValueError("script 'file' needs --trajectory FILE")
            doc = json.loads(Path(cfg.trajectory).read_text())
            return operator_scripts.load_trajectory(doc["t"], doc["commands"], space)
        rng = np.random.default_rng(cfg.seed)
        kwargs = {"duration_s": cfg.script_duration_s} if cfg.script == "paper" else {}
        return operator_scripts.script(cfg.script, space, surface, rng, **kwargs)

    def _log_status(self, elapsed: float, command: np.ndarray) -> None:
        state, fusion, ref = self.states.peek(), self.fusion.peek(), self.references.peek()
        arm = np.round(state[0].pose, 3).tolist() if state else None
        status = f"{fusion[0].status_text or fusion[0].status}" if fusion else "no fusion status"
        authority = np.round(ref[0].authority, 2).tolist() if ref else None
        model = f"{ref[0].model_id}@{ref[0].model_version}" if ref and ref[0].model_id else "none"
        logger.info("t=%5.1fs %-10s command=%s arm=%s model=%s authority=%s fusion=%s", elapsed, self.phase,
                    np.round(command, 3).tolist(), arm, model, authority, status)

    def _finish_recording(self, recorder: DemonstrationRecorder, space: StateSpace) -> int:
        cfg = self.config
        try:
            demo = recorder.demonstration({"recorded_by": SERVICE, "script": cfg.script, "task_frame": cfg.frame})
        except ValueError as exc:
            logger.error("the recording is not a valid demonstration: %s", exc)
            return 3
        document = demonstration_to_json(demo)
        if cfg.output:
            Path(cfg.output).parent.mkdir(parents=True, exist_ok=True)
            Path(cfg.output).write_bytes(document)
            logger.info("wrote the demonstration %r (%d samples) to %s", demo.name, demo.n_samples, cfg.output)
        if cfg.upload_url:
            return upload_demonstration(cfg.upload_url, cfg.api_token, document)
        return 0


def upload_demonstration(url: str, token: str | None, document: bytes) -> int:
    """POST a demonstration (JSON) to model-training; 0 on success."""
    with TrainingClient(url, token, timeout_s=30.0) as client:
        try:
            public = client.upload_demonstration(document)
        except TrainingApiError as exc:
            logger.error("upload to %s refused: %s", url, exc)
            return 4
    logger.info("uploaded the demonstration: %s", public)
    return 0


def main(config: Config, *, stop: threading.Event | None = None) -> int:
    """Run the console until its script ends (web mode: until stopped), SIGINT/SIGTERM or ``config.duration_s``.

    Returns 0 on success; 2 no arm state or frames / bad script, 3 invalid recording, 4 upload refused (scripted);
    1 the web server could not start (web). Set ``stop`` to stop it from another thread.
    """
    if config.web:
        with ServiceRuntime(stop=stop) as runtime:
            from teleassist_services.operator_console.web import run_web  # viser, uvicorn: only for the web mode

            return run_web(config, runtime.stop)
    options = watching(config.zenoh, Keys(config.namespace), config.record_rate_hz)
    with ServiceRuntime(options, stop, duration_s=config.duration_s) as runtime:
        return Console(config, runtime.stop).run(runtime.session)


__all__ = ["SERVICE", "Config", "demonstration_from_json", "main", "operator_covariance",
           "upload_demonstration"]
