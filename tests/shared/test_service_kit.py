"""Tests of teleassist.service_kit: settings declared once, parsed from flags over environment over defaults.

The runtime runs against real parts: signals sent to this process, a real Zenoh session on loopback (multicast
scouting off) whose health token and queryable another session sees come and go.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from typing import Literal

import httpx
import pytest
import uvicorn
from conftest import poll_until
from fastapi import FastAPI
from pydantic import Field, SecretStr

from teleassist.keys import Keys
from teleassist.messages import Health
from teleassist.service_kit import ServiceRuntime, ServiceSettings, parse_settings, setting, stop_on_signals
from teleassist.transport import ZenohOptions, query_latest

WAIT_S = 10.0


class Example(ServiceSettings):
    zenoh: ZenohOptions = Field(default_factory=ZenohOptions)
    rate_hz: float = setting(100.0, "rate, in Hz", gt=0.0, allow_inf_nan=False)
    robot: Literal["planar", "baxter"] = setting("planar", "robot")
    wake: bool = setting(True, "tick only on deadlines")
    verbose: bool = setting(False, "say more", env=False)
    url: str | None = setting(None, "base URL", flag=("--url", "--api-url"), env="EXAMPLE_URL")
    token: SecretStr | None = setting(None, flag=False, env=("EXAMPLE_READ_TOKEN", "EXAMPLE_TOKEN"))
    duration_s: float | None = setting(None, "run this long, in s", ge=0.0, allow_inf_nan=False)


def parse(argv, environ=None) -> Example:
    return parse_settings(Example, argv, prog="example", environ={} if environ is None else environ)


def test_defaults_flags_and_environment():
    assert parse([]) == Example()
    env = {"TELEASSIST_RATE_HZ": "250", "TELEASSIST_WAKE": "0", "EXAMPLE_URL": "http://h:1", "EXAMPLE_TOKEN": "t",
           "TELEASSIST_VERBOSE": "1", "TELEASSIST_ZENOH_CONNECT": "tcp/a:1, tcp/b:2", "TELEASSIST_LOG_LEVEL": "debug"}
    config = parse([], env)
    assert (config.rate_hz, config.wake, config.url) == (250.0, False, "http://h:1")
    assert config.token.get_secret_value() == "t"
    assert not config.verbose  # a setting with env=False reads no environment variable
    assert config.zenoh.connect == ("tcp/a:1", "tcp/b:2") and config.log_level == "DEBUG"
    config = parse(["--rate-hz", "50", "--api-url", "http://x:2", "--verbose", "--connect", "tcp/c:3"], env)
    assert (config.rate_hz, config.url, config.verbose) == (50.0, "http://x:2", True)
    assert config.zenoh.connect == ("tcp/c:3",)  # a flag wins over the environment
    assert parse([], {**env, "EXAMPLE_READ_TOKEN": "r"}).token.get_secret_value() == "r"  # the first variable wins
    assert not parse(["--no-wake"]).wake and parse(["--duration-s", "0"]).duration_s == 0.0


def test_a_plain_constructor_reads_no_environment(monkeypatch):
    monkeypatch.setenv("TELEASSIST_RATE_HZ", "7")
    assert Example().rate_hz == 100.0
    assert parse_settings(Example, [], prog="example").rate_hz == 7.0  # os.environ by default


def test_zenoh_flags_build_the_options():
    config = parse(["--mode", "client", "--connect", "tcp/127.0.0.1:7447", "--no-multicast-scouting"])
    assert config.zenoh == ZenohOptions(mode="client", connect=("tcp/127.0.0.1:7447",), multicast_scouting=False)
    unset = parse([], {"ZENOH_CONFIG": "/etc/zenoh.json5"}).zenoh  # with a file, what is unset is left to it
    assert (unset.mode, unset.multicast_scouting, unset.config_file) == (None, None, "/etc/zenoh.json5")


@pytest.mark.parametrize(
    ("argv", "environ", "match"),
    [
        (["--rate-hz", "0"], {}, r"argument --rate-hz: Input should be greater than 0, got '0'"),  # out of bounds
        (["--rate-hz", "nan"], {}, r"argument --rate-hz: Input should be a finite number"),  # not finite
        ([], {"TELEASSIST_RATE_HZ": "x"}, r"TELEASSIST_RATE_HZ: Input should be a valid number.*got 'x'"),  # env
        (["--robot", "ur5"], {}, r"argument --robot: invalid choice: 'ur5'"),  # argparse's own check
        ([], {"TELEASSIST_ROBOT": "ur5"}, r"TELEASSIST_ROBOT: Input should be 'planar' or 'baxter'"),  # env choice
        (["--mode", "client", "--listen", "tcp/0.0.0.0:1"], {}, r"a Zenoh client only connects"),  # Zenoh options
        (["--credentials", "/nonexistent/file"], {}, r"cannot read the Zenoh credentials file"),  # unreadable
        (["--unknown"], {}, r"unrecognized arguments: --unknown"),  # not a flag
    ],
)
def test_bad_values_exit_2_with_a_usage_message(argv, environ, match, capsys):
    with pytest.raises(SystemExit, match="2"):
        parse(argv, environ)
    err = capsys.readouterr().err
    assert err.startswith("usage: example") and __import__("re").search(match, err), err


def test_a_secret_is_never_shown(capsys):
    class Strict(ServiceSettings):
        token: SecretStr = setting(SecretStr("x" * 16), flag=False, min_length=16)

    with pytest.raises(SystemExit, match="2"):
        parse_settings(Strict, [], prog="strict", environ={"TELEASSIST_TOKEN": "hunter2"})
    err = capsys.readouterr().err
    assert "TELEASSIST_TOKEN: Value should have at least 16 items" in err and "hunter2" not in err


def test_help_lists_each_flag_with_its_variable_and_default(capsys):
    with pytest.raises(SystemExit, match="0"):
        parse(["--help"])
    out = " ".join(capsys.readouterr().out.split())
    assert "--rate-hz RATE_HZ rate, in Hz (env TELEASSIST_RATE_HZ; 100)" in out
    assert "--url URL, --api-url URL base URL (env EXAMPLE_URL)" in out
    assert "--verbose say more" in out and "--no-multicast-scouting" in out and "--token" not in out


# ---------------------------------------------------------------------------------------------------------
# Runtime
# ---------------------------------------------------------------------------------------------------------


def test_sigterm_sets_the_stop_event_and_the_handlers_come_back():
    before = signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)
    stop = threading.Event()
    with stop_on_signals(stop):
        assert signal.getsignal(signal.SIGTERM) not in before
        os.kill(os.getpid(), signal.SIGTERM)
        assert stop.wait(WAIT_S)
    assert (signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)) == before


def test_no_handler_is_installed_off_the_main_thread():
    before, seen = signal.getsignal(signal.SIGTERM), []

    def body() -> None:
        with stop_on_signals(threading.Event()):
            seen.append(signal.getsignal(signal.SIGTERM))

    thread = threading.Thread(target=body)
    thread.start()
    thread.join(WAIT_S)
    assert seen == [before]


def test_a_signal_taken_by_another_thread_still_ends_the_wait():
    # Python runs the handler in the main thread only when it wakes: wait() steps in 0.05 s.
    with ServiceRuntime() as runtime:
        threading.Timer(0.1, os.kill, (os.getpid(), signal.SIGINT)).start()
        start = time.monotonic()
        runtime.wait(0.05)
    assert time.monotonic() - start < WAIT_S


def test_duration_sets_the_stop_event():
    with ServiceRuntime(duration_s=0.05) as runtime:
        assert runtime.stop.wait(WAIT_S)


def test_the_session_and_health_live_as_long_as_the_runtime(zenoh_config_factory, zenoh_session_factory, free_port):
    keys = Keys("kit-test")
    observer = zenoh_session_factory(listen=[free_port])
    key = keys.health("arm-simulation")
    with ServiceRuntime(zenoh_config_factory(connect=[free_port])) as runtime:
        session = runtime.session
        poll_until(lambda: observer.info.peers_zid(), WAIT_S, "the runtime's session connected")
        runtime.declare_health(keys, "arm-simulation", lambda: Health(service="arm-simulation", status="degraded"))
        reply = poll_until(lambda: query_latest(observer, key, Health, timeout_s=0.5), WAIT_S, "a health reply")
        assert (reply.service, reply.status, reply.seq) == ("arm-simulation", "degraded", 0)
    assert runtime.session is None and session.is_closed()
    assert query_latest(observer, key, Health, timeout_s=0.2) is None


def test_a_runtime_without_zenoh_options_has_no_session():
    with ServiceRuntime() as runtime, pytest.raises(RuntimeError, match="has no Zenoh session"):
        runtime.declare_health(Keys(), "arm-simulation", lambda: Health(service="arm-simulation"))


def _server(port: int) -> uvicorn.Server:
    app = FastAPI()
    app.get("/ping")(lambda: "pong")
    return uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_config=None, lifespan="off"))


def test_the_http_server_runs_until_the_runtime_stops_it(free_port_factory):
    port = free_port_factory()
    with ServiceRuntime() as runtime:
        thread = runtime.serve_http(_server(port), "kit-http", WAIT_S, WAIT_S)
        assert thread is not None and httpx.get(f"http://127.0.0.1:{port}/ping", timeout=WAIT_S).json() == "pong"
    assert not thread.is_alive()
    with pytest.raises(httpx.ConnectError):
        httpx.get(f"http://127.0.0.1:{port}/ping", timeout=WAIT_S)


@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")  # uvicorn's SystemExit(3)
def test_an_http_server_that_cannot_listen_is_reported(free_port_factory):
    with socket.socket() as taken, ServiceRuntime() as runtime:
        taken.bind(("127.0.0.1", free_port_factory()))
        taken.listen()
        assert runtime.serve_http(_server(taken.getsockname()[1]), "kit-http", WAIT_S, WAIT_S) is None


def test_a_service_that_only_encodes_never_loads_numba():
    # numba's import and the compiled message check cost about a second of start-up: the router and the kit take
    # them only when something decodes (a LatestSlot loads the check when it is made).
    code = ("import sys, teleassist_services.zenoh_router.__main__, teleassist.service_kit; "
            "assert not {'numba', 'pydantic_settings'} & set(sys.modules), sorted(sys.modules)")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)
