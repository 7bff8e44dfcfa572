// A rolling piano roll on a canvas: time across (now near the right edge, the past scrolling
// left), one row per bell, bells by pitch up, each strike a mark coloured by its impact velocity.
//
//   const roll = new PianoRoll(canvas, { bells: welcome.instrument.bells });
//   roll.add({ seq, bell, atS, velocity_m_s, played });   // atS: on the roll's clock (s)
//   roll.start(() => performance.now() / 1000);           // or roll.draw(nowS) yourself
//   roll.visible   // what the last draw showed: [{seq, bell, x, y}] in CSS pixels
//
// The roll's clock is whatever the caller uses for `atS` and `now` (the listener: local time at
// which each strike is heard; the teacher: engine time). A strike drawn but not played
// (history from a resync, or heard before the Listen button) is drawn hollow.
//
// A reference lane (a performance's notes, the teacher's page):
//   roll.setReference([{ bell, atS }]);   // drawn as pale bars in each bell's row, behind
//   roll.add({ ..., atS })                // a strike then carries `offsetMs` against the nearest
//                                         // reference note of its bell (+ late), drawn beside it
//   roll.visibleReference                 // [{bell, x, y}] of the last draw

const SHARP_NAMES = ["C", "C#", "D", "D#", "E", "F", "F#", "G", "G#", "A", "A#", "B"];

export function noteName(midi) {
  return `${SHARP_NAMES[((midi % 12) + 12) % 12]}${Math.floor(midi / 12) - 1}`;
}

// Velocity colour scale: logarithmic between lo and hi (m/s), from blue (soft) through teal and
// gold to red (hard). The default range covers the model's strikes (a few cm/s for a soft
// treble note to about 1 m/s).
export const VELOCITY_RANGE = Object.freeze([0.02, 1.0]);
const RAMP = [[0.0, [64, 104, 230]], [0.33, [38, 178, 170]], [0.67, [236, 190, 60]],
  [1.0, [232, 58, 40]]];

export function velocityColour(v, [lo, hi] = VELOCITY_RANGE) {
  const u = Number.isFinite(v) && v > 0
    ? Math.min(1, Math.max(0, Math.log(v / lo) / Math.log(hi / lo))) : 0;
  let i = 0;
  while (i < RAMP.length - 2 && u > RAMP[i + 1][0]) i += 1;
  const [u0, c0] = RAMP[i];
  const [u1, c1] = RAMP[i + 1];
  const f = (u - u0) / (u1 - u0);
  const c = c0.map((a, k) => Math.round(a + (c1[k] - a) * f));
  return `rgb(${c[0]}, ${c[1]}, ${c[2]})`;
}

// The reference note of `bell` nearest `atS` (s) among `reference` ([{bell, atS}]), within
// `windowS`; its offset in ms (+: the strike came late), or null when there is none that near.
export const REFERENCE_WINDOW_S = 1.0;
export function nearestReference(reference, bell, atS, windowS = REFERENCE_WINDOW_S) {
  let best = null;
  for (const r of reference) {
    if (r.bell !== bell) continue;
    const d = atS - r.atS;
    if (Math.abs(d) <= windowS && (best === null || Math.abs(d) < Math.abs(best.offsetS))) {
      best = { atS: r.atS, offsetS: d };
    }
  }
  return best && { atS: best.atS, offsetMs: best.offsetS * 1000 };
}

export class PianoRoll {
  // bells: [{bell, midi, note?}] (welcome.instrument.bells); spanS: seconds across the roll;
  // aheadS: seconds of future at the right of the "now" line (strikes waiting in the buffer);
  // velocityRange: [lo, hi] m/s of the colour scale; noteS: a mark's length in seconds.
  constructor(canvas, { bells = [], spanS = 10, aheadS = 0.6, velocityRange = VELOCITY_RANGE,
    noteS = 0.18 } = {}) {
    if (!(canvas instanceof HTMLCanvasElement)) throw new TypeError("PianoRoll: canvas must be a <canvas>");
    for (const [name, v] of [["spanS", spanS], ["aheadS", aheadS], ["noteS", noteS]]) {
      if (!(Number.isFinite(v) && v >= 0)) throw new RangeError(`PianoRoll: ${name} must be a number ≥ 0, got ${v}`);
    }
    if (!(spanS > aheadS)) throw new RangeError(`PianoRoll: spanS (${spanS}) must exceed aheadS (${aheadS})`);
    if (!(velocityRange[0] > 0 && velocityRange[1] > velocityRange[0])) {
      throw new RangeError(`PianoRoll: velocityRange must be [lo, hi] with 0 < lo < hi, got ${velocityRange}`);
    }
    this.canvas = canvas;
    this.ctx = canvas.getContext("2d");
    this.spanS = spanS;
    this.aheadS = aheadS;
    this.noteS = noteS;
    this.velocityRange = velocityRange;
    this.strikes = [];
    this.visible = [];
    this.reference = [];
    this.visibleReference = [];
    this.frame = null;
    this.setBells(bells);
  }

  // The rows: bells sorted by pitch (sounding MIDI note), the lowest at the bottom.
  setBells(bells) {
    this.rows = [...bells].sort((a, b) => a.midi - b.midi || a.bell - b.bell);
    this.rowOf = new Map(this.rows.map((b, i) => [b.bell, i]));
  }

  add({ seq = null, bell, atS, velocity_m_s, played = true }) {
    if (!Number.isFinite(atS)) throw new RangeError(`PianoRoll.add: atS must be a finite number, got ${atS}`);
    const near = this.reference.length ? nearestReference(this.reference, bell, atS) : null;
    const s = { seq, bell, atS, velocity: velocity_m_s, played, offsetMs: near ? near.offsetMs : null,
      referenceS: near ? near.atS : null };
    this.strikes.push(s);
    return s;
  }

  // The reference lane: [{bell, atS}] (a performance's notes), in place of any before.
  setReference(notes) {
    for (const n of notes) {
      if (!Number.isFinite(n.atS)) throw new RangeError(`PianoRoll.setReference: atS must be a finite number, got ${n.atS}`);
    }
    this.reference = [...notes].sort((a, b) => a.atS - b.atS);
  }

  clear() { this.strikes = []; }

  colour(v) { return velocityColour(v, this.velocityRange); }

  // The canvas's backing store follows its CSS size and the device pixel ratio.
  fit() {
    const dpr = window.devicePixelRatio || 1;
    const w = Math.max(1, Math.round(this.canvas.clientWidth * dpr));
    const h = Math.max(1, Math.round(this.canvas.clientHeight * dpr));
    if (this.canvas.width !== w || this.canvas.height !== h) {
      this.canvas.width = w;
      this.canvas.height = h;
    }
    return dpr;
  }

  draw(nowS) {
    const dpr = this.fit();
    const { ctx } = this;
    const W = this.canvas.width / dpr;
    const H = this.canvas.height / dpr;
    ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
    const left = 34;  // note labels
    const plotW = Math.max(1, W - left);
    const n = Math.max(1, this.rows.length);
    const rowH = H / n;
    const t0 = nowS + this.aheadS - this.spanS;
    const xOf = (t) => left + ((t - t0) / this.spanS) * plotW;
    const yOf = (row) => H - (row + 0.5) * rowH;

    ctx.fillStyle = "#1f1b16";
    ctx.fillRect(0, 0, W, H);
    // rows: sharps a little darker, as on a clavier; a line and a label at each C
    for (let i = 0; i < this.rows.length; i += 1) {
      const midi = this.rows[i].midi;
      if ([1, 3, 6, 8, 10].includes(((midi % 12) + 12) % 12)) {
        ctx.fillStyle = "#191612";
        ctx.fillRect(left, H - (i + 1) * rowH, plotW, rowH);
      }
      if (midi % 12 === 0) {
        ctx.strokeStyle = "#3d362c";
        ctx.beginPath();
        ctx.moveTo(left, H - i * rowH + 0.5);
        ctx.lineTo(W, H - i * rowH + 0.5);
        ctx.stroke();
        ctx.fillStyle = "#a89d8a";
        ctx.font = "10px system-ui, sans-serif";
        ctx.textBaseline = "middle";
        ctx.fillText(noteName(midi), 3, Math.min(H - 6, Math.max(6, yOf(i))));
      }
    }
    // seconds
    ctx.strokeStyle = "#2c2720";
    for (let s = Math.ceil(t0); s <= t0 + this.spanS; s += 1) {
      const x = Math.round(xOf(s)) + 0.5;
      ctx.beginPath();
      ctx.moveTo(x, 0);
      ctx.lineTo(x, H);
      ctx.stroke();
    }
    // the present: strikes cross this line when they are heard
    const xNow = Math.round(xOf(nowS)) + 0.5;
    ctx.strokeStyle = "#e8dcc4";
    ctx.beginPath();
    ctx.moveTo(xNow, 0);
    ctx.lineTo(xNow, H);
    ctx.stroke();

    // forget what has scrolled away
    const keepFrom = t0 - this.noteS;
    if (this.strikes.length && this.strikes[0].atS < keepFrom) {
      this.strikes = this.strikes.filter((s) => s.atS >= keepFrom);
    }
    const markH = Math.max(2, Math.min(12, rowH * 0.9));
    const markW = Math.max(3, (this.noteS / this.spanS) * plotW);
    // the reference lane: pale bars the height of the row, behind what is played
    this.visibleReference = [];
    ctx.fillStyle = "rgba(232, 220, 196, 0.22)";
    ctx.strokeStyle = "rgba(232, 220, 196, 0.7)";
    for (const r of this.reference) {
      const row = this.rowOf.get(r.bell);
      if (row === undefined) continue;
      const x = xOf(r.atS);
      if (x + markW < left || x > W) continue;
      const y = yOf(row);
      const h = Math.max(markH + 2, Math.min(rowH, 16));
      ctx.fillRect(x, y - h / 2, markW, h);
      ctx.beginPath();
      ctx.moveTo(Math.round(x) + 0.5, y - h / 2);
      ctx.lineTo(Math.round(x) + 0.5, y + h / 2);
      ctx.stroke();
      this.visibleReference.push({ bell: r.bell, x, y });
    }
    this.visible = [];
    for (const s of this.strikes) {
      const row = this.rowOf.get(s.bell);
      if (row === undefined) continue;
      const x = xOf(s.atS);
      if (x + markW < left || x > W) continue;
      const y = yOf(row);
      const colour = this.colour(s.velocity);
      if (s.played) {
        ctx.fillStyle = colour;
        ctx.fillRect(x, y - markH / 2, markW, markH);
      } else {
        ctx.strokeStyle = colour;
        ctx.lineWidth = 1.5;
        ctx.strokeRect(x + 0.75, y - markH / 2 + 0.75, markW - 1.5, markH - 1.5);
        ctx.lineWidth = 1;
      }
      if (s.offsetMs !== null) {  // the strike's timing against its reference note
        const xr = xOf(s.referenceS);
        ctx.strokeStyle = "#e8dcc4";
        ctx.beginPath();
        ctx.moveTo(xr, y);
        ctx.lineTo(x, y);
        ctx.stroke();
        ctx.fillStyle = "#e8dcc4";
        ctx.font = "9px system-ui, sans-serif";
        ctx.textBaseline = "bottom";
        ctx.fillText(`${s.offsetMs >= 0 ? "+" : ""}${Math.round(s.offsetMs)}`, x + markW + 2, y);
      }
      this.visible.push({ seq: s.seq, bell: s.bell, x: x + markW / 2, y, played: s.played,
        offsetMs: s.offsetMs });
    }
  }

  // Draw on every animation frame with the clock `nowFn` (seconds); stop() ends it.
  start(nowFn) {
    this.stop();
    const loop = () => {
      this.draw(nowFn());
      this.frame = requestAnimationFrame(loop);
    };
    this.frame = requestAnimationFrame(loop);
  }

  stop() {
    if (this.frame !== null) cancelAnimationFrame(this.frame);
    this.frame = null;
  }
}
