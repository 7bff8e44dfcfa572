// The teacher page: live traces of tip force and position, the force–position loop of each
// stroke, strike velocity per note, timing against the metronome, cue controls, recordings and
// their review with the same views. docs/teacher.md describes it.
import { api, connect, roomOf, token } from "./connection.js";
import { networkLevels, worse } from "./health.js";
import {
  Metronome, StrokeCutter, beatOffset, beatsFromInputs, commandedForce, framesFromTrace,
  isRebound, loopOf, meanSd, tipArms,
} from "./strokes.js";
import { LoopChart, TimingChart, TraceChart, VelocityChart } from "./teacher_plots.js";
import { PianoRoll } from "./piano_roll.js";
import { embedView } from "./view3d.js";

const TRACE_WINDOW_S = 5;   // the rolling trace shows this much
const LIVE_KEEP_S = 8;      // frames kept for it
const LOOPS_SHOWN = 4;      // strokes overlaid in the loop chart
const MAX_SELECTED = 3;     // bells traced at once
const TIMED_SHOWN = 100;    // strikes in the timing chart and its mean/SD
const STRIKES_LISTED = 20;
const REDRAW_MS = 66;       // at most ~15 redraws a second (a shared 2-core machine)

const $ = (id) => document.getElementById(id);
const statusEl = $("status");

// -- sources: the live stream, or a recording under review; the views draw either --------------
function makeSource(kind, bells, arms, { keep } = {}) {
  const armOf = new Map(arms.map((a) => [a.bell, a.tipArmM]));
  const missing = bells.filter((b) => !armOf.has(b.bell)).map((b) => b.bell);
  if (missing.length) throw new Error(`the profile has no baton for bell(s) ${missing.join(", ")}`);
  const tipArmM = bells.map((b) => armOf.get(b.bell));
  return {
    kind, bells, tipArmM, index: new Map(bells.map((b, i) => [b.bell, i])),
    cutter: new StrokeCutter({ bells: bells.map((b) => b.bell), tipArmM, ...(keep ? { keep } : {}) }),
    frames: [], strikes: [], lastOf: new Map(), velocities: new Map(), timings: [],
    metronome: new Metronome(), now: null,
  };
}

function noteOf(src, bell) { return src.bells[src.index.get(bell)]?.note ?? "?"; }

// a strike into a source: its stroke, its note's latest velocity, its offset from the beat
function takeStrike(src, strike, offsetS) {
  const previous = src.lastOf.get(strike.bell);
  const rebound = isRebound(strike, previous);
  src.lastOf.set(strike.bell, strike);
  src.cutter.addStrike(strike);
  const row = { ...strike, note: noteOf(src, strike.bell), rebound, offset_s: rebound ? null : offsetS };
  src.strikes.push(row);
  if (src.kind === "live" && src.strikes.length > 2000) src.strikes.shift();
  if (!rebound) {
    src.velocities.set(strike.bell, strike.velocity_m_s);
    if (offsetS !== null) src.timings.push(row);
    if (src.kind === "live" && src.timings.length > 2000) src.timings.shift();
  }
  return row;
}

// -- page state ---------------------------------------------------------------------------------
const page = {
  welcome: null, instrument: null, live: null, review: null, frames: 0, beats: 0,
  selected: [], follow: true, pinned: null, recording: null, recordings: [],
  metronomeText: "metronome off", loopsDrawn: { bell: null, drawn: 0, strokes: [] },
  traceDrawn: null, health: null, engineUp: false, lastFaultAt: null, lastFault: null,
  errors: [],
};
const dirty = { strip: true, trace: true, loops: true, velocity: true, timing: true, strikes: true };
const markAll = () => { for (const k of Object.keys(dirty)) dirty[k] = true; };
const source = () => page.review ?? page.live;

const traceChart = new TraceChart($("trace-chart"));
const loopChart = new LoopChart($("loop-chart"), { strokes: LOOPS_SHOWN });
const velocityChart = new VelocityChart($("velocity-chart"));
const timingChart = new TimingChart($("timing-chart"));
// the performance's reference lane and the strikes, on engine time (its notes ahead at the right)
const ROLL_SPAN_S = 12;
const ROLL_AHEAD_S = 4;
const roll = new PianoRoll($("performance-roll"), { spanS: ROLL_SPAN_S, aheadS: ROLL_AHEAD_S });
const performanceShown = { id: null, state: null, notes: 0, by: null, offsets: [] };

async function loadInstrument(instrument) {
  const profile = await api(`/api/profiles/${encodeURIComponent(instrument.id)}`);
  const live = makeSource("live", instrument.bells, tipArms(profile));
  page.instrument = instrument;
  page.live = live;
  roll.setBells(instrument.bells);
  page.selected = page.selected.filter((b) => live.index.has(b));
  if (!page.review) buildStrip(live.bells);
  markAll();
}

// -- the connection -----------------------------------------------------------------------------
const link = connect({
  open() { statusEl.textContent = "connected"; },
  welcome(m) {
    page.welcome = m;
    page.engineUp = Boolean(m.engine?.connected);
    statusEl.textContent = `${m.role} in room ${m.room}: ${m.instrument.name}`;
    showRecording(m.recording);
    const same = page.instrument && page.instrument.id === m.instrument.id
      && page.instrument.bells.length === m.instrument.bells.length;
    if (!same) loadInstrument(m.instrument).catch((e) => fail(`profile ${m.instrument.id}: ${e.message}`));
  },
  state(frame) {
    const live = page.live;
    if (!live) return;
    if (frame.n !== live.bells.length) return;  // a profile change on the way: profile_applied follows
    page.frames += 1;
    live.frames.push(frame);
    while (live.frames.length && live.frames[0].t < frame.t - LIVE_KEEP_S) live.frames.shift();
    if (live.frames.length && live.frames[0].t > frame.t) live.frames = [frame];  // restarted engine
    const { started, ended } = live.cutter.addFrame(frame);
    live.now = frame.t;
    if (started.length && page.follow && !page.review) follow(started[started.length - 1].bell);
    if (ended.length) { dirty.loops = true; dirty.strip = true; }
    if (!page.review) dirty.trace = true;
  },
  strike(m) { liveStrike(m); },
  strike_end(m) { liveStrikeEnd(m); },
  strikes(m) {
    for (const s of m.strikes) liveStrike(s);
    if (m.lost) note(`${m.lost} strike(s) were no longer held by the server`);
  },
  cue(m) {
    const live = page.live;
    if (!live) return;
    if (m.announce) {
      live.metronome.announce(m);
      page.metronomeText = m.kind === "metronome" ? `metronome at ${m.bpm} bpm (by ${m.by})`
        : m.kind === "tick" ? `tick (by ${m.by})` : `metronome stopped (by ${m.by})`;
      $("metronome-state").textContent = page.metronomeText;
    } else if (Number.isFinite(m.t)) {
      live.metronome.beat(m.t);
      page.beats += 1;
      flashBeat();
    }
  },
  select(m) { choose(m.bell, { add: false }); },
  recording(m) {
    showRecording(m);
    if (m.state === "stopped") refreshRecordings({ stopped: m.id });
  },
  profile_applied(m) {
    if (m.instrument) loadInstrument(m.instrument).catch((e) => fail(`profile: ${e.message}`));
  },
  performance(m) { showPerformance(m); },
  health(m) { page.health = m; showHealth(); },
  fault(m) {
    if (m.raised?.length) { page.lastFaultAt = performance.now(); page.lastFault = m.raised.join(", "); }
    showHealth();
  },
  engine(m) { page.engineUp = Boolean(m.connected); showHealth(); },
  error(m) {
    const where = m.in_reply_to === "cue" ? "cue-error" : m.in_reply_to === "recording" ? "rec-error" : null;
    if (where) $(where).textContent = m.message;
    else note(m.message);
  },
  closed(e) {
    page.engineUp = false;
    statusEl.textContent = `disconnected (${e.reason || e.code}); reconnecting…`;
  },
});

function liveStrike(m) {
  const live = page.live;
  if (!live) return;
  takeStrike(live, m, live.metronome.offset(m.t));
  const drawn = roll.add({ seq: m.seq, bell: m.bell, atS: m.t, velocity_m_s: m.velocity_m_s });
  if (drawn.offsetMs !== null && performanceShown.id !== null) {
    performanceShown.offsets.push({ seq: m.seq, bell: m.bell, t: m.t, offset_ms: drawn.offsetMs });
    showPerformanceTiming();
  }
  if (page.review) return;  // kept for when the page is back to live
  if (page.follow) follow(m.bell);
  flashBell(m.bell, m.velocity_m_s);
  dirty.velocity = dirty.timing = dirty.strikes = dirty.loops = true;
}

// A live strike's end: its row gets its contact and whether it rests.
function liveStrikeEnd(m) {
  const row = page.live?.strikes.findLast((s) => s.seq === m.seq);
  if (!row) return;
  row.contact_s = m.contact_s;
  row.resting = m.resting;
  dirty.strikes = true;
}

function note(text) {
  page.errors.push(text);
  $("page-error").textContent = text;
}

function fail(text) {
  page.errors.push(text);
  statusEl.textContent = text;
  statusEl.classList.add("error-text");
}

// -- a performance (a MIDI file the performer plays into the room) -----------------------------
function showPerformance(m) {
  if (m.state === "playing") {
    if (performanceShown.id !== m.id) performanceShown.offsets = [];
    roll.setReference((m.notes ?? []).map((n) => ({ bell: n.bell, atS: n.t })));
  }
  Object.assign(performanceShown, { id: m.id, state: m.state, notes: m.strokes, by: m.by });
  const what = `performance ${m.id}: ${m.strokes} note${m.strokes === 1 ? "" : "s"}, `
    + `${m.duration_s.toFixed(1)} s, by the ${m.by}`;
  $("performance-state").textContent = m.state === "playing" ? `${what}: playing`
    : m.state === "finished" ? `${what}: finished`
      : `${what}: stopped after ${m.played} note${m.played === 1 ? "" : "s"}`
        + (m.stopped_by ? ` (by the ${m.stopped_by})` : "");
  showPerformanceTiming();
}

function showPerformanceTiming() {
  const ms = performanceShown.offsets.slice(-TIMED_SHOWN).map((o) => o.offset_ms);
  const { n, mean, sd } = meanSd(ms);
  $("performance-timing").textContent = performanceShown.id === null
    ? "no performance: against its notes, once one plays"
    : n ? `against the performance: ${n} note${n > 1 ? "s" : ""}, mean ${mean >= 0 ? "+" : ""}${mean.toFixed(1)} ms, `
      + `SD ${sd === null ? "–" : sd.toFixed(1)} ms (+ late)`
      : `against the performance: no note played near its notes yet`;
}

function drawRoll() {
  const now = link.clock.engineNow();
  if (now !== null && !page.review) roll.draw(now);
}

// -- the bell strip and selection ---------------------------------------------------------------
// the strip of the bells shown (the live instrument's, or a reviewed recording's)
function buildStrip(bells) {
  const strip = $("strip");
  strip.replaceChildren();
  for (const b of bells) {
    const button = document.createElement("button");
    button.type = "button";
    button.className = `bell${b.sharp ?? b.note.includes("#") ? " sharp" : ""}`;
    button.dataset.bell = b.bell;
    button.title = `bell ${b.bell}: ${b.note}${b.weight_kg ? `, ${Math.round(b.weight_kg)} kg` : ""}`;
    button.setAttribute("role", "option");
    const n = document.createElement("span"), note = document.createElement("span");
    n.className = "n";
    n.textContent = b.bell;
    note.className = "note";
    note.textContent = b.note;  // a profile's text: never parsed as HTML
    button.append(n, note);
    button.addEventListener("click", (e) => choose(b.bell, { add: e.shiftKey || e.ctrlKey || e.metaKey }));
    strip.append(button);
  }
  dirty.strip = true;
}

function follow(bell) {
  if (page.selected.length === 1 && page.selected[0] === bell) return;
  page.selected = [bell];
  page.pinned = null;
  dirty.strip = dirty.trace = dirty.loops = true;
}

function choose(bell, { add }) {
  const src = source();
  if (!src || !src.index.has(bell)) { note(`there is no bell ${bell} here`); return; }
  page.follow = false;
  $("follow").checked = false;
  if (add) {
    const at = page.selected.indexOf(bell);
    if (at >= 0) page.selected.splice(at, 1);
    else page.selected = [...page.selected, bell].slice(-MAX_SELECTED);
  } else page.selected = [bell];
  page.pinned = null;
  dirty.strip = dirty.trace = dirty.loops = true;
}

$("follow").addEventListener("change", (e) => { page.follow = e.target.checked; });

function velocityColour(v) {
  // 0.01 m/s (pale) … 1 m/s (deep bronze-red), on a log scale
  const x = Math.min(1, Math.max(0, (Math.log10(Math.max(v, 1e-3)) + 2) / 2));
  return `hsl(${40 - 35 * x}, ${55 + 35 * x}%, ${78 - 38 * x}%)`;
}

function flashBell(bell, v) {
  const el = document.querySelector(`#strip .bell[data-bell="${bell}"]`);
  if (!el) return;
  el.style.setProperty("--struck", velocityColour(v));
  el.classList.remove("struck");
  void el.offsetWidth;  // restart the animation
  el.classList.add("struck");
}

function flashBeat() {
  const el = $("metronome-state");
  el.classList.remove("beat");
  void el.offsetWidth;
  el.classList.add("beat");
}

function drawStrip() {
  const src = source();
  const counts = src ? src.cutter.counts() : {};
  for (const el of $("strip").children) {
    const bell = Number(el.dataset.bell);
    el.classList.toggle("selected", page.selected.includes(bell));
    el.setAttribute("aria-selected", page.selected.includes(bell) ? "true" : "false");
    el.dataset.strokes = counts[bell] ?? 0;
  }
  $("selected-text").textContent = page.selected.length
    ? `showing ${page.selected.map((b) => `bell ${b} (${src ? noteOf(src, b) : "?"})`).join(", ")}`
    : "no bell selected yet: strike one or pick one";
}

// -- the views ----------------------------------------------------------------------------------
function framesBetween(frames, t0, t1) {
  let lo = 0; let hi = frames.length;
  while (lo < hi) { const mid = (lo + hi) >> 1; if (frames[mid].t < t0) lo = mid + 1; else hi = mid; }
  const out = [];
  for (let k = lo; k < frames.length && frames[k].t <= t1; k++) out.push(frames[k]);
  return out;
}

function drawTrace() {
  const src = source();
  if (!src) return;
  const now = src.now ?? 0;
  const shown = framesBetween(src.frames, now - TRACE_WINDOW_S, now);
  const series = page.selected.filter((b) => src.index.has(b)).map((bell) => {
    const i = src.index.get(bell);
    return {
      bell, label: `${bell} ${noteOf(src, bell)}`, t: shown.map((f) => f.t),
      force_n: shown.map((f) => f.force[i]), tip_m: shown.map((f) => f.baton[i] * src.tipArmM[i]),
    };
  });
  traceChart.draw(series, now, TRACE_WINDOW_S);
  page.traceDrawn = { now, points: shown.length, series };
  $("trace-note").textContent = series.length ? `the last ${TRACE_WINDOW_S} s` : "pick a bell";
}

function visibleStrokes(src, bell) {
  const all = src.cutter.strokes(bell);
  return src.kind === "review" ? all.filter((s) => s.end_t <= src.now + 1e-9) : all;
}

function drawLoops() {
  const src = source();
  const bell = page.selected[0];
  const list = $("stroke-list");
  if (!src || bell === undefined) {
    loopChart.draw([]);
    list.replaceChildren();
    page.loopsDrawn = { bell: null, drawn: 0, strokes: [] };
    return;
  }
  const strokes = visibleStrokes(src, bell);
  let end = strokes.length;
  if (page.pinned && page.pinned.bell === bell) {
    const at = strokes.findIndex((s) => s.number === page.pinned.number);
    if (at >= 0) end = at + 1;
  }
  const shown = strokes.slice(Math.max(0, end - LOOPS_SHOWN), end).reverse();  // newest first
  const loops = shown.map(loopOf);
  loopChart.draw(loops);
  page.loopsDrawn = {
    bell, drawn: loops.length,
    strokes: shown.map((s, k) => ({
      number: s.number, start_t: s.start_t, end_t: s.end_t, velocity_m_s: s.velocity_m_s,
      peak_force_n: s.peak_force_n, max_tip_m: s.max_tip_m, strikes: s.strikes.length,
      down: loops[k].down, up: loops[k].up,
    })),
  };
  const items = strokes.slice(-12).reverse().map((s) => {
    const li = document.createElement("li");
    li.value = s.number;
    const v = s.velocity_m_s === null ? "no strike" : `${s.velocity_m_s.toFixed(3)} m/s`;
    const f = Number.isFinite(s.peak_force_n) && s.peak_force_n > 0 ? `${s.peak_force_n.toFixed(1)} N` : "force –";
    li.textContent = `${f}, ${(s.max_tip_m * 1000).toFixed(1)} mm, ${((s.end_t - s.start_t) * 1000).toFixed(0)} ms, ${v}`;
    li.dataset.number = s.number;
    li.classList.toggle("shown", shown.includes(s));
    li.classList.toggle("pinned", page.pinned?.bell === bell && page.pinned.number === s.number);
    li.addEventListener("click", () => pin(bell, s));
    return li;
  });
  list.replaceChildren(...items);
}

function pin(bell, stroke) {
  const same = page.pinned && page.pinned.bell === bell && page.pinned.number === stroke.number;
  page.pinned = same ? null : { bell, number: stroke.number };
  if (!same && page.review) setReviewTime(stroke.end_t);
  dirty.loops = true;
}

function drawVelocity() {
  const src = source();
  if (!src) return;
  velocityChart.draw(src.bells, src.velocities);
}

function shownStrikes(src) {
  return src.kind === "review" ? src.strikes.filter((s) => s.t <= src.now + 1e-9) : src.strikes;
}

function drawTiming() {
  const src = source();
  if (!src) return;
  const timed = (src.kind === "review" ? src.timings.filter((s) => s.t <= src.now + 1e-9) : src.timings)
    .slice(-TIMED_SHOWN);
  const ms = timed.map((s) => s.offset_s * 1000);
  timingChart.draw(ms);
  const { n, mean, sd } = meanSd(ms);
  $("timing-stats").textContent = n
    ? `${n} strike${n > 1 ? "s" : ""} timed: mean ${mean.toFixed(1)} ms, SD ${sd === null ? "–" : sd.toFixed(1)} ms (+ late)`
    : "no strikes timed yet: start the metronome and play";
}

function drawStrikes() {
  const src = source();
  if (!src) return;
  const rows = shownStrikes(src).slice(-STRIKES_LISTED).reverse().map((s) => {
    const tr = document.createElement("tr");
    tr.dataset.seq = s.seq;
    tr.dataset.bell = s.bell;
    const offset = s.offset_s === null ? (s.rebound ? "rebound" : "–") : (s.offset_s * 1000).toFixed(1);
    const ended = s.contact_s !== null && s.contact_s !== undefined;  // (its end to come)
    for (const text of [s.seq, s.bell, s.note, s.velocity_m_s.toFixed(3),
      ended ? (s.contact_s * 1000).toFixed(2) : "…", ended ? (s.resting ? "yes" : "no") : "…",
      offset]) {
      const td = document.createElement("td");
      td.textContent = text;
      tr.append(td);
    }
    return tr;
  });
  $("strikes-table").tBodies[0].replaceChildren(...rows);
}

let lastDraw = 0;
function frame(now) {
  requestAnimationFrame(frame);
  if (now - lastDraw < REDRAW_MS) return;
  lastDraw = now;
  try {
    if (dirty.strip) { dirty.strip = false; drawStrip(); }
    if (dirty.trace) { dirty.trace = false; drawTrace(); }
    if (dirty.loops) { dirty.loops = false; drawLoops(); }
    if (dirty.velocity) { dirty.velocity = false; drawVelocity(); }
    if (dirty.timing) { dirty.timing = false; drawTiming(); }
    if (dirty.strikes) { dirty.strikes = false; drawStrikes(); }
    drawRoll();
  } catch (e) {
    fail(`drawing: ${e.message}`);
    throw e;
  }
}
requestAnimationFrame(frame);

// -- health -------------------------------------------------------------------------------------
function light(id, level, text) {
  const el = $(id);
  el.classList.remove("ok", "warn", "bad");
  if (level) el.classList.add(level);
  el.textContent = text;
}

function showHealth() {
  light("light-engine", page.engineUp ? "ok" : "bad", page.engineUp ? "engine" : "engine down");
  const p99 = page.health?.loop?.lateness_us?.p99;
  if (Number.isFinite(p99)) {
    light("light-loop", p99 < 250 ? "ok" : p99 < 1000 ? "warn" : "bad", `loop ${(p99 / 1000).toFixed(2)} ms`);
  }
  // the player's two network lights in one (health.js, network.js: the same figures)
  const { rttMs, jitterMs, exchanges, busy } = link.clock.path.figures();
  if (rttMs !== null) {
    const { network, jitter } = networkLevels({ rttMs, jitterMs });
    light("light-net", worse(network, jitter),
          `network ${rttMs.toFixed(0)} ± ${jitterMs.toFixed(0)} ms`);
  } else if (exchanges) {
    light("light-net", null, busy ? "network: page busy" : "network measuring");
  }
  const recent = page.lastFaultAt !== null && performance.now() - page.lastFaultAt < 5000;
  light("light-faults", recent ? "bad" : "ok", recent ? `fault: ${page.lastFault}` : "no faults");
}
setInterval(showHealth, 1000);

// -- cues ---------------------------------------------------------------------------------------
function bpmValue() {
  const v = Number($("bpm").value);
  if (!Number.isInteger(v) || v < 20 || v > 300) throw new Error(`bpm must be a whole number from 20 to 300, not "${$("bpm").value}"`);
  return v;
}

function cue(kind) {
  $("cue-error").textContent = "";
  try {
    const msg = { type: "cue", kind, bpm: bpmValue() };
    if (!link.send(msg)) throw new Error("not connected");
  } catch (e) {
    $("cue-error").textContent = e.message;
  }
}
$("cue-tick").addEventListener("click", () => cue("tick"));
$("cue-metronome").addEventListener("click", () => cue("metronome"));
$("cue-stop").addEventListener("click", () => cue("stop"));

// -- recordings ---------------------------------------------------------------------------------
function showRecording(rec) {
  page.recording = rec ?? null;
  const running = rec?.state === "recording";
  $("rec-state").textContent = running
    ? `recording #${rec.id}${rec.title ? ` “${rec.title}”` : ""} (by ${rec.by})`
    : rec ? `recording #${rec.id} stopped` : "not recording";
  $("rec-state").classList.toggle("on", running);
  $("rec-start").disabled = running;
  $("rec-stop").disabled = !running;
}

$("rec-start").addEventListener("click", () => {
  $("rec-error").textContent = "";
  const title = $("rec-title").value.trim();
  const msg = { type: "recording", action: "start", ...(title ? { title } : {}) };
  if (!link.send(msg)) $("rec-error").textContent = "not connected";
});
$("rec-stop").addEventListener("click", () => {
  $("rec-error").textContent = "";
  if (!link.send({ type: "recording", action: "stop" })) $("rec-error").textContent = "not connected";
});
$("rec-refresh").addEventListener("click", () => refreshRecordings());

// The list; after a stop, asked again (a few times, 0.3 s apart) until the store has
// committed the stop (its reads see what is committed).
async function refreshRecordings({ stopped = null, tries = 6 } = {}) {
  try {
    const list = await api("/api/recordings");
    const pending = stopped !== null && list.some((r) => r.id === stopped && r.status === "recording");
    if (pending && tries > 1) setTimeout(() => refreshRecordings({ stopped, tries: tries - 1 }), 300);
    page.recordings = list;
    const rows = list.slice().reverse().map((r) => {
      const tr = document.createElement("tr");
      tr.dataset.id = r.id;
      const started = new Date(r.started_at * 1000);
      for (const text of [r.id, r.title ?? "", started.toLocaleString(), r.status, r.strikes,
        r.duration_s === null || r.duration_s === undefined ? "–" : r.duration_s.toFixed(1)]) {
        const td = document.createElement("td");
        td.textContent = text;
        tr.append(td);
      }
      const td = document.createElement("td");
      const button = document.createElement("button");
      button.type = "button";
      button.className = "load";
      button.textContent = page.review?.id === r.id ? "Reviewing" : "Review";
      button.addEventListener("click", () => loadRecording(r.id));
      td.append(button);
      for (const [kind, label] of [["mid", "MIDI"], ["wav", "WAV"]]) {
        const a = document.createElement("a");
        a.href = `/api/recordings/${r.id}/export.${kind}?token=${encodeURIComponent(token())}`;
        a.textContent = label;
        a.className = "export";
        a.download = `recording-${r.id}.${kind}`;
        td.append(" ", a);
      }
      tr.append(td);
      return tr;
    });
    $("recordings-table").tBodies[0].replaceChildren(...rows);
  } catch (e) {
    $("rec-error").textContent = `recordings: ${e.message}`;
  }
}

async function loadRecording(id) {
  $("rec-error").textContent = "";
  try {
    const [rec, strikes, trace, inputs] = await Promise.all([
      api(`/api/recordings/${id}`), api(`/api/recordings/${id}/strikes`),
      api(`/api/recordings/${id}/trace`), api(`/api/recordings/${id}/inputs`)]);
    const profile = rec.profile;
    const arms = tipArms(profile);
    const liveBells = page.instrument?.id === rec.profile_id ? page.instrument.bells : null;
    const bells = liveBells ?? profile.bells.map((b) => ({ bell: b.bell, note: b.note }));
    const src = makeSource("review", bells, arms, { keep: 100000 });
    src.id = id;
    src.summary = rec;
    const bellNumbers = bells.map((b) => b.bell);
    const keyBell = new Map((liveBells ?? []).map((b) => [b.key_midi, b.bell]));
    const forces = trace.force_n ? null : commandedForce(inputs, bellNumbers, trace.t, keyBell);
    const frames = framesFromTrace(trace, forces);
    if (frames.length && frames[0].baton.length !== bells.length) {
      throw new Error(`its trace has ${frames[0].baton.length} bells, its profile ${bells.length}`);
    }
    for (const f of frames) src.cutter.addFrame(f);
    src.frames = frames;
    const endT = rec.t0 + (rec.duration_s ?? 0);
    const beats = beatsFromInputs(inputs, endT);
    src.beats = beats;
    for (const s of strikes.slice().sort((a, b) => a.t - b.t)) takeStrike(src, s, beatOffset(s.t, beats));
    const tEnd = Math.max(endT, frames.length ? frames[frames.length - 1].t : -Infinity,
                          strikes.length ? Math.max(...strikes.map((s) => s.t)) : -Infinity);
    src.t0 = rec.t0;
    src.tEnd = Number.isFinite(tEnd) ? tEnd : rec.t0;
    src.forceFrom = trace.force_n ? "recorded" : "inputs";
    page.review = src;
    page.pinned = null;
    const slider = $("review-time");
    slider.min = 0;
    slider.max = Math.max(0.01, src.tEnd - src.t0).toFixed(2);
    $("review").hidden = false;
    $("review-title").textContent = `Reviewing #${id}${rec.title ? ` “${rec.title}”` : ""}: ${strikes.length} strikes, ${frames.length} trace frames`;
    $("review-note").textContent = src.forceFrom === "recorded"
      ? "tip force as recorded"
      : "the recording keeps the baton trace, not the force: the tip force shown is the one commanded by the recorded inputs (force and stroke messages; clavier notes leave it unknown). Beats are the recorded cue commands.";
    $("mode").textContent = `review #${id}`;
    $("mode").classList.add("review");
    if (page.follow) {
      const last = strikes.length ? strikes.reduce((a, b) => (b.t > a.t ? b : a)) : null;
      if (last) page.selected = [last.bell];
    }
    page.selected = page.selected.filter((b) => src.index.has(b));
    buildStrip(src.bells);
    setReviewTime(src.tEnd);
    refreshRecordings();
  } catch (e) {
    $("rec-error").textContent = `recording ${id}: ${e.message}`;
  }
}

function setReviewTime(t) {
  const src = page.review;
  if (!src) return;
  src.now = Math.min(src.tEnd, Math.max(src.t0, t));
  $("review-time").value = (src.now - src.t0).toFixed(2);
  $("review-time-text").textContent = `${(src.now - src.t0).toFixed(2)} s of ${(src.tEnd - src.t0).toFixed(2)} s`;
  markAll();
}

$("review-time").addEventListener("input", (e) => {
  if (page.review) setReviewTime(page.review.t0 + Number(e.target.value));
});

$("review-live").addEventListener("click", () => {
  page.review = null;
  page.pinned = null;
  $("review").hidden = true;
  $("mode").textContent = "live";
  $("mode").classList.remove("review");
  if (page.live) {
    buildStrip(page.live.bells);
    page.selected = page.selected.filter((b) => page.live.index.has(b));
  }
  markAll();
  refreshRecordings();
});

// -- the 3D view (embedded when opened: it is the heaviest thing a page can show) ----------------
$("view-panel").addEventListener("toggle", (e) => {
  if (e.target.open && !$("view3d").firstChild) embedView($("view3d"), { room: roomOf(), token: token() });
});

refreshRecordings();

// -- for tests and the screenshot command -------------------------------------------------------
window.carillon = {
  get mode() { return page.review ? "review" : "live"; },
  get frames() { return page.frames; },
  get strokes() { return source()?.cutter.counts() ?? {}; },
  get selectedBell() { return page.selected[0] ?? null; },
  get selected() { return page.selected.slice(); },
  get loops() { return page.loopsDrawn; },
  get trace() { return page.traceDrawn; },
  get velocities() { return Object.fromEntries(source()?.velocities ?? []); },
  get strikes() { return source() ? shownStrikes(source()) : []; },
  get beats() { return page.review ? page.review.beats.length : page.beats; },
  get metronome() { return page.metronomeText; },
  get timing() {
    const src = source();
    const timed = src ? src.timings.filter((s) => src.kind !== "review" || s.t <= src.now + 1e-9) : [];
    return { ...meanSd(timed.slice(-TIMED_SHOWN).map((s) => s.offset_s * 1000)),
             offsets: timed.map((s) => ({ seq: s.seq, bell: s.bell, t: s.t, offset_ms: s.offset_s * 1000 })) };
  },
  get performance() {
    const { n, mean, sd } = meanSd(performanceShown.offsets.map((o) => o.offset_ms));
    return { ...performanceShown, offsets: performanceShown.offsets.slice(), n, mean, sd,
             reference: roll.reference.length, drawn: roll.visible, drawnReference: roll.visibleReference,
             text: $("performance-timing").textContent, stateText: $("performance-state").textContent };
  },
  get recording() { return page.recording; },
  get recordings() { return page.recordings; },
  get review() {
    const r = page.review;
    return r && { id: r.id, frames: r.frames.length, strikes: r.strikes.length, now: r.now,
                  t0: r.t0, t_end: r.tEnd, force: r.forceFrom };
  },
  get errors() { return page.errors.slice(); },
  get network() { return link.clock.path.figures(); },  // the network light's figures
  get ready() { return Boolean(page.live); },
  select: (bell) => choose(bell, { add: false }),
  reviewAt: (t) => setReviewTime(t),
};
