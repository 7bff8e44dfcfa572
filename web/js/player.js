// The performer's page: the clavier (computer keyboard, mouse, touch and pen, Web MIDI), each
// baton's live motion, the player's own strikes heard at once, latency, health lights, the 3D
// view and the room's recording. docs/player.md describes the key map and the force mapping.
import { PeakMeter } from "./meter.js";
import { BellSound } from "./bell_sound.js";
import { Clavier, showKey } from "./clavier.js";
import { api, connect, roomOf, token } from "./connection.js";
import { HealthLights } from "./health.js";
import { PerformancePanel } from "./performance_panel.js";
import { velocityColour } from "./piano_roll.js";
import { CLOSE_CODES, MAX_FORCE_N } from "./protocol.js";
import { embedView } from "./view3d.js";

const $ = (id) => document.getElementById(id);
const nowMs = () => performance.now();

// -- the computer keyboard (by physical key, event.code: the same places on any layout) --------
// the lower row from the octave's C, the upper row an octave higher; the rows above as sharps
export const LOWER_ROW = ["KeyZ", "KeyS", "KeyX", "KeyD", "KeyC", "KeyV", "KeyG", "KeyB", "KeyH",
  "KeyN", "KeyJ", "KeyM", "Comma", "KeyL", "Period", "Semicolon", "Slash"];  // C … E'
export const UPPER_ROW = ["KeyQ", "Digit2", "KeyW", "Digit3", "KeyE", "KeyR", "Digit5", "KeyT",
  "Digit6", "KeyY", "Digit7", "KeyU", "KeyI", "Digit9", "KeyO", "Digit0", "KeyP"];  // C' … E''
const KEY_OFFSET = new Map([...LOWER_ROW.map((c, i) => [c, i]),
  ...UPPER_ROW.map((c, i) => [c, 12 + i])]);
const CODE_LABEL = { Comma: ",", Period: ".", Semicolon: ";", Slash: "/" };
const labelOf = (code) => CODE_LABEL[code] ?? code.replace(/^Key|^Digit/, "");
const DYNAMICS_STEP = 16;
const ACCENT_VELOCITY = 127;

// -- the force of a pointer press (docs/player.md) ----------------------------------------------
// force = scale × (LOW + (HIGH − LOW) · x), x the depth on the baton (0 back … 1 front) or the
// device's pressure; scale is the bell's full-stroke holding force (`hold_force_n` in
// welcome.instrument). Once the bell sounds the press eases to EASE × scale (a constant push would let the clapper's kick-back lift the baton and
// strike again); sliding the pointer SLIDE_AGAIN or more pushes again.
export const FORCE_LOW = 2.2;
export const FORCE_HIGH = 5.0;
const DRAG_EVERY_MS = 30;       // at most one drag per pointer this often (the room's rate limit)
const DRAG_CHANGE = 0.01;       // and only for a change of more than 1 %
export const EASE = 0.3;        // × scale: the force a pointer eases to once its bell sounded
const SLIDE_AGAIN = 0.1;        // an eased pointer pushes again when it slides this far (0–1)
const DEFAULT_FULL_STROKE_RAD = 0.2094;
const PENDING_MS = 3000;        // a press not answered by a strike this long is forgotten
const STRIKES_SHOWN = 12;
const STRIKES_KEPT = 500;
const PEAK_WINDOW_MS = 1500;

export function pressForceN(scaleN, x) {
  const u = Math.min(1, Math.max(0, Number.isFinite(x) ? x : 0.5));
  return Math.min(MAX_FORCE_N, scaleN * (FORCE_LOW + (FORCE_HIGH - FORCE_LOW) * u));
}


// -- page state -----------------------------------------------------------------------------------
const room = roomOf();
const tok = token();
const clavierBox = $("clavier");
let instrument = null;
let bellByKey = new Map();     // written key → bell entry
let column = new Map();        // bell → index in state frames
let fullStroke = new Map();    // bell → rad
let scaleN = new Map();        // bell → N
let base = 60;                 // written key of the lower row's first key (a C)
let baseRange = [48, 96];
const heldKeys = new Map();    // event.code → {key, bell}
const pointerPress = new Map(); // pointerId → {bell, force, sentAt}
const pendingInput = new Map(); // bell → performance.now() of the press waiting for its strike
const latencies = [];
let latestFrame = null;
let drawnSeq = -1;
let sound = null;
let soundStarting = null;
let meter = null;  // a PeakMeter on the sound's output
let midiAccess = null;

const carillon = {
  role: "performer",
  room,
  connected: false,
  instrument: null,
  keys: 0,
  strikes: [],          // strike messages received (each seq once), with `at` (ms, local)
  sent: [],             // the last messages this page sent (for tests and debugging)
  lastLatencyMs: null,  // press (key, pointer, MIDI) → its strike message, ms
  latencies,
  state: null,          // the latest state frame's seq
  frames: 0,
  travel: {},           // bell → drawn fraction of full stroke
  travelPeak: {},       // bell → the largest received since that bell's last press by this page
  forceScaleN: {},      // bell → the scale of pointer forces (N)
  forcesReady: false,   // the profile was read (or could not be)
  peak: 0,              // largest |sample| at the output over the last 1.5 s
  peakMax: 0,           // largest since the sound was started
  soundOn: false,
  audioLatencyMs: null, // AudioContext baseLatency + outputLatency
  octave: null,         // {base, name}
  dynamics: 80,
  midi: "unknown",
  recording: null,
  selected: null,
  errors: [],
  error: null,
  health: null,
  get sound() { return sound; },
};
window.carillon = carillon;

const ERROR_SHOWN_MS = 10000;
let errorTimer = null;

// the latest error, shown under the clavier for a while (every one is kept in carillon.errors)
function showError(text) {
  carillon.error = text || null;
  if (text) carillon.errors.push(text);
  $("error").textContent = text || "";
  $("error").hidden = !text;
  clearTimeout(errorTimer);
  if (text) errorTimer = setTimeout(() => showError(null), ERROR_SHOWN_MS);
}

// -- the clavier --------------------------------------------------------------------------------
const clavier = new Clavier(clavierBox, {
  press: (bell, where) => pointerDown(bell, where),
  move: (bell, where) => pointerMove(bell, where),
  release: (bell, info) => pointerUp(bell, info),
});
carillon.clavier = clavier;
const health = new HealthLights($("health"));
carillon.health = health.values;

function transpositionText(t) {
  if (!t) return "The keys sound as written.";
  const n = Math.abs(t);
  return `Labelled by written key; the bells sound ${n} semitone${n === 1 ? "" : "s"} ` +
    `${t < 0 ? "lower" : "higher"} (transposition ${t < 0 ? "−" : "+"}${n}).`;
}

function setInstrument(inst) {
  instrument = inst;
  carillon.instrument = inst;
  bellByKey = new Map(inst.bells.map((b) => [b.key_midi, b]));
  column = new Map(inst.bells.map((b, i) => [b.bell, i]));
  carillon.keys = clavier.setInstrument(inst);
  carillon.travel = {};
  carillon.travelPeak = {};
  latestFrame = null;
  drawnSeq = -1;
  const keys = inst.bells.map((b) => b.key_midi);
  const lo = Math.min(...keys);
  const hi = Math.max(...keys);
  const first = inst.bells.find((b) => b.key_midi === lo);
  const last = inst.bells.find((b) => b.key_midi === hi);
  $("instrument").textContent = `${inst.name}: ${inst.bells.length} bells, keys ` +
    `${showKey(first.key)}–${showKey(last.key)}`;
  $("transposition").textContent = transpositionText(inst.transposition_semitones);
  baseRange = [12 * Math.floor(lo / 12), 12 * Math.floor(hi / 12)];
  setBase(base);
  loadForces(inst);
}

// each bell's force scale (the server's hold_force_n: the static force holding full stroke) and
// full stroke (from the room's profile)
async function loadForces(inst) {
  scaleN = new Map(inst.bells.map((b) => [b.bell, b.hold_force_n]));
  carillon.forceScaleN = Object.fromEntries(scaleN);
  carillon.forcesReady = false;
  fullStroke = new Map(inst.bells.map((b) => [b.bell, DEFAULT_FULL_STROKE_RAD]));
  let doc;
  try {
    doc = await api(`/api/profiles/${encodeURIComponent(inst.id)}`);
  } catch (err) {
    if (instrument !== inst) return;
    showError(`profile ${inst.id} could not be read (${err.message}): batons drawn with a ` +
      `${DEFAULT_FULL_STROKE_RAD} rad full stroke`);
    carillon.forcesReady = true;
    return;
  }
  if (instrument !== inst) return;  // a newer profile came meanwhile
  const defaultStroke = doc.defaults?.baton?.full_stroke_rad ?? DEFAULT_FULL_STROKE_RAD;
  const own = new Map((doc.bells || []).map((b) => [b.bell, b.baton?.full_stroke_rad]));
  fullStroke = new Map(inst.bells.map((b) => [b.bell, own.get(b.bell) ?? defaultStroke]));
  carillon.fullStrokeRad = Object.fromEntries(fullStroke);
  carillon.forcesReady = true;
}

function setBase(b) {
  base = Math.min(baseRange[1], Math.max(baseRange[0], b));
  const name = `C${base / 12 - 1}`;
  carillon.octave = { base, name };
  $("octave").textContent = `Z = ${name}`;
  const hints = new Map();
  for (const [code, offset] of KEY_OFFSET) {
    const bell = bellByKey.get(base + offset);
    if (!bell) continue;
    // a key both rows reach is labelled by the upper row's letter
    if (!hints.has(bell.bell) || offset >= 12 && UPPER_ROW.includes(code)) {
      hints.set(bell.bell, labelOf(code));
    }
  }
  clavier.setHints(hints);
}

// -- sending --------------------------------------------------------------------------------------
let conn = null;

function send(msg) {
  carillon.sent.push(msg);
  if (carillon.sent.length > 100) carillon.sent.shift();
  if (!conn || !conn.send(msg)) {
    showError(`not connected: ${msg.type} not sent`);
    return false;
  }
  return true;
}

function expectStrike(bell) {
  pendingInput.set(bell, nowMs());
  carillon.travelPeak[bell] = carillon.travel[bell] ?? 0;
}

function playNote(key, velocity) {
  const bell = bellByKey.get(key);
  if (!bell) return null;
  if (velocity > 0) expectStrike(bell.bell);
  send({ type: "note", key, velocity });
  return bell;
}

// -- pointer --------------------------------------------------------------------------------------
const xOf = (where) => (where.pressure !== null && where.pressure !== undefined
  ? where.pressure : where.depth);
const round3 = (f) => Math.round(f * 1000) / 1000;
const scaleOf = (bell) => scaleN.get(bell) ?? 10;

function pointerDown(bell, where) {
  startSound();
  const x = xOf(where);
  const force = round3(pressForceN(scaleOf(bell), x));
  pointerPress.set(where.pointerId, { bell, x, force, sentAt: nowMs(), eased: false });
  expectStrike(bell);
  send({ type: "force", bell, action: "press", force_n: force });
}

function pointerMove(bell, where) {
  const p = pointerPress.get(where.pointerId);
  if (!p) return;
  const wait = DRAG_EVERY_MS - (nowMs() - p.sentAt);
  if (wait > 0) {  // too soon: the latest position goes when the interval is up
    p.next = where;
    if (!p.timer) {
      p.timer = setTimeout(() => {
        p.timer = null;
        if (pointerPress.get(where.pointerId) === p && p.next) pointerMove(bell, p.next);
      }, wait);
    }
    return;
  }
  p.next = null;
  const x = xOf(where);
  if (p.eased) {
    if (Math.abs(x - p.x) < SLIDE_AGAIN) return;  // a hand resting on the baton
    p.eased = false;
    expectStrike(bell);
  }
  const force = round3(pressForceN(scaleOf(bell), x));
  if (Math.abs(force - p.force) <= DRAG_CHANGE * p.force) return;
  Object.assign(p, { x, force, sentAt: nowMs() });
  send({ type: "force", bell, action: "drag", force_n: force });
}

// the bell sounded: a pressing pointer eases off, as a hand follows the baton up after a stroke
function easePointers(bell) {
  for (const p of pointerPress.values()) {
    if (p.bell !== bell || p.eased) continue;
    p.eased = true;
    p.force = round3(EASE * scaleOf(bell));
    p.sentAt = nowMs();
    send({ type: "force", bell, action: "drag", force_n: p.force });
  }
}

function pointerUp(bell, { pointerId }) {
  const p = pointerPress.get(pointerId);
  if (!p) return;
  clearTimeout(p.timer);
  pointerPress.delete(pointerId);
  send({ type: "force", bell, action: "release", force_n: 0 });
}

// -- computer keyboard ----------------------------------------------------------------------------
const typing = (target) => target instanceof Element &&
  target.matches("input[type=text], input:not([type]), textarea, [contenteditable], select");

function velocityNow(shift) {
  return shift ? ACCENT_VELOCITY : carillon.dynamics;
}

function setDynamics(v) {
  carillon.dynamics = Math.min(127, Math.max(1, Math.round(v)));
  $("dynamics").value = String(carillon.dynamics);
  $("dynamics-out").textContent = String(carillon.dynamics);
}

window.addEventListener("keydown", (e) => {
  if (typing(e.target) || e.ctrlKey || e.metaKey || e.altKey) return;
  const arrows = { ArrowUp: () => setBase(base + 12), ArrowDown: () => setBase(base - 12),
    ArrowLeft: () => setDynamics(carillon.dynamics - DYNAMICS_STEP),
    ArrowRight: () => setDynamics(carillon.dynamics + DYNAMICS_STEP) };
  if (arrows[e.code]) {
    e.preventDefault();
    if (!e.repeat) arrows[e.code]();
    return;
  }
  const offset = KEY_OFFSET.get(e.code);
  if (offset === undefined) return;
  e.preventDefault();
  startSound();
  if (e.repeat || heldKeys.has(e.code)) return;
  const key = base + offset;
  const bell = playNote(key, velocityNow(e.shiftKey));
  heldKeys.set(e.code, { key, bell: bell ? bell.bell : null });
  if (bell) clavier.setHeld(bell.bell, true);
});

window.addEventListener("keyup", (e) => {
  const held = heldKeys.get(e.code);
  if (!held) return;
  heldKeys.delete(e.code);
  if (held.bell !== null) {
    clavier.setHeld(held.bell, false);
    send({ type: "note", key: held.key, velocity: 0 });
  }
});

function releaseEverything() {
  for (const [code, held] of [...heldKeys]) {
    heldKeys.delete(code);
    if (held.bell !== null) {
      clavier.setHeld(held.bell, false);
      send({ type: "note", key: held.key, velocity: 0 });
    }
  }
  clavier.releaseAll();
}
window.addEventListener("blur", releaseEverything);

$("dynamics").addEventListener("input", (e) => setDynamics(Number(e.target.value)));
$("octave-up").addEventListener("click", () => setBase(base + 12));
$("octave-down").addEventListener("click", () => setBase(base - 12));

// -- Web MIDI -------------------------------------------------------------------------------------
function setMidi(text) {
  carillon.midi = text;
  $("midi-status").textContent = `MIDI: ${text}`;
}

function midiMessage(e) {
  const [status, key, velocity] = e.data;
  const kind = status & 0xf0;
  if (kind === 0x90 && velocity > 0) {
    startSound();
    if (!playNote(key, velocity)) setMidi(`key ${key} is not on this clavier`);
  } else if (kind === 0x80 || (kind === 0x90 && velocity === 0)) {
    if (bellByKey.has(key)) send({ type: "note", key, velocity: 0 });
  }
}

function bindMidi() {
  const inputs = [...midiAccess.inputs.values()];
  for (const input of inputs) input.onmidimessage = midiMessage;
  setMidi(inputs.length ? inputs.map((i) => i.name || i.id).join(", ") : "no inputs");
}

async function startMidi() {
  if (!navigator.requestMIDIAccess) { setMidi("not available in this browser"); return; }
  $("midi-on").hidden = true;
  setMidi("asking…");
  try {
    midiAccess = await navigator.requestMIDIAccess();
  } catch (err) {
    setMidi(`refused (${err.name || err.message})`);
    $("midi-on").hidden = false;
    return;
  }
  midiAccess.onstatechange = bindMidi;
  bindMidi();
}

async function offerMidi() {
  if (!navigator.requestMIDIAccess) { setMidi("not available in this browser"); return; }
  let state = "prompt";
  try {
    state = (await navigator.permissions.query({ name: "midi" })).state;
  } catch { /* this browser does not say */ }
  if (state === "granted") { startMidi(); return; }
  setMidi(state === "denied" ? "refused by the browser's settings" : "off");
  $("midi-on").hidden = state === "denied";
}
$("midi-on").addEventListener("click", startMidi);

// -- sound ----------------------------------------------------------------------------------------
function startSound() {
  if (sound) {
    if (sound.context.state !== "running") sound.resume().catch(() => { /* not a gesture */ });
    return soundStarting;
  }
  if (soundStarting) return soundStarting;
  const context = new AudioContext({ latencyHint: "interactive" });
  context.resume().catch(() => { /* not a gesture: the next press resumes it */ });
  $("sound-on").disabled = true;
  $("sound-on").textContent = "Starting…";
  soundStarting = BellSound.create({ room, token: tok, context }).then((s) => {
    const analyser = context.createAnalyser();
    analyser.fftSize = 2048;
    meter = new PeakMeter(analyser, PEAK_WINDOW_MS);
    s.output.disconnect();
    s.output.connect(analyser).connect(context.destination);
    sound = s;
    carillon.soundOn = true;
    $("sound-on").textContent = "Sound is on";
    showAudioLatency();
    return s;
  }).catch((err) => {
    soundStarting = null;
    context.close().catch(() => {});
    $("sound-on").disabled = false;
    $("sound-on").textContent = "Sound on";
    showError(`sound: ${err.message}`);
    return null;
  });
  return soundStarting;
}
$("sound-on").addEventListener("click", () => startSound());

function showAudioLatency() {
  if (!sound) return;
  const ctx = sound.context;
  const baseMs = (ctx.baseLatency || 0) * 1000;
  const outMs = (ctx.outputLatency || 0) * 1000;
  carillon.audioLatencyMs = baseMs + outMs;
  $("audio-latency").textContent = `${(baseMs + outMs).toFixed(1)} ms ` +
    `(base ${baseMs.toFixed(1)} + output ${outMs.toFixed(1)}; ${ctx.state})`;
}

function readMeter() {
  if (!meter) return;
  carillon.peak = meter.read(nowMs());
  carillon.peakMax = meter.max;
  $("level").textContent = carillon.peak > 0
    ? `${(20 * Math.log10(carillon.peak)).toFixed(1)} dBFS` : "silent";
}

// -- what the room sends --------------------------------------------------------------------------
const strikeList = $("strikes");

function showStrike(msg) {
  const b = instrument?.bells.find((x) => x.bell === msg.bell);
  const item = document.createElement("li");
  item.textContent = `bell ${msg.bell}${b ? ` (${showKey(b.key)})` : ""}: ` +
    `${msg.velocity_m_s.toFixed(2)} m/s${msg.resting ? ", resting" : ""}` +
    `${msg.source === "replay" ? ", replay" : ""}`;
  item.style.borderLeftColor = velocityColour(msg.velocity_m_s);
  strikeList.prepend(item);
  while (strikeList.children.length > STRIKES_SHOWN) strikeList.lastElementChild.remove();
}

function keep(msg) {
  carillon.strikes.push({ ...msg, at: nowMs() });
  if (carillon.strikes.length > STRIKES_KEPT) carillon.strikes.shift();
}

function median(xs) {
  const s = [...xs].sort((a, b) => a - b);
  if (!s.length) return null;
  const m = s.length >> 1;
  return s.length % 2 ? s[m] : (s[m - 1] + s[m]) / 2;
}

function onStrike(msg) {
  if (sound) {
    try { sound.strike(msg, 0); } catch (err) { showError(`sound: ${err.message}`); }
  }
  keep(msg);
  if (msg.source !== "replay") easePointers(msg.bell);
  clavier.flash(msg.bell, velocityColour(msg.velocity_m_s));
  showStrike(msg);
  const asked = pendingInput.get(msg.bell);
  if (asked !== undefined && msg.source !== "replay") {
    pendingInput.delete(msg.bell);
    const ms = nowMs() - asked;
    if (ms <= PENDING_MS) {
      carillon.lastLatencyMs = ms;
      latencies.push(ms);
      if (latencies.length > 20) latencies.shift();
      $("latency").textContent = `${ms.toFixed(0)} ms (bell ${msg.bell})`;
      $("latency-median").textContent = `${median(latencies).toFixed(0)} ms`;
    }
  }
}

// The end of a live strike: its contact; a clapper resting on the bell damps it now (the
// page sounds each strike as it arrives, and the end follows within its contact).
function onStrikeEnd(msg) {
  const kept = carillon.strikes.findLast((s) => s.seq === msg.seq);
  if (kept) { kept.contact_s = msg.contact_s; kept.resting = msg.resting; }
  if (sound && msg.resting) {
    try { sound.end(msg, 0); } catch (err) { showError(`sound: ${err.message}`); }
  }
}

function showRecording(rec) {
  carillon.recording = rec;
  const running = rec && rec.state === "recording";
  $("rec-button").textContent = running ? "Stop recording" : "Start recording";
  $("rec-button").classList.toggle("recording", Boolean(running));
  const title = rec && rec.title ? ` “${rec.title}”` : "";
  $("rec-state").textContent = !rec ? "not recording"
    : running ? `recording no. ${rec.id}${title}, started by the ${rec.by}`
      : `stopped no. ${rec.id}${title}${rec.stopped_by ? ` (by the ${rec.stopped_by})` : ""}`;
}

$("rec-button").addEventListener("click", () => {
  const running = carillon.recording && carillon.recording.state === "recording";
  if (running) { send({ type: "recording", action: "stop" }); return; }
  const title = $("rec-title").value.trim();
  send({ type: "recording", action: "start", ...(title ? { title } : {}) });
});

// -- a MIDI file played into the room (performance_panel.js) --------------------------------------
const performancePanel = new PerformancePanel({
  file: $("perf-file"), transpose: $("perf-transpose"), fold: $("perf-fold"), play: $("perf-play"),
  stop: $("perf-stop"), state: $("perf-state"), outside: $("perf-outside"), error: $("perf-error"),
}, room, () => (instrument ? instrument.id : "the instrument"));
carillon.performance = performancePanel;

function travelIn(frame, bell) {
  return Math.min(1, Math.max(0, frame.baton[column.get(bell)]
    / (fullStroke.get(bell) || DEFAULT_FULL_STROKE_RAD)));
}

function onFrame(frame) {
  latestFrame = frame;
  carillon.state = frame.seq;
  carillon.frames += 1;
  // every frame, not only those drawn: a stroke is over in a few tenths of a second, which a
  // slow display (a frame a second) would miss
  if (instrument && frame.n === instrument.bells.length) {
    for (const bell of Object.keys(carillon.travelPeak)) {
      const f = travelIn(frame, +bell);
      if (f > carillon.travelPeak[bell]) carillon.travelPeak[bell] = f;
    }
  }
}

// drawn at the display's rate, from the newest frame
function draw() {
  if (latestFrame && latestFrame.seq !== drawnSeq && instrument &&
      latestFrame.n === instrument.bells.length) {
    drawnSeq = latestFrame.seq;
    for (const b of instrument.bells) {
      clavier.setTravel(b.bell, travelIn(latestFrame, b.bell));
      carillon.travel[b.bell] = clavier.travelOf(b.bell);
    }
  }
  readMeter();
  requestAnimationFrame(draw);
}
requestAnimationFrame(draw);

setInterval(() => {
  if (conn) health.network(conn.clock);
  showAudioLatency();
  const t = nowMs();
  for (const [bell, at] of [...pendingInput]) if (t - at > PENDING_MS) pendingInput.delete(bell);
}, 1000);

conn = connect({
  open: () => {
    carillon.connected = true;
    $("status").textContent = `connected to room ${room}`;
  },
  welcome: (m) => {
    setInstrument(m.instrument);
    health.engine(m.engine);
    showRecording(m.recording);
    $("status").textContent = `${m.role} in room ${m.room}`;
  },
  strike: onStrike,
  strike_end: onStrikeEnd,
  strikes: (m) => { for (const s of m.strikes) { keep(s); showStrike(s); } },
  state: onFrame,
  health: (m) => health.health(m),
  fault: (m) => health.fault(m),
  engine: (m) => health.engine(m),
  recording: (m) => showRecording(m),
  profile_applied: (m) => {
    setInstrument(m.instrument);
    if (sound) sound.reload().catch((err) => showError(`sound: ${err.message}`));
  },
  select: (m) => { carillon.selected = m.bell; clavier.select(m.bell); },
  performance: (m) => performancePanel.show(m),
  error: (m) => showError(m.message),
  cue: () => {},
  pong: () => {},
  closed: (e) => {
    carillon.connected = false;
    health.disconnected();
    const final = [CLOSE_CODES.unauthorised, CLOSE_CODES.forbidden, CLOSE_CODES.no_room];
    $("status").textContent = final.includes(e.code)
      ? `refused (${e.code}): ${e.reason || "closed"}` : `reconnecting… (${e.code})`;
  },
});
carillon.connection = conn;

// The 3D view (WebGL) is heavy: it is embedded once half its panel is scrolled into view, so
// that on a small machine the clavier's input and sound come first. carillon.showView() embeds
// it at once.
let viewFrame = null;
function showView() {
  if (!viewFrame) viewFrame = embedView($("view3d"), { room, token: tok });
  carillon.view = viewFrame;
  return viewFrame;
}
carillon.showView = showView;
carillon.view = null;
if ("IntersectionObserver" in window) {
  const seen = new IntersectionObserver((entries) => {
    if (entries.some((e) => e.intersectionRatio >= 0.5)) { seen.disconnect(); showView(); }
  }, { threshold: 0.5 });  // half of it in view
  seen.observe($("view3d"));
} else {
  showView();
}
offerMidi();
