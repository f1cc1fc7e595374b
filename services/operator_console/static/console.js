// teleassist operator console: the page's side of the console (services/operator_console/web.py).
//
// The console sends its state over /ws at ~20 Hz; the page shows it and sends back the operator's input at
// INPUT_HZ: a jog twist (vx, vy, vz, wx, wy, wz) in [-1, 1] from the keyboard, the gamepad and the on-screen pad,
// the dead-man switch and "fine". The console integrates the twist into the command (jog.py); a page that goes
// quiet for longer than the console's input timeout counts as a released dead-man.
//
// Everything but the page itself needs a session: the operator signs in with the API token (POST /api/session;
// the console sets an HttpOnly cookie the page never sees). A 401 from the API, or the websocket closed with 4401
// (signed out elsewhere, expired), brings the sign-in form back.
"use strict";

const INPUT_HZ = 30;
const PLOT_WINDOW_S = 20;
const GAMEPAD_DEADZONE = 0.15;
const AXIS_COLORS = ["#e0403a", "#28a745", "#2a62d8"];
const STREAM_STYLE = {
  arm: { dash: [], width: 2.0 },
  command: { dash: [6, 4], width: 1.5 },
  reference: { dash: [2, 3], width: 1.2 },
};

const $ = (id) => document.getElementById(id);
const ui = {
  ws: null, hello: null, instance: null, last: null, space: null, history: [],
  keys: new Set(), padHeld: new Map(), deadmanButton: false, latched: false,
  gamepad: null, lastInputSent: 0, settingsTimer: null, demos: [], models: [], job: null, uploadedFiles: new Set(),
};

// ---------------------------------------------------------------------------------------------------------------
// Keyboard: key code -> [twist axis, sign]. Space: dead-man (held), Esc: pause, Shift: fine.
// ---------------------------------------------------------------------------------------------------------------
const KEYMAP = {
  KeyD: [0, +1], KeyA: [0, -1], ArrowRight: [0, +1], ArrowLeft: [0, -1],
  KeyW: [1, +1], KeyS: [1, -1], ArrowUp: [1, +1], ArrowDown: [1, -1],
  KeyR: [2, +1], KeyF: [2, -1],
  KeyL: [3, +1], KeyJ: [3, -1],
  KeyI: [4, +1], KeyK: [4, -1],
  KeyE: [5, +1], KeyQ: [5, -1],
};

function isTyping(target) {
  if (!target || !target.tagName) return false;
  const tag = target.tagName.toLowerCase();
  return (tag === "input" && (target.type === "text" || target.type === "password")) || tag === "textarea" || tag === "select";
}

function onKey(event) {
  const down = event.type === "keydown";
  if (event.code === "Escape") {
    if (down) pause();
    event.preventDefault();
    return;
  }
  if (isTyping(event.target)) return;
  const ours = event.code === "Space" || event.code in KEYMAP || event.key === "Shift";
  if (!ours) return;
  // Ours alone: the 3D view's own keyboard camera controls must not move the camera meanwhile.
  event.preventDefault();
  event.stopImmediatePropagation();
  const name = event.key === "Shift" ? "Shift" : event.code;
  if (down) ui.keys.add(name); else ui.keys.delete(name);
  sendInput(true);
}

function releaseAll() {
  ui.keys.clear();
  ui.padHeld.clear();
  ui.deadmanButton = false;
  document.querySelectorAll(".jog button.held").forEach((b) => b.classList.remove("held"));
}

for (const target of [window]) {
  target.addEventListener("keydown", onKey, true);
  target.addEventListener("keyup", onKey, true);
}
window.addEventListener("blur", () => { releaseAll(); sendInput(true); });
document.addEventListener("visibilitychange", () => {
  if (document.hidden) { releaseAll(); setLatched(false); sendInput(true); }
});

// The 3D view (viser's client) runs in an iframe. Its WebGL frames can take hundreds of milliseconds where WebGL
// runs in software (no GPU, a headless browser), which would stall this page's input if both shared a renderer
// process. Loaded from the other loopback name (127.0.0.1 <-> localhost, another site for the browser), it gets a
// process of its own. Its keys cannot be seen from here then: when a click on the view takes the focus, give it
// back at once (dragging the camera needs no focus). Elsewhere (a remote console) the view is same-origin and its
// keys are caught in its window.
const viewer = $("viewer");
const focusSink = $("deadman");
window.addEventListener("blur", () => {
  setTimeout(() => { if (document.activeElement === viewer) focusSink.focus({ preventScroll: true }); }, 0);
});
viewer.addEventListener("load", () => {
  try {
    const w = viewer.contentWindow;
    w.addEventListener("keydown", onKey, true);
    w.addEventListener("keyup", onKey, true);
  } catch (err) {
    // Cross-origin: the focus is handed back instead (above).
  }
});

function viewerOrigin() {
  const alias = { "127.0.0.1": "localhost", localhost: "127.0.0.1" }[location.hostname];
  return alias ? `${location.protocol}//${alias}${location.port ? ":" + location.port : ""}` : location.origin;
}

function loadViewer() {
  const origin = viewerOrigin();
  const socket = origin.replace(/^http/, "ws") + `/viewer/ws?token=${encodeURIComponent(ui.hello.viewer_token)}`;
  viewer.src = `${origin}/viewer/?websocket=${encodeURIComponent(socket)}`;
  ui.viewerLoaded = performance.now();
}

// ---------------------------------------------------------------------------------------------------------------
// Dead-man button, latch, pause, on-screen jog pad
// ---------------------------------------------------------------------------------------------------------------
const deadman = $("deadman");
deadman.addEventListener("pointerdown", (e) => { ui.deadmanButton = true; deadman.setPointerCapture(e.pointerId); sendInput(true); });
for (const type of ["pointerup", "pointercancel", "lostpointercapture"]) {
  deadman.addEventListener(type, () => { ui.deadmanButton = false; sendInput(true); });
}
$("latch").addEventListener("change", (e) => { setLatched(e.target.checked); sendInput(true); });
$("pause").addEventListener("click", pause);

function setLatched(on) {
  ui.latched = on;
  $("latch").checked = on;
}

function pause() {
  releaseAll();
  setLatched(false);
  send({ type: "pause" });
  sendInput(true);
}

function buildJogPad(labels) {
  const pad = $("jogpad");
  pad.innerHTML = "";
  const axes = twistAxesFor(ui.space);
  labels.forEach((label, i) => {
    const axis = axes[i];
    if (axis === undefined) return;
    const cell = document.createElement("div");
    cell.className = "jog";
    const minus = document.createElement("button");
    minus.textContent = "−";
    const plus = document.createElement("button");
    plus.textContent = "+";
    const name = document.createElement("b");
    name.textContent = label;
    for (const [button, sign] of [[minus, -1], [plus, +1]]) {
      const id = `${axis}${sign}`;
      button.dataset.jog = id;
      button.title = `hold to jog ${label} ${sign > 0 ? "+" : "−"} (with the dead-man held)`;
      button.addEventListener("pointerdown", (e) => {
        ui.padHeld.set(id, [axis, sign]); button.classList.add("held"); button.setPointerCapture(e.pointerId); sendInput(true);
      });
      for (const type of ["pointerup", "pointercancel", "lostpointercapture"]) {
        button.addEventListener(type, () => { ui.padHeld.delete(id); button.classList.remove("held"); sendInput(true); });
      }
    }
    cell.append(minus, name, plus);
    pad.append(cell);
  });
}

// Which twist axis each tangent degree of freedom of the space uses (see jog.velocity_from_twist).
function twistAxesFor(space) {
  if (space === "planar") return [0, 1, 5];
  return [0, 1, 2, 3, 4, 5];
}

// ---------------------------------------------------------------------------------------------------------------
// Gamepad (standard mapping)
// ---------------------------------------------------------------------------------------------------------------
function readGamepad() {
  const pads = navigator.getGamepads ? Array.from(navigator.getGamepads()).filter((p) => p && p.connected) : [];
  const pad = pads[0];
  if (!pad) { ui.gamepad = null; return null; }
  ui.gamepad = pad.id;
  const dz = (v) => (Math.abs(v) < GAMEPAD_DEADZONE ? 0 : v);
  const ax = (i) => dz(pad.axes[i] || 0);
  const btn = (i) => (pad.buttons[i] ? pad.buttons[i].value : 0);
  const twist = [ax(0), -ax(1), btn(7) - btn(6), -ax(3), btn(15) - btn(14), -ax(2)];
  const held = btn(4) > 0.5 || btn(5) > 0.5;
  const active = held || twist.some((v) => v !== 0);
  return { twist, held, active, fine: btn(0) > 0.5 };
}

// ---------------------------------------------------------------------------------------------------------------
// Input to the console
// ---------------------------------------------------------------------------------------------------------------
function currentInput() {
  const twist = [0, 0, 0, 0, 0, 0];
  let source = "";
  for (const key of ui.keys) {
    const m = KEYMAP[key];
    if (m) { twist[m[0]] += m[1]; source = "keyboard"; }
  }
  for (const [axis, sign] of ui.padHeld.values()) { twist[axis] += sign; source = "pointer"; }
  const pad = readGamepad();
  if (pad) {
    pad.twist.forEach((v, i) => { twist[i] += v; });
    if (pad.active) source = "gamepad";
  }
  for (let i = 0; i < 6; i++) twist[i] = Math.max(-1, Math.min(1, twist[i]));
  const keyDeadman = ui.keys.has("Space");
  const deadmanHeld = keyDeadman || ui.deadmanButton || (pad && pad.held) || ui.latched;
  if (!source) {
    source = keyDeadman ? "keyboard" : ui.deadmanButton ? "pointer" : pad && pad.held ? "gamepad" : ui.latched ? "latch" : "";
  }
  return { type: "input", twist, deadman: !!deadmanHeld, fine: ui.keys.has("Shift") || !!(pad && pad.fine), source };
}

function send(message) {
  if (ui.ws && ui.ws.readyState === WebSocket.OPEN) ui.ws.send(JSON.stringify(message));
}

function sendInput(now) {
  const t = performance.now();
  if (!now && t - ui.lastInputSent < 1000 / INPUT_HZ - 2) return;
  ui.lastInputSent = t;
  const input = currentInput();
  $("input-source").textContent = input.source || "none";
  $("gamepad").textContent = ui.gamepad ? `gamepad: ${ui.gamepad.slice(0, 40)}` : "no gamepad";
  send(input);
}
setInterval(() => sendInput(false), 1000 / INPUT_HZ);

// ---------------------------------------------------------------------------------------------------------------
// Settings (log-scale sliders)
// ---------------------------------------------------------------------------------------------------------------
const SLIDERS = {
  "linear-speed": { key: "linear_speed", fmt: (v) => `${(v * 100).toFixed(1)} cm/s` },
  "angular-speed": { key: "angular_speed", fmt: (v) => `${(v * 180 / Math.PI).toFixed(0)} °/s` },
  "position-variance": { key: "position_variance", fmt: (v) => `σ ${(Math.sqrt(v) * 1000).toFixed(1)} mm` },
  "orientation-variance": { key: "orientation_variance", fmt: (v) => `σ ${(Math.sqrt(v) * 180 / Math.PI).toFixed(1)}°` },
};
for (const [id, spec] of Object.entries(SLIDERS)) {
  const el = $(id);
  el.addEventListener("input", () => {
    const value = Math.pow(10, Number(el.value));
    $(`${id}-value`).textContent = spec.fmt(value);
    el.dataset.editing = "1";
    clearTimeout(ui.settingsTimer);
    ui.settingsTimer = setTimeout(() => {
      send({ type: "settings", changes: { [spec.key]: value } });
      delete el.dataset.editing;
    }, 120);
  });
}
$("rotation-frame").addEventListener("change", (e) => send({ type: "settings", changes: { rotation_frame: e.target.value } }));

function showSettings(settings) {
  for (const [id, spec] of Object.entries(SLIDERS)) {
    const el = $(id);
    const value = settings[spec.key];
    if (el.dataset.editing || value === undefined || value === null) continue;
    el.value = Math.log10(value);
    $(`${id}-value`).textContent = spec.fmt(value);
  }
  $("rotation-frame").value = settings.rotation_frame;
}

// ---------------------------------------------------------------------------------------------------------------
// State from the console
// ---------------------------------------------------------------------------------------------------------------
// ---------------------------------------------------------------------------------------------------------------
// Session: sign in, sign out, and what a 401 means
// ---------------------------------------------------------------------------------------------------------------
function showSignIn(reason) {
  document.body.dataset.auth = "signed-out";
  releaseAll();
  setLatched(false);
  $("signin").classList.remove("hidden");
  $("signin-error").textContent = reason || "";
  $("signin-token").focus();
  if (ui.ws) { const ws = ui.ws; ui.ws = null; ws.onclose = null; ws.close(); }
  document.body.dataset.ws = "closed";
  setPill("conn", "signed out", "err");
}

function signedIn() {
  document.body.dataset.auth = "signed-in";
  $("signin").classList.add("hidden");
  $("signin-error").textContent = "";
  if (!ui.ws) connect();
}

// Whether this page holds a session: true, false, or null when the console does not answer.
async function checkSession() {
  try {
    const response = await fetch("/api/session", { cache: "no-store" });
    if (!response.ok) return null;
    return (await response.json()).signed_in === true;
  } catch (err) {
    return null;
  }
}

$("signin-form").addEventListener("submit", async (event) => {
  event.preventDefault();
  const field = $("signin-token");
  $("signin-submit").disabled = true;
  try {
    const response = await fetch("/api/session", {
      method: "POST", headers: { "Content-Type": "application/json" }, body: JSON.stringify({ token: field.value }),
    });
    const data = await response.json().catch(() => ({}));
    if (response.ok) { field.value = ""; signedIn(); }
    else $("signin-error").textContent = data.detail || `HTTP ${response.status}`;
  } catch (err) {
    $("signin-error").textContent = `the console does not answer: ${err.message}`;
  } finally {
    $("signin-submit").disabled = false;
  }
});

$("sign-out").addEventListener("click", async () => {
  pause();
  try { await fetch("/api/session", { method: "DELETE" }); } catch (err) { /* the form comes back anyway */ }
  showSignIn("signed out");
});

async function start() {
  const state = await checkSession();
  if (state === true) signedIn();
  else if (state === false) showSignIn();
  else { setPill("conn", "console unreachable: retrying", "err"); setTimeout(start, 1000); }
}

function connect() {
  const proto = location.protocol === "https:" ? "wss://" : "ws://";
  const ws = new WebSocket(proto + location.host + "/ws");
  ui.ws = ws;
  ws.onopen = () => { document.body.dataset.ws = "open"; setPill("conn", "console connected", "ok"); };
  ws.onclose = async (event) => {
    if (ui.ws !== ws) return;
    ui.ws = null;
    document.body.dataset.ws = "closed";
    setPill("conn", "console disconnected: retrying", "err");
    $("viewer-overlay").textContent = "console disconnected: retrying…";
    $("viewer-overlay").classList.remove("hidden");
    // Refused or closed for want of a session (a refused handshake shows only as 1006): ask the console.
    const session = event.code === 4401 ? false : await checkSession();
    if (session === false) { showSignIn(event.code === 4401 ? "the session ended: sign in again" : ""); return; }
    setTimeout(() => { if (!ui.ws && document.body.dataset.auth === "signed-in") connect(); }, 1000);
  };
  ws.onmessage = (event) => {
    const message = JSON.parse(event.data);
    if (message.type === "hello") {
      ui.hello = message;
      if (ui.instance !== message.instance) {  // a new console (or the first): (re)load the 3D view
        ui.instance = message.instance;
        ui.history = [];
        loadViewer();
        refreshModels();
        refreshDemos();
        api("GET", "/api/session-recording").then(showSession, (err) => { $("session-error").textContent = err.message; });
      }
    } else if (message.type === "state") {
      showState(message);
    } else if (message.type === "error") {
      console.warn("console:", message.text);
    }
  };
}

function setPill(id, text, level) {
  const el = $(id);
  el.textContent = text;
  el.className = "pill" + (el.classList.contains("big") || id === "engaged-pill" ? " big" : "") + (level ? " " + level : "");
}

// The link to the robot site, from assistance-fusion's status (web.py's LinkMonitor).
function showLink(s) {
  const l = s.link;
  if (!l || l.state === "unknown") {
    $("link-state").textContent = "unknown (no fusion status yet)";
    for (const id of ["link-latency", "link-loss", "link-showing"]) $(id).textContent = "—";
    return;
  }
  $("link-state").textContent = l.state === "up" ? "up" : `down (nothing for ${l.age_s.toFixed(1)} s)`;
  $("link-state").className = l.state === "up" ? "" : "error";
  $("link-latency").textContent = `${(1000 * l.latency_s).toFixed(0)} ms`;
  $("link-loss").textContent = l.loss === null ? "—" : `${(100 * l.loss).toFixed(1)} %`;
  $("link-showing").textContent = `the robot's real state, ${(1000 * l.latency_s).toFixed(0)} ms late` +
    (s.twin ? ", and its twin now" : "");
}

// The twin of the arm (--twin): where the assistance takes the tool now, and how well it predicted the arm.
function showTwin(s) {
  const t = s.twin;
  for (const id of ["twin-swatch", "twin-legend"]) $(id).classList.toggle("hidden", !t);
  if (!t) {
    $("link-twin").textContent = "none (the console runs without --twin)";
    return;
  }
  const e = t.error_m;
  const fit = e ? `; predicts the arm within ${(1000 * e.twin).toFixed(1)} mm RMS (the late state: ` +
    `${(1000 * e.delayed).toFixed(1)} mm)` : "";
  $("link-twin").textContent = t.status + fit;
}

function showState(s) {
  ui.last = s;
  if (s.space !== ui.space) {
    ui.space = s.space;
    ui.history = [];
    buildJogPad(s.dof_labels);
    $("rotation-frame-row").style.display = s.space === "pose" ? "" : "none";
    $("orientation-title").textContent = s.space === "planar" ? "orientation: angle (rad)" :
      "orientation: axis-angle rx ry rz (rad)";
    if (!$("train-model").value && s.space) $("train-model").value = `${s.space === "planar" ? "planar" : "baxter"}-teleop`;
    refreshDemos();
  }
  document.body.dataset.space = s.space || "";
  $("namespace").textContent = `namespace ${s.namespace}`;
  const armState = !s.arm ? "none" : s.arm.fresh ? "ok" : "stale";
  document.body.dataset.arm = armState;
  document.body.dataset.engaged = s.operator.engaged ? "1" : "0";
  const v = s.viewer || {};
  document.body.dataset.viewer = `${v.scene}:${v.meshes}:${v.clients}`;
  // The view cannot reconnect by itself while it has no focus: reload it when the console sees no view for long.
  if (v.clients > 0) ui.viewerSeen = performance.now();
  const since = Math.max(ui.viewerSeen || 0, ui.viewerLoaded || 0);
  if (ui.hello && v.clients === 0 && performance.now() - since > 15000) loadViewer();

  // Header: services and engagement.
  const services = $("services");
  services.innerHTML = "";
  for (const [name, up] of Object.entries(s.services)) {
    const pill = document.createElement("div");
    pill.className = "pill " + (up ? "ok" : "err");
    pill.textContent = name;
    pill.title = up ? `${name} is up` : `${name}: no liveliness token`;
    services.append(pill);
  }
  const op = s.operator;
  setPill("engaged-pill", op.engaged ? "ENGAGED" : "RELEASED", op.engaged ? "ok" : "");
  $("engage-reason").textContent = op.other_has_control ? "another page has control" : op.reason;

  // Viewer overlay: say plainly when there is nothing live to show.
  const overlay = $("viewer-overlay");
  if (armState === "none") { overlay.textContent = "no arm state yet: is arm-simulation running?"; overlay.classList.remove("hidden"); }
  else if (armState === "stale") { overlay.textContent = `no arm state for ${s.arm.age_s.toFixed(1)} s: arm-simulation down?`; overlay.classList.remove("hidden"); }
  else if (v.meshes === "loading") { overlay.textContent = "loading the robot's meshes…"; overlay.classList.remove("hidden"); }
  else overlay.classList.add("hidden");

  showLink(s);
  showTwin(s);

  // Assistance.
  const f = s.fusion;
  const model = f && f.fresh ? f.model_id ? `${f.model_id} v${f.model_version}` : "none (operator only)" : "unknown";
  $("model").textContent = model;
  $("fusion-status").textContent = !f ? "no status yet" : f.fresh ? f.status_text : `stale (${f.age_s.toFixed(1)} s)`;
  $("arm-status").textContent = !s.arm ? "no state yet" : s.arm.fresh ? `${s.arm.mode}: ${s.arm.status_text}` :
    `no state for ${s.arm.age_s.toFixed(1)} s`;
  showAuthority(s);
  const notices = $("notices");
  notices.innerHTML = "";
  for (const n of s.notices) {
    const li = document.createElement("li");
    li.className = n.level;
    li.textContent = n.text;
    notices.append(li);
  }
  showSettings(s.settings);
  showRecording(s.recording);

  // Plot history.
  const sample = { t: s.t };
  for (const name of ["arm", "command", "reference"]) {
    const item = s[name];
    if (item && item.position && (name !== "arm" || item.fresh) && (name !== "reference" || item.fresh)) {
      sample[name] = { position: item.position, orientation: item.orientation };
    }
  }
  ui.history.push(sample);
  while (ui.history.length && ui.history[0].t < s.t - PLOT_WINDOW_S) ui.history.shift();
}

function showAuthority(s) {
  const box = $("authority");
  const labels = s.dof_labels || [];
  const ref = s.reference && s.reference.fresh ? s.reference : null;
  if (box.childElementCount !== labels.length * 3) {
    box.innerHTML = "";
    for (const label of labels) {
      const name = document.createElement("span");
      name.textContent = label;
      const bar = document.createElement("div");
      bar.className = "bar";
      bar.append(document.createElement("div"));
      const value = document.createElement("span");
      value.className = "authority-value";
      box.append(name, bar, value);
    }
  }
  labels.forEach((_, i) => {
    const a = ref ? ref.authority[i] : null;
    box.children[3 * i + 1].firstChild.style.width = a === null ? "0%" : `${(100 * a).toFixed(0)}%`;
    box.children[3 * i + 2].textContent = a === null ? "—" : a.toFixed(2);
  });
}

// ---------------------------------------------------------------------------------------------------------------
// Plots (Fig. 5 style: orientation and position over time; arm solid, command dashed, reference dotted)
// ---------------------------------------------------------------------------------------------------------------
function drawPlot(canvas, key) {
  const dpr = window.devicePixelRatio || 1;
  const w = canvas.clientWidth, h = canvas.clientHeight;
  if (canvas.width !== Math.round(w * dpr) || canvas.height !== Math.round(h * dpr)) {
    canvas.width = Math.round(w * dpr); canvas.height = Math.round(h * dpr);
  }
  const g = canvas.getContext("2d");
  g.setTransform(dpr, 0, 0, dpr, 0, 0);
  g.clearRect(0, 0, w, h);
  const hist = ui.history;
  if (!hist.length) return;
  const t1 = hist[hist.length - 1].t, t0 = t1 - PLOT_WINDOW_S;
  let lo = Infinity, hi = -Infinity, n = 0;
  for (const s of hist) for (const name of ["arm", "command", "reference"]) {
    const values = s[name] && s[name][key];
    if (!values) continue;
    n = Math.max(n, values.length);
    for (const v of values) { lo = Math.min(lo, v); hi = Math.max(hi, v); }
  }
  if (!isFinite(lo)) return;
  const pad = Math.max(0.05 * (hi - lo), key === "position" ? 0.02 : 0.05);
  lo -= pad; hi += pad;
  const left = 44, right = w - 6, top = 4, bottom = h - 16;
  const X = (t) => left + (right - left) * (t - t0) / PLOT_WINDOW_S;
  const Y = (v) => bottom - (bottom - top) * (v - lo) / (hi - lo);
  g.strokeStyle = "#d8dde5"; g.fillStyle = "#667085"; g.lineWidth = 1; g.font = "11px system-ui";
  for (let i = 0; i <= 4; i++) {
    const v = lo + (hi - lo) * i / 4, y = Y(v);
    g.beginPath(); g.moveTo(left, y); g.lineTo(right, y); g.stroke();
    g.fillText(v.toFixed(2), 2, y + 4);
  }
  for (let s = Math.ceil(t0 / 5) * 5; s <= t1; s += 5) g.fillText(`${(s - t1).toFixed(0)} s`, X(s) - 8, h - 3);
  for (const name of ["reference", "command", "arm"]) {
    const style = STREAM_STYLE[name];
    for (let i = 0; i < n; i++) {
      g.strokeStyle = AXIS_COLORS[i % 3]; g.lineWidth = style.width; g.setLineDash(style.dash);
      g.beginPath();
      let pen = false;
      for (const s of hist) {
        const values = s[name] && s[name][key];
        if (!values || values[i] === undefined) { pen = false; continue; }
        const x = X(s.t), y = Y(values[i]);
        if (pen) g.lineTo(x, y); else { g.moveTo(x, y); pen = true; }
      }
      g.stroke();
    }
  }
  g.setLineDash([]);
  const names = key === "position" ? ["x", "y", "z"] : ui.space === "planar" ? ["angle"] : ["rx", "ry", "rz"];
  names.slice(0, n).forEach((name, i) => { g.fillStyle = AXIS_COLORS[i % 3]; g.fillText(name, right - 60 + 20 * i, top + 10); });
}

function frame() {
  drawPlot($("plot-orientation"), "orientation");
  drawPlot($("plot-position"), "position");
  setTimeout(() => requestAnimationFrame(frame), 60);
}
requestAnimationFrame(frame);

// ---------------------------------------------------------------------------------------------------------------
// Models, recording, training (the console's /api/..., which calls model-training)
// ---------------------------------------------------------------------------------------------------------------
async function api(method, path, body) {
  const init = { method, headers: {} };
  if (body !== undefined) { init.headers["Content-Type"] = "application/json"; init.body = JSON.stringify(body); }
  const response = await fetch(path, init);
  const data = await response.json().catch(() => ({}));
  if (response.status === 401) showSignIn("the session ended: sign in again");
  if (!response.ok) throw new Error(data.detail || `HTTP ${response.status}`);
  return data;
}

async function refreshModels() {
  const box = $("models");
  try {
    const data = await api("GET", "/api/models");
    ui.models = data.models;
    const active = data.active || {};
    ui.activeModel = active.model_id;
    showUploadMapping();
    const table = document.createElement("table");
    table.innerHTML = "<tr><th>model</th><th>version</th><th>space</th><th>K</th><th></th></tr>";
    for (const m of data.models) {
      const tr = document.createElement("tr");
      const isActive = active.model_id === m.model_id;
      if (isActive) tr.className = "active";
      tr.dataset.model = m.model_id;
      for (const text of [m.model_id, isActive ? `v${active.version} (of ${m.version})` : `v${m.version}`, m.space, m.n_components]) {
        const td = document.createElement("td"); td.textContent = text; tr.append(td);
      }
      const td = document.createElement("td");
      const button = document.createElement("button");
      button.className = "tiny";
      button.textContent = isActive ? "active" : "activate";
      button.disabled = isActive || (ui.space && m.space !== ui.space);
      button.title = m.space !== ui.space ? `this model is for the ${m.space} space` : "make it the active model";
      button.addEventListener("click", () => activate(m.model_id, null));
      td.append(button); tr.append(td); table.append(tr);
    }
    box.innerHTML = "";
    box.append(table);
    if (!active.model_id) box.append(Object.assign(document.createElement("div"), { textContent: "no active model: operator only" }));
    $("models-error").textContent = "";
  } catch (err) {
    box.textContent = "—";
    $("models-error").textContent = err.message;
  }
}

async function activate(modelId, version) {
  try {
    await api("PUT", "/api/active-model", { model_id: modelId, version });
    $("models-error").textContent = "";
  } catch (err) { $("models-error").textContent = err.message; }
  refreshModels();
}

$("models-refresh").addEventListener("click", refreshModels);
$("model-clear").addEventListener("click", async () => {
  try { await api("DELETE", "/api/active-model"); $("models-error").textContent = ""; }
  catch (err) { $("models-error").textContent = err.message; }
  refreshModels();
});

async function refreshDemos() {
  const box = $("demos");
  try {
    const data = await api("GET", "/api/demonstrations");
    const checked = new Set(Array.from(box.querySelectorAll("input:checked")).map((c) => c.value));
    const fresh = !ui.demos.length;
    ui.demos = data.demonstrations.filter((d) => !ui.space || d.space === ui.space);
    const table = document.createElement("table");
    for (const d of ui.demos) {
      const tr = document.createElement("tr");
      const td0 = document.createElement("td");
      const box2 = document.createElement("input");
      box2.type = "checkbox"; box2.value = d.id; box2.checked = fresh || checked.has(d.id) || d.id === ui.justUploaded || ui.uploadedFiles.has(d.id);
      td0.append(box2); tr.append(td0);
      for (const text of [d.name || d.id.slice(0, 8), `${d.n_samples} samples`, `${d.duration_s.toFixed(1)} s`]) {
        const td = document.createElement("td"); td.textContent = text; tr.append(td);
      }
      table.append(tr);
    }
    box.innerHTML = "";
    if (ui.demos.length) box.append(table); else box.textContent = "none yet";
    $("demos-error").textContent = "";
  } catch (err) {
    box.textContent = "—";
    $("demos-error").textContent = err.message;
  }
}

function showRecording(r) {
  $("record-start").disabled = r.active;
  $("record-stop").disabled = !r.active;
  $("record-upload").disabled = r.active || !r.last || !!r.uploaded;
  const parts = [];
  if (r.active) parts.push(`● recording "${r.name}": ${r.n_samples} samples, ${r.duration_s.toFixed(1)} s`);
  else if (r.last) parts.push(`last: "${r.last.name}", ${r.last.n_samples} samples, ${r.last.duration_s.toFixed(1)} s` +
    (r.uploaded ? `, uploaded (${r.uploaded.id.slice(0, 8)})` : ", not uploaded"));
  else parts.push("not recording");
  $("recording").textContent = parts.join(" ");
}

$("record-start").addEventListener("click", async () => {
  try { await api("POST", "/api/recording/start", { name: $("record-name").value }); $("demos-error").textContent = ""; }
  catch (err) { $("demos-error").textContent = err.message; }
});
$("record-stop").addEventListener("click", async () => {
  try { await api("POST", "/api/recording/stop", {}); $("demos-error").textContent = ""; }
  catch (err) { $("demos-error").textContent = err.message; }
});
$("record-upload").addEventListener("click", async () => {
  try {
    const r = await api("POST", "/api/recording/upload", {});
    ui.justUploaded = r.uploaded && r.uploaded.id;
    $("demos-error").textContent = "";
    const name = $("record-name");
    const m = name.value.match(/^(.*?)(\d+)$/);
    if (m) name.value = m[1] + (Number(m[2]) + 1);
  } catch (err) { $("demos-error").textContent = err.message; }
  refreshDemos();
});

// A file upload: a ROS recording takes the topics of the tool and of the active model's task frames.
const RECORDING_FILE = /\.(bag|mcap|db3)$/i;
function showUploadMapping() {
  const file = $("upload-file").files[0];
  const recording = !!file && RECORDING_FILE.test(file.name);
  const mapping = $("upload-mapping");
  mapping.classList.toggle("hidden", !recording && !(file && /\.csv$/i.test(file.name)));
  mapping.classList.toggle("file", !recording);
  const model = ui.models.find((m) => m.model_id === ui.activeModel);
  const frames = (model && model.frames) || ["surface"];
  const box = $("upload-frames");
  if (box.dataset.frames !== frames.join(",")) {
    box.dataset.frames = frames.join(",");
    box.innerHTML = "";
    for (const name of frames) {
      const row = Object.assign(document.createElement("div"), { className: "row" });
      const label = Object.assign(document.createElement("label"), { textContent: `frame "${name}" topic` });
      const input = Object.assign(document.createElement("input"), { type: "text", name: `frame.${name}`,
                                                                     id: `upload-frame-${name}`, placeholder: `/${name}_pose` });
      label.htmlFor = input.id;
      row.append(label, input); box.append(row);
    }
  }
  if (ui.space && !mapping.dataset.touched) $("upload-space").value = ui.space;
}
$("upload-file").addEventListener("change", showUploadMapping);
$("upload-space").addEventListener("change", () => { $("upload-mapping").dataset.touched = "1"; });
$("upload-form").addEventListener("submit", async (event) => {
  event.preventDefault();
  const result = $("upload-result");
  const file = $("upload-file").files[0];
  delete result.dataset.count;
  if (!file) { result.textContent = "choose a file first"; result.className = "small error"; return; }
  const mapping = $("upload-mapping");
  const form = new FormData();
  form.append("file", file);
  if (!mapping.classList.contains("hidden")) {
    for (const input of mapping.querySelectorAll("input, select")) {
      if (input.offsetParent !== null && input.value.trim()) form.append(input.name, input.value.trim());
    }
  }
  $("upload-submit").disabled = true;
  try {
    const response = await fetch("/api/demonstrations/files", { method: "POST", body: form });
    const data = await response.json().catch(() => ({}));
    if (response.status === 401) showSignIn("the session ended: sign in again");
    if (!response.ok) throw new Error(data.detail || `HTTP ${response.status}`);
    for (const d of data.data) ui.uploadedFiles.add(d.id);
    result.textContent = `stored ${data.count} demonstration${data.count === 1 ? "" : "s"}: ` +
      data.data.map((d) => `${d.name || ""} (${d.id.slice(0, 8)})`).join(", ");
    result.className = "small";
    result.dataset.count = data.count;
  } catch (err) {
    result.textContent = err.message;
    result.className = "small error";
  } finally {
    $("upload-submit").disabled = false;
  }
  refreshDemos();
});

// A session recording: the streams the console may read, to an MCAP file in the console's data folder.
function showSession(r) {
  $("session-start").disabled = r.active;
  $("session-stop").disabled = !r.active;
  const link = $("session-download");
  link.classList.toggle("hidden", r.active || !r.file);
  if (r.file) {
    link.href = `/api/session-recordings/${encodeURIComponent(r.file)}`;
    link.download = r.file;
    link.textContent = `download ${r.file}`;
  }
  let text = r.active ? `● recording ${r.file}` : r.file ? `${r.file}: ${r.counts.written} messages` : "not recording";
  if (r.not_granted.length) text += ` (not recorded, the console may not read them: ${r.not_granted.join(", ")})`;
  $("session-status").textContent = text;
  $("session-status").dataset.active = r.active;
  $("session-error").textContent = "";
}
for (const action of ["start", "stop"]) {
  $(`session-${action}`).addEventListener("click", async () => {
    try { showSession(await api("POST", `/api/session-recording/${action}`, {})); }
    catch (err) { $("session-error").textContent = err.message; }
  });
}

$("train").addEventListener("click", async () => {
  const ids = Array.from($("demos").querySelectorAll("input:checked")).map((c) => c.value);
  const k = $("train-k").value;
  try {
    const job = await api("POST", "/api/training-jobs", {
      model_id: $("train-model").value.trim(), demonstrations: ids, n_components: k ? Number(k) : null,
    });
    ui.job = job.id;
    $("demos-error").textContent = "";
    followJob(job.id);
  } catch (err) { $("demos-error").textContent = err.message; }
});

// A trained model with warnings (too few demonstrations, a component fed by one demonstration, ...) is not made
// active by "activate when trained": the page lists the warnings and asks the operator to confirm.
async function followJob(id) {
  const box = $("training");
  showTrained(null);
  while (ui.job === id) {
    let job;
    try { job = await api("GET", `/api/training-jobs/${id}`); }
    catch (err) { box.textContent = `training: ${err.message}`; return; }
    box.textContent = `training ${job.model_id}: ${job.status} ${(100 * job.progress).toFixed(0)}%` +
      (job.message ? ` (${job.message})` : "");
    box.dataset.status = job.status;
    if (job.status === "succeeded") {
      const r = job.result || {};
      const report = r.report || {};
      box.textContent = `trained ${job.model_id} v${job.model_version}: K=${r.n_components}` +
        (report.reason ? ` (${report.reason})` : "") +
        `, log-likelihood ${r.log_likelihood !== undefined ? r.log_likelihood.toFixed(2) : "?"} per sample`;
      const warnings = r.warnings || [];
      showTrained(job, warnings);
      if ($("train-activate").checked && !warnings.length) await activate(job.model_id, job.model_version);
      refreshModels();
      return;
    }
    if (job.status === "failed") { box.textContent = `training failed: ${job.message}`; return; }
    await new Promise((resolve) => setTimeout(resolve, 500));
  }
}

// The trained model's warnings, the button that activates it anyway, and its figure (null: clear them).
function showTrained(job, warnings) {
  const list = $("training-warnings");
  const button = $("training-activate");
  const plot = $("training-plot");
  list.innerHTML = "";
  button.classList.add("hidden");
  button.onclick = null;
  if (!job) { plot.classList.add("hidden"); plot.removeAttribute("src"); return; }
  for (const w of warnings) {
    const li = document.createElement("li");
    li.className = "warning";
    li.dataset.code = w.code;
    li.textContent = w.message;
    list.append(li);
  }
  if (warnings.length) {
    const note = document.createElement("li");
    note.className = "info";
    note.textContent = $("train-activate").checked
      ? "not activated: this model has warnings; activate it only if you accept them"
      : "this model has warnings";
    list.append(note);
    button.textContent = `Activate ${job.model_id} v${job.model_version} despite ${warnings.length} warning(s)`;
    button.classList.remove("hidden");
    button.onclick = async () => {
      const text = warnings.map((w) => `- ${w.message}`).join("\n");
      if (!window.confirm(`Activate ${job.model_id} v${job.model_version} despite these warnings?\n\n${text}`)) return;
      button.classList.add("hidden");
      await activate(job.model_id, job.model_version);
    };
  }
  plot.src = `/api/models/${encodeURIComponent(job.model_id)}/versions/${job.model_version}/plot.png`;
  plot.classList.remove("hidden");
}

// Other pages (or tools) may change the models and demonstrations: look again now and then.
setInterval(() => {
  if (!document.hidden && ui.hello && document.body.dataset.auth === "signed-in") { refreshModels(); refreshDemos(); }
}, 15000);

start();
