// The carillon's sound: ONE AudioWorkletProcessor, a bank of complex resonators (docs/sound.md).
//
// Each mode of a bell is one resonator X (complex, float64): a strike adds a·e^(λ·frac) to it
// (frac: the part of a sample between the strike's onset and its first sample, so a strike lands
// on its exact sample and phase), every sample the output takes Im X and X ← X·z with
// z = e^λ, λ = (−α + 2πif)/rate. The bank keeps X as the pair (p, q) = (Im X, Im X/z), on
// which the step is real: Im(X z) = 2 Re z · p − |z|² · q (two multiplies a sample, not four);
// a strike, a damping change and culling go through X itself (xOf, setX). A bell's modes share
// frequency and decay across strikes, so a bell's later strikes add to its resonators (the
// model is linear): at most bells × modes resonators ring, however many strikes. While a clapper rests on its bell, that bell's resonators use
// λ with α × resting_damping_factor: a resting strike damps from its onset + contact_s until
// the bell's next strike. A resonator is culled once 80 dB (CULL_DB) under its level just after
// the last strike that fed it. Each strike also adds its splash (bell_model.splash) from its
// onset sample. Modes, splash and every number come from bell_model.js: the formulas of
// server/sound/model.py.
//
// Port messages in: {type: "voices", voices} (a new table: later strikes use it, the ringing
// keep theirs), {type: "strike", strike, when} (strike: {bell, seq, velocity_m_s, contact_s,
// resting}; when: context seconds of the onset, 0 or past = at the next sample),
// {type: "strikes", list: [{strike, when}]}, {type: "damp", bell, seq, when} (the strike's
// clapper rests from `when`: its strike_end), {type: "count", id}, {type: "silence"},
// {type: "close"}. Out: {type: "count", id, strikes, modes, opened, frame, late, lost}
// (modes: ringing now; opened: resonators begun since the start, culled or not), and
// {type: "error", message} for a strike it could not use. processorOptions: {voices, schedule:
// [{strike, when} or {end, when} (a strike_end: its bell, seq, resting)], reportEveryS} (the schedule is in place before the first sample: what an
// OfflineAudioContext render needs).
import { bellTable, checkVoices, splash, strikeAmps } from "./bell_model.js";

const TWO_PI = 2 * Math.PI;
const DAMP = 0;  // event order within a sample: damping changes before strikes (as sound.py)
const STRIKE = 1;

class BellBank extends AudioWorkletProcessor {
  constructor(options) {
    super();
    const o = options?.processorOptions || {};
    this.rate = sampleRate;
    this.voices = null;
    this.generation = 0;
    this.bells = new Map();  // bell number → {table, gen, slots (by mode, -1 none), damped, ...}
    this.events = [];  // pending, sorted by (frame, order, n)
    this.eventCount = 0;
    this.splashes = [];  // {buf: Float32Array, pos, start}
    this.late = 0;  // strikes that came after their onset (played at once)
    this.lost = 0;  // strikes it could not play (unknown bell)
    this.opened = 0;  // resonators begun (a mode of a bell not already ringing)
    this.closed = false;
    this.acc = new Float64Array(128);
    this.allocate(1024);
    this.reportEvery = o.reportEveryS > 0 ? Math.max(128, Math.round(o.reportEveryS * this.rate)) : 0;
    this.nextReport = this.reportEvery;
    this.port.onmessage = (e) => this.receive(e.data);
    if (o.voices) this.setVoices(o.voices);
    for (const item of o.schedule || []) {
      if (item.end) { if (item.end.resting) this.dampAt(item.end.bell, item.end.seq, item.when); }
      else this.schedule(item.strike, item.when);
    }
  }

  // Slot arrays (one resonator a slot); grown by doubling, never per sample.
  allocate(capacity) {
    const old = this.cap ? this : null;
    const f64 = (name) => { const a = new Float64Array(capacity); if (old) a.set(old[name]); return a; };
    const i32 = (name) => { const a = new Int32Array(capacity); if (old) a.set(old[name]); return a; };
    this.p = f64("p"); this.q = f64("q");  // state: Im X, Im X/z
    this.fr = f64("fr"); this.fi = f64("fi");  // z ringing freely
    this.dr = f64("dr"); this.di = f64("di");  // z damped by a resting clapper
    this.cr = f64("cr"); this.ci = f64("ci");  // the one in use
    this.c1 = f64("c1"); this.c2 = f64("c2");  // its 2 Re z and |z|²
    this.alpha = f64("alpha"); this.omega = f64("omega");  // α (1/s, free) and 2πf/rate
    this.floor2 = f64("floor2");  // |X|² under which the slot is culled
    this.slotBell = i32("slotBell"); this.slotMode = i32("slotMode"); this.slotGen = i32("slotGen");
    this.active = i32("active");
    const free = new Int32Array(capacity);
    let n = 0;
    for (let s = capacity - 1; s >= (old ? this.cap : 0); s--) free[n++] = s;
    if (old) { free.set(this.free.subarray(0, this.nFree), n); n += this.nFree; }
    this.free = free;
    this.nFree = n;
    if (!old) this.nActive = 0;
    this.cap = capacity;
  }

  receive(msg) {
    try {
      switch (msg?.type) {
        case "voices": this.setVoices(msg.voices); break;
        case "strike": this.schedule(msg.strike, msg.when); break;
        case "strikes": for (const item of msg.list) this.schedule(item.strike, item.when); break;
        case "damp": this.dampAt(msg.bell, msg.seq, msg.when); break;
        case "count": this.report(msg.id); break;
        case "silence": this.silence(); break;
        case "close": this.silence(); this.closed = true; break;
        default: throw new Error(`unknown message type ${JSON.stringify(msg?.type)}`);
      }
    } catch (err) {
      this.port.postMessage({ type: "error", message: String(err?.message || err) });
    }
  }

  setVoices(voices) {
    this.voices = checkVoices(voices);
    this.generation += 1;  // later strikes get new resonators; the ringing ones ring out
    this.cullFactor2 = 10 ** (-voices.model.CULL_DB / 10);
    this.dampFactor = voices.acoustics.resting_damping_factor;
    for (const b of this.bells.values()) { b.table = null; b.slots = null; }
  }

  bellOf(number) {
    let b = this.bells.get(number);
    if (!b) {
      b = { table: null, gen: -1, slots: null, damped: false, token: 0, seq: null, strikes: 0,
        slotsOn: 0 };
      this.bells.set(number, b);
    }
    if (b.gen !== this.generation || !b.table) {
      b.table = bellTable(this.voices, number, this.rate);  // throws for an unknown bell
      b.slots = new Int32Array(b.table.freq.length).fill(-1);
      b.gen = this.generation;
    }
    return b;
  }

  push(event) {
    event.n = this.eventCount++;
    const ev = this.events;
    let i = ev.length;
    while (i > 0 && before(event, ev[i - 1])) i--;
    ev.splice(i, 0, event);
  }

  schedule(strike, when) {
    if (!this.voices) throw new Error("strike before any voices");
    const at = Number(when) || 0;
    const exact = at * this.rate;
    this.push({ frame: Math.ceil(exact), order: STRIKE, exact, when: at, asap: !(at > 0), strike });
  }

  // The clapper of strike `seq` rests on bell `bell` from AudioContext time `when` (its
  // strike_end came after the strike): damped from then, unless the bell was struck again.
  dampAt(bell, seq, when) {
    const at = Number(when) || 0;
    this.push({ frame: Math.ceil(at * this.rate), order: DAMP, bell, seq });
  }

  report(id) {
    let strikes = 0;
    for (const b of this.bells.values()) strikes += b.strikes;
    this.port.postMessage({ type: "count", id, strikes, modes: this.nActive, opened: this.opened,
      frame: currentFrame,
      late: this.late, lost: this.lost });
  }

  silence() {
    for (let j = 0; j < this.nActive; j++) this.release(this.active[j]);
    this.nActive = 0;
    this.splashes = [];
    this.events = [];
    for (const b of this.bells.values()) { b.strikes = 0; b.slotsOn = 0; b.damped = false; b.token++; }
  }

  // The resonator's X = (re, im) from its (p, q) and the z in use.
  xOf(s) {
    const zr = this.cr[s]; const zi = this.ci[s];
    const im = this.p[s];
    return [(im * zr - this.q[s] * (zr * zr + zi * zi)) / zi, im];
  }

  // Sets the resonator's X = (re, im) under the z in use (and its coefficients).
  setX(s, re, im) {
    const zr = this.cr[s]; const zi = this.ci[s];
    const z2 = zr * zr + zi * zi;
    this.c1[s] = 2 * zr; this.c2[s] = z2;
    this.p[s] = im;
    this.q[s] = (im * zr - re * zi) / z2;
  }

  // A slot leaves the bank (the caller removes it from the active list).
  release(s) {
    this.p[s] = 0; this.q[s] = 0;
    const b = this.bells.get(this.slotBell[s]);
    if (b) {
      if (b.slots && this.slotGen[s] === b.gen && b.slots[this.slotMode[s]] === s) {
        b.slots[this.slotMode[s]] = -1;
      }
      b.slotsOn -= 1;
      if (b.slotsOn <= 0) { b.slotsOn = 0; b.strikes = 0; }
    }
    this.free[this.nFree++] = s;
  }

  setDamped(number, b, damped) {
    if (b.damped === damped) return;
    b.damped = damped;
    const { slotBell, cr, ci } = this;
    const [srcR, srcI] = damped ? [this.dr, this.di] : [this.fr, this.fi];
    for (let j = 0; j < this.nActive; j++) {
      const s = this.active[j];
      if (slotBell[s] === number) {
        const [re, im] = this.xOf(s);
        cr[s] = srcR[s]; ci[s] = srcI[s];
        this.setX(s, re, im);
      }
    }
  }

  // An event at `frame` (the sample about to be rendered).
  apply(event, frame) {
    if (event.order === DAMP) {
      const b = this.bells.get(event.bell);
      const same = event.seq === undefined ? b?.token === event.token : b?.seq === event.seq;
      if (b && same) this.setDamped(event.bell, b, true);
      return;
    }
    const msg = event.strike;
    const number = msg.bell;
    let b;
    try {
      b = this.bellOf(number);
    } catch (err) {
      this.lost += 1;
      this.port.postMessage({ type: "error", message: String(err?.message || err) });
      return;
    }
    let exact = event.exact;
    let when = event.when;
    if (event.frame < frame) {  // late (or "as soon as possible"): the whole strike, now
      if (!event.asap) this.late += 1;
      exact = frame;
      when = frame / this.rate;
    }
    // the clapper has left the bell to strike again: its damping ends here
    b.token += 1;
    b.seq = msg.seq;
    this.setDamped(number, b, false);
    const contact = Number(msg.contact_s) || 0;
    const resting = Boolean(msg.resting);
    if (resting) {
      const from = Math.ceil((when + Math.max(contact, 0)) * this.rate);
      if (from <= frame) this.setDamped(number, b, true);
      else this.push({ frame: from, order: DAMP, bell: number, token: b.token });
    }
    const velocity = Number(msg.velocity_m_s) || 0;
    const { table } = b;
    const { amps, nominalAmp, contact: tau } = strikeAmps(table, velocity, contact, resting,
      this.voices.model);
    const frac = frame - exact;
    let added = false;
    for (let i = 0; i < amps.length; i++) {
      const a = amps[i];
      if (!(a > 0)) continue;
      let s = b.slots[i];
      if (s < 0) s = this.open(number, b, i);
      const alpha = b.damped ? this.alpha[s] * this.dampFactor : this.alpha[s];
      const mag = a * Math.exp(-alpha * frac / this.rate);
      const ph = this.omega[s] * frac;
      const [re0, im0] = this.xOf(s);
      const re = re0 + mag * Math.cos(ph);
      const im = im0 + mag * Math.sin(ph);
      this.setX(s, re, im);
      this.floor2[s] = (re * re + im * im) * this.cullFactor2;
      added = true;
    }
    if (added) b.strikes += 1;
    if (nominalAmp > 0) {
      const seq = Number.isInteger(msg.seq) ? msg.seq : 0;
      const buf = Float32Array.from(splash(this.voices, number, seq, nominalAmp, tau, this.rate));
      this.splashes.push({ buf, pos: 0, start: frame });
    }
  }

  // A new resonator for mode i of bell `number`.
  open(number, b, i) {
    if (this.nFree === 0) this.allocate(this.cap * 2);
    const s = this.free[--this.nFree];
    this.opened += 1;
    const { table } = b;
    const alpha = table.decay[i];
    const omega = TWO_PI * table.freq[i] / this.rate;
    const free = Math.exp(-alpha / this.rate);
    const damped = Math.exp(-alpha * this.dampFactor / this.rate);
    this.fr[s] = free * Math.cos(omega); this.fi[s] = free * Math.sin(omega);
    this.dr[s] = damped * Math.cos(omega); this.di[s] = damped * Math.sin(omega);
    this.cr[s] = b.damped ? this.dr[s] : this.fr[s];
    this.ci[s] = b.damped ? this.di[s] : this.fi[s];
    this.alpha[s] = alpha; this.omega[s] = omega;
    this.setX(s, 0, 0);
    this.slotBell[s] = number; this.slotMode[s] = i; this.slotGen[s] = b.gen;
    b.slots[i] = s;
    b.slotsOn += 1;
    this.active[this.nActive++] = s;
    return s;
  }

  // Every ringing resonator into acc[k0, k1): four at a time (four independent chains), each
  // sample out = p, then (p, q) ← (c1·p − c2·q, p).
  ring(k0, k1) {
    const { acc, active, p: P, q: Q, c1: C1, c2: C2 } = this;
    const n = this.nActive;
    let j = 0;
    for (; j + 4 <= n; j += 4) {
      const s0 = active[j]; const s1 = active[j + 1]; const s2 = active[j + 2]; const s3 = active[j + 3];
      let p0 = P[s0]; let q0 = Q[s0]; const a0 = C1[s0]; const b0 = C2[s0];
      let p1 = P[s1]; let q1 = Q[s1]; const a1 = C1[s1]; const b1 = C2[s1];
      let p2 = P[s2]; let q2 = Q[s2]; const a2 = C1[s2]; const b2 = C2[s2];
      let p3 = P[s3]; let q3 = Q[s3]; const a3 = C1[s3]; const b3 = C2[s3];
      for (let k = k0; k < k1; k++) {
        acc[k] += (p0 + p1) + (p2 + p3);
        const t0 = a0 * p0 - b0 * q0; q0 = p0; p0 = t0;
        const t1 = a1 * p1 - b1 * q1; q1 = p1; p1 = t1;
        const t2 = a2 * p2 - b2 * q2; q2 = p2; p2 = t2;
        const t3 = a3 * p3 - b3 * q3; q3 = p3; p3 = t3;
      }
      P[s0] = p0; Q[s0] = q0; P[s1] = p1; Q[s1] = q1;
      P[s2] = p2; Q[s2] = q2; P[s3] = p3; Q[s3] = q3;
    }
    for (; j < n; j++) {
      const s = active[j];
      let p = P[s]; let q = Q[s]; const a = C1[s]; const b = C2[s];
      for (let k = k0; k < k1; k++) {
        acc[k] += p;
        const t = a * p - b * q; q = p; p = t;
      }
      P[s] = p; Q[s] = q;
    }
  }

  cull() {
    const { active, floor2, p, q, cr, ci } = this;
    let j = 0;
    while (j < this.nActive) {
      const s = active[j];
      const zr = cr[s]; const zi = ci[s]; const im = p[s];  // X, as xOf (no allocation)
      const re = (im * zr - q[s] * (zr * zr + zi * zi)) / zi;
      if (re * re + im * im < floor2[s]) {
        this.release(s);
        active[j] = active[--this.nActive];
      } else {
        j++;
      }
    }
  }

  mixSplashes(f0, length) {
    const { acc } = this;
    let kept = 0;
    for (const sp of this.splashes) {
      const k0 = Math.max(0, sp.start + sp.pos - f0);
      const m = Math.min(length - k0, sp.buf.length - sp.pos);
      for (let k = 0; k < m; k++) acc[k0 + k] += sp.buf[sp.pos + k];
      sp.pos += Math.max(m, 0);
      if (sp.pos < sp.buf.length) this.splashes[kept++] = sp;
    }
    this.splashes.length = kept;
  }

  process(inputs, outputs) {
    if (this.closed) return false;
    const out = outputs[0][0];
    const length = out.length;
    if (this.acc.length < length) this.acc = new Float64Array(length);
    const f0 = currentFrame;
    const end = f0 + length;
    let k = 0;
    const ev = this.events;
    while (ev.length && ev[0].frame < end) {
      const event = ev.shift();
      const at = Math.max(event.frame, f0) - f0;
      if (at > k) { this.ring(k, at); k = at; }
      this.apply(event, f0 + k);
    }
    if (k < length) this.ring(k, length);
    this.mixSplashes(f0, length);
    const { acc } = this;
    for (let i = 0; i < length; i++) { out[i] = acc[i]; acc[i] = 0; }
    for (let c = 1; c < outputs[0].length; c++) outputs[0][c].set(out);
    this.cull();
    if (this.reportEvery && end >= this.nextReport) {
      this.nextReport += this.reportEvery;
      this.report(null);
    }
    return true;
  }
}

function before(a, b) {
  if (a.frame !== b.frame) return a.frame < b.frame;
  if (a.order !== b.order) return a.order < b.order;
  return a.n < b.n;
}

registerProcessor("carillon-bell-bank", BellBank);
