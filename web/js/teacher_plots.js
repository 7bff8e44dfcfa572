// The teacher page's charts (uPlot): live traces, force–position loops, velocity per note,
// timing against the metronome. Each chart takes plain arrays in SI units and shows them in
// the units a teacher reads (mm, N, m/s, ms).
import uPlot from "/static/vendor/uplot/uPlot.esm.js";

const BELL_COLOURS = ["#b8862b", "#2f6db5", "#2e9d4f", "#8e44ad"];
const DOWN = "#b8862b";
const UP = "#2f6db5";

function widthOf(el, fallback = 600) {
  return Math.max(240, Math.floor(el.clientWidth || fallback));
}

function fade(hex, alpha) {
  const v = parseInt(hex.slice(1), 16);
  return `rgba(${v >> 16}, ${(v >> 8) & 255}, ${v & 255}, ${alpha})`;
}

const finiteOrNull = (x) => (Number.isFinite(x) ? x : null);

// Resize every chart with its container.
const charts = new Set();
let resizeQueued = false;
window.addEventListener("resize", () => {
  if (resizeQueued) return;
  resizeQueued = true;
  requestAnimationFrame(() => {
    resizeQueued = false;
    for (const c of charts) c.resize();
  });
});

class Chart {
  constructor(el, height) { this.el = el; this.height = height; this.plot = null; charts.add(this); }
  resize() { this.plot?.setSize({ width: widthOf(this.el), height: this.height }); }
  make(opts, data) {
    this.plot?.destroy();
    this.plot = new uPlot({ width: widthOf(this.el), height: this.height, ...opts }, data, this.el);
  }
}

// Tip force (N, left axis) and tip position (mm, right axis) against time (s before the latest
// frame, or the review time) for a few bells.
export class TraceChart extends Chart {
  constructor(el, { height = 240 } = {}) { super(el, height); this.bells = null; }

  // series: [{bell, label, t: [...s], force_n: [...], tip_m: [...]}]; now: the time at the
  // right edge (s); windowS: how much is shown
  draw(series, now, windowS) {
    const key = series.map((s) => s.bell).join(",");
    if (key !== this.bells) {
      this.bells = key;
      const lines = [];
      series.forEach((s, k) => {
        const colour = BELL_COLOURS[k % BELL_COLOURS.length];
        lines.push({ label: `${s.label} force (N)`, scale: "n", stroke: colour, width: 2,
                     value: (u, v) => (v == null ? "–" : v.toFixed(2)) });
        lines.push({ label: `${s.label} tip (mm)`, scale: "mm", stroke: colour, width: 1.5,
                     dash: [6, 4], value: (u, v) => (v == null ? "–" : v.toFixed(1)) });
      });
      this.make({
        scales: { x: { time: false }, n: { auto: true }, mm: { auto: true } },
        axes: [
          { label: "time (s)" },
          { scale: "n", label: "tip force (N)" },
          { scale: "mm", side: 1, label: "tip position (mm, down +)", grid: { show: false } },
        ],
        series: [{ label: "t (s)", value: (u, v) => (v == null ? "–" : v.toFixed(2)) }, ...lines],
        legend: { live: true },
        cursor: { drag: { x: false, y: false } },
      }, this.#data(series, now));
    } else {
      this.plot.setData(this.#data(series, now));
    }
    this.plot.setScale("x", { min: -windowS, max: 0 });
  }

  #data(series, now) {
    // one shared time axis: the union of the series' times (they share frames)
    const t = series.length ? series[0].t.map((x) => x - now) : [];
    const data = [t];
    for (const s of series) {
      data.push(s.force_n.map(finiteOrNull));
      data.push(s.tip_m.map((x) => finiteOrNull(x * 1000)));
    }
    return data;
  }
}

// Force against tip position for the last few strokes: going down solid (bronze), coming up
// dashed (blue); older strokes fainter.
export class LoopChart extends Chart {
  constructor(el, { height = 300, strokes = 4 } = {}) {
    super(el, height);
    this.strokes = strokes;
    const series = [{}];
    for (let k = 0; k < strokes; k++) {
      const alpha = 1 - k / strokes * 0.75;  // k = 0: the newest
      series.push({ label: k ? `stroke −${k} down` : "latest down", stroke: fade(DOWN, alpha),
                    width: k ? 1.5 : 2.5, facets: [{ scale: "x", auto: true }, { scale: "y", auto: true }],
                    points: { show: false } });
      series.push({ label: k ? `stroke −${k} up` : "latest up", stroke: fade(UP, alpha),
                    width: k ? 1.5 : 2.5, dash: [6, 4],
                    facets: [{ scale: "x", auto: true }, { scale: "y", auto: true }],
                    points: { show: false } });
    }
    this.make({
      mode: 2,
      scales: { x: { time: false, auto: true }, y: { auto: true } },
      axes: [{ label: "tip position (mm, down +)" }, { label: "tip force (N)" }],
      series,
      legend: { show: false },
      cursor: { show: false },
    }, this.#empty());
  }

  #empty() {
    const data = [null];
    for (let k = 0; k < 2 * this.strokes; k++) data.push([[], []]);
    return data;
  }

  // loops: [{down: {tip_m, force_n}, up: {...}}], newest first
  draw(loops) {
    const data = this.#empty();
    loops.slice(0, this.strokes).forEach((loop, k) => {
      for (const [j, part] of [[0, loop.down], [1, loop.up]]) {
        const keep = part.force_n.map((f) => Number.isFinite(f));
        data[1 + 2 * k + j] = [part.tip_m.filter((_, i) => keep[i]).map((x) => x * 1000),
                               part.force_n.filter((_, i) => keep[i])];
      }
    });
    this.plot.setData(data);
  }
}

// The latest strike velocity (m/s) of each bell, as bars along the clavier.
export class VelocityChart extends Chart {
  constructor(el, { height = 200 } = {}) { super(el, height); this.labels = []; }

  // bells: [{bell, note}] in clavier order; velocities: Map bell -> m/s
  draw(bells, velocities) {
    const x = bells.map((_, i) => i);
    const y = bells.map((b) => velocities.get(b.bell) ?? null);
    const key = bells.map((b) => b.bell).join(",");
    if (key !== this.labels.join(",")) {
      this.labels = bells.map((b) => b.bell);
      const notes = bells.map((b) => b.note);
      this.make({
        scales: { x: { time: false, range: [-0.5, bells.length - 0.5] }, y: { range: (u, lo, hi) => [0, Math.max(0.1, hi * 1.1)] } },
        axes: [
          { label: "note (bell number in the legend)", space: 36, incrs: [1, 2, 3, 4, 6, 12, 24],
            values: (u, ticks) => ticks.map((i) => (Number.isInteger(i) && notes[i] ? notes[i] : "")) },
          { label: "strike velocity (m/s)" },
        ],
        series: [
          { label: "bell", value: (u, i) => (i == null || !notes[i] ? "–" : `${i + 1} ${notes[i]}`) },
          { label: "velocity (m/s)", fill: fade(DOWN, 0.7), stroke: DOWN, width: 1,
            paths: uPlot.paths.bars({ size: [0.8, 24] }), points: { show: false },
            value: (u, v) => (v == null ? "–" : v.toFixed(3)) },
        ],
        cursor: { drag: { x: false, y: false } },
      }, [x, y]);
    } else {
      this.plot.setData([x, y]);
    }
  }
}

// Each strike's offset (ms, + late) from the nearest beat, in strike order.
export class TimingChart extends Chart {
  constructor(el, { height = 200 } = {}) {
    super(el, height);
    this.make({
      scales: {
        x: { time: false },
        // symmetric about the beat, at least ±20 ms
        y: { range: (u, lo, hi) => { const m = Math.max(20, Math.abs(lo ?? 0), Math.abs(hi ?? 0)) * 1.15; return [-m, m]; } },
      },
      axes: [{ label: "strike (n)", incrs: [1, 2, 5, 10, 20, 50, 100] },
             { label: "offset (ms, + late)", size: 64, space: 24 }],
      series: [
        { label: "strike" },
        { label: "offset (ms)", stroke: DOWN, width: 0, points: { show: true, size: 7, fill: DOWN },
          value: (u, v) => (v == null ? "–" : v.toFixed(1)) },
        { label: "beat", stroke: "#999", width: 1, points: { show: false } },
      ],
      cursor: { drag: { x: false, y: false } },
    }, [[], [], []]);
  }

  // offsetsMs: offsets in strike order (null: not timed)
  draw(offsetsMs) {
    const x = offsetsMs.map((_, i) => i + 1);
    this.plot.setData([x, offsetsMs.map(finiteOrNull), x.map(() => 0)]);
  }
}
