"""``teleassist demo --link-latency S``: the paper's experiment with the operator across a slow link.

Two sites (docs/sites.md): the robot's router with arm-simulation, assistance-fusion and model-training; the
operator's router, joined to it through the link emulator (``python -m teleassist_services.demo.link_run``: the relay
as a
process of its own); the scripted operator at the operator site. The demonstrations are recorded at the robot site,
the runs (unassisted, assisted, assisted with a cut) across the link, once per latency; each latency gets the usual
report plus ``link.json`` and ``fig_link_cut.png``.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import logging
import math
import os
import re
import shutil
import signal
import sys
import threading
import time
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import zenoh

from teleassist.link import LinkProfile
from teleassist.messages import ArmState, MessageError, StatusCode
from teleassist.security import RECORDER
from teleassist.timing import poll_until
from teleassist_services.demo.run import RECORD_RATE_HZ, TASK, TASK_OF_SCENARIO, Demo, DemoError, free_port
from teleassist_services.launcher import ProcessGroup
from teleassist_services.link_emulator import LinkEmulator
from teleassist_services.stack import MODULES, SITES, service_commands
from teleassist_services.zenoh_router.credentials import client_options, ensure_credentials

logger = logging.getLogger("teleassist.demo")

SCENARIOS = ("planar-ndt", "baxter-ndt")  # the paper's operator (the plug task has its own runs)
CUT_S = 2.0  # the cut in the third run, in s
COMMAND_AGE_MARGIN_S = 0.5  # commands this much older than the link's delay still count as fresh, in s
CUT_AFTER_S = 3.0  # it begins this long after the operator's first command reached the robot, in s
AFTER_RESUME_S = 6.0  # the cut run goes on this long after the commands reach the robot again, in s
RESUME_WINDOW_S = 1.0  # the resume's speed is the tool's largest in this long after the commands return, in s
SPEED_WINDOW_S = 0.1  # tool speeds are differences over this window (states are timed on arrival), in s
STATUS_PERIOD_S = 0.2  # the relay process rewrites its status file this often, in s
PROBE_RATE_HZ = 20.0  # arm states a second the operator site's probe takes
#: The console's last line of a script with ``--twin`` (teleassist_services.operator_console.service).
TWIN_LINE = re.compile(r"twin: position error RMS ([0-9.]+) mm against the arm's \(the delayed arm state shown: "
                       r"([0-9.]+) mm\), over ([0-9]+) arm states")
MODEL_SWITCH_S = 90.0  # the longest wait for the fusion to load a model, in s


class _Link(LinkEmulator):
    """The relay, with a cut on demand (the same reset and refusal as a scheduled one)."""

    cuts_done: list[tuple[float, float]]  # (start, end) of each cut on demand, monotonic s (the machine's clock)

    async def cut(self, duration_s: float) -> None:
        start = time.monotonic()
        logger.warning("link cut for %.1f s", duration_s)
        self._close(reset=True)
        await asyncio.sleep(duration_s)
        await self._open()
        self.cuts_done.append((start, time.monotonic()))
        logger.warning("link up again")


def relay_main(profile: LinkProfile, upstream_port: int, port: int, status: Path) -> int:
    """The relay as a process of its own (a busy demo process would delay what it relays): SIGUSR1 cuts the link
    for CUT_S; ``status`` (JSON, rewritten every STATUS_PERIOD_S) holds the bytes delivered and the cuts done."""

    async def serve() -> None:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        async with _Link(profile, ("127.0.0.1", upstream_port), ("127.0.0.1", port)) as link:
            link.cuts_done = []
            cuts: list[asyncio.Task[None]] = []
            loop.add_signal_handler(signal.SIGUSR1, lambda: cuts.append(loop.create_task(link.cut(CUT_S))))
            while not stop.is_set():
                counters = link.counters()
                doc = {"operator_to_robot_bytes": counters.forward.bytes_out,
                       "robot_to_operator_bytes": counters.back.bytes_out, "t": time.monotonic(),
                       "cuts": link.cuts_done}
                tmp = status.with_suffix(".tmp")
                tmp.write_text(json.dumps(doc))
                tmp.replace(status)
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(stop.wait(), STATUS_PERIOD_S)

    try:
        asyncio.run(serve())
    except OSError as exc:
        logger.error("the link cannot listen on port %d: %s", port, exc)
        return 2
    return 0


class LinkProcess:
    """:func:`relay_main` in a child of the demo's process group, one profile at a time, on a fixed port."""

    def __init__(self, group: ProcessGroup, upstream_port: int, port: int, folder: Path) -> None:
        self.group = group
        self.upstream_port = upstream_port
        self.port = port
        self.status = folder / "link-status.json"
        self.process = None

    def start(self, profile: LinkProfile) -> None:
        self.status.unlink(missing_ok=True)
        self.process = self.group.start(f"link-{profile.delay_s:g}", "teleassist_services.demo.link_run", [
            "--upstream", str(self.upstream_port), "--port", str(self.port), "--delay-s", str(profile.delay_s),
            "--jitter-s", str(profile.jitter_s), "--seed", str(profile.seed), "--status", str(self.status)])
        poll_until(lambda: self.status.exists() or self.process.popen.poll() is not None, 60.0,
                   "the link to listen", interval_s=0.05)
        if self.process.popen.poll() is not None:
            raise DemoError(f"the link emulator exited with code {self.process.popen.returncode} (see its log)")

    def stop(self) -> None:
        if self.process is not None:
            self.group.stop_one(self.process)
            self.group.processes.remove(self.process)
            self.process = None

    def read(self) -> dict:
        for _ in range(100):
            with contextlib.suppress(OSError, ValueError):
                return json.loads(self.status.read_text())
            time.sleep(0.01)
        raise DemoError(f"the link's status file {self.status} is unreadable")

    def cut(self) -> tuple[float, float]:
        """Cut the link for CUT_S; its (start, end), monotonic s."""
        done = len(self.read()["cuts"])
        os.kill(self.process.popen.pid, signal.SIGUSR1)
        cuts = poll_until(lambda: (c := self.read()["cuts"])[done:] and c, CUT_S + 10.0, "the cut to end",
                          interval_s=0.05)
        return tuple(cuts[done])

    def bytes_out(self) -> tuple[int, int]:
        """Bytes delivered so far (operator -> robot, robot -> operator)."""
        doc = self.read()
        return doc["operator_to_robot_bytes"], doc["robot_to_operator_bytes"]


class ArmProbe:
    """The arm state as the operator site sees it: the newest one and how old each was on arrival."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.last_arrival = -math.inf  # monotonic s
        self.ages: list[float] = []  # s, from the arm's stamp (wall clock, one machine) to the arrival

    def on_state(self, sample: zenoh.Sample) -> None:
        try:
            state = ArmState.decode(sample.payload.to_bytes())
        except MessageError:
            return
        with self.lock:
            self.last_arrival = time.monotonic()
            self.ages.append(time.time_ns() * 1e-9 - state.stamp_ns * 1e-9)

    def take_ages(self) -> list[float]:
        with self.lock:
            ages, self.ages = self.ages, []
        return ages


class LinkDemo(Demo):
    """The demo with the operator at the other end of :class:`LinkProcess`'s link, one profile after another."""

    def __init__(self, scenario: str, out: Path, n_demos: int, seed: int, profiles: list[LinkProfile],
                 rate_hz: float | None = None) -> None:
        super().__init__(scenario, out, n_demos, seed)
        self.settings = replace(self.settings, site="robot")
        self.profiles = profiles
        self.rate_hz = rate_hz
        self.operator_endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.link_port = free_port()

    def run(self) -> int:
        if self.work.exists():
            shutil.rmtree(self.work)
        # The paper's operator is late but steady: the fusion executes commands as old as the slowest link's
        # delay (plus its jitter and COMMAND_AGE_MARGIN_S), and holds on older ones (docs/freshness.md).
        max_age_s = max(p.delay_s + p.jitter_s for p in self.profiles) + COMMAND_AGE_MARGIN_S
        env = {"TELEASSIST_API_TOKEN": self.token, "TELEASSIST_API_URL": self.api,
               "TELEASSIST_MAX_COMMAND_AGE_S": f"{max_age_s:g}"}
        self.security = Path(self.settings.security_dir)
        ensure_credentials(self.security, self.keys, [self.settings.router_endpoint],
                           operator_site=SITES["operator"], peer_router=None)
        ensure_credentials(self.security, self.keys, [self.operator_endpoint], operator_site=SITES["operator"],
                           peer_router=f"tcp/127.0.0.1:{self.link_port}")
        operator_router = service_commands(replace(self.settings, site="operator",
                                                   router_endpoint=self.operator_endpoint))["zenoh-router"]
        robot_port = int(self.settings.router_endpoint.rsplit(":", 1)[1])
        self.probe = ArmProbe()
        results = []
        with self.training, ProcessGroup(self.work / "logs", env=env) as group:
            self.group = group
            self.link = LinkProcess(group, robot_port, self.link_port, self.work)
            self._stage("start the robot site", lambda: self._start(group, service_commands(self.settings)))
            group.start("operator-router", MODULES["zenoh-router"], operator_router)
            # The recorder at the robot site (what the arm did, the commands as they reached it) and, at the
            # operator site, a probe of the arm state's delay (at PROBE_RATE_HZ).
            with zenoh.open(self._zenoh(self.settings.router_endpoint, RECORDER, RECORD_RATE_HZ)) as session, \
                    zenoh.open(self._zenoh(self.operator_endpoint, "operator-console", PROBE_RATE_HZ)) as operator:
                self._session(session)
                probe = operator.declare_subscriber(self.keys.arm_state, self.probe.on_state)
                self._stage(f"record {self.n_demos} demonstrations at the robot site", self._collect)
                model_id = self._stage("train the task model", self._train)
                test_pose = self.robot.random_reachable_surface_pose(self.rng)
                for profile in self.profiles:
                    results.append(self._stage(f"the runs across a link of {profile.delay_s:g} s",
                                               lambda p=profile: self._link_runs(p, model_id, test_pose)))
                probe.undeclare()
        return self._verdict(results)

    def _set_active_model(self, model_id: str | None) -> None:
        """Demo's, with a longer wait: on a loaded machine the fusion may take more than 15 s to build a model."""
        if model_id is None:
            self.training.clear_active_model()
        else:
            self.training.set_active_model(model_id)
        poll_until(lambda: (got := self.fusion.peek()) is not None and (got[0].model_id or None) == model_id,
                   MODEL_SWITCH_S, f"assistance-fusion to switch to model {model_id!r}", interval_s=0.1)

    def _zenoh(self, endpoint: str, subject: str, rate_hz: float) -> zenoh.Config:
        """A session at ``endpoint`` as ``subject``, taking the 1 kHz streams at ``rate_hz`` (Zenoh drops the rest)."""
        from teleassist.transport import zenoh_config

        limits = ((self.keys.arm_state, rate_hz), (self.keys.reference, rate_hz))
        return zenoh_config(client_options(self.security, subject, endpoint, ingress_limits=limits))

    # ---- one link profile -------------------------------------------------------------------------------------
    def _folder(self, profile: LinkProfile) -> Path:
        if len(self.profiles) == 1:
            return self.out
        folder = self.out / f"latency-{profile.delay_s:g}"
        folder.mkdir(parents=True, exist_ok=True)
        for name in ("demonstrations", "model.json"):
            if not (folder / name).exists():
                (folder / name).symlink_to(Path("..") / name)
        return folder

    def _link_runs(self, profile: LinkProfile, model_id: str, surface: np.ndarray) -> dict:
        self.link.stop()
        self.link.start(profile)
        poll_until(lambda: time.monotonic() - self.probe.last_arrival < profile.delay_s + 0.5, 120.0,
                   "the arm state at the operator site, across the link", interval_s=0.2)
        folder = self._folder(profile)
        self.probe.take_ages()
        bytes0, t0 = self.link.bytes_out(), time.monotonic()
        twin: dict[str, dict | None] = {}
        for name, model in (("unassisted", None), ("assisted", model_id)):
            self._set_active_model(model)
            pose = self._move_surface(surface)
            self.recorder.start()
            console = f"operator-console-{name}-{profile.delay_s:g}"
            self._console(console, self._operator_argv(profile, *self._twin_flags()), timeout_s=180.0,
                          endpoint=self.operator_endpoint)
            self._in_flight(profile)
            self.recorder.save(folder / "runs" / f"{name}.npz", self.space, pose, self.task.transition_s)
            twin[name] = self._twin_errors(console)
        bytes1, t1 = self.link.bytes_out(), time.monotonic()
        ages = np.array(self.probe.take_ages())
        cut = self._cut_run(profile, folder, pose)
        from teleassist_services.demo.report import build_report

        metrics, summary = build_report(folder, self.scenario)
        (folder / "summary.txt").write_text(summary + "\n")
        doc = {
            "profile": asdict(profile),
            "one_way_delay_of_arm_state_s": _stats(ages),
            "link_bytes_per_s": {"operator_to_robot": (bytes1[0] - bytes0[0]) / (t1 - t0),
                                 "robot_to_operator": (bytes1[1] - bytes0[1]) / (t1 - t0)},
            "cut": cut,
            "near_angle_error_rms_deg": {k: metrics[k]["near"]["angle_error_rms_deg"]
                                         for k in ("unassisted", "assisted")},
            "far_deviation_from_operator_rms_deg": {k: metrics[k]["far"]["deviation_from_operator_rms_deg"]
                                                    for k in ("unassisted", "assisted")},
            "comparison": metrics["comparison"],
            "twin_position_error_rms_m": twin,
        }
        (folder / "link.json").write_text(json.dumps(doc, indent=2) + "\n")
        near, far = doc["near_angle_error_rms_deg"], doc["far_deviation_from_operator_rms_deg"]
        logger.info("   latency %g s: near angle error %s deg (unassisted %s deg), far deviation %s deg; cut: "
                    "hold after %.3f s, drift %.1f mm, largest speed after %.3f m/s", profile.delay_s,
                    _fmt(near["assisted"]), _fmt(near["unassisted"]), _fmt(far["assisted"]), cut["hold_after_s"],
                    cut["drift_m"] * 1e3, cut["max_speed_resume_m_s"])
        for name, errors in twin.items():
            if errors is not None:
                logger.info("   latency %g s, %s: the twin at the operator site predicted the arm within %.1f mm RMS "
                            "(the late arm state: %.1f mm)", profile.delay_s, name, 1e3 * errors["twin"],
                            1e3 * errors["delayed"])
        return doc

    def _twin_flags(self) -> list[str]:
        """The console's twin of the arm (docs/sites.md, "The twin"), its models from model-training."""
        urdf = self.settings.urdf.flags() if self.settings.urdf is not None else []
        return ["--twin", "--robot", self.robot_name, *urdf, "--api-url", self.api]

    def _twin_errors(self, console: str) -> dict | None:
        """The twin's errors the console logged at the end of its script (None if it logged none)."""
        log = (self.work / "logs" / f"{console}.log").read_text(errors="replace")
        found = TWIN_LINE.findall(log)
        if not found:
            return None
        twin, delayed, n = found[-1]
        return {"twin": float(twin) * 1e-3, "delayed": float(delayed) * 1e-3, "n_states": int(n)}

    def _operator_argv(self, profile: LinkProfile, *extra: str) -> list[str]:
        # The console's first arm state comes once its routes are declared across the link (about six one-way
        # delays after it connected: docs/link.md).
        rate = ["--rate-hz", f"{self.rate_hz:g}"] if self.rate_hz else []
        return ["--script", self.task.operator, "--transition-s", str(self.task.transition_s),
                "--wait-s", f"{10.0 + 8.0 * (profile.delay_s + profile.jitter_s):g}", *rate, *extra]

    def _in_flight(self, profile: LinkProfile) -> None:
        """Wait until the operator's last commands crossed the link (the console exits when it put them)."""
        def quiet() -> bool:
            with self.recorder.lock:
                last = self.recorder.commands[-1][0] if self.recorder.commands else 0.0
            return time.monotonic() - self.recorder.t0 - last > 0.5
        poll_until(quiet, profile.delay_s + profile.jitter_s + 10.0, "the operator's last commands at the robot",
                   interval_s=0.05)

    def _cut_run(self, profile: LinkProfile, folder: Path, surface: np.ndarray) -> dict:
        """The assisted operator, again and again, with a cut of CUT_S once its commands reach the robot."""
        self.recorder.start()
        cut: dict[str, float] = {}

        def commands_since() -> float | None:
            with self.recorder.lock:
                return self.recorder.commands[0][0] if self.recorder.commands else None

        def cutter() -> None:
            try:
                first = poll_until(commands_since, 60.0 + profile.delay_s, "the operator's commands at the robot",
                                   interval_s=0.01)
                while time.monotonic() - self.recorder.t0 < first + CUT_AFTER_S:
                    time.sleep(0.005)
                start, end = self.link.cut()
                cut["at_s"], cut["end_s"] = start - self.recorder.t0, end - self.recorder.t0
            except (TimeoutError, RuntimeError) as exc:
                cut["error"] = str(exc)

        thread = threading.Thread(target=cutter, daemon=True)
        thread.start()
        # Long enough for the routers to reconnect across the link (docs/link.md: a retry within 4 s, then about six
        # one-way delays) and AFTER_RESUME_S more.
        duration_s = 10.0 + CUT_AFTER_S + CUT_S + 4.0 + 8.0 * profile.delay_s + AFTER_RESUME_S
        self._console(f"operator-console-cut-{profile.delay_s:g}", self._operator_argv(
            profile, "--repeat", "--duration-s", f"{duration_s:.1f}"), timeout_s=duration_s + 60.0,
            endpoint=self.operator_endpoint)
        thread.join(CUT_S + 70.0)
        if "error" in cut or "end_s" not in cut:
            raise DemoError(f"the cut run did not cut the link: {cut.get('error', 'no cut')}")
        self._in_flight(profile)
        path = folder / "runs" / "cut.npz"
        self.recorder.save(path, self.space, surface, self.task.transition_s)
        from teleassist_services.demo.report import load_run

        run = load_run(path)
        metrics = cut_metrics(run.t_state, run.state[:, :3], run.t_reference, run.reference_status, run.t_command,
                              cut["at_s"], cut["end_s"])
        _fig_cut(run.t_state, run.state[:, :3], cut["at_s"], cut["end_s"], metrics, folder / "fig_link_cut.png")
        return {"duration_s": CUT_S, **metrics}

    def _verdict(self, results: list[dict]) -> int:
        table = link_table(results)
        (self.out / "link-table.md").write_text(table + "\n")
        logger.info("report in %s\n%s", self.out, table)
        bad = [r["profile"]["delay_s"] for r in results
               if not (r["comparison"]["assistance_helps_near"] and r["comparison"]["operator_followed_far"])]
        if bad:
            logger.error("across a link of %s s the assisted run did not behave as learned (see link.json)", bad)
            return 1
        return 0


def _fmt(value: float | None) -> str:
    return "n/a" if value is None else f"{value:.2f}"


def _stats(x: np.ndarray) -> dict[str, float | int]:
    if not len(x):
        return {"n_samples": 0}
    return {"n_samples": len(x), "mean": float(x.mean()), "min": float(x.min()), "max": float(x.max())}


def tool_speed(t: np.ndarray, p: np.ndarray, window_s: float = SPEED_WINDOW_S) -> tuple[np.ndarray, np.ndarray]:
    """The tool's linear speed from positions, as differences over ``window_s``.

    Parameters
    ----------
    t : array of shape (n_samples,), in s
    p : array of shape (n_samples, n_position), in m

    Returns
    -------
    t_mid : array of shape (n_speeds,)
        The middle of each window, in s.
    speed : array of shape (n_speeds,)
        In m/s.
    """
    later = np.searchsorted(t, t + window_s)
    ok = later < len(t)
    i, j = np.nonzero(ok)[0], later[ok]
    return 0.5 * (t[i] + t[j]), np.linalg.norm(p[j] - p[i], axis=1) / (t[j] - t[i])


def cut_metrics(t_state: np.ndarray, p: np.ndarray, t_reference: np.ndarray, status: np.ndarray,
                t_command: np.ndarray, at_s: float, end_s: float) -> dict[str, float]:
    """What a cut of the link from ``at_s`` to ``end_s`` did to the arm (all times on the recorder's clock, in s).

    ``hold_after_s``: from the cut's start to the first reference that holds (``STALE_COMMAND``);
    ``resumed_after_s``: from the cut's end to the first operator command at the robot; ``drift_m``: the largest
    distance of the tool from where it was at the cut's start, until then; ``max_speed_{before,after}_m_s``: the
    tool's largest speed before the cut and after the commands resumed; ``max_speed_resume_m_s``: its largest in the
    :data:`RESUME_WINDOW_S` after they resumed (the resume itself: later speeds are the task's own, the assisted
    probe turning to the surface, as in the run without a cut).
    """
    holds = t_reference[(t_reference >= at_s) & (status == int(StatusCode.STALE_COMMAND))]
    resumed = t_command[t_command > end_s]
    if not len(holds) or not len(resumed):
        raise DemoError(f"the cut run shows {'no hold' if not len(holds) else 'no command after the cut'}")
    resume_s = float(resumed[0])
    p_cut = p[min(np.searchsorted(t_state, at_s), len(p) - 1)]
    during = (t_state >= at_s) & (t_state <= resume_s)
    t_mid, speed = tool_speed(t_state, p)
    before, after = speed[t_mid < at_s], speed[t_mid > resume_s]
    resuming = speed[(t_mid > resume_s) & (t_mid < resume_s + RESUME_WINDOW_S)]
    return {
        "at_s": at_s, "end_s": end_s,
        "hold_after_s": float(holds[0] - at_s),
        "resumed_after_s": resume_s - end_s,
        "drift_m": float(np.linalg.norm(p[during] - p_cut, axis=1).max()) if during.any() else 0.0,
        "max_speed_before_m_s": float(before.max()) if len(before) else 0.0,
        "max_speed_after_m_s": float(after.max()) if len(after) else 0.0,
        "max_speed_resume_m_s": float(resuming.max()) if len(resuming) else 0.0,
    }


def _fig_cut(t: np.ndarray, p: np.ndarray, at_s: float, end_s: float, metrics: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t_mid, speed = tool_speed(t, p)
    p_cut = p[min(np.searchsorted(t, at_s), len(p) - 1)]
    fig, (ax0, ax1) = plt.subplots(2, 1, figsize=(8, 5), sharex=True)
    ax0.plot(t_mid, speed, lw=0.8)
    ax0.set_ylabel("tool speed (m/s)")
    ax1.plot(t, 1e3 * np.linalg.norm(p - p_cut, axis=1), lw=0.8)
    ax1.set_ylabel("distance from the pose at the cut (mm)")
    ax1.set_xlabel("time at the robot (s)")
    resume = end_s + metrics["resumed_after_s"]
    for ax in (ax0, ax1):
        ax.axvspan(at_s, end_s, color="tab:red", alpha=0.2, label=f"link cut ({end_s - at_s:.1f} s)")
        ax.axvline(resume, color="tab:green", lw=0.8, label="commands at the robot again")
    ax0.legend(loc="upper right", fontsize=8)
    ax0.set_title(f"cut: hold after {metrics['hold_after_s'] * 1e3:.0f} ms, drift {metrics['drift_m'] * 1e3:.1f} mm, "
                  f"largest speed in the {RESUME_WINDOW_S:g} s after {metrics['max_speed_resume_m_s']:.3f} m/s",
                  fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def link_table(results: list[dict]) -> str:
    """The Markdown table of docs/sites.md: one row per link latency."""
    rows = ["| one-way latency | near: angle error RMS, assisted / unassisted | far: deviation from the operator "
            "RMS, assisted / unassisted | cut of 2 s: hold after | drift | resumed after the cut | largest speed "
            "in the 1 s after (before the cut) |", "|---|---|---|---|---|---|---|"]
    for r in results:
        near, far, cut = r["near_angle_error_rms_deg"], r["far_deviation_from_operator_rms_deg"], r["cut"]
        rows.append(f"| {r['profile']['delay_s']:g} s | {_fmt(near['assisted'])} / {_fmt(near['unassisted'])} deg | "
                    f"{_fmt(far['assisted'])} / {_fmt(far['unassisted'])} deg | {cut['hold_after_s'] * 1e3:.0f} ms | "
                    f"{cut['drift_m'] * 1e3:.1f} mm | {cut['resumed_after_s']:.2f} s | "
                    f"{cut['max_speed_resume_m_s']:.3f} ({cut['max_speed_before_m_s']:.3f}) m/s |")
    return "\n".join(rows)


def run_link_demo(scenario: str, out: Path, latencies: list[float], *, jitter_s: float = 0.0,
                  rate_hz: float | None = None, n_demos: int | None = None, seed: int = 0) -> int:
    """The link demo, one set of runs per one-way latency in ``latencies``; 0 on success, 1 if a stage failed or
    the assistance did not behave as learned, 2 for bad arguments."""
    if scenario not in SCENARIOS:
        logger.error("--link-latency: scenario %r has no link runs; expected one of %s", scenario, list(SCENARIOS))
        return 2
    try:
        profiles = [LinkProfile(delay_s=latency, jitter_s=jitter_s, seed=seed) for latency in latencies]
    except ValueError as exc:  # named as the profile's fields: delay_s is --link-latency, jitter_s --link-jitter
        logger.error("--link-latency / --link-jitter: %s", exc)
        return 2
    if rate_hz is not None and not (math.isfinite(rate_hz) and rate_hz > 0):
        logger.error("--link-rate %s: expected a command rate > 0, in Hz", rate_hz)
        return 2
    n_demos = TASK[TASK_OF_SCENARIO[scenario]].n_demos if n_demos is None else n_demos
    try:
        return LinkDemo(scenario, out, n_demos, seed, profiles, rate_hz).run()
    except (RuntimeError, TimeoutError) as exc:
        logger.error("demo failed: %s", exc)
        return 1


def main(argv: list[str] | None = None) -> int:
    """``python -m teleassist_services.demo.link_run --upstream PORT --port PORT ...``: the relay process of the link
    demo."""
    parser = argparse.ArgumentParser(prog="python -m teleassist_services.demo.link_run", description=relay_main.__doc__)
    parser.add_argument("--upstream", type=int, required=True, help="the robot router's port on 127.0.0.1")
    parser.add_argument("--port", type=int, required=True, help="where the operator's router connects")
    parser.add_argument("--delay-s", type=float, default=0.0)
    parser.add_argument("--jitter-s", type=float, default=0.0)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--status", type=Path, required=True, help="the status file (JSON)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        profile = LinkProfile(delay_s=args.delay_s, jitter_s=args.jitter_s, seed=args.seed)
    except ValueError as exc:
        parser.error(str(exc))
    return relay_main(profile, args.upstream, args.port, args.status)


if __name__ == "__main__":
    sys.exit(main())
