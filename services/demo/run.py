"""``teleassist demo``: the paper's experiment end to end, through the real services.

It starts the stack, records demonstrations by scripted teleoperation, trains over REST, runs the operator without
and with assistance, and writes the report; a failed stage is a non-zero exit code and the reason. The stages:
``docs/design/demo-and-launcher.md``.
"""

from __future__ import annotations

import json
import logging
import secrets
import shutil
import socket
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import zenoh

from teleassist.keys import Keys
from teleassist.messages import (
    ArmState,
    FrameCommand,
    FusionStatus,
    MessageError,
    OperatorCommand,
    Reference,
    TaskFrames,
)
from teleassist.robots import make_robot
from teleassist.security import LAUNCHER, RECORDER
from teleassist.timing import poll_until
from teleassist.training_client import TrainingClient
from teleassist.transport import (
    LatestSlot,
    publisher_reliable,
    subscribe_latest,
    wait_for_subscribers,
    zenoh_config,
)
from teleassist_services.launcher import ProcessGroup, wait_ready
from teleassist_services.stack import (
    MODULES,
    TASK_OF_SCENARIO,
    StackSettings,
    UrdfSource,
    scenario_robot,
    service_commands,
)
from teleassist_services.zenoh_router.credentials import client_options, ensure_credentials

logger = logging.getLogger("teleassist.demo")

@dataclass(frozen=True)
class Task:
    """What a scenario's demo records, learns and reproduces.

    Time-based EM initialisation separates the demonstrations' phases (far and near, approach and insertion);
    k-means++ on the stacked data may split a few demonstrations along the surface instead.
    """

    space: str
    frames: tuple[str, ...]  # the model's task frames; the last is the one the left arm (or the line) carries
    input_parts: tuple[str, ...]
    output_parts: tuple[str, ...]
    expert: str  # operator-console scripts
    operator: str
    n_tests: int = 1  # frame poses not seen in training, each run without and with assistance
    n_demos: int = 6
    n_components: int = 2  # far and near; the plug task's approach, insertion and hold
    transition_s: float = 1.5  # the console's move from the arm's pose to the operator script's start
    console_args: tuple[str, ...] = ()

    @property
    def moved_frame(self) -> str:
        return self.frames[-1]


#: Arm states and references recorded per second during a run (both come at 1 kHz).
RECORD_RATE_HZ = 250.0

#: The task of each scenario (:data:`teleassist_services.stack.TASK_OF_SCENARIO`), the same on every robot that runs it.
TASK = {
    "planar-ndt": Task("planar", ("surface",), ("position",), ("angle",), "expert", "paper"),
    "ndt": Task("pose", ("surface",), ("position",), ("orientation",), "expert", "paper"),
    # The plug task's operator is stiffer in position (2 cm standard deviation) than the NDT default (10 cm):
    # demonstrations track the expert closely, and the fixture takes over where it is tighter than that.
    "plug": Task("pose", ("base", "socket"), ("position",), ("position", "orientation"), "plug-expert",
                 "plug-operator", n_tests=2, n_demos=8, n_components=3, transition_s=3.0,
                 console_args=("--frame", "socket", "--position-variance", "4e-4")),
}


class DemoError(RuntimeError):
    """A stage of the demo failed; the message says which and why."""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _decode(message_cls, sample: zenoh.Sample):
    try:
        return message_cls.decode(sample.payload.to_bytes())
    except MessageError as exc:
        logger.warning("dropped a malformed %s: %s", message_cls.__name__, exc)
        return None


@dataclass
class StreamRecorder:
    """Every state, command and reference of a run, in arrival order, timed by this process's monotonic clock."""

    t0: float = field(default_factory=time.monotonic)
    lock: threading.Lock = field(default_factory=threading.Lock)
    states: list[tuple[float, np.ndarray]] = field(default_factory=list)
    commands: list[tuple[float, np.ndarray]] = field(default_factory=list)
    references: list[tuple[float, np.ndarray, np.ndarray, int]] = field(default_factory=list)
    active: bool = False

    def on_state(self, sample: zenoh.Sample) -> None:
        if self.active:
            msg = _decode(ArmState, sample)
            if msg is None:
                return
            with self.lock:
                self.states.append((time.monotonic() - self.t0, np.array(msg.pose)))

    def on_command(self, sample: zenoh.Sample) -> None:
        if self.active:
            msg = _decode(OperatorCommand, sample)
            if msg is not None and msg.enabled:
                with self.lock:
                    self.commands.append((time.monotonic() - self.t0, np.array(msg.pose)))

    def on_reference(self, sample: zenoh.Sample) -> None:
        if self.active:
            msg = _decode(Reference, sample)
            if msg is None:
                return
            with self.lock:
                self.references.append((time.monotonic() - self.t0, np.array(msg.pose), np.array(msg.authority),
                                        int(msg.status)))

    def start(self) -> None:
        with self.lock:
            self.states.clear()
            self.commands.clear()
            self.references.clear()
            self.t0 = time.monotonic()
            self.active = True

    def save(self, path: Path, space: str, surface: np.ndarray, transition_s: float) -> None:
        """Write the run from the operator's first command on (the console's start-up is not part of it)."""
        self.active = False
        with self.lock:
            if self.commands:
                start = self.commands[0][0]
                self.states = [s for s in self.states if s[0] >= start]
                self.references = [r for r in self.references if r[0] >= start]
            if not (self.states and self.commands and self.references):
                raise DemoError(
                    f"the run recorded {len(self.states)} states, {len(self.commands)} commands and "
                    f"{len(self.references)} references: a service is not publishing"
                )
            path.parent.mkdir(parents=True, exist_ok=True)
            np.savez_compressed(
                path, space=np.array(space), surface=surface, transition_s=np.array(float(transition_s)),
                t_state=np.array([s[0] for s in self.states]), state=np.stack([s[1] for s in self.states]),
                t_command=np.array([c[0] for c in self.commands]), command=np.stack([c[1] for c in self.commands]),
                t_reference=np.array([r[0] for r in self.references]),
                reference=np.stack([r[1] for r in self.references]),
                authority=np.stack([r[2] for r in self.references]),
                reference_status=np.array([r[3] for r in self.references]),
            )


class Demo:
    """The running stack and the client side of the demo."""

    def __init__(self, scenario: str, out: Path, n_demos: int, seed: int, robot: str | None = None,
                 urdf: UrdfSource | None = None) -> None:
        self.scenario = scenario
        self.task_name = TASK_OF_SCENARIO[scenario]
        self.robot_name = scenario_robot(scenario, robot)
        self.out = out
        self.work = out / "work"
        self.n_demos = n_demos
        self.rng = np.random.default_rng(seed)
        self.seed = seed
        self.task = TASK[self.task_name]
        self.space = self.task.space
        self.token = secrets.token_urlsafe(24)
        api_port = free_port()
        self.settings = StackSettings(
            scenario=scenario, robot=robot, urdf=urdf, router_endpoint=f"tcp/127.0.0.1:{free_port()}",
            api_port=api_port,
            models_dir=str(self.work / "models"), data_dir=str(self.work / "demonstrations"),
            default_model=False, console=None, seed=seed, security_dir=str((self.work / "security").resolve()),
        )
        self.api = f"http://127.0.0.1:{api_port}"
        self.keys = Keys(self.settings.namespace)
        self.training = TrainingClient(self.api, self.token, self.settings.namespace, timeout_s=60.0)
        # only to draw reachable surface poses
        self.robot = make_robot(self.robot_name, **(urdf.kwargs() if urdf is not None else {}))

    # ---- stages ---------------------------------------------------------------------------------------------
    def run(self) -> int:
        if self.work.exists():
            shutil.rmtree(self.work)
        env = {"TELEASSIST_API_TOKEN": self.token, "TELEASSIST_API_URL": self.api}
        self.security = Path(self.settings.security_dir)  # logins for every service, the ACL on the router
        ensure_credentials(self.security, self.keys, [self.settings.router_endpoint])
        commands = service_commands(self.settings)
        with self.training, ProcessGroup(self.work / "logs", env=env) as group:
            self.group = group
            self._stage("start the services", lambda: self._start(group, commands))
            # A client of the router like the services, logged in as the recorder (it reads every stream and
            # moves the task frames), which records the 1 kHz streams at RECORD_RATE_HZ: Zenoh drops the rest
            # before any Python code runs for them.
            options = client_options(
                self.security, RECORDER, self.settings.router_endpoint,
                ingress_limits=((self.keys.arm_state, RECORD_RATE_HZ), (self.keys.reference, RECORD_RATE_HZ)),
            )
            with zenoh.open(zenoh_config(options)) as session:
                self._session(session)
                self._stage(f"record {self.n_demos} demonstrations by teleoperation", self._collect)
                model_id = self._stage("train the task model", self._train)
                for i in range(self.task.n_tests):
                    test_pose = self.robot.random_reachable_surface_pose(self.rng)
                    suffix = f"-{i}" if self.task.n_tests > 1 else ""
                    self._stage(f"run the operator without assistance{suffix}",
                                lambda p=test_pose, s=suffix: self._reproduce(f"unassisted{s}", p, None))
                    self._stage(f"run the operator with assistance{suffix}",
                                lambda p=test_pose, s=suffix: self._reproduce(f"assisted{s}", p, model_id))
        from teleassist_services.demo.plug_report import build_plug_report
        from teleassist_services.demo.report import build_report

        metrics, summary = self._stage("write the report", lambda: build_plug_report(self.out) if self.task_name
                                       == "plug" else build_report(self.out, self.scenario, self.robot_name))
        (self.out / "summary.txt").write_text(summary + "\n")
        logger.info("report in %s\n%s", self.out, summary)
        comparison = metrics["comparison"]
        verdicts = ("assistance_helps_final", "approach_free") if self.task_name == "plug" else (
            "assistance_helps_near", "operator_followed_far")
        if not all(comparison[v] for v in verdicts):
            logger.error("the assisted run did not behave as learned (see %s/metrics.json): %s", self.out, comparison)
            return 1
        return 0

    def _stage(self, what: str, fn):
        logger.info("== %s", what)
        t0 = time.monotonic()
        result = fn()
        logger.info("   done in %.1f s", time.monotonic() - t0)
        return result

    def _start(self, group: ProcessGroup, commands: dict[str, list[str]]) -> None:
        for name, argv in commands.items():
            group.start(name, MODULES[name], argv)
        wait_ready(group, self.settings.router_endpoint, self.keys, [n for n in commands if n != "zenoh-router"],
                   self.api, timeout_s=90.0,
                   zenoh_options=client_options(self.security, LAUNCHER, self.settings.router_endpoint))

    def _session(self, session: zenoh.Session) -> None:
        self.session = session
        self.frames: LatestSlot[TaskFrames] = LatestSlot(TaskFrames)
        self.fusion: LatestSlot[FusionStatus] = LatestSlot(FusionStatus)
        self.recorder = StreamRecorder()
        self.subscribers = [
            subscribe_latest(session, self.keys.task_frames, TaskFrames, self.frames),
            subscribe_latest(session, self.keys.fusion_status, FusionStatus, self.fusion),
            session.declare_subscriber(self.keys.arm_state, self.recorder.on_state),
            session.declare_subscriber(self.keys.operator_command, self.recorder.on_command),
            session.declare_subscriber(self.keys.reference, self.recorder.on_reference),
        ]
        self.frame_publisher = publisher_reliable(session, self.keys.frame_command)
        self.frame_seq = 0
        wait_for_subscribers(self.frame_publisher, timeout_s=5.0)

    def _move_surface(self, pose: np.ndarray, timeout_s: float = 15.0) -> np.ndarray:
        """Command the carried frame (surface or socket) to ``pose`` and wait until the arm shows it there, still."""
        self.frame_seq += 1  # receivers drop repeated sequence numbers
        name = self.task.moved_frame
        command = FrameCommand(seq=self.frame_seq, space=self.space, name=name, pose=pose).encode()
        seen = {"put": 0.0, "pose": None}

        def there() -> bool:
            if time.monotonic() - seen["put"] > 1.0:  # a put may be lost before the subscriber is known
                self.frame_publisher.put(command)
                seen["put"] = time.monotonic()
            got = self.frames.peek()
            if got is None:
                return False
            msg = got[0]
            if name not in msg.names:
                raise DemoError(f"the arm publishes no {name!r} frame (frames: {msg.names})")
            previous, seen["pose"] = seen["pose"], np.array(msg.poses[msg.names.index(name)])
            close = np.max(np.abs(seen["pose"][:3] - pose[:3])) < 5e-3
            return close and previous is not None and np.max(np.abs(seen["pose"] - previous)) < 1e-5

        poll_until(there, timeout_s, f"the {name} frame to rest at {np.round(pose, 3).tolist()}", interval_s=0.1)
        return seen["pose"]

    def _console(self, name: str, argv: list[str], timeout_s: float = 120.0, endpoint: str | None = None) -> None:
        """A scripted console connected to ``endpoint`` (default the stack's router; the link demo: the operator
        site's router, ``services/demo/link_run.py``)."""
        common = ["--namespace", self.settings.namespace, "--mode", "client", "--connect",
                  endpoint or self.settings.router_endpoint, "--no-multicast-scouting", "--credentials",
                  str(self.security / "operator-console" / "credentials"), *self.task.console_args]
        rc = self.group.run(name, MODULES["operator-console"], [*common, *argv], timeout_s)
        if rc != 0:
            log = (self.work / "logs" / f"{name}.log").read_text(errors="replace").splitlines()[-15:]
            raise DemoError(f"{name} exited with code {rc}:\n" + "\n".join(log))

    def _collect(self) -> None:
        self._set_active_model(None)
        (self.out / "demonstrations").mkdir(parents=True, exist_ok=True)
        for i in range(self.n_demos):
            surface = self._move_surface(self.robot.random_reachable_surface_pose(self.rng))
            out = self.out / "demonstrations" / f"demo-{i:02d}.json"
            self._console(f"operator-console-demo-{i:02d}", [
                "--script", self.task.expert, "--seed", str(self.seed * 1000 + i), "--record", f"demo-{i:02d}",
                "--upload-url", self.api, "--output", str(out),
            ])
            logger.info("   demonstration %d/%d recorded with the %s at %s", i + 1, self.n_demos,
                        self.task.moved_frame, np.round(surface, 3).tolist())

    def _train(self) -> str:
        ids = [d["id"] for d in self.training.demonstrations()]
        if len(ids) != self.n_demos:
            raise DemoError(f"model-training holds {len(ids)} demonstrations, expected {self.n_demos}")
        model_id = f"{self.scenario}-demo"
        job = self.training.train({
            "model_id": model_id, "demonstrations": ids, "frames": list(self.task.frames),
            "input_parts": list(self.task.input_parts), "output_parts": list(self.task.output_parts),
            "n_components": self.task.n_components, "init_params": "time", "random_state": self.seed,
        })

        def finished() -> dict | None:
            status = self.training.job(job["id"])
            if status["status"] == "failed":
                raise DemoError(f"training did not succeed: {status}")
            return status if status["status"] == "succeeded" else None

        status = poll_until(finished, 300.0, f"the training job {job['id']}", interval_s=0.5)
        (self.out / "model.json").write_bytes(self.training.model_document(model_id))
        logger.info("   trained %s: %s", model_id, json.dumps(status.get("result", {})))
        return model_id

    def _set_active_model(self, model_id: str | None) -> None:
        if model_id is None:
            self.training.clear_active_model()
        else:
            self.training.set_active_model(model_id)
        poll_until(lambda: (got := self.fusion.peek()) is not None and (got[0].model_id or None) == model_id, 15.0,
                   f"assistance-fusion to switch to model {model_id!r}", interval_s=0.1)

    def _reproduce(self, name: str, surface: np.ndarray, model_id: str | None) -> None:
        self._set_active_model(model_id)
        surface = self._move_surface(surface)
        self.recorder.start()
        self._console(f"operator-console-{name}", ["--script", self.task.operator, "--transition-s",
                                                   str(self.task.transition_s)])
        self.recorder.save(self.out / "runs" / f"{name}.npz", self.space, surface, self.task.transition_s)


def run_demo(scenario: str, out: Path, *, n_demos: int | None = None, seed: int = 0, robot: str | None = None,
             urdf: UrdfSource | None = None) -> int:
    """Run the demo of ``scenario`` on ``robot`` (None: the scenario's; ``"urdf"`` takes ``urdf``), ``n_demos`` by
    default the task's :attr:`Task.n_demos`; 0 on success, 2 for a scenario the robot does not run, 1 with the
    reason logged if a stage failed."""
    try:
        if (robot == "urdf") != (urdf is not None):
            raise ValueError("--robot urdf needs --urdf PATH and --tool-frame NAME (and only it takes them)")
        scenario_robot(scenario, robot)
        n_demos = TASK[TASK_OF_SCENARIO[scenario]].n_demos if n_demos is None else n_demos
        demo = Demo(scenario, out, n_demos, seed, robot, urdf)  # builds the robot: a URDF that does not load
    except ValueError as exc:
        logger.error("%s", exc)
        return 2
    try:
        return demo.run()
    except (RuntimeError, TimeoutError) as exc:  # DemoError, TrainingApiError, the launcher's readiness errors
        logger.error("demo failed: %s", exc)
        return 1
