"""Start the services as separate local processes, watch them, and stop them cleanly.

Each service runs as ``python -m <module> <flags>`` (:mod:`services.stack`), with its output in a log file.
Readiness is what a user would check: every service's liveliness token on Zenoh and model-training's
``/healthz`` over HTTP.
"""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import zenoh

from teleassist.keys import Keys
from teleassist.transport import ZenohOptions, zenoh_config

logger = logging.getLogger("teleassist.launcher")

SERVICE_ENV = {
    "OPENBLAS_NUM_THREADS": "1",  # BLAS threads contend with the control loops on small machines
    "OMP_NUM_THREADS": "1",
    "PYTHONUNBUFFERED": "1",
}


@dataclass
class Process:
    name: str
    popen: subprocess.Popen
    log_path: Path


@dataclass
class ProcessGroup:
    """Child processes of one stack; a context manager that stops them all on exit."""

    log_dir: Path
    env: dict[str, str] = field(default_factory=dict)
    processes: list[Process] = field(default_factory=list)

    def start(self, name: str, module: str, argv: list[str]) -> Process:
        self.log_dir.mkdir(parents=True, exist_ok=True)
        log_path = self.log_dir / f"{name}.log"
        log = log_path.open("ab")
        env = {**os.environ, **SERVICE_ENV, **self.env}
        popen = subprocess.Popen(
            [sys.executable, "-m", module, *argv], stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
            env=env, start_new_session=True,
        )
        log.close()
        process = Process(name, popen, log_path)
        self.processes.append(process)
        logger.info("started %s (pid %d): %s", name, popen.pid, " ".join([module, *argv]))
        return process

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
        if process.popen.poll() is None:
            os.killpg(process.popen.pid, signal.SIGTERM)
            try:
                process.popen.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                logger.warning("%s ignored SIGTERM for %.0f s: killing it", process.name, timeout_s)
                os.killpg(process.popen.pid, signal.SIGKILL)
                process.popen.wait()

    def stop_all(self) -> None:
        for process in reversed(self.processes):  # the router last
            self.stop_one(process)
        self.processes.clear()

    def tail(self, process: Process, n_lines: int = 20) -> str:
        try:
            return "\n".join(process.log_path.read_text(errors="replace").splitlines()[-n_lines:])
        except OSError:
            return ""

    def __enter__(self) -> ProcessGroup:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop_all()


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
    """Make SIGTERM (a supervisor's or ``timeout``'s stop) act as Ctrl-C: it raises KeyboardInterrupt in the main
    thread, so that leaving a :class:`ProcessGroup` stops every service instead of orphaning them."""

    def handler(signum: int, frame: object) -> None:
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, handler)


def wait_ready(
    group: ProcessGroup, router_endpoint: str, keys: Keys, services: list[str], api_url: str | None,
    timeout_s: float = 60.0, zenoh_options: ZenohOptions | None = None,
) -> None:
    """Wait until every service's liveliness token is up (and /healthz answers); raise with the reason if not.

    ``zenoh_options`` (e.g. with the launcher's login) default to a plain client of ``router_endpoint``.
    """
    options = zenoh_options or ZenohOptions(mode="client", connect=(router_endpoint,), multicast_scouting=False)
    deadline = time.monotonic() + timeout_s
    missing = set(services)
    with open_when_up(options, deadline) as session:
        while True:
            dead = group.dead()
            if dead:
                p = dead[0]
                raise RuntimeError(f"{p.name} exited with code {p.popen.returncode}:\n{group.tail(p)}")
            alive = {keys.service_from_key(str(reply.ok.key_expr))
                     for reply in session.liveliness().get(keys.alive_any, timeout=1.0) if reply.ok is not None}
            missing = set(services) - alive
            if not missing:
                break
            if time.monotonic() > deadline:
                raise RuntimeError(f"services not up after {timeout_s:.0f} s: {sorted(missing)}")
            time.sleep(0.2)
    while api_url is not None:
        try:
            if httpx.get(f"{api_url}/healthz", timeout=2.0).status_code == 200:
                break
        except httpx.HTTPError:
            pass
        if time.monotonic() > deadline:
            raise RuntimeError(f"model-training's REST endpoint {api_url} is not up after {timeout_s:.0f} s")
        time.sleep(0.2)
