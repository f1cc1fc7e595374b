"""Start the services as separate local processes, watch them, restart them, and stop them cleanly.

:class:`ProcessGroup` runs each service in a process group of its own that never outlives the launcher,
:class:`Supervisor` restarts one that exits (backing off on a crash loop), and :func:`wait_ready` waits for every
liveliness token and ``/healthz``. How: ``docs/design/demo-and-launcher.md``.
"""

from __future__ import annotations

import ctypes
import errno
import logging
import os
import runpy
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager, suppress
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from teleassist.keys import Keys
from teleassist.timing import poll_until
from teleassist.training_client import TrainingClient
from teleassist.transport import ZenohOptions, zenoh_config

READY_REPORT_S = 5.0  # wait_ready logs which services are still starting this often, in s
logger = logging.getLogger("teleassist.launcher")

SERVICE_ENV = {
    "OPENBLAS_NUM_THREADS": "1",  # BLAS threads contend with the control loops on small machines
    "OMP_NUM_THREADS": "1",
    "PYTHONUNBUFFERED": "1",
}

#: The signals that stop a stack (Ctrl-C, a supervisor's or ``timeout``'s stop, a closed terminal).
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
PARENT_DEATH_MODES = ("auto", "signal", "watch")
PARENT_WATCH_PERIOD_S = 0.2  # how often a watched child looks for its parent
PARENT_GONE_GRACE_S = 5.0  # after SIGTERM to itself, a watched child kills its own process group

_PR_SET_PDEATHSIG = 1  # <linux/prctl.h>


def _load_prctl() -> Callable[..., int] | None:
    if not sys.platform.startswith("linux"):
        return None
    try:
        return ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):
        return None


_prctl = _load_prctl()  # resolved here, in the parent: the child only calls it between fork and exec


def _die_with_parent(parent_pid: int) -> Callable[[], None]:
    """A ``preexec_fn``: SIGTERM to the child when its parent dies (the kernel keeps it across exec)."""

    def preexec() -> None:
        if _prctl is not None:
            _prctl(_PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)
        if os.getppid() != parent_pid:  # the parent died before the request took effect
            os._exit(1)

    return preexec


def describe_exit(returncode: int) -> str:
    """``"exit code 1"`` or, for a negative return code, ``"signal SIGKILL"``."""
    if returncode < 0:
        try:
            return f"signal {signal.Signals(-returncode).name}"
        except ValueError:
            return f"signal {-returncode}"
    return f"exit code {returncode}"


@dataclass
class Process:
    name: str
    popen: subprocess.Popen
    log_path: Path
    module: str = ""
    argv: list[str] = field(default_factory=list)
    started_at: float = 0.0  # time.monotonic() at start


@dataclass
class ProcessGroup:
    """Child processes of one stack; a context manager that stops them all on exit.

    ``parent_death`` says how a child learns that the launcher died: ``"signal"`` (Linux ``PR_SET_PDEATHSIG``;
    only from the main thread, since the kernel watches the thread that forked), ``"watch"`` (a thread in the child
    polls its parent) or ``"auto"`` (``"signal"`` where it works, else ``"watch"``).
    """

    log_dir: Path
    env: dict[str, str] = field(default_factory=dict)
    processes: list[Process] = field(default_factory=list)
    parent_death: str = "auto"

    def __post_init__(self) -> None:
        if self.parent_death not in PARENT_DEATH_MODES:
            raise ValueError(f"parent_death must be one of {', '.join(PARENT_DEATH_MODES)}, got {self.parent_death!r}")

    def _parent_death_mode(self) -> str:
        if self.parent_death != "auto":
            return self.parent_death
        main = threading.current_thread() is threading.main_thread()
        return "signal" if _prctl is not None and main else "watch"

    def start(self, name: str, module: str, argv: list[str]) -> Process:
        self.log_dir.mkdir(parents=True, exist_ok=True)
        log_path = self.log_dir / f"{name}.log"
        log = log_path.open("ab")
        env = {**os.environ, **SERVICE_ENV, **self.env}
        command = [sys.executable, "-m", module, *argv]
        preexec = None
        if self._parent_death_mode() == "signal":
            preexec = _die_with_parent(os.getpid())
        else:
            command = [sys.executable, "-m", "teleassist_services.launcher", "--watch-parent", str(os.getpid()),
                       module, *argv]
        try:
            popen = subprocess.Popen(
                command, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                env=env, start_new_session=True, preexec_fn=preexec,
            )
        finally:
            log.close()
        process = Process(name, popen, log_path, module, list(argv), time.monotonic())
        self.processes.append(process)
        logger.info("started %s (pid %d): %s", name, popen.pid, " ".join([module, *argv]))
        return process

    def restart(self, process: Process) -> Process:
        """Start ``process``'s command again; the new process takes the old one's place (and stop order)."""
        index = self.processes.index(process)
        new = self.start(process.name, process.module, process.argv)
        self.processes.remove(new)
        self.processes[index] = new
        return new

    def run(self, name: str, module: str, argv: list[str], timeout_s: float) -> int:
        """Run a short-lived process to completion (e.g. a scripted operator); its return code."""
        process = self.start(name, module, argv)
        try:
            return process.popen.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            logger.error("%s did not finish within %.0f s", name, timeout_s)
            self.stop_one(process)
            return -1
        finally:
            self.processes.remove(process)

    def dead(self) -> list[Process]:
        return [p for p in self.processes if p.popen.poll() is not None]

    def stop_one(self, process: Process, timeout_s: float = 5.0) -> None:
        self._stop([process], timeout_s)

    def stop_all(self, timeout_s: float = 5.0) -> None:
        """Stop every child: SIGTERM to each process group, SIGKILL to those still there after ``timeout_s``; the
        first one started (the router) last. A stop signal (SIGINT, SIGTERM, SIGHUP) meanwhile kills at once."""
        with _kill_on_signal(list(self.processes)):
            self._stop(self.processes[1:], timeout_s)
            self._stop(self.processes[:1], timeout_s)
        self.processes.clear()

    def _stop(self, processes: list[Process], timeout_s: float) -> None:
        with _kill_on_signal(processes):
            for process in processes:
                if process.popen.poll() is None:
                    _signal_group(process, signal.SIGTERM)
            with suppress(TimeoutError):
                poll_until(lambda: all(p.popen.poll() is not None for p in processes), timeout_s,
                           "the services to stop", interval_s=0.02)
            for process in processes:
                if process.popen.poll() is None:
                    logger.warning("%s ignored SIGTERM for %.0f s: killing it", process.name, timeout_s)
                    _signal_group(process, signal.SIGKILL)
                    process.popen.wait()
                _signal_group(process, signal.SIGKILL)  # descendants left behind in its group, if any

    def tail(self, process: Process, n_lines: int = 20) -> str:
        try:
            return "\n".join(process.log_path.read_text(errors="replace").splitlines()[-n_lines:])
        except OSError:
            return ""

    def __enter__(self) -> ProcessGroup:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop_all()


def _signal_group(process: Process, signum: signal.Signals) -> None:
    """Send ``signum`` to ``process``'s process group (its id is the child's pid: a new session each)."""
    with suppress(ProcessLookupError, PermissionError):  # gone (or, long gone, its id reused by another user)
        os.killpg(process.popen.pid, signum)


@contextmanager
def _kill_on_signal(processes: list[Process]) -> Iterator[None]:
    """While stopping: a stop signal SIGKILLs every process group of ``processes`` instead of interrupting the stop
    (which would orphan the children). Only the main thread can handle signals; elsewhere this does nothing."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def kill_now(signum: int, frame: object) -> None:
        logger.warning("%s while stopping: killing %s", signal.Signals(signum).name,
                       ", ".join(p.name for p in processes if p.popen.poll() is None) or "nothing")
        for process in processes:
            _signal_group(process, signal.SIGKILL)

    previous = {s: signal.signal(s, kill_now) for s in STOP_SIGNALS}
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)


@dataclass(frozen=True)
class RestartPolicy:
    """When a supervised service that exited is started again.

    An exit within ``crash_window_s`` of the service's start continues a crash loop; the ``n``-th exit of a loop
    waits ``min(initial_delay_s * 2 ** (n - 1), max_delay_s)`` before the next start. A run of at least
    ``crash_window_s`` ends the loop: its exit counts as the first of a new one (restarted after
    ``initial_delay_s``). With ``max_failures`` set, the ``max_failures``-th exit of a loop gives the service up
    (the others keep running); by default (None) a crash-looping service is retried at the capped delay for good,
    like compose's ``restart: unless-stopped``.
    """

    initial_delay_s: float = 0.5  # in s
    max_delay_s: float = 8.0  # in s, the cap of the backoff
    crash_window_s: float = 30.0  # in s: an exit sooner after the start continues a crash loop
    max_failures: int | None = None

    def __post_init__(self) -> None:
        if not 0.0 < self.initial_delay_s <= self.max_delay_s:
            raise ValueError(f"RestartPolicy needs 0 < initial_delay_s <= max_delay_s, got initial_delay_s "
                             f"{self.initial_delay_s} and max_delay_s {self.max_delay_s}")
        if not self.crash_window_s > 0.0:
            raise ValueError(f"RestartPolicy.crash_window_s must be > 0, got {self.crash_window_s}")
        if self.max_failures is not None and self.max_failures < 1:
            raise ValueError(f"RestartPolicy.max_failures must be None or >= 1, got {self.max_failures}")

    def after_exit(self, failures: int, ran_s: float) -> tuple[int, float | None]:
        """The failure count after an exit that follows ``failures`` failures in a row (0: none yet) and a run of
        ``ran_s`` seconds, and the delay before the next start (None: give up)."""
        failures = 1 if ran_s >= self.crash_window_s else failures + 1
        if self.max_failures is not None and failures >= self.max_failures:
            return failures, None
        return failures, min(self.initial_delay_s * 2.0 ** (failures - 1), self.max_delay_s)


class Supervisor:
    """Restart the processes of a :class:`ProcessGroup` that exit, following a :class:`RestartPolicy`.

    Call :meth:`poll` periodically from the thread that owns the group. Every exit is logged with the service's
    name, its exit code or signal, how long it ran, the delay before its restart and the tail of its log; every
    restart with its count (:attr:`restarts`). A crash loop (an exit within the policy's ``crash_window_s`` of the
    start, after another one) is named as such; a service given up on stays down and is named in
    :attr:`given_up`. The other services are never touched.
    """

    def __init__(self, group: ProcessGroup, policy: RestartPolicy | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.group = group
        self.policy = policy or RestartPolicy()
        self.clock = clock
        self.failures: dict[str, int] = {}
        self.restarts: dict[str, int] = {}
        self.pending: dict[str, float] = {}  # name -> when to start it again (clock time)
        self.given_up: list[str] = []

    def poll(self) -> None:
        now = self.clock()
        for process in list(self.group.processes):
            name = process.name
            if name in self.given_up:
                continue
            if name in self.pending:
                if now >= self.pending[name]:
                    del self.pending[name]
                    self.restarts[name] = self.restarts.get(name, 0) + 1
                    logger.info("restarting %s (restart %d)", name, self.restarts[name])
                    try:
                        self.group.restart(process)
                    except OSError as exc:  # no process to start (e.g. out of memory or processes): try again later
                        delay = self.policy.max_delay_s
                        self.pending[name] = now + delay
                        logger.error("cannot restart %s: %s; trying again in %g s", name, exc, delay)
                continue
            returncode = process.popen.poll()
            if returncode is None:
                continue
            self._exited(process, returncode, now)

    def _exited(self, process: Process, returncode: int, now: float) -> None:
        name, policy = process.name, self.policy
        ran_s = max(0.0, now - process.started_at)
        failures, delay = policy.after_exit(self.failures.get(name, 0), ran_s)
        self.failures[name] = failures
        exited = f"{name} exited ({describe_exit(returncode)}) after {ran_s:.1f} s"
        loop = (f"crash loop: exit {failures} in a row within {policy.crash_window_s:g} s of its start"
                if failures > 1 else "")
        tail = f"Last lines of {process.log_path}:\n{self.group.tail(process)}"
        if delay is None:
            self.given_up.append(name)
            logger.error("%s; %s: giving up on it; the other services keep running. Fix the cause and start "
                         "teleassist again. %s", exited, loop or f"exit {failures} in a row", tail)
            return
        self.pending[name] = now + delay
        if loop:
            logger.error("%s; %s: restarting it in %g s (the delay doubles up to %g s; the other services keep "
                         "running). %s", exited, loop, delay, policy.max_delay_s, tail)
        else:
            logger.error("%s; restarting it in %g s. %s", exited, delay, tail)


def check_ports_free(ports: Mapping[str, int], host: str = "127.0.0.1") -> None:
    """Raise ``RuntimeError`` (one line: the port and the option to change) if a port of ``ports`` (option ->
    port) is invalid, given twice, or cannot be bound on ``host`` now."""
    seen: dict[int, str] = {}
    for option, port in ports.items():
        if not 1 <= port <= 65535:
            raise RuntimeError(f"{option} {port} is not a TCP port: choose one in 1-65535")
        if port in seen:
            raise RuntimeError(f"{seen[port]} and {option} are both {port}: choose different ports")
        seen[port] = option
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as servers do: TIME_WAIT is no obstacle
            try:
                sock.bind((host, port))
            except OSError as exc:
                reason = "is already in use" if exc.errno == errno.EADDRINUSE else f"cannot be bound ({exc.strerror})"
                raise RuntimeError(f"port {port} ({option}) on {host} {reason}: stop what holds it or choose "
                                   f"another with {option}") from None


def open_when_up(options: ZenohOptions, deadline: float) -> zenoh.Session:
    """Open a session to a router that may still be starting: retry until ``deadline`` (monotonic)."""
    while True:
        try:
            return zenoh.open(zenoh_config(options))
        except zenoh.ZError as exc:
            if time.monotonic() > deadline:
                raise RuntimeError(f"cannot reach the Zenoh router at {options.connect}: {exc}") from exc
            time.sleep(0.2)


def interrupt_on_sigterm() -> None:
    """Make SIGTERM (a supervisor's or ``timeout``'s stop) and SIGHUP (a closed terminal) act as Ctrl-C: they raise
    KeyboardInterrupt in the main thread, so that leaving a :class:`ProcessGroup` stops every service instead of
    orphaning them. SIGINT does so too even where a shell started us ignoring it (``cmd &`` in a script); SIGHUP
    stays ignored under ``nohup``."""

    def handler(signum: int, frame: object) -> None:
        raise KeyboardInterrupt

    for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        if s != signal.SIGHUP or signal.getsignal(s) is not signal.SIG_IGN:
            signal.signal(s, handler)


def keep_stopping() -> None:
    """Once a stop has begun, a further stop signal must not interrupt it (KeyboardInterrupt would leave the
    children to the kernel): it is only logged here, and :meth:`ProcessGroup.stop_all` kills what is left."""

    def handler(signum: int, frame: object) -> None:
        logger.warning("%s: already stopping", signal.Signals(signum).name)

    for s in STOP_SIGNALS:
        if s != signal.SIGHUP or signal.getsignal(s) is not signal.SIG_IGN:
            signal.signal(s, handler)


def wait_ready(
    group: ProcessGroup, router_endpoint: str, keys: Keys, services: list[str], api_url: str | None,
    timeout_s: float = 60.0, zenoh_options: ZenohOptions | None = None, report_every_s: float = READY_REPORT_S,
) -> None:
    """Wait until every service's liveliness token is up (and /healthz answers); raise with the reason if not.

    Every ``report_every_s`` (s) it logs which services are not up yet, how long since each started and the last
    line of each one's log (e.g. the fusion's "loading the compiled kernels"), and the same goes into the error
    of a timeout. ``zenoh_options`` (e.g. with the launcher's login) default to a plain client of
    ``router_endpoint``.
    """
    options = zenoh_options or ZenohOptions(mode="client", connect=(router_endpoint,), multicast_scouting=False)
    t0 = time.monotonic()
    deadline = t0 + timeout_s
    missing = set(services)
    next_report = t0 + report_every_s
    ready_at: dict[str, float] = {}

    def running() -> bool:  # what answers when a service died would not be ours
        dead = group.dead()
        if dead:
            raise RuntimeError(f"{dead[0].name} exited ({describe_exit(dead[0].popen.returncode)}):\n"
                               f"{group.tail(dead[0])}")
        return True

    def waiting_for(names: set[str]) -> str:
        return "; ".join(starting_text(group, name) for name in sorted(names))

    def report(names: set[str]) -> None:
        nonlocal next_report
        now = time.monotonic()
        if names and now >= next_report:
            logger.info("after %.0f s, still starting: %s", now - t0, waiting_for(names))
            next_report = now + report_every_s

    def alive(session: zenoh.Session) -> bool:
        running()
        replies = session.liveliness().get(keys.alive_any, timeout=1.0)
        missing.clear()
        missing.update(set(services) - {keys.service_from_key(str(r.ok.key_expr)) for r in replies if r.ok is not None})
        for name in set(services) - missing - set(ready_at):
            ready_at[name] = time.monotonic() - t0
        report(missing)
        return not missing

    with open_when_up(options, deadline) as session:
        try:
            poll_until(lambda: alive(session), deadline - time.monotonic(), "every service", interval_s=0.2)
        except TimeoutError:
            raise RuntimeError(f"services not up after {timeout_s:.0f} s: {waiting_for(missing)}") from None
    if api_url is not None:
        with TrainingClient(api_url, None, timeout_s=2.0) as client:
            def healthy() -> bool:
                up = running() and client.healthy()
                report(set() if up else {"model-training"})
                return up

            try:
                poll_until(healthy, deadline - time.monotonic(), "/healthz", interval_s=0.2)
            except TimeoutError:
                raise RuntimeError(f"model-training's REST endpoint {api_url} is not up after {timeout_s:.0f} s: "
                                   f"{starting_text(group, 'model-training')}") from None
    logger.info("every service up after %.1f s (%s)", time.monotonic() - t0,
                ", ".join(f"{name} {ready_at[name]:.1f} s" for name in sorted(ready_at, key=ready_at.__getitem__)))


def starting_text(group: ProcessGroup, name: str) -> str:
    """``name`` with the time since it started and the last line of its log, for a wait's progress report."""
    process = next((p for p in group.processes if p.name == name), None)
    if process is None:
        return f"{name} (not started here)"
    last = group.tail(process, 1).strip()
    return (f"{name} ({time.monotonic() - process.started_at:.0f} s since its start; "
            f"{'its log: ' + last[:200] if last else 'nothing logged yet: importing'})")


def _run_watched(argv: list[str]) -> int:
    """``python -m teleassist_services.launcher --watch-parent PID MODULE ARGS...``: run ``MODULE`` as ``python -m``
    would,
    with a thread that stops this process (SIGTERM, then SIGKILL of its process group) once PID is no longer its
    parent: the launcher's fallback where the kernel cannot signal a parent's death."""
    if len(argv) < 3 or argv[0] != "--watch-parent" or not argv[1].isdigit():
        sys.stderr.write("usage: python -m teleassist_services.launcher --watch-parent PID MODULE [ARGS...]\n")
        return 2
    parent_pid, module = int(argv[1]), argv[2]

    def watch() -> None:
        while os.getppid() == parent_pid:
            time.sleep(PARENT_WATCH_PERIOD_S)
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(PARENT_GONE_GRACE_S)
        os.killpg(os.getpgid(0), signal.SIGKILL)

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()
    sys.argv = [module, *argv[3:]]
    runpy.run_module(module, run_name="__main__", alter_sys=True)
    return 0


if __name__ == "__main__":
    sys.exit(_run_watched(sys.argv[1:]))
