// The listener page: the room's strikes, heard on the engine's clock through a jitter buffer,
// drawn on a rolling piano roll, optionally heard from the square below the tower.
//
// Times: engine time t (s) → local time (performance.now() s) by the connection's EngineClock →
// + the jitter buffer's delay → AudioContext time through a stamp of the audio and local clocks
// (getOutputTimestamp: the sample at the speaker now) → sound.strike(msg, when).
import { PeakMeter } from "./meter.js";
import { connect, roomOf, token } from "./connection.js";
import { JitterBuffer, toAudioTime } from "./jitter_buffer.js";
import { CLOSE_CODES } from "./protocol.js";
import { PianoRoll, velocityColour } from "./piano_roll.js";
import { SPEED_OF_SOUND_M_S, Square, airCutoffHz } from "./square.js";

const $ = (id) => document.getElementById(id);
const nowS = () => performance.now() / 1000;
const LOG_KEPT = 500;
const PEAK_WINDOW_S = 1.5;  // window.carillon.peak: the largest |sample| over this long
const PLAYING_S = 8;  // "being played" while a strike came within this long
const CLOCK_TRUSTED_S = 0.1;  // the engine clock is used once its offset is known this well

const buffer = new JitterBuffer();
const roll = new PianoRoll($("roll"), { spanS: 10, aheadS: 0.6 });
const squareSettings = { enabled: false, distanceM: Number($("distance").value),
  wet: Number($("wet").value) / 100 };

let conn = null;
let sound = null;        // BellSound, after the Listen click
let square = null;       // Square, in sound's context
let meter = null;  // a PeakMeter on the final output
let stamp = null;        // {contextTime, performanceTime}: the audio clock against the local one
let lastStrikeLocal = -Infinity;
let engineConnected = null;

const carillon = {
  role: "listener",
  room: roomOf(),
  connected: false,
  listening: false,
  strikes: 0,          // strikes received (live and from resyncs), each seq once
  scheduled: 0,        // strikes handed to the sound
  resynced: 0,         // of the strikes received, those that came in a resync's backlog
  lost: 0,             // strikes the server no longer held when resyncing
  peak: 0,             // the largest |sample| at the output over the last PEAK_WINDOW_S
  seqs: [],            // every seq received, in order of arrival
  log: [],             // the last LOG_KEPT strikes: {seq, bell, t, atS, when, played, late, ...}
  instrument: null,
  engine: null,
  error: null,
  get late() { return buffer.counts.late; },
  get bufferMs() { return buffer.delayS * 1000; },
  get drawn() { return roll.visible; },
  get square() { return square ? square.describe() : { ...squareSettings, active: false }; },
  get outputLatencyMs() { return sound ? audioLead() * 1000 : null; },
  get clockUncertaintyMs() { return conn ? clockUncertaintyS() * 1000 : null; },
  get clockTrusted() { return clockTrusted(); },
  get connection() { return conn; },
  buffer, roll,
  get sound() { return sound; },
};
window.carillon = carillon;

function showError(text) {
  carillon.error = text || null;
  $("error").textContent = text;
  $("error").hidden = !text;
}

function setStatus(text) { $("status").textContent = text; }

// ---- audio ---------------------------------------------------------------------------------

function audioStamp() {
  const ctx = sound.context;
  const ts = ctx.getOutputTimestamp ? ctx.getOutputTimestamp() : null;
  if (ts && ts.contextTime > 0 && ts.performanceTime > 0) {
    return { contextTime: ts.contextTime, performanceTime: ts.performanceTime };
  }
  return { contextTime: ctx.currentTime, performanceTime: performance.now() };
}

// How long from now until a sample rendered now is heard (s): the output's lead.
function audioLead() {
  const s = audioStamp();
  return Math.max(0, sound.context.currentTime - toAudioTime(nowS(), s));
}

async function startListening() {
  const button = $("listen");
  button.disabled = true;
  button.textContent = "Loading the bells…";
  showError("");
  try {
    const mod = await import("./bell_sound.js");
    const BellSound = mod.BellSound ?? mod.default;
    sound = await BellSound.create({ room: roomOf(), token: token() });
    const ctx = sound.context;
    if (ctx.state !== "running") await ctx.resume();
    sound.output.disconnect();
    square = new Square(ctx, squareSettings);
    const master = ctx.createGain();
    const analyser = ctx.createAnalyser();
    analyser.fftSize = 4096;
    meter = new PeakMeter(analyser, PEAK_WINDOW_S);
    sound.output.connect(square.input);
    square.output.connect(master).connect(analyser).connect(ctx.destination);
    stamp = audioStamp();
    carillon.listening = true;
    setInterval(readMeter, 50);
  } catch (error) {
    sound = null;
    showError(`The bells could not be loaded: ${error.detail || error.message}`);
  }
  showListen();
}

async function toggleListening() {
  if (!sound) { await startListening(); return; }
  const ctx = sound.context;
  if (carillon.listening) {
    carillon.listening = false;
    await ctx.suspend();
  } else {
    await ctx.resume();
    stamp = audioStamp();
    carillon.listening = true;
  }
  showListen();
}

function showListen() {
  const button = $("listen");
  button.disabled = false;
  button.textContent = carillon.listening ? "Listening" : "Listen";
  button.title = carillon.listening ? "Click to stop listening" : "Click to hear the bells";
  button.classList.toggle("on", carillon.listening);
}

function readMeter() {
  if (!meter) return;
  carillon.peak = meter.read(nowS());
}

// ---- strikes -------------------------------------------------------------------------------

// The clock's offset is known to within half the shortest round trip it was measured with. A
// page's first pings, sent while it loads, can take seconds to come back: until the estimate is
// good, strikes are played on arrival (plus the buffer's delay) rather than judged by it.
function clockUncertaintyS() {
  return conn.clock.ready ? conn.clock.uncertaintyS : Infinity;
}

function clockTrusted() { return Boolean(conn) && clockUncertaintyS() <= CLOCK_TRUSTED_S; }

function onStrike(msg, backlog) {
  const clock = conn.clock;
  carillon.strikes += 1;
  carillon.seqs.push(msg.seq);
  if (backlog) carillon.resynced += 1;
  const audible = Boolean(sound && carillon.listening);
  const lead = audible ? audioLead() : 0;
  const arrival = nowS() + lead;  // the earliest this strike can be heard
  const onset = clockTrusted() ? clock.toLocal(msg.t) : null;
  const p = backlog ? buffer.placeBacklog(msg.t, arrival, onset)
    : buffer.place(msg.t, arrival, onset);
  let when = null;
  let restamped = false;  // the page → audio clock mapping was taken afresh for this strike
  let atOnce = false;     // played now: its time had passed (late, or the audio clock ran ahead)
  if (p.play && audible) {
    const fresh = audioStamp();
    if (p.reanchored || !stamp ||
        Math.abs(toAudioTime(p.atS, fresh) - toAudioTime(p.atS, stamp)) > 0.02) {
      stamp = fresh;
      restamped = true;
    }
    when = toAudioTime(p.atS, stamp);
    atOnce = p.late || when <= sound.context.currentTime;
    try {
      sound.strike(msg, atOnce ? 0 : when);
      if (atOnce) when = sound.context.currentTime;
      carillon.scheduled += 1;
    } catch (error) {  // a strike the voices cannot play (a bell they lack): shown, not thrown
      when = null;
      showError(`Strike ${msg.seq} (bell ${msg.bell}) could not be played: ${error.message}`);
    }
  }
  const played = when !== null;
  roll.add({ seq: msg.seq, bell: msg.bell, atS: p.atS, velocity_m_s: msg.velocity_m_s, played });
  carillon.log.push({ seq: msg.seq, bell: msg.bell, t: msg.t, velocity_m_s: msg.velocity_m_s,
    atS: p.atS, when, played, backlog, late: Boolean(p.late), phraseStart: Boolean(p.phraseStart),
    reanchored: Boolean(p.reanchored), restamped, atOnce, latenessS: p.latenessS ?? null,
    delayS: buffer.delayS });
  if (carillon.log.length > LOG_KEPT) carillon.log.shift();
  if (!backlog) lastStrikeLocal = nowS();
}

// The end of a live strike (sent at its impact): its contact, and a clapper that rests on the
// bell damps it from the strike's scheduled onset + its contact.
function onStrikeEnd(msg) {
  const entry = carillon.log.findLast((e) => e.seq === msg.seq);
  if (!entry) return;
  entry.contact_s = msg.contact_s;
  entry.resting = msg.resting;
  entry.ended = true;
  if (msg.resting && entry.played && sound) {
    try { sound.end(msg, entry.when + msg.contact_s); } catch (error) { showError(error.message); }
  }
}

// ---- what the page shows -------------------------------------------------------------------

function showInstrument(instrument) {
  carillon.instrument = instrument;
  $("instrument").textContent = instrument.name;
  $("place").textContent = `${instrument.place} · ${instrument.bells.length} bells`;
  roll.setBells(instrument.bells);
  document.title = `${instrument.name} · Haptic Carillon · Listener`;
}

function showEngine() {
  const light = $("engine-light");
  const recent = nowS() - lastStrikeLocal < PLAYING_S;
  light.className = `light ${engineConnected ? (recent ? "ok" : "warn") : "bad"}`;
  light.textContent = engineConnected === null ? "instrument: unknown"
    : !engineConnected ? "the instrument is offline (its engine is not connected)"
      : recent ? "being played now" : "the instrument is ready; no one is playing just now";
}

function showRecording(rec) {
  const light = $("recording-light");
  const on = Boolean(rec && rec.state === "recording");
  light.hidden = !on;
  light.className = "light bad";
  light.textContent = on ? `recording${rec.title ? ` “${rec.title}”` : ""}` : "";
}

const ms = (s) => `${Math.round(s * 1000)} ms`;

function showFigures() {
  const s = buffer.stats();
  $("buffer-ms").textContent = ms(s.delayS) + (s.targetS !== s.delayS ? ` (→ ${ms(s.targetS)})` : "");
  $("late").textContent = String(s.late) + (s.stale ? ` (${s.stale} too late to play)` : "");
  const clock = conn?.clock;
  $("network").textContent = clock && clock.rttMs !== null
    ? `${Math.round(clock.rttMs / 2)} ms one way, ±${clock.jitterMs.toFixed(1)} ms jitter` : "–";
  $("lateness").textContent = s.latenessP95S === null ? "–"
    : `${ms(s.latenessP95S)}${sound ? ` (audio output ${ms(audioLead())})` : ""}`;
  $("counts").textContent = `${carillon.scheduled} / ${carillon.strikes}` +
    (carillon.lost ? ` (${carillon.lost} lost in an outage)` : "");
  const db = carillon.peak > 0 ? 20 * Math.log10(carillon.peak) : -Infinity;
  $("meter").value = Math.max(-80, db);
  $("level").textContent = Number.isFinite(db) ? `${db.toFixed(1)} dBFS` : "silent";
  showEngine();
}

function showSquare() {
  $("distance-out").textContent = `${squareSettings.distanceM} m`;
  $("wet-out").textContent = `${Math.round(squareSettings.wet * 100)} %`;
  const d = squareSettings.distanceM;
  $("square-note").textContent = squareSettings.enabled
    ? `${d} m from the tower: the sound arrives ${ms(d / SPEED_OF_SOUND_M_S)} later, ` +
      `air takes the highs above ${Math.round(airCutoffHz(d))} Hz`
    : "Off: the bells as the carillonneur hears them.";
}

$("square-on").addEventListener("change", (e) => {
  squareSettings.enabled = e.target.checked;
  square?.setEnabled(squareSettings.enabled);
  showSquare();
});
$("distance").addEventListener("input", (e) => {
  squareSettings.distanceM = Number(e.target.value);
  square?.setDistance(squareSettings.distanceM);
  showSquare();
});
$("wet").addEventListener("input", (e) => {
  squareSettings.wet = Number(e.target.value) / 100;
  square?.setWet(squareSettings.wet);
  showSquare();
});
$("listen").addEventListener("click", () => { toggleListening(); });

const stops = [0, 0.25, 0.5, 0.75, 1].map((u) => {
  const [lo, hi] = roll.velocityRange;
  return `${velocityColour(lo * (hi / lo) ** u, roll.velocityRange)} ${u * 100}%`;
});
$("ramp").style.background = `linear-gradient(to right, ${stops.join(", ")})`;
$("ramp").title = `impact velocity, ${roll.velocityRange[0]}–${roll.velocityRange[1]} m/s (log scale)`;

// ---- the room ------------------------------------------------------------------------------

conn = connect({
  welcome: (m) => {
    carillon.connected = true;
    showInstrument(m.instrument);
    carillon.engine = m.engine;
    engineConnected = Boolean(m.engine?.connected);
    showRecording(m.recording);
    setStatus(`connected to room ${m.room}`);
    showEngine();
  },
  strike: (m) => onStrike(m, false),
  strike_end: (m) => onStrikeEnd(m),
  strikes: (m) => {
    carillon.lost += m.lost || 0;
    for (const s of m.strikes) onStrike(s, true);
  },
  engine: (m) => { engineConnected = Boolean(m.connected); carillon.engine = m; showEngine(); },
  recording: (m) => showRecording(m),
  profile_applied: async (m) => {
    if (m.instrument) showInstrument(m.instrument);
    if (sound) {
      try { await sound.reload(); } catch (error) { showError(`The new bells could not be loaded: ${error.message}`); }
    }
  },
  error: (m) => showError(`The server said: ${m.message}`),
  open: () => setStatus("connected, waiting for the room…"),
  closed: (e) => {
    carillon.connected = false;
    const final = [CLOSE_CODES.unauthorised, CLOSE_CODES.forbidden, CLOSE_CODES.no_room]
      .includes(e.code);
    setStatus(final ? `closed: ${e.reason || e.code}` : "reconnecting…");
    if (final) showError(`The server closed the connection: ${e.reason || e.code}`);
  },
});

$("listen").disabled = false;
showSquare();
roll.start(nowS);
setInterval(showFigures, 250);
