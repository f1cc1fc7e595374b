"""The supervisor of ``teleassist up`` (services/launcher.py): restarts with backoff (crash loops too), stops on
every signal (the second one kills), children that die with the launcher, and ports in use found before anything
starts.

The launcher parts run stub services (a module written to ``tmp_path``); the end-to-end tests run the real stack
as a user does (``python -m teleassist_services.cli up``, free ports everywhere) and watch it over Zenoh, logged in
with the
passwords it made (the router admits no session without one).
"""

from __future__ import annotations

import itertools
import json
import logging
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from datetime import datetime
from pathlib import Path

import numpy as np
import pytest
import zenoh
from conftest import poll_until

from teleassist.keys import Keys
from teleassist.messages import ArmState, OperatorCommand, StatusCode
from teleassist.robots import make_robot
from teleassist.security import RECORDER
from teleassist.transport import publisher_latest, zenoh_config
from teleassist_services.arm_simulation.service import Config as ArmConfig
from teleassist_services.launcher import ProcessGroup, RestartPolicy, Supervisor, check_ports_free, describe_exit
from teleassist_services.zenoh_router.credentials import client_options

REPO = Path(__file__).resolve().parents[2]
KEYS = Keys("default")
OPERATOR = "operator-console"  # the subject that may command the arm
RESTART_WITHIN_S = 5.0  # the launcher starts a killed service again within this (by its log's clock)
BACK_TIMEOUT_S = 60.0  # how long a test waits for a restarted service's liveliness token (the machine may be busy)

STUB = '''
import os, signal, subprocess, sys, time
what = sys.argv[1]
print(f"stub {what} pid {os.getpid()}", flush=True)
if what == "crash":
    print("boom: cannot go on", flush=True)
    sys.exit(int(sys.argv[2]))
if what == "stubborn":  # ignores SIGTERM, and has a child in its process group
    signal.signal(signal.SIGTERM, lambda *_: print("got SIGTERM, ignoring it", flush=True))
    child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(600)"])
    print(f"grandchild pid {child.pid}", flush=True)
while True:
    time.sleep(0.05)
'''


# ---- helpers ---------------------------------------------------------------------------------------------------
def alive(pid: int) -> bool:
    """Whether ``pid`` is a process that still runs (a zombie does not)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


def wait_for_line(log: Path, pattern: str, timeout_s: float = 20.0) -> re.Match:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        match = re.search(pattern, log.read_text() if log.exists() else "")
        if match:
            return match
        time.sleep(0.02)
    raise AssertionError(f"no {pattern!r} in {log} after {timeout_s} s:\n{log.read_text() if log.exists() else ''}")


@pytest.fixture
def stub_env(tmp_path: Path) -> dict[str, str]:
    (tmp_path / "stub_service.py").write_text(STUB)
    return {"PYTHONPATH": os.pathsep.join([str(tmp_path), str(REPO / "shared"), str(REPO)])}


def listening_socket() -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.bind(("127.0.0.1", 0))
    sock.listen()
    return sock


# ---- the restart policy (pure) ---------------------------------------------------------------------------------
def test_a_crash_loop_is_restarted_with_a_delay_that_doubles_up_to_its_cap_for_good() -> None:
    policy = RestartPolicy(initial_delay_s=0.5, max_delay_s=3.0, crash_window_s=10.0)
    failures, delays = 0, []
    for _ in range(8):  # every run shorter than the crash window
        failures, delay = policy.after_exit(failures, ran_s=1.0)
        delays.append(delay)
    assert delays == [0.5, 1.0, 2.0, 3.0, 3.0, 3.0, 3.0, 3.0]  # 0.5 * 2**k capped at 3; never given up on
    assert failures == 8


def test_a_long_run_ends_the_crash_loop() -> None:
    policy = RestartPolicy(initial_delay_s=0.5, max_delay_s=8.0, crash_window_s=10.0)
    assert policy.after_exit(0, ran_s=0.1) == (1, 0.5)  # a first exit, however soon: the initial delay
    assert policy.after_exit(3, ran_s=9.9) == (4, 4.0)  # within the window: the loop goes on
    assert policy.after_exit(3, ran_s=10.0) == (1, 0.5)  # it ran a while: the first exit of a new row
    assert policy.after_exit(3, ran_s=3600.0) == (1, 0.5)


def test_a_policy_with_max_failures_gives_up_at_the_last_one() -> None:
    policy = RestartPolicy(initial_delay_s=0.5, max_delay_s=8.0, crash_window_s=10.0, max_failures=3)
    assert policy.after_exit(1, ran_s=1.0) == (2, 1.0)
    assert policy.after_exit(2, ran_s=1.0) == (3, None)
    assert policy.after_exit(2, ran_s=10.0) == (1, 0.5)  # a long run first: not a loop


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"initial_delay_s": 0.0}, "0 < initial_delay_s <= max_delay_s"),
    ({"initial_delay_s": 2.0, "max_delay_s": 1.0}, "0 < initial_delay_s <= max_delay_s"),
    ({"crash_window_s": 0.0}, "crash_window_s must be > 0"),
    ({"max_failures": 0}, "max_failures must be None or >= 1"),
])
def test_restart_policy_refuses_settings_that_make_no_sense(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        RestartPolicy(**kwargs)


def test_describe_exit_names_the_signal() -> None:
    assert describe_exit(3) == "exit code 3"
    assert describe_exit(-9) == "signal SIGKILL"


# ---- the port check --------------------------------------------------------------------------------------------
def test_a_port_in_use_is_named_with_the_option_that_changes_it(free_port: int) -> None:
    with listening_socket() as taken:
        port = taken.getsockname()[1]
        with pytest.raises(RuntimeError, match=rf"^port {port} \(--api-port\) on 127.0.0.1 is already in use: stop "
                                               r"what holds it or choose another with --api-port$"):
            check_ports_free({"--router-port": free_port, "--api-port": port})
    check_ports_free({"--router-port": free_port, "--api-port": port})  # free again


@pytest.mark.parametrize(("ports", "match"), [
    ({"--api-port": 8123, "--web-port": 8123}, "--api-port and --web-port are both 8123: choose different ports"),
    ({"--web-port": 0}, r"--web-port 0 is not a TCP port: choose one in 1-65535"),
    ({"--router-port": 70000}, r"--router-port 70000 is not a TCP port"),
])
def test_ports_given_twice_or_out_of_range_are_refused(ports: dict[str, int], match: str) -> None:
    with pytest.raises(RuntimeError, match=match):
        check_ports_free(ports)


# ---- the launcher with stub services (real processes) ----------------------------------------------------------
class FakeClock:
    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


def test_a_crash_looping_service_waits_longer_each_time_up_to_the_cap_and_the_rest_keeps_running(
    tmp_path: Path, stub_env: dict[str, str], caplog: pytest.LogCaptureFixture
) -> None:
    """Real processes that exit at once; the supervisor's clock is the test's, so that each delay is seen to be
    kept: no restart a moment before it ends, one at its end."""
    caplog.set_level(logging.INFO, logger="teleassist.launcher")
    clock = FakeClock()
    policy = RestartPolicy(initial_delay_s=0.5, max_delay_s=2.0, crash_window_s=10.0)
    with ProcessGroup(tmp_path / "logs", env=stub_env) as group:
        steady = group.start("steady", "stub_service", ["sleep"])
        group.start("crasher", "stub_service", ["crash", "3"])
        supervisor = Supervisor(group, policy, clock=clock)
        for process in group.processes:
            process.started_at = clock.now  # on the supervisor's clock
        delays = []
        for restart in range(1, 7):
            crasher = group.processes[1]
            crasher.popen.wait(timeout=30)
            supervisor.poll()  # sees the exit
            delay = supervisor.pending["crasher"] - clock.now
            delays.append(delay)
            clock.now += delay - 0.01
            supervisor.poll()
            assert group.processes[1] is crasher, "restarted before its delay was over"
            clock.now += 0.01
            supervisor.poll()
            assert group.processes[1] is not crasher and supervisor.restarts == {"crasher": restart}
            group.processes[1].started_at = clock.now
            clock.now += 0.2  # it dies 0.2 s after its start, well within the crash window
        assert delays == [0.5, 1.0, 2.0, 2.0, 2.0, 2.0]
        assert supervisor.given_up == [] and supervisor.failures == {"crasher": 6}
        assert group.processes[0] is steady and steady.popen.poll() is None  # the others keep running
        group.processes[1].popen.wait(timeout=30)
        clock.now += 60.0  # a long run ends the loop
        supervisor.poll()
        assert supervisor.pending["crasher"] - clock.now == 0.5 and supervisor.failures == {"crasher": 1}
        log = (tmp_path / "logs" / "crasher.log").read_text()
        assert log.count("boom: cannot go on") == 7  # 7 runs, in one log
    messages = [r.getMessage() for r in caplog.records if "crasher exited" in r.getMessage()]
    assert len(messages) == 7
    assert all("(exit code 3)" in m and "boom: cannot go on" in m for m in messages)  # the code and the log's tail
    assert re.match(r"crasher exited \(exit code 3\) after 0\.\d s; restarting it in 0\.5 s\. Last lines", messages[0])
    assert ("crasher exited (exit code 3) after 0.2 s; crash loop: exit 2 in a row within 10 s of its start: "
            "restarting it in 1 s (the delay doubles up to 2 s; the other services keep running)") in messages[1]
    assert "crash loop: exit 6 in a row within 10 s of its start: restarting it in 2 s" in messages[5]
    assert "after 60.2 s; restarting it in 0.5 s." in messages[6] and "crash loop" not in messages[6]
    restarts = [r.getMessage() for r in caplog.records if r.getMessage().startswith("restarting crasher")]
    assert restarts == [f"restarting crasher (restart {n})" for n in range(1, 7)]


def test_a_restart_that_cannot_start_is_tried_again_at_the_capped_delay(
    tmp_path: Path, stub_env: dict[str, str], caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.INFO, logger="teleassist.launcher")
    clock = FakeClock()
    logs = tmp_path / "logs"
    with ProcessGroup(logs, env=stub_env) as group:
        crasher = group.start("crasher", "stub_service", ["crash", "3"])
        supervisor = Supervisor(group, RestartPolicy(initial_delay_s=0.5, max_delay_s=2.0), clock=clock)
        crasher.popen.wait(timeout=30)
        supervisor.poll()
        logs.rename(tmp_path / "logs.moved")
        logs.write_text("not a folder")  # the log cannot be opened: the start fails
        clock.now += 0.5
        supervisor.poll()
        assert group.processes == [crasher] and supervisor.pending["crasher"] - clock.now == 2.0
        assert any(r.getMessage().startswith("cannot restart crasher: ") and "trying again in 2 s" in r.getMessage()
                   for r in caplog.records)
        logs.unlink()
        clock.now += 2.0
        supervisor.poll()
        assert group.processes[0] is not crasher and supervisor.restarts == {"crasher": 2}
        group.processes[0].popen.wait(timeout=30)
    assert "boom: cannot go on" in (logs / "crasher.log").read_text()


def test_a_service_is_given_up_on_at_max_failures_and_the_rest_keeps_running(
    tmp_path: Path, stub_env: dict[str, str], caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.INFO, logger="teleassist.launcher")
    policy = RestartPolicy(initial_delay_s=0.05, max_delay_s=0.2, crash_window_s=30.0, max_failures=4)
    with ProcessGroup(tmp_path / "logs", env=stub_env) as group:
        steady = group.start("steady", "stub_service", ["sleep"])
        group.start("crasher", "stub_service", ["crash", "3"])
        supervisor = Supervisor(group, policy)
        poll_until(lambda: (supervisor.poll(), "crasher" in supervisor.given_up)[1], 60, "the supervisor to give up")
        for _ in range(10):  # it stays given up on
            supervisor.poll()
            time.sleep(0.02)
        assert supervisor.restarts == {"crasher": 3}  # failures 1, 2, 3 restarted; the 4th in a row gives up
        assert group.processes[0] is steady and steady.popen.poll() is None  # the others keep running
    messages = [r.getMessage() for r in caplog.records if "crasher exited" in r.getMessage()]
    assert len(messages) == 4
    assert "crash loop: exit 4 in a row within 30 s of its start: giving up on it; the other services keep " \
           "running" in messages[3]


def test_a_second_signal_while_stopping_kills_what_ignores_the_first(
    tmp_path: Path, stub_env: dict[str, str], caplog: pytest.LogCaptureFixture
) -> None:
    """A service that ignores SIGTERM, with a child of its own: the stop waits for it (up to a minute) until a
    second Ctrl-C arrives, which kills its whole process group; and the Ctrl-C interrupts nothing else."""
    before = signal.getsignal(signal.SIGINT)
    group = ProcessGroup(tmp_path / "logs", env=stub_env)
    stubborn = group.start("stubborn", "stub_service", ["stubborn"])
    log = tmp_path / "logs" / "stubborn.log"
    grandchild = int(wait_for_line(log, r"grandchild pid (\d+)").group(1))

    def second_ctrl_c() -> None:
        wait_for_line(log, "got SIGTERM, ignoring it")
        os.kill(os.getpid(), signal.SIGINT)

    interrupter = threading.Thread(target=second_ctrl_c, daemon=True)
    interrupter.start()
    group.stop_all(timeout_s=60.0)
    interrupter.join(timeout=10)
    assert stubborn.popen.returncode == -signal.SIGKILL
    assert any("SIGINT while stopping: killing stubborn" in r.getMessage() for r in caplog.records)
    assert not any("ignored SIGTERM" in r.getMessage() for r in caplog.records)  # killed by the signal, not the timeout
    poll_until(lambda: not alive(grandchild), 10, "the service's own child to be killed with its group")
    assert signal.getsignal(signal.SIGINT) is before


LAUNCHER = '''
import json, sys, time
from pathlib import Path
from teleassist_services.launcher import ProcessGroup
group = ProcessGroup(Path(sys.argv[1]), parent_death=sys.argv[2])
pids = [group.start(f"stub-{i}", "stub_service", ["sleep"]).popen.pid for i in range(2)]
print(json.dumps(pids), flush=True)
time.sleep(600)
'''


@pytest.mark.parametrize("parent_death", ["signal", "watch"])
def test_the_children_stop_when_the_launcher_is_killed(tmp_path: Path, stub_env: dict[str, str],
                                                       parent_death: str) -> None:
    launcher = subprocess.Popen([sys.executable, "-c", LAUNCHER, str(tmp_path / "logs"), parent_death],
                                stdout=subprocess.PIPE, text=True, env={**os.environ, **stub_env})
    pids: list[int] = []
    try:
        pids = json.loads(launcher.stdout.readline())
        for i, pid in enumerate(pids):
            wait_for_line(tmp_path / "logs" / f"stub-{i}.log", f"stub sleep pid {pid}")
            assert os.getpgid(pid) == pid  # each in its own process group
        assert all(alive(pid) for pid in pids)
        launcher.kill()
        launcher.wait(timeout=10)
        poll_until(lambda: not any(alive(pid) for pid in pids), 10, f"the children {pids} to stop")
    finally:
        launcher.kill()
        for pid in pids:
            if alive(pid):
                os.kill(pid, signal.SIGKILL)


# ---- teleassist up, end to end ---------------------------------------------------------------------------------
class Up:
    """``python -m teleassist_services.cli up`` on free ports, its merged output collected by a thread."""

    def __init__(self, tmp_path: Path, ports: Callable[[], int], *extra: str) -> None:
        self.router_port, self.api_port, self.web_port = ports(), ports(), ports()
        self.workdir = tmp_path / "up"
        self.lines: list[str] = []
        self.popen = subprocess.Popen(
            [sys.executable, "-m", "teleassist_services.cli", "up", "--router-port", str(self.router_port),
             "--api-port", str(self.api_port), "--web-port", str(self.web_port), "--workdir", str(self.workdir),
             "--models-dir", str(tmp_path / "models"), "--data-dir", str(tmp_path / "demonstrations"), *extra],
            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
            env={**os.environ, "OPENBLAS_NUM_THREADS": "1", "TELEASSIST_API_TOKEN": "k3Zp9qLx2vR7tYw4mN8bC6dF0gH5jS1u"},
        )
        self.reader = threading.Thread(target=self._read, daemon=True)
        self.reader.start()

    def _read(self) -> None:
        for line in self.popen.stdout:
            self.lines.append(line)

    def output(self) -> str:
        return "".join(self.lines)

    def wait_up(self, timeout_s: float = 180.0) -> None:
        poll_until(lambda: "teleassist is up" in self.output() or self.popen.poll() is not None,
                   timeout_s, "teleassist is up")
        assert "teleassist is up" in self.output(), self.output()[-3000:]

    def pids(self) -> dict[str, int]:
        """The newest pid of each service, from the launcher's "started <name> (pid <n>)" lines."""
        return {name: int(pid) for name, pid in re.findall(r"started (\S+) \(pid (\d+)\)", self.output())}

    def restarted_at(self, name: str, count: int) -> float:
        """When the launcher logged the ``count``-th restart of ``name`` (its log's clock, seconds since the epoch)."""
        match = re.search(rf"^(\S+ \S+) teleassist.launcher INFO restarting {name} \(restart {count}\)$", self.output(),
                          re.MULTILINE)
        assert match, f"no restart {count} of {name} in the launcher's output"
        return datetime.strptime(match.group(1), "%Y-%m-%d %H:%M:%S,%f").timestamp()

    def all_pids(self) -> set[int]:
        return {int(pid) for pid in re.findall(r"started \S+ \(pid (\d+)\)", self.output())}

    def cleanup(self) -> None:
        if self.popen.poll() is None:
            self.popen.kill()
            self.popen.wait()
        for pid in self.all_pids():
            if alive(pid):
                os.killpg(pid, signal.SIGKILL)


@pytest.fixture
def up_factory(tmp_path: Path, free_port_factory: Callable[[], int]) -> Iterator[Callable[..., Up]]:
    ups: list[Up] = []

    def make(*extra: str) -> Up:
        ups.append(Up(tmp_path, free_port_factory, *extra))
        return ups[-1]

    yield make
    for up in ups:
        up.cleanup()


def client_session(up: Up, subject: str = RECORDER) -> zenoh.Session:
    """A client of ``up``'s router logged in as ``subject`` with the password ``teleassist up`` made for it (the
    router admits no session without one). The default, the demo's recorder, reads the arm's state and the
    liveliness tokens and may put nothing that moves the arm."""
    config = zenoh_config(client_options(up.workdir / "security", subject, f"tcp/127.0.0.1:{up.router_port}"))
    config.insert_json5("scouting/delay", "0")
    return zenoh.open(config)


class Watch:
    """Liveliness tokens (the set of services alive now) and the arm's published states, from a client session."""

    def __init__(self, session: zenoh.Session) -> None:
        self.lock = threading.Lock()
        self.alive: set[str] = set()
        self.states: list[tuple[float, ArmState]] = []  # (receive time, state)
        self.subscribers = [
            session.liveliness().declare_subscriber(KEYS.alive_any, self._on_token, history=True),
            session.declare_subscriber(KEYS.arm_state, self._on_state),
        ]

    def _on_token(self, sample: zenoh.Sample) -> None:
        service = KEYS.service_from_key(str(sample.key_expr))
        with self.lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self.alive.add(service)
            else:
                self.alive.discard(service)

    def _on_state(self, sample: zenoh.Sample) -> None:
        state = ArmState.decode(sample.payload.to_bytes())
        with self.lock:
            self.states.append((time.monotonic(), state))
            del self.states[:-20000]

    def is_alive(self, service: str) -> bool:
        with self.lock:
            return service in self.alive

    def states_since(self, t: float) -> list[tuple[float, ArmState]]:
        with self.lock:
            return [p for p in self.states if p[0] >= t]


SERVICES = ["arm-simulation", "assistance-fusion", "model-training", "operator-console"]


@pytest.mark.slow
def test_up_restarts_every_killed_service_within_seconds_and_the_arm_holds_meanwhile(
    up_factory: Callable[..., Up],
) -> None:
    up = up_factory()
    up.wait_up()
    # A second stack on the same ports is refused at once, and does not disturb this one.
    second = subprocess.run(
        [sys.executable, "-m", "teleassist_services.cli", "up", "--router-port", str(up.router_port), "--api-port",
         str(up.api_port), "--web-port", str(up.web_port), "--workdir", str(up.workdir.parent / "second")],
        cwd=REPO, capture_output=True, text=True, timeout=60,
    )
    assert second.returncode != 0
    assert f"port {up.router_port} (--router-port) on 127.0.0.1 is already in use" in second.stderr
    assert "is up" not in second.stderr + second.stdout
    assert len(second.stderr.strip().splitlines()) == 1, second.stderr
    assert not (up.workdir.parent / "second").exists()  # it started nothing
    assert all(alive(pid) for pid in up.all_pids()) and "exited" not in up.output()  # the first stack runs on
    back_s, restarted_s = {}, {}
    with client_session(up) as session:
        watch = Watch(session)
        poll_until(lambda: all(watch.is_alive(s) for s in SERVICES), 10, "every service's token")
        poll_until(lambda: len(watch.states_since(time.monotonic() - 0.5)) > 10, 10, "the arm's state")
        for victim in [*SERVICES, "zenoh-router"]:
            old = up.pids()[victim]
            killed_at, killed_wall = time.monotonic(), time.time()
            os.kill(old, signal.SIGKILL)
            if victim == "zenoh-router":  # every token goes with it; the restarted router routes them again
                poll_until(lambda: not watch.is_alive("arm-simulation"), 5, "the tokens to vanish with the router")
                poll_until(lambda: all(watch.is_alive(s) for s in SERVICES),
                           BACK_TIMEOUT_S, "every token back through the restarted router")
            else:
                poll_until(lambda v=victim: not watch.is_alive(v), 5, f"{victim}'s token to vanish")
                poll_until(lambda v=victim: watch.is_alive(v), BACK_TIMEOUT_S, f"{victim}'s token back")
            back_s[victim] = time.monotonic() - killed_at
            restarted_s[victim] = up.restarted_at(victim, 1) - killed_wall
            assert restarted_s[victim] < RESTART_WITHIN_S, f"{victim} restarted {restarted_s[victim]:.1f} s after kill"
            assert up.pids()[victim] != old and alive(up.pids()[victim])
            time.sleep(0.5)
            # Nobody operates: the arm holds still through the kill and the restart (a restarted arm-simulation
            # starts where the arm rests, at its home).
            during = watch.states_since(killed_at)
            poses = np.array([state.pose for _, state in during])
            moved = np.max(np.linalg.norm(poses[:, :2] - poses[0, :2], axis=1))
            assert moved < 3e-3, f"the arm moved {moved * 1e3:.1f} mm while {victim} was restarted"
            speed = max(np.linalg.norm(state.velocity[:2]) for _, state in during)
            assert speed < 1e-2, f"the arm moved at {speed:.3f} m/s while {victim} was restarted"
            if victim == "assistance-fusion":  # the arm held while no reference came
                assert any(state.status == StatusCode.STALE_REFERENCE for _, state in during)
            assert re.search(rf"{victim} exited \(signal SIGKILL\) after [\d.]+ s; restarting it in 0.5 s\.",
                             up.output())
            assert f"restarting {victim} (restart 1)" in up.output()
        for s in watch.subscribers:
            s.undeclare()
    print(f"restarted after kill -9 (s): {json.dumps({k: round(v, 2) for k, v in restarted_s.items()})}")
    print(f"token back after kill -9 (s): {json.dumps({k: round(v, 2) for k, v in back_s.items()})}")
    assert "Traceback" not in up.output()
    up.popen.send_signal(signal.SIGINT)  # a double Ctrl-C, the second one while stopping: no service is left behind
    poll_until(lambda: "stopping (a second Ctrl-C kills what is left)" in up.output(), 30, "the stop to begin")
    up.popen.send_signal(signal.SIGINT)
    assert up.popen.wait(timeout=60) == 0
    up.reader.join(timeout=10)
    print("the second SIGINT", "killed" if "SIGINT while stopping: killing" in up.output() else "was logged")
    assert "Traceback" not in up.output() and "KeyboardInterrupt" not in up.output()
    poll_until(lambda: not any(alive(pid) for pid in up.all_pids()), 10, "every service to stop")


def resume_speed_m_s() -> float:
    """The arm's bound on its speed when it resumes tracking after a hold (or a start): arm-simulation's
    ``resume_speed_m_s`` where it ramps, else the planar robot's bound on its speed."""
    return getattr(ArmConfig(), "resume_speed_m_s", None) or make_robot("planar").max_speed


def assert_speed_bounded(states: list[tuple[float, ArmState]], bound: float, what: str) -> None:
    """Neither the arm's own velocity nor its pose from one published state to the next (on the arm's clock: the
    states' stamps, with 1 mm of slack) goes faster than ``bound`` (with 50 % over it for the impedance's lag)."""
    assert len(states) > 100, f"too few arm states {what}: {len(states)}"
    limit = 1.5 * bound
    speed = max(float(np.linalg.norm(state.velocity[:2])) for _, state in states)
    print(f"the arm's top speed {what}: {speed:.3f} m/s (bound {bound:g} m/s)")
    assert speed <= limit, f"the arm moved at {speed:.3f} m/s {what}; its bound is {bound:g} m/s"
    for (_, s0), (_, s1) in itertools.pairwise(states):
        step = float(np.linalg.norm(np.asarray(s1.pose[:2]) - np.asarray(s0.pose[:2])))
        dt = (s1.stamp_ns - s0.stamp_ns) * 1e-9
        assert step <= limit * dt + 1e-3, f"the arm jumped {step * 1e3:.1f} mm in {dt:.3f} s {what} (states " \
                                          f"{s0.seq} and {s1.seq})"


def settled(watch: Watch, what: str, timeout_s: float = 30.0) -> None:
    """Wait until the arm has been still (below 2 mm/s) for half a second."""
    def still() -> bool:
        recent = watch.states_since(time.monotonic() - 0.5)
        return len(recent) > 50 and all(np.linalg.norm(state.velocity[:2]) < 2e-3 for _, state in recent)

    poll_until(still, timeout_s, what)


def speed_profile(states: list[tuple[float, ArmState]]) -> str:
    """The arm's top speed in each 0.25 s after the first state, in mm/s (for the test's output)."""
    t0, bins = states[0][0], {}
    for t, state in states:
        k = int((t - t0) / 0.25)
        bins[k] = max(bins.get(k, 0.0), float(np.linalg.norm(state.velocity[:2])) * 1e3)
    return " ".join(f"{bins[k]:.0f}" for k in sorted(bins))


@pytest.mark.slow
@pytest.mark.parametrize("victim", ["assistance-fusion", "arm-simulation"])
def test_up_the_arm_resumes_at_its_bounded_speed_after_a_restart(up_factory: Callable[..., Up], victim: str) -> None:
    """This test is the operator (no console), engaged; the arm rests where the fusion puts it. Then ``victim`` is
    killed by SIGKILL and restarted by the launcher, and the arm goes on at no more than its bounded resume speed:

    - the fusion: the arm holds while it is down; the operator moves 5 cm meanwhile, and the arm resumes toward
      the new reference;
    - the arm-simulation (the operator moved 5 cm first, and the arm followed): the restarted one starts at its
      home, 5 cm from where the reference holds it; the fusion holds it there (another boot of the arm) until the
      operator lets go and engages again, and then it does not race there.
    """
    up = up_factory("--no-console")
    up.wait_up()
    bound = resume_speed_m_s()
    with client_session(up, OPERATOR) as session:  # it commands the arm, as the console would
        watch = Watch(session)
        poll_until(lambda: len(watch.states_since(time.monotonic() - 0.5)) > 10, 10, "the arm's state")
        start = np.array(watch.states_since(0.0)[-1][1].pose)
        publisher = publisher_latest(session, KEYS.operator_command)
        offset = np.zeros(3)
        engaged = threading.Event()
        engaged.set()
        stop = threading.Event()

        def operate() -> None:
            seq = 0
            while not stop.is_set():
                publisher.put(OperatorCommand(seq=seq, space="planar", pose=start + offset,
                                              covariance=np.eye(3) * 1e-2, enabled=engaged.is_set(),
                                              source="test").encode())
                seq += 1
                time.sleep(0.01)

        operator = threading.Thread(target=operate, daemon=True)
        operator.start()
        try:
            settled(watch, "the arm to rest under the operator's command")
            if victim == "arm-simulation":
                offset[0] = 0.05
                poll_until(lambda: watch.states_since(0.0)[-1][1].pose[0] - start[0] > 0.03,
                           20, "the arm to follow the operator")
                settled(watch, "the arm to rest where the operator moved it")
            old = up.pids()[victim]
            killed_at = time.monotonic()
            os.kill(old, signal.SIGKILL)
            poll_until(lambda: not watch.is_alive(victim), 5, f"{victim}'s token to vanish")
            if victim == "assistance-fusion":
                offset[0] = 0.05  # the operator moves on while the fusion is down
            poll_until(lambda: watch.is_alive(victim), BACK_TIMEOUT_S, f"{victim}'s token back")
            back_at = time.monotonic()
            time.sleep(1.0)
            if victim == "arm-simulation":  # held where the new arm is until the operator engages again
                held = watch.states_since(back_at + 0.5)
                moved = max(float(np.linalg.norm(s.pose[:2] - held[0][1].pose[:2])) for _, s in held)
                assert moved < 3e-3, f"the restarted arm moved {moved * 1e3:.1f} mm before the operator re-engaged"
                engaged.clear()
                time.sleep(0.3)
                engaged.set()
                held_x = held[-1][1].pose[0]
                poll_until(lambda: abs(watch.states_since(0.0)[-1][1].pose[0] - held_x) > 0.01,
                           20, "the arm to resume toward the operator once engaged again")
            settled(watch, f"the arm to rest after {victim} restarted")
            if victim == "assistance-fusion":
                during = watch.states_since(killed_at)
                assert any(state.status == StatusCode.STALE_REFERENCE for _, state in during)
            else:  # the new arm's states only: it starts at its home, wherever the old one was
                during = watch.states_since(back_at)
            print(f"after {victim} restarted, top speed per 0.25 s (mm/s): {speed_profile(during)}")
            assert_speed_bounded(during, bound, f"after {victim} restarted")
            travelled = abs(during[-1][1].pose[0] - during[0][1].pose[0])
            assert travelled > 0.02, f"the arm went {travelled * 1e3:.0f} mm only: the test saw no resume"
            assert up.pids()[victim] != old
        finally:
            stop.set()
            operator.join(timeout=5)
            for s in watch.subscribers:
                s.undeclare()
            publisher.undeclare()
    assert "Traceback" not in up.output()


@pytest.mark.slow
def test_up_a_service_that_keeps_dying_is_retried_with_a_growing_delay_and_the_others_keep_running(
    up_factory: Callable[..., Up],
) -> None:
    """The operator console is killed and its web port taken meanwhile: every restart fails at once (port in use),
    a crash loop the launcher names, retried after 0.5, 1, 2, 4 s...; the other services run on undisturbed. Once
    the port is free the console comes back."""
    up = up_factory()
    up.wait_up()
    before = up.pids()
    with client_session(up) as session:
        watch = Watch(session)
        poll_until(lambda: all(watch.is_alive(s) for s in SERVICES), 10, "every service's token")
        port_holder = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        try:
            os.kill(before["operator-console"], signal.SIGKILL)
            poll_until(lambda: not watch.is_alive("operator-console"), 10, "the console's token to vanish")
            port_holder.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            port_holder.bind(("127.0.0.1", up.web_port))  # before the restart, 0.5 s after the exit
            port_holder.listen()
            poll_until(lambda: "crash loop: exit 3 in a row" in up.output(), 180, "three exits in a row")
            for name in ("arm-simulation", "assistance-fusion", "model-training", "zenoh-router"):  # untouched
                assert up.pids()[name] == before[name] and alive(before[name]), name
                assert f"{name} exited" not in up.output()
            assert all(watch.is_alive(s) for s in SERVICES if s != "operator-console")
            assert len(watch.states_since(time.monotonic() - 0.5)) > 10  # the arm runs on
        finally:
            port_holder.close()
        poll_until(lambda: watch.is_alive("operator-console"), BACK_TIMEOUT_S, "the console back on its free port")
        for s in watch.subscribers:
            s.undeclare()
    exits = [line for line in up.output().splitlines() if "operator-console exited" in line]
    print("\n".join(exits))
    assert re.search(r"exited \(signal SIGKILL\) after [\d.]+ s; restarting it in 0\.5 s\.", exits[0])
    for n, delay in [(2, "1"), (3, "2"), (4, "4"), (5, "8"), (6, "8")][:len(exits) - 1]:
        assert re.search(rf"exited \(exit code 1\) after [\d.]+ s; crash loop: exit {n} in a row within 30 s of its "
                         rf"start: restarting it in {delay} s \(the delay doubles up to 8 s; the other services keep "
                         r"running\)", exits[n - 1]), exits[n - 1]
    assert "is the port taken?" in up.output()  # the console's own reason, in the log's tail
    assert "Traceback" not in up.output()


@pytest.mark.slow
def test_sigkill_of_up_stops_every_service(up_factory: Callable[..., Up]) -> None:
    up = up_factory("--no-console")
    up.wait_up()
    pids = up.all_pids()
    assert len(pids) == 4 and all(alive(pid) for pid in pids)
    names = {int(pid): name for name, pid in re.findall(r"started (\S+) \(pid (\d+)\)", up.output())}
    up.popen.kill()
    try:
        poll_until(lambda: not any(alive(pid) for pid in pids), 15, f"the services {pids} to stop with the launcher")
    except TimeoutError as exc:
        left = {names.get(pid, pid): Path(f"/proc/{pid}/status").read_text().split("\n")[2] for pid in pids
                if alive(pid)}
        raise AssertionError(f"{exc}; still running: {left}") from None


@pytest.mark.slow
@pytest.mark.parametrize("option", ["--router-port", "--api-port", "--web-port"])
def test_up_on_a_taken_port_fails_at_once_with_one_line_and_starts_nothing(
    up_factory: Callable[..., Up], option: str
) -> None:
    with listening_socket() as taken:
        port = taken.getsockname()[1]
        up = up_factory(option, str(port))  # the last occurrence of an option wins
        assert up.popen.wait(timeout=60) != 0
    up.reader.join(timeout=10)
    lines = up.output().splitlines()
    assert len(lines) == 1, lines
    assert f"port {port} ({option}) on 127.0.0.1 is already in use: stop what holds it or choose another with " \
           f"{option}" in lines[0]
    assert not (up.workdir / "logs").exists() and up.all_pids() == set()
