// Strokes from the state stream, per bell (pure: no DOM, no network).
//
// A stroke of a bell starts when its baton leaves rest (the tip more than `restM` from the
// détente) or the player's force at the tip rises above `forceN`, and ends when the baton is
// back at rest with no force, and has stayed so for `settleS` (so that a bounce off the upper
// felt belongs to the stroke it ends, not to a new one). Per stroke it keeps the time (engine s),
// the tip force (N, down +) and the tip position (m, down +: baton angle × the baton's tip arm),
// and the strikes that fell within it.
//
// Also here: the offset of a strike from the nearest metronome beat, and the beats and commanded
// forces reconstructed from a recording's inputs (for reviewing a recording).

export const STROKE_DEFAULTS = Object.freeze({
  restM: 0.0015,    // the tip within 1.5 mm of rest counts as at rest
  forceN: 0.5,      // a force above 0.5 N at the tip is a press
  settleS: 0.12,    // back at rest for 0.12 s ends the stroke
  keep: 16,         // completed strokes kept per bell (the newest)
  maxPoints: 1500,  // points kept per stroke (a longer stroke is thinned by half, repeatedly)
  strikeSlackS: 0.05,  // a strike this long before a stroke's first frame still belongs to it
});

function finiteArray(a, n, what) {
  if (!a || typeof a.length !== "number" || a.length !== n) {
    throw new Error(`strokes: ${what} needs ${n} values, got ${a ? a.length : a}`);
  }
}

// The tip arm (m) of each bell of a profile document, in the profile's bell order:
// bells[].baton.tip_arm_m, else defaults.baton.tip_arm_m.
export function tipArms(profile) {
  if (!profile || !Array.isArray(profile.bells)) throw new Error("strokes: a profile has bells");
  const fallback = profile.defaults?.baton?.tip_arm_m;
  return profile.bells.map((b) => {
    const arm = b.baton?.tip_arm_m ?? fallback;
    if (!(arm > 0)) throw new Error(`strokes: bell ${b.bell} has no baton tip_arm_m`);
    return { bell: b.bell, tipArmM: arm };
  });
}

export class StrokeCutter {
  // bells: bell numbers in the instrument's (state frame) order; tipArmM: the tip arm (m) of
  // each, same order.
  constructor({ bells, tipArmM, ...options }) {
    if (!Array.isArray(bells) || !bells.length) throw new Error("strokes: bells is a non-empty list");
    finiteArray(tipArmM, bells.length, "tipArmM");
    for (const key of Object.keys(options)) {
      if (!(key in STROKE_DEFAULTS)) throw new Error(`strokes: unknown option ${key}`);
    }
    this.options = { ...STROKE_DEFAULTS, ...options };
    this.bells = bells.slice();
    this.tipArmM = Float64Array.from(tipArmM);
    this.index = new Map(bells.map((b, i) => [b, i]));
    this.frames = 0;
    this.lastT = null;
    this.reset();
  }

  reset() {
    this.per = this.bells.map((bell) => ({
      bell, open: null, restSince: null, last: null, done: [], count: 0, pending: [],
    }));
    this.lastT = null;
  }

  // One state frame ({t, baton, force}, per-bell arrays in bell order). Returns the strokes
  // that began and those that ended with this frame.
  addFrame(frame) {
    const n = this.bells.length;
    finiteArray(frame.baton, n, "a frame's baton");
    finiteArray(frame.force, n, "a frame's force");
    const t = frame.t;
    if (!Number.isFinite(t)) throw new Error(`strokes: a frame's time is ${t}`);
    const started = [];
    const ended = [];
    if (this.lastT !== null && t <= this.lastT) this.reset();  // a restarted engine
    this.lastT = t;
    this.frames += 1;
    const { restM, forceN, settleS } = this.options;
    for (let i = 0; i < n; i++) {
      const p = this.per[i];
      const tip = frame.baton[i] * this.tipArmM[i];
      const force = frame.force[i];
      const active = Math.abs(tip) > restM || Math.abs(force) > forceN;
      if (!p.open) {
        if (active) {
          p.open = this.#begin(p, t, tip, force);
          started.push(p.open);
        }
      } else {
        this.#push(p.open, t, tip, force);
        if (active) p.restSince = null;
        else {
          if (p.restSince === null) p.restSince = { t, at: p.open.t.length - 1 };
          if (t - p.restSince.t >= settleS) {
            ended.push(this.#end(p));
          }
        }
      }
      p.last = { t, tip, force };
    }
    return { started, ended };
  }

  #begin(p, t, tip, force) {
    const s = {
      bell: p.bell, start_t: t, end_t: null, t: [], force_n: [], tip_m: [], strikes: [],
      velocity_m_s: null, peak_force_n: 0, max_tip_m: 0, number: p.count + 1,
    };
    if (p.last && t - p.last.t < 0.1) this.#push(s, p.last.t, p.last.tip, p.last.force);
    this.#push(s, t, tip, force);
    const slack = this.options.strikeSlackS;
    for (const strike of p.pending) if (strike.t >= t - slack) this.#attach(s, strike);
    p.pending = [];  // older ones belong to no stroke
    return s;
  }

  #push(s, t, tip, force) {
    s.t.push(t); s.tip_m.push(tip); s.force_n.push(force);
    if (force > s.peak_force_n) s.peak_force_n = force;
    if (tip > s.max_tip_m) s.max_tip_m = tip;
    if (s.t.length > this.options.maxPoints) {
      for (const key of ["t", "tip_m", "force_n"]) s[key] = s[key].filter((_, k) => k % 2 === 0);
    }
  }

  #end(p) {
    const s = p.open;
    // end where it came back to rest (the settling frames after it are dropped)
    const cut = s.t.findIndex((x) => x >= p.restSince.t);
    if (cut >= 0) for (const key of ["t", "tip_m", "force_n"]) s[key].length = cut + 1;
    s.end_t = p.restSince.t;
    p.open = null;
    p.restSince = null;
    p.count += 1;
    p.done.push(s);
    if (p.done.length > this.options.keep) p.done.shift();
    return s;
  }

  #attach(s, strike) {
    s.strikes.push(strike);
    s.strikes.sort((a, b) => a.t - b.t);
    s.velocity_m_s = s.strikes[0].velocity_m_s;
  }

  // A strike message ({bell, t, velocity_m_s, ...}): attached to its bell's stroke that
  // contains its time (the open one, or a completed one), else kept until a stroke begins.
  // Returns the stroke it joined, or null.
  addStrike(strike) {
    const i = this.index.get(strike.bell);
    if (i === undefined) return null;
    const p = this.per[i];
    const slack = this.options.strikeSlackS;
    if (p.open && strike.t >= p.open.start_t - slack) { this.#attach(p.open, strike); return p.open; }
    for (let k = p.done.length - 1; k >= 0; k--) {
      const s = p.done[k];
      if (strike.t >= s.start_t - slack && strike.t <= s.end_t + slack) {
        this.#attach(s, strike);
        return s;
      }
    }
    if (this.lastT === null || strike.t > this.lastT - slack) {
      p.pending.push(strike);
      if (p.pending.length > 8) p.pending.shift();
    }
    return null;
  }

  // completed strokes of a bell, oldest first (at most `keep`)
  strokes(bell) { return this.per[this.#at(bell)].done; }

  // the stroke of a bell in progress, or null
  current(bell) { return this.per[this.#at(bell)].open; }

  // completed strokes per bell since the start: {bell: count}
  counts() { return Object.fromEntries(this.per.map((p) => [p.bell, p.count])); }

  #at(bell) {
    const i = this.index.get(bell);
    if (i === undefined) throw new Error(`strokes: there is no bell ${bell}`);
    return i;
  }
}

// A stroke's force–position loop split into going down (to its deepest point) and coming up
// (from it): {down: {tip_m, force_n}, up: {tip_m, force_n}}; the deepest point is in both.
export function loopOf(stroke) {
  let deepest = 0;
  for (let k = 1; k < stroke.tip_m.length; k++) {
    if (stroke.tip_m[k] > stroke.tip_m[deepest]) deepest = k;
  }
  const part = (a, b) => ({ tip_m: stroke.tip_m.slice(a, b), force_n: stroke.force_n.slice(a, b) });
  return { down: part(0, deepest + 1), up: part(deepest, stroke.tip_m.length), deepest };
}

// The metronome as the strikes are timed against it: the beats heard (engine times of the
// engine's `cue` events) and, while a metronome runs, its period for beats still to come.
export class Metronome {
  constructor() { this.beats = []; this.periodS = null; this.keep = 2000; }

  // a server announcement {kind, bpm}: metronome starts the grid, stop/tick end it
  announce(msg) {
    if (msg.kind === "metronome") {
      if (!(msg.bpm >= 20 && msg.bpm <= 300)) throw new Error(`metronome: bpm ${msg.bpm} is not 20–300`);
      this.periodS = 60 / msg.bpm;
    } else if (msg.kind === "stop") this.periodS = null;
  }

  // an engine cue event (a beat) at engine time t
  beat(t) {
    if (!Number.isFinite(t)) throw new Error(`metronome: beat time ${t}`);
    if (this.beats.length && t < this.beats[this.beats.length - 1]) this.beats.length = 0;  // restarted engine
    this.beats.push(t);
    if (this.beats.length > this.keep) this.beats.shift();
  }

  // The period the beats keep, when no announcement was seen (a page opened while a
  // metronome ran): the last three beats evenly spaced within 2 ms, the last one recent.
  inferredPeriod(t) {
    const b = this.beats;
    if (b.length < 3) return null;
    const g1 = b[b.length - 1] - b[b.length - 2];
    const g2 = b[b.length - 2] - b[b.length - 3];
    return Math.abs(g1 - g2) < 0.002 && t - b[b.length - 1] < 2 * g1 ? g1 : null;
  }

  // offset (s) of engine time t from the nearest beat, or null if no beat is near
  offset(t) { return beatOffset(t, this.beats, this.periodS ?? this.inferredPeriod(t)); }
}

// Whether a strike is a rebound of the previous one of its bell (the clapper bouncing off the
// bell: still moving, within 0.15 s): not a note of its own, so neither timed nor taken as the
// note's velocity.
export function isRebound(strike, previous, withinS = 0.15) {
  return Boolean(previous && strike.still_moving && strike.t - previous.t >= 0
                 && strike.t - previous.t < withinS);
}

// The offset (s, + late) of time t from the nearest beat. beats: beat times, ascending; periodS:
// the running metronome's period, which extends the grid past the last beat (a strike can come
// just before a beat whose cue has not arrived yet), or null. With no running metronome a beat
// counts only within `reachS` (default: half the period the beats show, or 1 s for a lone tick).
export function beatOffset(t, beats, periodS = null, reachS = null) {
  if (!beats.length) return null;
  // binary search: the last beat at or before t
  let lo = 0; let hi = beats.length - 1;
  if (t < beats[0]) hi = -1;
  else {
    while (lo < hi) {
      const mid = (lo + hi + 1) >> 1;
      if (beats[mid] <= t) lo = mid; else hi = mid - 1;
    }
  }
  const candidates = [];
  if (hi >= 0) candidates.push(beats[hi]);
  if (hi + 1 < beats.length) candidates.push(beats[hi + 1]);
  const last = beats[beats.length - 1];
  if (periodS && t > last) {
    const k = Math.round((t - last) / periodS);
    candidates.push(last + k * periodS, last + (k + 1) * periodS);
  }
  let best = null;
  for (const b of candidates) if (best === null || Math.abs(t - b) < Math.abs(t - best)) best = b;
  let reach = reachS;
  if (reach === null) {
    if (periodS) reach = periodS / 2;
    else if (beats.length >= 2) {
      const gaps = beats.slice(1).map((b, k) => b - beats[k]).filter((g) => g > 0);
      gaps.sort((a, b) => a - b);
      reach = gaps.length ? gaps[gaps.length >> 1] / 2 : 1;
    } else reach = 1;
  }
  const d = t - best;
  return Math.abs(d) <= reach + 1e-9 ? d : null;
}

// mean and sample standard deviation of a list (null when empty; sd null for one value)
export function meanSd(values) {
  const v = values.filter(Number.isFinite);
  if (!v.length) return { n: 0, mean: null, sd: null };
  const mean = v.reduce((a, b) => a + b, 0) / v.length;
  const sd = v.length > 1 ? Math.sqrt(v.reduce((a, b) => a + (b - mean) ** 2, 0) / (v.length - 1)) : null;
  return { n: v.length, mean, sd };
}

// The beats of a recording from its cue inputs ([{t, kind: "cue", msg: {kind, bpm}}]): a tick is
// one beat, a metronome a beat every 60/bpm s from its start until a stop, the next cue or endT.
// (The engine's beats themselves are not recorded; these are the server's times of the
// commands, within a tick or two of the engine's.)
export function beatsFromInputs(inputs, endT) {
  // the engine's own beats when the recording kept them; else rebuilt from the cue commands
  const kept = inputs.filter((x) => x.kind === "beat").map((x) => x.t);
  if (kept.length) return kept.sort((a, b) => a - b);
  const cues = inputs.filter((x) => x.kind === "cue").sort((a, b) => a.t - b.t);
  const beats = [];
  for (let k = 0; k < cues.length; k++) {
    const { t, msg } = cues[k];
    if (msg.kind === "tick") beats.push(t);
    if (msg.kind === "metronome") {
      const period = 60 / (msg.bpm ?? 120);
      const until = k + 1 < cues.length ? cues[k + 1].t : endT;
      for (let b = t; b < until + 1e-9; b += period) beats.push(b);
    }
  }
  return beats.sort((a, b) => a - b);
}

// The force at each tip commanded by a recording's inputs, at the given times: `force` and
// `stroke` messages as the engine renders them (press: a 5 ms ramp to force_n, kept; hold: kept;
// release: a 5 ms ramp to zero; drag: at once; stroke: a half-sine of peak_n over press_s, added).
// A `note` (a clavier key: the engine's MIDI mapping, whose force depends on the bell's holding
// force) makes the force unknown (NaN) for its 0.2 s press; keyBell maps a written key to its bell.
// Returns an array (one per time) of Float32Arrays in `bells` order.
export function commandedForce(inputs, bells, times, keyBell = new Map()) {
  const ramp = 0.005;
  const press = 0.2;
  const index = new Map(bells.map((b, i) => [b, i]));
  const per = bells.map(() => []);
  for (const x of inputs) {
    if (x.kind === "note") {
      const bell = keyBell.get(x.msg.key);
      if (bell !== undefined && x.msg.velocity > 0 && index.has(bell)) per[index.get(bell)].push(x);
    } else if ((x.kind === "force" || x.kind === "stroke") && index.has(x.msg.bell)) {
      per[index.get(x.msg.bell)].push(x);
    }
  }
  const out = times.map(() => new Float32Array(bells.length));
  per.forEach((events, i) => {
    events.sort((a, b) => a.t - b.t);
    let from = 0; let to = 0; let rampAt = -Infinity; let rampS = 0;
    const level = (t) => (rampS > 0 && t < rampAt + rampS ? from + (to - from) * (t - rampAt) / rampS : to);
    let e = 0;
    let first = 0;  // events before this one ended long ago (a press lasts at most 2 s)
    times.forEach((t, k) => {
      while (first < events.length && events[first].t + 2.5 < t) first += 1;
      while (e < events.length && events[e].t <= t) {
        const { t: et, kind, msg } = events[e];
        if (kind === "force") {
          const now = level(et);
          if (msg.action === "press") { from = now; to = msg.force_n; rampAt = et; rampS = ramp; }
          else if (msg.action === "release") { from = now; to = 0; rampAt = et; rampS = ramp; }
          else if (msg.action === "drag") { from = to = msg.force_n; rampS = 0; }
          else { from = to = now; rampS = 0; }  // hold
        }
        e += 1;
      }
      let pulse = 0;
      for (let j = first; j < events.length; j++) {
        const x = events[j];
        if (x.t > t) break;
        if (x.kind === "stroke" && t <= x.t + x.msg.press_s) {
          pulse += x.msg.peak_n * Math.sin(Math.PI * (t - x.t) / x.msg.press_s);
        }
        if (x.kind === "note" && t <= x.t + press) pulse = NaN;
      }
      out[k][i] = level(t) + pulse;
    });
  });
  return out;
}

// State-frame-like records from a recording's trace ({t, baton_rad: [[per bell] per frame],
// force_n?: same shape}); without a recorded force, `forces` (from commandedForce) is used.
export function framesFromTrace(trace, forces = null) {
  if (!trace || !Array.isArray(trace.t) || !Array.isArray(trace.baton_rad)) {
    throw new Error("strokes: a trace has t and baton_rad");
  }
  if (trace.baton_rad.length !== trace.t.length) {
    throw new Error(`strokes: a trace has ${trace.t.length} times but ${trace.baton_rad.length} frames`);
  }
  return trace.t.map((t, k) => {
    const baton = Float32Array.from(trace.baton_rad[k]);
    let force;
    if (trace.force_n) force = Float32Array.from(trace.force_n[k]);
    else if (forces) force = forces[k];
    else force = new Float32Array(baton.length);
    return { t, baton, force };
  });
}
