"""Two sites over one slow link: `teleassist up --site robot`, a link of 0.3 s each way, `up --site operator`.

The operator's router logs in to the robot's through the link (the console's grants). This test is first the
console (logged in at the operator's router as it; the web console, idle, would put its own released commands),
with a recorder at the robot's: the arm state's delay, a command's round trip to the fusion and back as a
reference, and a 2 s cut (the fusion holds on its command watchdog; the routers reconnect). Then the whole operator
site, its web console included. Figures are printed (``-s``; docs/sites.md).
"""

from __future__ import annotations

import asyncio
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
import zenoh
from conftest import non_loopback_ipv4, poll_until

from teleassist.keys import Keys
from teleassist.link import LinkProfile
from teleassist.messages import ArmState, FusionStatus, OperatorCommand, Reference, StatusCode
from teleassist.security import RECORDER
from teleassist.transport import zenoh_config
from teleassist_services.link_emulator import LinkEmulator
from teleassist_services.zenoh_router.credentials import client_options

pytestmark = pytest.mark.slow
REPO = Path(__file__).resolve().parents[2]
DELAY_S = 0.3  # each way
CUT_AT_S, CUT_S = 30.0, 2.0  # link time (from the operator site's start), in s




@contextmanager
def up(site: str, *flags: str) -> Iterator[subprocess.Popen]:
    """``teleassist up --site SITE FLAGS`` until it says it is up; SIGTERM on exit."""
    process = subprocess.Popen([sys.executable, "-m", "teleassist_services.cli", "up", "--site", site, *flags],
                               cwd=REPO,
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                               env={**os.environ, "OPENBLAS_NUM_THREADS": "1"})
    try:
        lines = []
        deadline = time.monotonic() + 180.0
        while time.monotonic() < deadline and process.poll() is None:
            lines.append(process.stdout.readline())
            if f"{site} site)" in lines[-1]:
                break
        assert f"{site} site)" in lines[-1], "".join(lines[-30:])
        threading.Thread(target=process.stdout.read, daemon=True).start()  # keep the pipe drained
        yield process
    finally:
        process.send_signal(signal.SIGTERM)
        try:
            process.wait(timeout=60.0)
        except subprocess.TimeoutExpired:
            process.kill()


@contextmanager
def link(profile: LinkProfile, upstream_port: int, host: str = "127.0.0.1") -> Iterator[LinkEmulator]:
    """A :class:`LinkEmulator` to ``host:upstream_port`` on its own event loop, in a thread."""
    started, ready, stop = threading.Event(), [], None

    async def serve() -> None:
        nonlocal stop
        stop = asyncio.Event()
        async with LinkEmulator(profile, upstream=(host, upstream_port)) as emulator:
            ready.append(emulator)
            started.set()
            await stop.wait()
        others = asyncio.all_tasks() - {asyncio.current_task()}  # connections still open: ended before the loop
        for task in others:
            task.cancel()
        await asyncio.gather(*others, return_exceptions=True)

    loop = asyncio.new_event_loop()
    thread = threading.Thread(target=loop.run_until_complete, args=(serve(),), daemon=True)
    thread.start()
    assert started.wait(10.0)
    try:
        yield ready[0]
    finally:
        loop.call_soon_threadsafe(stop.set)
        thread.join(10.0)


def session(options) -> zenoh.Session:
    config = zenoh_config(options)
    config.insert_json5("connect/timeout_ms", "5000")
    return zenoh.open(config)


def test_two_sites_over_a_slow_link(tmp_path: Path, free_port_factory) -> None:
    models = tmp_path / "models"
    shutil.copytree(REPO / "models", models, ignore=shutil.ignore_patterns("active.json"))
    robot_port, api_port, operator_port = (free_port_factory() for _ in range(3))
    workdir = tmp_path / "up"  # both sites on this machine: one folder of logins (docs/sites.md)
    common = ["--namespace", "default", "--workdir", str(workdir)]
    keys = Keys("default")
    with up("robot", *common, "--router-port", str(robot_port), "--api-port", str(api_port),
            "--models-dir", str(models), "--data-dir", str(tmp_path / "demonstrations")):
        profile = LinkProfile(delay_s=DELAY_S, cuts=((CUT_AT_S, CUT_S),))
        with link(profile, robot_port) as zenoh_link, link(LinkProfile(delay_s=DELAY_S), api_port) as rest_link, \
                session(client_options(workdir / "security", RECORDER, f"tcp/127.0.0.1:{robot_port}")) as recorder:
            through = ["--peer-router", f"tcp/127.0.0.1:{zenoh_link.port}", "--api-url",
                       f"http://127.0.0.1:{rest_link.port}"]
            with up("operator", *common, "--router-port", str(operator_port), "--no-console", *through), \
                    session(client_options(workdir / "security", "operator-console",
                                           f"tcp/127.0.0.1:{operator_port}")) as console:
                _measure(console, recorder, keys, zenoh_link, zenoh_link.now_s())
            operator_port = free_port_factory()  # the whole operator site now, its web console included
            with up("operator", *common, "--router-port", str(operator_port), "--web-port", str(free_port_factory()),
                    *through), \
                    session(client_options(workdir / "security", "operator-console",
                                           f"tcp/127.0.0.1:{operator_port}")) as console:
                _web_console(console, recorder, keys)


def test_the_robot_router_thins_the_fast_streams_across_a_tls_link(tmp_path: Path, free_port_factory) -> None:
    """``up --site robot --link-listen tls/<eth0's address> --link-interface eth0``: the operator site gets the arm
    state and the references at --link-state-hz, the robot site all of them; the frames cross unthinned."""
    found = non_loopback_ipv4()
    if found is None:
        pytest.skip("this machine has no IPv4 address off loopback to put the link on")
    interface, address = found
    workdir = tmp_path / "up"
    shutil.copytree(REPO / "models", tmp_path / "models", ignore=shutil.ignore_patterns("active.json"))
    subprocess.run([sys.executable, "-m", "teleassist_services.cli", "certs", "--out", str(workdir / "security"),
                    "--host", "127.0.0.1"], check=True, capture_output=True, timeout=120)
    robot_port, link_port, api_port, operator_port = (free_port_factory() for _ in range(4))
    common, keys = ["--namespace", "default", "--workdir", str(workdir)], Keys("default")
    with up("robot", *common, "--router-port", str(robot_port), "--api-port", str(api_port), "--models-dir",
            str(tmp_path / "models"), "--data-dir", str(tmp_path / "demonstrations"), "--link-listen",
            f"tls/{address}:{link_port}", "--link-interface", interface, "--link-state-hz", "20"), \
            link(LinkProfile(delay_s=0.05), link_port, address) as zenoh_link, \
            up("operator", *common, "--router-port", str(operator_port), "--no-console", "--peer-router",
               f"tls/127.0.0.1:{zenoh_link.port}", "--api-url", f"http://127.0.0.1:{api_port}"):
        counts, back = {}, 0.0
        for where, port, subject in (("operator", operator_port, "operator-console"), ("robot", robot_port, RECORDER)):
            with session(client_options(workdir / "security", subject, f"tcp/127.0.0.1:{port}")) as watcher:
                n = dict.fromkeys((keys.arm_state, keys.reference, keys.task_frames), 0)
                subscribers = [watcher.declare_subscriber(key, lambda _, key=key, n=n: n.__setitem__(key, n[key] + 1))
                               for key in n]
                poll_until(lambda n=n: n[keys.arm_state] > 0 and n[keys.reference] > 0, 60.0,
                           f"the arm state and the references at the {where} site")
                time.sleep(0.5)
                start = dict(n)
                time.sleep(3.0)
                counts[where] = {key: (n[key] - start[key]) / 3.0 for key in n}
                back = zenoh_link.counters().back.bytes_per_s if where == "operator" else back
                del subscribers
    print(f"\nper second: {counts}; the link carried {back:.0f} B/s to the operator site")
    for key in (keys.arm_state, keys.reference):
        assert 10.0 <= counts["operator"][key] <= 25.0, counts  # 20 Hz asked, what the link carried
        assert counts["robot"][key] > 200.0, counts  # 1 kHz on loopback (a busy machine runs the arm slower)
    assert counts["operator"][keys.task_frames] > 0.7 * counts["robot"][keys.task_frames], counts  # unthinned
    assert 0 < back < 100_000  # unthinned, the planar arm state and references alone are about 0.8 MB/s


def _web_console(console: zenoh.Session, recorder: zenoh.Session, keys: Keys) -> None:
    """The web console's own commands (released: nobody holds its dead-man) reach the fusion, and come back."""
    lock = threading.Lock()
    stamps: dict[int, int] = {}  # seq -> stamp_ns of the console's commands, as they reach the robot site
    trips: list[float] = []  # stamp of a command -> its first reference back at the operator site, in s
    statuses: list[FusionStatus] = []

    def on_command(sample: zenoh.Sample) -> None:
        command = OperatorCommand.decode(sample.payload.to_bytes())
        with lock:
            stamps[command.seq] = command.stamp_ns

    def on_reference(sample: zenoh.Sample) -> None:
        reference = Reference.decode(sample.payload.to_bytes())
        now_ns = time.time_ns()
        with lock:
            if reference.command_seq in stamps:
                trips.append((now_ns - stamps.pop(reference.command_seq)) * 1e-9)

    subscribers = [recorder.declare_subscriber(keys.operator_command, on_command),
                   recorder.declare_subscriber(keys.fusion_status, lambda sample: statuses.append(
                       FusionStatus.decode(sample.payload.to_bytes()))),
                   console.declare_subscriber(keys.reference, on_reference)]
    poll_until(lambda: len(trips) >= 100, 60.0, "references of the web console's commands")
    del subscribers
    with lock:
        median = float(np.median(trips))
    print(f"web console: its command -> reference back at the operator site: median {median:.4f} s, "
          f"min {min(trips):.4f} s, max {max(trips):.4f} s ({len(trips)} commands); fusion: {statuses[-1].status_text}")
    assert 2 * DELAY_S - 0.01 < median < 2 * DELAY_S + 0.3
    assert statuses[-1].status == StatusCode.OPERATOR_PAUSED


def _measure(console: zenoh.Session, recorder: zenoh.Session, keys: Keys, zenoh_link: LinkEmulator,
             t_up: float) -> None:
    lock = threading.Lock()
    state_delays: list[float] = []  # arm state: stamped at the robot, received at the operator site, in s
    states: list[ArmState] = []
    returns: dict[int, float] = {}  # command seq -> when its reference came back to the operator site
    robot_refs: list[tuple[float, Reference]] = []  # at the robot site: (link time, reference)
    fusion_statuses: list[FusionStatus] = []  # at the robot site

    def on_state(sample: zenoh.Sample) -> None:
        state = ArmState.decode(sample.payload.to_bytes())
        with lock:
            state_delays.append(time.time_ns() * 1e-9 - state.stamp_ns * 1e-9)
            states.append(state)

    def on_reference(sample: zenoh.Sample) -> None:
        reference = Reference.decode(sample.payload.to_bytes())
        with lock:
            returns.setdefault(reference.command_seq, time.monotonic())

    def on_robot_reference(sample: zenoh.Sample) -> None:
        reference = Reference.decode(sample.payload.to_bytes())
        with lock:
            robot_refs.append((zenoh_link.now_s(), reference))

    subscribers = [console.declare_subscriber(keys.arm_state, on_state),
                   console.declare_subscriber(keys.reference, on_reference),
                   recorder.declare_subscriber(keys.reference, on_robot_reference),
                   recorder.declare_subscriber(keys.fusion_status, lambda sample: fusion_statuses.append(
                       FusionStatus.decode(sample.payload.to_bytes())))]
    poll_until(lambda: len(states) > 50, 30.0, "the arm state at the operator site")
    pose = states[-1].pose.copy()
    sent: dict[int, float] = {}
    stop = threading.Event()

    def operate() -> None:  # the operator: a command every 20 ms, holding the arm where it is
        publisher = console.declare_publisher(keys.operator_command)
        seq = 0
        while not stop.is_set():
            seq += 1
            with lock:
                sent[seq] = time.monotonic()
            publisher.put(OperatorCommand("planar", pose, np.eye(3) * 1e-2, seq=seq, source="test").encode())
            time.sleep(0.02)

    operator = threading.Thread(target=operate, daemon=True)
    operator.start()
    try:
        poll_until(lambda: len(returns) > 100, 30.0, "references of the operator's commands")
        time.sleep(2.0)
        with lock:
            delays = np.array(state_delays[-200:])
            trips = np.array([returns[s] - sent[s] for s in sent if s in returns and s > 0][-100:])
        print(f"\narm state, robot -> operator site: mean {delays.mean():.4f} s, "
              f"min {delays.min():.4f} s, max {delays.max():.4f} s ({delays.size} states)")
        print(f"operator command -> reference back at the operator site: mean {trips.mean():.4f} s, "
              f"min {trips.min():.4f} s, max {trips.max():.4f} s ({trips.size} commands); up at link time "
              f"{t_up:.1f} s")
        assert DELAY_S - 0.02 < np.median(delays) < DELAY_S + 0.15
        # the fusion's estimate of the link's latency, from the commands' stamps (same clock: no skew here)
        latency_s = fusion_statuses[-1].counters["command_latency_us"] * 1e-6
        counters = zenoh_link.counters()
        print(f"fusion: link latency estimated {latency_s:.4f} s; link bytes per second: operator -> robot "
              f"{counters.forward.bytes_per_s:.0f} B/s, robot -> operator {counters.back.bytes_per_s:.0f} B/s "
              f"(totals {counters.forward.bytes_out} B, {counters.back.bytes_out} B)")
        assert DELAY_S - 0.01 < latency_s < DELAY_S + 0.15
        late = fusion_statuses[-1].counters["late_command_ticks"]
        ticks = fusion_statuses[-1].counters["ticks"]
        print(f"fusion: {late} of {ticks} ticks held on a late command (0.3 s is within max_command_age_s)")
        # A steady 0.3 s link is within the age limit: holds come only from the relay stalling (it shares this busy
        # process with 2,000 arm states a second decoded here); an age misjudged as too old would hold nearly all.
        assert late < 0.05 * ticks
        assert 0 < counters.forward.bytes_per_s < counters.back.bytes_per_s  # 50 commands vs 1000 arm states
        assert 2 * DELAY_S - 0.01 < np.median(trips) < 2 * DELAY_S + 0.3
        assert zenoh_link.now_s() < CUT_AT_S - 1.0, "the stack came up too late for the cut: raise CUT_AT_S"
        while zenoh_link.now_s() < CUT_AT_S:
            time.sleep(0.01)
        with lock:
            seq_at_cut = max(sent)
        poll_until(lambda: zenoh_link.now_s() > CUT_AT_S + CUT_S, CUT_S + 1.0, "the end of the cut")
        end = CUT_AT_S + CUT_S
        poll_until(lambda: any(s > seq_at_cut + 10 for s in returns), 30.0, "a reference after the cut")
        back = time.monotonic()
        t_back = zenoh_link.now_s() - (time.monotonic() - back)
        time.sleep(1.0)
    finally:
        stop.set()
        operator.join(2.0)
        del subscribers
    with lock:
        during = [(t, r) for t, r in robot_refs if CUT_AT_S <= t <= end]
        hold = next(t for t, r in during if r.status == StatusCode.STALE_COMMAND)
        assert all(r.status == StatusCode.STALE_COMMAND for t, r in during if t > hold)  # it holds until the end
        tracking = next(t for t, r in robot_refs if t > end and r.command_seq > seq_at_cut)
    print(f"cut at {CUT_AT_S:.1f} s for {CUT_S:.1f} s: the fusion holds {hold - CUT_AT_S:.3f} s after it began "
          f"(STALE_COMMAND); after it, commands reach the fusion {tracking - end:.3f} s and their references the "
          f"operator site {t_back - end:.3f} s after the cut ended")
    assert hold - CUT_AT_S < 0.5
    assert tracking - end < 15.0
