"""The operator console's web page, in a real headless browser (Debian's chromium driven by Playwright), against the
real services run as subprocesses: arm-simulation, assistance-fusion, model-training and the console (``--web``).
The test's own Zenoh session is the router they all connect to, and subscribes to what the console publishes.

What a person would do and see is checked: the page connects and shows the robot (pixel statistics of a
screenshot, not a blank canvas), keys held in the page jog the ``OperatorCommand`` on Zenoh only while the dead-man
is held and the arm follows, models are switched, a session is recorded, uploaded and trained into a model that
becomes active, and the page stays up and says so plainly while the arm and then the console itself restart. Every
request the page makes is intercepted: one to an address other than this machine fails the test. Half-sent requests
to the console and to model-training, left hanging meanwhile, are closed by the servers.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import httpx
import numpy as np
import pytest
import zenoh
from conftest import poll_until
from mcap.reader import make_reader
from PIL import Image
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Bag2Writer

from teleassist import ros2
from teleassist.keys import Keys
from teleassist.messages import ArmState, MessageError, OperatorCommand
from teleassist.synthetic import pose_ndt_demonstrations

playwright_api = pytest.importorskip("playwright.sync_api")

REPO = Path(__file__).resolve().parents[2]
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run", "--disable-quic"]
LOCAL_HOSTS = {"127.0.0.1", "localhost", "::1", "[::1]"}
TOKEN = "test-operator-console-web-token-8d1e"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
START_S = 90.0  # bound of the waits for services to come up (imports, Baxter's meshes) on a busy 2-core machine
WAIT_S = 30.0  # bound of every other wait
# The services run slower than their defaults, to leave the 2 cores to the browser's software WebGL.
ARM_ARGS = ["--rate-hz", "500", "--state-rate-hz", "250", "--frames-rate-hz", "50"]
FUSION_ARGS = ["--rate-hz", "250", "--control-dt-s", "0.002"]


logger = logging.getLogger(__name__)
_T0 = [time.monotonic()]


def phase(what: str) -> None:
    """Log the test's progress with the time since its start (shown by pytest when a test fails)."""
    logger.info("%6.1f s  %s", time.monotonic() - _T0[0], what)


class Services:
    """The services as subprocesses (``python -m services.<name>``), logs in ``tmp_path``."""

    def __init__(self, tmp_path: Path, port: int, namespace: str) -> None:
        self.tmp_path, self.namespace = tmp_path, namespace
        self.common = ["--namespace", namespace, "--connect", f"tcp/127.0.0.1:{port}", "--no-multicast-scouting",
                       "--log-level", "INFO"]
        self.env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "TELEASSIST_API_TOKEN": TOKEN}
        self.procs: dict[str, subprocess.Popen] = {}
        self.argv: dict[str, list[str]] = {}

    def start(self, name: str, module: str, *args: str) -> None:
        self.argv[name] = [sys.executable, "-m", module, *self.common, *args]
        log = open(self.tmp_path / f"{name}.log", "ab")  # noqa: SIM115 (closed with the process)
        self.procs[name] = subprocess.Popen(self.argv[name], cwd=REPO, env=self.env, stdout=log,
                                            stderr=subprocess.STDOUT)
        log.close()

    def stop(self, name: str) -> int:
        proc = self.procs.pop(name)
        proc.send_signal(signal.SIGTERM)
        try:
            return proc.wait(20)
        except subprocess.TimeoutExpired:
            proc.kill()
            pytest.fail(f"{name} did not stop within 20 s of SIGTERM")

    def restart(self, name: str) -> None:
        argv = self.argv[name]
        log = open(self.tmp_path / f"{name}.log", "ab")  # noqa: SIM115
        self.procs[name] = subprocess.Popen(argv, cwd=REPO, env=self.env, stdout=log, stderr=subprocess.STDOUT)
        log.close()

    def check_alive(self) -> None:
        for name, proc in self.procs.items():
            if proc.poll() is not None:
                tail = (self.tmp_path / f"{name}.log").read_text(errors="replace")[-3000:]
                pytest.fail(f"{name} exited with code {proc.returncode}:\n{tail}")

    def close(self) -> None:
        for name in list(self.procs):
            proc = self.procs.pop(name)
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(20)
            except subprocess.TimeoutExpired:
                proc.kill()


class Stream:
    """Every message of one type on a key, decoded, with its arrival time (Zenoh callback thread)."""

    def __init__(self, session: zenoh.Session, key: str, message_cls: type) -> None:
        self.message_cls = message_cls
        self._lock = threading.Lock()
        self.items: list[Any] = []
        self._sub = session.declare_subscriber(key, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            message = self.message_cls.decode(sample.payload.to_bytes())
        except MessageError:
            return
        with self._lock:
            self.items.append(message)

    def __len__(self) -> int:
        with self._lock:
            return len(self.items)

    def since(self, start: int) -> list[Any]:
        with self._lock:
            return self.items[start:]

    def latest(self) -> Any:
        with self._lock:
            return self.items[-1] if self.items else None


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    if not os.path.exists(CHROMIUM):
        pytest.fail(f"{CHROMIUM} is missing: install Debian's browser with 'apt-get install -y chromium'")
    with playwright_api.sync_playwright() as playwright:
        instance = playwright.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        yield instance
        instance.close()


class Page:
    """A browser page on the console, with every request checked to stay on this machine."""

    def __init__(self, browser: Any, url: str) -> None:
        self.context = browser.new_context(viewport={"width": 1280, "height": 800})
        self.blocked: list[str] = []
        self.websockets: list[str] = []
        self.errors: list[str] = []
        self.context.route("**/*", self._route)
        # The Gamepad API with a pad the test moves (a browser has no way to plug one in): only on the console's page.
        self.context.add_init_script("""
            if (location.pathname === "/") {
              window.__pad = {id: "test pad (STANDARD GAMEPAD)", connected: true, mapping: "standard",
                              plugged: false, axes: [0, 0, 0, 0],
                              buttons: Array.from({length: 17}, () => ({pressed: false, value: 0}))};
              navigator.getGamepads = () => [window.__pad.plugged ? window.__pad : null];
            }""")
        self.page = self.context.new_page()
        self.page.on("websocket", lambda ws: self.websockets.append(ws.url))
        self.page.on("pageerror", lambda error: self.errors.append(str(error)))
        self.page.goto(url)
        self.page.evaluate("window.__loaded_once = true")  # gone if the page ever reloads

    def sign_in(self, token: str) -> None:
        """Sign in through the page's form: first a wrong token (refused, the page stays signed out), then ``token``."""
        self.wait("document.body.dataset.auth === 'signed-out'", "the sign-in form", START_S)
        assert self.page.evaluate("document.body.dataset.ws") != "open", "the page is live before signing in"
        self.page.fill("#signin-token", token + "-wrong")
        self.page.click("#signin-submit")
        self.wait("document.getElementById('signin-error').textContent === 'wrong token'", "the refused sign-in")
        self.page.fill("#signin-token", token)
        self.page.click("#signin-submit")
        self.wait("document.body.dataset.auth === 'signed-in'", "the sign-in")

    def _route(self, route: Any) -> None:
        url = route.request.url
        parts = urlsplit(url)
        if parts.scheme in ("data", "blob") or (parts.scheme in ("http", "https", "ws", "wss")
                                                and parts.hostname in LOCAL_HOSTS):
            route.continue_()
        else:
            self.blocked.append(url)
            route.abort()

    def wait(self, expression: str, what: str, timeout_s: float = WAIT_S) -> None:
        try:
            self.page.wait_for_function(expression, timeout=timeout_s * 1000)
        except playwright_api.TimeoutError:
            body = self.page.evaluate("JSON.stringify(document.body.dataset)")
            pytest.fail(f"timed out after {timeout_s} s waiting for {what} (page state {body})")

    def text(self, selector: str) -> str:
        return self.page.inner_text(selector)

    def dismiss_viewer_notices(self) -> None:
        """Close the 3D view's 'software WebGL' notice, if shown (it hides part of the view in a picture)."""
        for frame in self.page.frames:
            if "/viewer/" in frame.url:
                frame.evaluate("document.querySelector('#webgl-software-rendering .mantine-Notification-closeButton')"
                               "?.click()")
                try:
                    frame.wait_for_function("!document.getElementById('webgl-software-rendering')", timeout=30000)
                except playwright_api.TimeoutError:
                    logger.warning("the 3D view's notice did not close: it stays in the picture")

    def viewer_pixels(self, path: Path) -> np.ndarray:
        """A screenshot of the page, saved to ``path``; returns the 3D view's part as RGB, shape (h, w, 3)."""
        self.page.screenshot(path=str(path))
        box = self.page.locator("#viewer").bounding_box()
        image = np.asarray(Image.open(path).convert("RGB"))
        x0, y0 = int(box["x"]), int(box["y"])
        return image[y0 : y0 + int(box["height"]), x0 : x0 + int(box["width"])]

    def wait_for_pixels(self, path: Path, count: Callable[[np.ndarray], int], minimum: int, what: str,
                        timeout_s: float = WAIT_S) -> np.ndarray:
        """Screenshots until ``count(pixels of the 3D view) > minimum`` (the view draws what it received late
        where WebGL runs in software); returns the last one's pixels as int, shape (h, w, 3)."""
        deadline = time.monotonic() + timeout_s
        while True:
            pixels = self.viewer_pixels(path).astype(int)
            found = count(pixels)
            if found > minimum:
                return pixels
            if time.monotonic() > deadline:
                pytest.fail(f"after {timeout_s} s the 3D view shows {found} pixels of {what}, expected more than "
                            f"{minimum} (last screenshot: {path})")
            time.sleep(0.5)

    def check_local_only(self) -> None:
        assert self.blocked == [], f"the page asked for non-local addresses: {self.blocked}"
        foreign = [u for u in self.websockets if urlsplit(u).hostname not in LOCAL_HOSTS]
        assert foreign == [], f"the page opened websockets to non-local addresses: {foreign}"
        assert self.errors == [], f"JavaScript errors on the page: {self.errors}"

    def close(self) -> None:
        self.context.close()


@pytest.fixture
def stack(zenoh_session_factory, free_port_factory, tmp_path) -> Iterator[tuple[zenoh.Session, Services]]:
    """The test's router session and a :class:`Services` whose processes connect to it."""
    port = free_port_factory()
    session = zenoh_session_factory(listen=[port], mode="router")
    services = Services(tmp_path, port, f"web-{port}")
    yield session, services
    services.close()


def start_common(services: Services, robot: str, model: str, web_port: int, api_port: int, tmp_path: Path,
                 surface: str | None = None, console_args: tuple[str, ...] = ()) -> None:
    shutil.copytree(REPO / "models", tmp_path / "models")
    services.start("arm-simulation", "teleassist_services.arm_simulation", "--robot", robot, *ARM_ARGS,
                   *([f"--surface={surface}"] if surface else []))
    services.start("assistance-fusion", "teleassist_services.assistance_fusion", *FUSION_ARGS, "--api-url",
                   f"http://127.0.0.1:{api_port}")
    services.start("model-training", "teleassist_services.model_training", "--port", str(api_port), "--models-dir",
                   str(tmp_path / "models"), "--data-dir", str(tmp_path / "data"), "--default-active-model", model)
    services.start("operator-console", "teleassist_services.operator_console", "--web", "--web-port", str(web_port),
                   "--api-url", f"http://127.0.0.1:{api_port}", "--input-timeout-s", "1.0", *console_args)


def wait_http(url: str, services: Services, what: str) -> None:
    def up() -> bool:
        services.check_alive()
        try:
            return httpx.get(url, timeout=2.0).status_code == 200
        except httpx.HTTPError:
            return False

    poll_until(up, START_S, what)


def signed_in_client(web_port: int) -> httpx.Client:
    """An HTTP client holding a session of the console on ``web_port`` (as the page does)."""
    base = f"http://127.0.0.1:{web_port}"
    client = httpx.Client(base_url=base, timeout=5.0)
    response = client.post("/api/session", json={"token": TOKEN}, headers={"Origin": base})
    assert response.status_code == 200, response.text
    return client


def half_sent_request(port: int) -> socket.socket:
    """A connection to ``port`` that sends half a request line and nothing more."""
    sock = socket.create_connection(("127.0.0.1", port), timeout=WAIT_S)
    sock.sendall(b"GET /api/status HTT")
    return sock


def assert_closed_without_an_answer(sock: socket.socket, what: str) -> None:
    """The server closed ``sock`` (opened well over its header timeout ago) without answering."""
    try:
        data = sock.recv(4096)
    except ConnectionResetError:
        data = b""
    except TimeoutError:
        pytest.fail(f"{what}: a half-sent request is still open")
    finally:
        sock.close()
    assert data == b"", f"{what} answered a half-sent request: {data[:100]!r}"


def orange_pixels(pixels: np.ndarray) -> int:
    """Pixels of the arm's probe colour, (255, 140, 0) lit and shaded."""
    return int(np.sum((pixels[..., 0] > 200) & (np.abs(pixels[..., 1] - 140) < 50) & (pixels[..., 2] < 90)))


def red_pixels(pixels: np.ndarray) -> int:
    """Pixels of Baxter's red shells."""
    return int(np.sum((pixels[..., 0] > 150) & (pixels[..., 1] < 80) & (pixels[..., 2] < 80)))


def engaged_runs(commands: list[OperatorCommand]) -> list[list[OperatorCommand]]:
    """Maximal runs of consecutive enabled commands (each run starts with a clutch at the arm's pose)."""
    runs, current = [], []
    for command in commands:
        if command.enabled:
            current.append(command)
        elif current:
            runs.append(current)
            current = []
    if current:
        runs.append(current)
    return runs


def hold_keys(page: Page, keys: list[str]) -> None:
    page.page.locator("header").click()  # the page, not a text field or the 3D view, has the focus
    for key in keys:
        page.page.keyboard.down(key)


def release_keys(page: Page, keys: list[str]) -> None:
    for key in reversed(keys):
        page.page.keyboard.up(key)


# ------------------------------------------------------------------------------------------------------------------


def test_planar_teleoperation_models_recording_and_restarts(browser, stack, tmp_path, free_port_factory):
    session, services = stack
    _T0[0] = time.monotonic()
    keys = Keys(services.namespace)
    web_port, api_port = free_port_factory(), free_port_factory()
    states = Stream(session, keys.arm_state, ArmState)
    commands = Stream(session, keys.operator_command, OperatorCommand)
    start_common(services, "planar", "planar-ndt", web_port, api_port, tmp_path, surface="0,-0.3,0")
    console_url = f"http://127.0.0.1:{web_port}/"
    wait_http(console_url + "healthz", services, "the console's page")
    wait_http(f"http://127.0.0.1:{api_port}/healthz", services, "model-training")
    phase("services up")
    # Half-sent requests to both HTTP servers, checked once the header timeout (10 s) is long past.
    half_sent = {"the console": half_sent_request(web_port), "model-training": half_sent_request(api_port)}
    page = Page(browser, console_url)
    try:
        page.sign_in(TOKEN)
        page.wait("document.body.dataset.ws === 'open' && document.body.dataset.arm === 'ok'",
                  "the page to show a live arm", START_S)
        phase("page live")
        page.wait("/^planar:none:[1-9]/.test(document.body.dataset.viewer)", "the 3D view to connect", START_S)
        page.wait("document.getElementById('model').textContent.includes('planar-ndt v1')", "the active model",
                  START_S)

        phase("3D view and model shown")
        # The link panel: the fusion's status arrives (one machine: a few ms late), nothing lost.
        page.wait("document.getElementById('link-state').textContent === 'up'", "the link panel to say up")
        assert page.text("#link-latency").endswith(" ms") and int(page.text("#link-latency")[:-3]) < 1000
        assert page.text("#link-loss") in ("0.0 %", "—") and "real state" in page.text("#link-showing")
        # Released: commands flow, disabled, at the arm's pose.
        start = len(commands)
        poll_until(lambda: len(commands) >= start + 20, WAIT_S, "20 commands from the console")
        assert not any(c.enabled for c in commands.since(start)), "no dead-man: every command is disabled"
        assert page.text("#engaged-pill") == "RELEASED"

        # Hold the dead-man and +x: the command moves along x only, and the arm follows.
        x0 = states.latest().pose[0]
        start = len(commands)
        hold_keys(page, ["Space", "KeyD"])
        page.wait("document.getElementById('engaged-pill').textContent === 'ENGAGED'", "the page to say ENGAGED")
        poll_until(lambda: any(c.enabled and c.pose[0] > x0 + 0.06 for c in commands.since(start)),
                   WAIT_S, "the jogged command to lead the arm's start by 6 cm")
        poll_until(lambda: states.latest().pose[0] > x0 + 0.04, WAIT_S, "the arm to follow the jog by 4 cm")
        release_keys(page, ["Space", "KeyD"])
        def released_at() -> int | None:
            jog = commands.since(start)
            return next((i for i in range(1, len(jog)) if jog[i - 1].enabled and not jog[i].enabled), None)

        end = poll_until(released_at, WAIT_S, "the release")
        runs = engaged_runs(commands.since(start)[: end + 1])
        assert runs, "commands were enabled while the dead-man was held"
        for run in runs:
            poses = np.array([c.pose for c in run])
            assert np.all(poses[:, 1:] == poses[0, 1:]), "only x is jogged: y and the angle stay at the clutch"
            assert np.all(np.diff(poses[:, 0]) >= 0.0), "x only increases while D is held"
        assert sum(run[-1].pose[0] - run[0].pose[0] for run in runs) > 0.05
        page.wait("document.getElementById('engaged-pill').textContent === 'RELEASED'", "the page to say RELEASED")

        phase("jogged")

        # A gamepad: LB is the dead-man, the left stick pushed up jogs +y.
        y0 = states.latest().pose[1]
        start = len(commands)
        page.page.evaluate("__pad.plugged = true; __pad.buttons[4] = {pressed: true, value: 1}; __pad.axes[1] = -1")
        poll_until(lambda: any(c.enabled and c.pose[1] > y0 + 0.04 for c in commands.since(start)),
                   WAIT_S, "the gamepad's jog to lead the arm by 4 cm in y")
        assert page.text("#input-source") == "gamepad" and "test pad" in page.text("#gamepad")
        page.page.evaluate("__pad.buttons[4] = {pressed: false, value: 0}; __pad.axes[1] = 0")
        poll_until(lambda: not commands.latest().enabled, WAIT_S, "the release of the gamepad's dead-man")
        for run in engaged_runs(commands.since(start)):
            poses = np.array([c.pose for c in run])
            assert np.all(poses[:, [0, 2]] == poses[0, [0, 2]]) and np.all(np.diff(poses[:, 1]) >= 0.0)
        phase("gamepad jogged")

        # The page shows the robot: the arm's orange probe is on the canvas, which is not blank.
        pixels = page.wait_for_pixels(tmp_path / "planar.png", orange_pixels, 150, "the arm's orange probe")
        assert pixels.std() > 20, "the 3D view should not be a blank canvas"

        phase("screenshot checked")
        # Models: operator only, then the shipped model again.
        page.wait("!!document.querySelector(\"#models tr[data-model='planar-ndt']\")", "the models table")
        assert "baxter-ndt" in page.text("#models")
        page.page.click("#model-clear")
        page.wait("document.getElementById('model').textContent.includes('none')", "the fusion to drop the model")
        page.page.click("#models tr[data-model='planar-ndt'] button")
        page.wait("document.getElementById('model').textContent.includes('planar-ndt v1')", "planar-ndt again")

        phase("models switched")
        # Record a session, upload it, train a model from it and make it active.
        page.page.fill("#record-name", "browser-session")
        page.page.click("#record-start")
        page.wait("document.getElementById('recording').textContent.includes('recording \"browser-session\"')",
                  "the recording to start")
        hold_keys(page, ["Space", "KeyW"])
        status = f"http://127.0.0.1:{web_port}/api/status"
        assert httpx.get(status, timeout=2.0).status_code == 401, "the console's API without a session"
        console = signed_in_client(web_port)
        poll_until(lambda: console.get(status).json()["recording"]["n_samples"] >= 60, WAIT_S, "60 recorded samples")
        release_keys(page, ["Space", "KeyW"])
        page.page.click("#record-stop")
        page.wait("document.getElementById('recording').textContent.includes('not uploaded')", "the stopped take")
        page.page.click("#record-upload")
        page.wait("document.getElementById('recording').textContent.includes('uploaded (')", "the upload")
        last = console.get(status).json()["recording"]["last"]
        stored = httpx.get(f"http://127.0.0.1:{api_port}/api/v1/demonstrations", headers=AUTH,
                           timeout=5.0).json()["data"]
        assert [(d["name"], d["n_samples"]) for d in stored] == [("browser-session", last["n_samples"])]
        page.wait("document.querySelectorAll('#demos input:checked').length === 1", "the demonstration listed")
        phase("recorded and uploaded")
        page.page.select_option("#train-k", "1")
        page.page.click("#train")
        page.wait("document.getElementById('training').dataset.status === 'succeeded'", "the training", 60.0)
        # One demonstration: the model comes with a warning, is not activated, and its figure is shown.
        page.wait("document.querySelector('#training-warnings li[data-code=\"few_demonstrations\"]') !== null",
                  "the warning about too few demonstrations")
        page.wait("document.getElementById('training-plot').complete && "
                  "document.getElementById('training-plot').naturalWidth > 300", "the trained model's figure")
        active_url = f"http://127.0.0.1:{api_port}/api/v1/robots/{services.namespace}/active-model"
        active_id = lambda: httpx.get(active_url, headers=AUTH, timeout=5.0).json()["model_id"]  # noqa: E731
        assert active_id() == "planar-ndt", "activated despite a warning"
        assert "planar-ndt v1" in page.text("#model")
        # The operator declines once (nothing changes), then confirms.
        messages: list[str] = []
        page.page.once("dialog", lambda dialog: (messages.append(dialog.message), dialog.dismiss()))
        page.page.click("#training-activate")
        page.wait("document.getElementById('training-activate').offsetParent !== null", "the button to stay")
        assert len(messages) == 1, messages
        assert "despite these warnings" in messages[0] and "demonstration" in messages[0], messages
        assert active_id() == "planar-ndt", "activated though declined"
        page.page.once("dialog", lambda dialog: dialog.accept())
        page.page.click("#training-activate")
        page.wait("document.getElementById('model').textContent.includes('planar-teleop v1')",
                  "the confirmed model to be active in the fusion")
        active = httpx.get(active_url, headers=AUTH, timeout=5.0).json()
        assert (active["model_id"], active["version"]) == ("planar-teleop", 1)

        phase("trained, confirmed and activated")
        for what, sock in half_sent.items():
            assert_closed_without_an_answer(sock, what)
        # The arm goes down and comes back: the page says so, and recovers without a reload.
        services.stop("arm-simulation")
        page.wait("document.body.dataset.arm === 'stale'", "the page to mark the arm state stale")
        page.wait("document.getElementById('viewer-overlay').textContent.includes('no arm state')",
                  "the 'no arm state' notice over the 3D view")
        page.wait("document.getElementById('notices').textContent.includes('arm-simulation is down')",
                  "the notice that arm-simulation is down")
        services.restart("arm-simulation")
        page.wait("document.body.dataset.arm === 'ok'", "the arm state to come back", START_S)
        page.wait("document.getElementById('viewer-overlay').classList.contains('hidden')", "the notice to go")

        phase("arm restarted")
        # The console itself restarts: the page says it is disconnected, then reconnects, 3D view included.
        assert services.stop("operator-console") == 0, "the console stops cleanly on SIGTERM"
        page.wait("document.body.dataset.ws === 'closed'", "the page to notice the console is gone")
        assert "disconnected" in page.text("#conn")
        services.restart("operator-console")
        page.wait("document.body.dataset.ws === 'open' && document.body.dataset.arm === 'ok'",
                  "the page to reconnect to the new console", START_S)
        page.wait("/^planar:none:[1-9]/.test(document.body.dataset.viewer)", "the 3D view to reconnect", START_S)
        phase("console restarted")
        assert page.page.evaluate("window.__loaded_once === true"), "the page was never reloaded"
        services.check_alive()
        page.check_local_only()
    finally:
        page.close()
        for sock in half_sent.values():
            sock.close()


def test_baxter_in_the_browser_jogs_down_and_shows_the_robot(browser, stack, tmp_path, free_port_factory):
    session, services = stack
    _T0[0] = time.monotonic()
    keys = Keys(services.namespace)
    web_port, api_port = free_port_factory(), free_port_factory()
    states = Stream(session, keys.arm_state, ArmState)
    commands = Stream(session, keys.operator_command, OperatorCommand)
    start_common(services, "baxter", "baxter-ndt", web_port, api_port, tmp_path,
                 console_args=("--robot", "baxter", "--twin"))
    console_url = f"http://127.0.0.1:{web_port}/"
    wait_http(console_url + "healthz", services, "the console's page")
    phase("services up")
    page = Page(browser, console_url)
    try:
        page.sign_in(TOKEN)
        page.wait("document.body.dataset.ws === 'open' && document.body.dataset.arm === 'ok'",
                  "the page to show a live arm", START_S)
        phase("page live")
        page.wait("/^baxter:ready:[1-9]/.test(document.body.dataset.viewer)", "Baxter's meshes in the 3D view",
                  START_S)
        phase("meshes shown")
        page.wait("document.getElementById('model').textContent.includes('baxter-ndt v1')", "the active model",
                  START_S)
        assert "rx" in page.text("#authority") and "rz" in page.text("#authority")

        # Hold the dead-man and F: the command goes down in z, nothing else changes; the arm follows.
        z0 = states.latest().pose[2]
        start = len(commands)
        hold_keys(page, ["Space", "KeyF"])
        poll_until(lambda: any(c.enabled and c.pose[2] < z0 - 0.05 for c in commands.since(start)),
                   WAIT_S, "the jogged command 5 cm below the arm's start")
        page.page.keyboard.up("KeyF")
        poll_until(lambda: states.latest().pose[2] < z0 - 0.03, WAIT_S, "the arm to follow down by 3 cm")
        phase("jogged")

        # The twin (--twin): the same model, fetched from model-training, took its tool down with the arm's; it
        # predicted the arm (on one machine the late state is a few ms late: both errors are small).
        client = signed_in_client(web_port)
        try:
            twin = poll_until(lambda: (t := client.get("/api/status").json()["twin"])["error_m"] and t, WAIT_S,
                              "the twin's errors")
        finally:
            client.close()
        assert twin["status"] == "assisted by baxter-ndt v1" and twin["model"]["model_id"] == "baxter-ndt"
        assert twin["pose"][2] < z0 - 0.03 and twin["error_m"]["n"] > 0
        assert twin["error_m"]["twin"] < 0.02, twin
        page.wait("document.getElementById('link-twin').textContent.startsWith('assisted by baxter-ndt v1')",
                  "the link panel to show the twin")
        assert "and its twin now" in page.text("#link-showing")

        # Baxter is on the canvas, the dead-man still held: its red shells, among other colours (not blank).
        screenshot_to = os.environ.get("TELEASSIST_CONSOLE_SCREENSHOT")  # e.g. docs/console.png, for the README
        if screenshot_to:
            page.dismiss_viewer_notices()
        pixels = page.wait_for_pixels(tmp_path / "baxter.png", red_pixels, 2000, "Baxter's red shells", START_S)
        phase("screenshot taken")
        assert pixels.std() > 20, "the 3D view should not be a blank canvas"
        if screenshot_to:
            shutil.copyfile(tmp_path / "baxter.png", REPO / screenshot_to)
        page.page.keyboard.up("Space")
        poll_until(lambda: not commands.latest().enabled, WAIT_S, "the release")
        page.wait("document.getElementById('engaged-pill').textContent === 'RELEASED'", "the page to say RELEASED")
        runs = engaged_runs(commands.since(start))
        assert runs
        for run in runs:
            poses = np.array([c.pose for c in run])
            assert np.all(poses[:, [0, 1, 3, 4, 5, 6]] == poses[0, [0, 1, 3, 4, 5, 6]]), "only z is jogged"
            assert np.all(np.diff(poses[:, 2]) <= 0.0)
            assert all(c.space == "pose" and c.covariance.shape == (6, 6) for c in run)
        services.check_alive()
        page.check_local_only()
    finally:
        page.close()


def write_rosbag2_mcap(folder: Path) -> Path:
    """A rosbag2 bag (MCAP storage) of two demonstrations' tool and surface poses, 2 s apart; its .mcap file."""
    demos = pose_ndt_demonstrations(np.random.default_rng(0), n_demos=2, rate_hz=20.0)
    with Bag2Writer(folder, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        connections = {topic: writer.add_connection(topic, "geometry_msgs/msg/PoseStamped",
                                                    typestore=ros2.typestore())
                       for topic in ("/tool_pose", "/surface_pose")}
        offset = 1_700_000_000_000_000_000
        for demo in demos:
            stamps = offset + np.round((demo.t - demo.t[0]) * 1e9).astype(np.int64)
            for i, stamp in enumerate(stamps.tolist()):
                for topic, pose in (("/tool_pose", demo.X[i]), ("/surface_pose", demo.frames["surface"][i])):
                    writer.write(connections[topic], stamp, ros2.encode(ros2.pose_stamped(pose, stamp, "world")))
            offset = int(stamps[-1]) + 2_000_000_000
    (path,) = folder.glob("*.mcap")
    return path


def test_upload_a_ros_recording_and_record_the_session_to_mcap(browser, stack, tmp_path, free_port_factory):
    """A rosbag2 .mcap uploaded through the page's file input with its topics: two demonstrations stored and listed;
    without the tool's topic the page shows model-training's error naming the field. A session recorded from the
    page and downloaded holds the arm's states."""
    _, services = stack
    _T0[0] = time.monotonic()
    keys = Keys(services.namespace)
    web_port, api_port = free_port_factory(), free_port_factory()
    services.env["TELEASSIST_DATA_DIR"] = str(tmp_path / "home")  # the console's data folder
    shutil.copytree(REPO / "models", tmp_path / "models")
    services.start("arm-simulation", "teleassist_services.arm_simulation", "--robot", "planar", *ARM_ARGS)
    services.start("model-training", "teleassist_services.model_training", "--port", str(api_port), "--models-dir",
                   str(tmp_path / "models"), "--data-dir", str(tmp_path / "data"), "--default-active-model",
                   "planar-ndt")
    services.start("operator-console", "teleassist_services.operator_console", "--web", "--web-port", str(web_port),
                   "--api-url", f"http://127.0.0.1:{api_port}")
    console_url = f"http://127.0.0.1:{web_port}/"
    wait_http(console_url + "healthz", services, "the console's page")
    wait_http(f"http://127.0.0.1:{api_port}/healthz", services, "model-training")
    bag = write_rosbag2_mcap(tmp_path / "bag")
    page = Page(browser, console_url)
    try:
        page.sign_in(TOKEN)
        page.wait("document.body.dataset.ws === 'open' && document.body.dataset.arm === 'ok'",
                  "the page to show a live arm", START_S)
        page.wait("!!document.querySelector(\"#models tr[data-model='planar-ndt']\")", "the models table")
        phase("page live")

        # A recording without the tool's topic: model-training's 422, naming the field, and nothing stored.
        page.page.set_input_files("#upload-file", str(bag))
        page.wait("document.getElementById('upload-frame-surface')?.offsetParent !== null",
                  "the topic fields of the active model's frame")
        assert page.page.input_value("#upload-space") == "planar"
        page.page.fill("#upload-frame-surface", "/surface_pose")
        page.page.click("#upload-submit")
        page.wait("document.getElementById('upload-result').classList.contains('error')", "the refused upload")
        refused = page.text("#upload-result")
        assert refused.startswith("model-training: ") and "tool" in refused, refused
        stored_url = f"http://127.0.0.1:{api_port}/api/v1/demonstrations"
        assert httpx.get(stored_url, headers=AUTH, timeout=5.0).json()["count"] == 0
        # With it: two demonstrations (the 2 s gap splits them), listed and checked for training.
        page.page.fill("#upload-tool", "/tool_pose")
        page.page.click("#upload-submit")
        page.wait("document.getElementById('upload-result').dataset.count === '2'", "the stored count")
        stored = httpx.get(stored_url, headers=AUTH, timeout=5.0).json()["data"]
        assert [d["space"] for d in stored] == ["planar", "planar"]
        shown = page.text("#upload-result")
        assert shown.startswith("stored 2 demonstrations") and all(d["id"][:8] in shown for d in stored), shown
        page.wait("document.querySelectorAll('#demos input:checked').length === 2", "the uploads listed, checked")
        checked = page.page.eval_on_selector_all("#demos input:checked", "boxes => boxes.map(b => b.value)")
        assert sorted(checked) == sorted(d["id"] for d in stored)
        phase("recording uploaded")

        # A session recording: started, stopped after some arm states, downloaded, read back with mcap.
        page.page.click("#session-start")
        page.wait("document.getElementById('session-status').dataset.active === 'true'", "the session recording")
        assert keys.operator_command in page.text("#session-status"), "the stream it may not read is named"
        console = signed_in_client(web_port)
        poll_until(lambda: console.get("/api/session-recording").json()["counts"]["written"] >= 50, WAIT_S,
                   "50 recorded messages")
        page.page.click("#session-stop")
        page.wait("document.getElementById('session-status').dataset.active === 'false'", "the stopped recording")
        name = console.get("/api/session-recording").json()["file"]
        assert (tmp_path / "home" / "recordings" / name).is_file()
        with page.page.expect_download() as download:
            page.page.click("#session-download")
        assert download.value.suggested_filename == name
        with open(download.value.path(), "rb") as f:
            reader = make_reader(f)
            topics = {c.topic for c in reader.get_summary().channels.values()}
            states = [ArmState(**json.loads(m.data))
                      for _, c, m in reader.iter_messages(topics=[keys.arm_state])]
        assert keys.arm_state in topics and keys.operator_command not in topics
        assert len(states) > 10 and all(s.space == "planar" and np.shape(s.pose) == (3,) for s in states)
        assert np.all(np.diff([s.seq for s in states]) > 0), "the arm's states in order, none twice"
        services.check_alive()
        page.check_local_only()
    finally:
        page.close()


def test_the_link_monitor_measures_latency_loss_and_outage():
    """The link panel's numbers, on a clock the test moves: 10 status messages a second, each 0.3 s late."""
    from teleassist_services.operator_console.web import LinkMonitor

    now = [100.0]
    link = LinkMonitor(window_s=10.0, down_after_s=1.0, clock=lambda: now[0], wall_ns=lambda: int(now[0] * 1e9))
    assert link.view()["state"] == "unknown"
    for seq in range(50):
        now[0] += 0.1
        if seq % 5 != 4:  # every fifth message is lost: 20 %
            link.add(seq, int((now[0] - 0.3) * 1e9))
    view = link.view()
    assert view["state"] == "up" and view["latency_s"] == pytest.approx(0.3, abs=1e-6)
    assert view["loss"] == pytest.approx(1 - 40 / 49)  # seqs 0..48 expected, 40 arrived (the last, 49, lost)
    now[0] += 1.5  # the link goes quiet (the last message, 48, came 0.1 s before the lost 49)
    assert link.view()["state"] == "down" and link.view()["age_s"] == pytest.approx(1.6)
    now[0] += 10.0
    link.add(50, int(now[0] * 1e9))  # the window forgot the old ones: one message, no loss measurable
    assert link.view() == {"state": "up", "latency_s": 0.0, "loss": None, "age_s": 0.0, "showing": "robot"}
