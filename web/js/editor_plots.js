// The editor's charts (uPlot): the static force curve, the free-motion response and the strike
// response of one bell, the edited bell drawn next to the original (the stored profile's).
// SI units come in (m, N, s); the tip is shown in mm.
import uPlot from "/static/vendor/uplot/uPlot.esm.js";

const EDITED = "#b8862b";
const ORIGINAL = "#5a6b85";
const PRESS_SHADES = ["#e2b65a", "#c9962f", "#9c6d14", "#6b4a0a"];  // edited, one per press time
const ORIGINAL_SHADES = ["#9aa8bd", "#7585a0", "#56657f", "#39465d"];

// Series sampled on different x values as one uPlot table: the union of the x values (sorted),
// each series null where it has no sample (lines are drawn across: spanGaps).
export function alignSeries(list) {
  const xs = [...new Set(list.flatMap((s) => s.x.filter((x) => x !== null)))].sort((a, b) => a - b);
  const at = new Map(xs.map((x, i) => [x, i]));
  const ys = list.map((s) => {
    const out = new Array(xs.length).fill(null);
    s.x.forEach((x, i) => { if (x !== null) out[at.get(x)] = s.y[i] ?? null; });
    return out;
  });
  return [xs, ...ys];
}

const scaleBy = (k) => (values) => values.map((v) => (v === null ? null : v * k));

class Chart {
  // series: [{label, stroke, dash, width}]
  constructor(container, { title, xLabel, yLabel, series, logX = false, height = 220 }) {
    this.container = container;
    this.title = title;
    const width = Math.max(container.clientWidth, 320);
    this.plot = new uPlot({
      title, width, height,
      scales: { x: { time: false, distr: logX ? 3 : 1 } },
      legend: { live: false },
      cursor: { drag: { x: false, y: false } },
      axes: [{ label: xLabel }, { label: yLabel, size: 56 }],
      series: [{ label: xLabel },
        ...series.map((s) => ({ spanGaps: true, width: 2, points: { show: false }, ...s }))],
    }, [[], ...series.map(() => [])], container);
    this.observer = new ResizeObserver(() => {
      const w = Math.max(this.container.clientWidth, 320);
      if (Math.abs(w - this.plot.width) > 2) this.plot.setSize({ width: w, height });
    });
    this.observer.observe(container);
  }

  setData(data) {
    this.plot.setData(data);
    this.data = data;
  }
}

// Static force curve: force (N) to hold the tip still at each position, going down and coming
// up, for the edited bell and the original. `curve`: {tip_m, down_n, up_n}.
export class ForceCurveChart extends Chart {
  constructor(container) {
    super(container, {
      title: "Static force at the tip", xLabel: "tip position (mm)", yLabel: "force (N)",
      series: [  // the original first, so that the edited bell is drawn over it
        { label: "original, down", stroke: ORIGINAL },
        { label: "original, up", stroke: ORIGINAL, dash: [6, 4], width: 1.5 },
        { label: "edited, down", stroke: EDITED },
        { label: "edited, up", stroke: EDITED, dash: [6, 4], width: 1.5 },
      ],
    });
  }

  draw(edited, original) {
    const mm = scaleBy(1000);
    this.setData(alignSeries([
      { x: mm(original.tip_m), y: original.down_n }, { x: mm(original.tip_m), y: original.up_n },
      { x: mm(edited.tip_m), y: edited.down_n }, { x: mm(edited.tip_m), y: edited.up_n },
    ]));
  }
}

// Free motion: the tip (mm) after release from full stroke. `motion`: {t_s, tip_m}.
export class FreeMotionChart extends Chart {
  constructor(container) {
    super(container, {
      title: "Free motion after release from full stroke", xLabel: "time (s)",
      yLabel: "tip (mm)",
      series: [{ label: "original", stroke: ORIGINAL }, { label: "edited", stroke: EDITED }],
    });
  }

  draw(edited, original) {
    const mm = scaleBy(1000);
    this.setData(alignSeries([
      { x: original.t_s, y: mm(original.tip_m) }, { x: edited.t_s, y: mm(edited.tip_m) },
    ]));
  }
}

// Strike response: the clapper's impact velocity (m/s) against the peak force of a half-sine
// press, one line per press time. `result`: {points: [{peak_force_n, press_s,
// impact_velocity_m_s}]}. The press times are those of the first answer.
export class StrikeChart {
  constructor(container) {
    this.container = container;
    this.chart = null;
    this.pressTimes = [];
  }

  draw(edited, original) {
    const press = [...new Set(edited.points.map((p) => p.press_s))].sort((a, b) => a - b);
    if (!this.chart || press.join() !== this.pressTimes.join()) {
      this.chart?.observer.disconnect();
      this.container.replaceChildren();
      this.pressTimes = press;
      this.chart = new Chart(this.container, {
        title: "Strike: impact velocity against peak force", xLabel: "peak force (N)",
        yLabel: "impact (m/s)", logX: true,
        series: [
          ...press.map((p, i) => ({ label: `original, ${Math.round(p * 1000)} ms`,
            stroke: ORIGINAL_SHADES[i % 4], dash: [5, 4], width: 1.5 })),
          ...press.map((p, i) => ({ label: `edited, ${Math.round(p * 1000)} ms`,
            stroke: PRESS_SHADES[i % 4] })),
        ],
      });
    }
    const line = (result, p) => {
      const pts = result.points.filter((q) => q.press_s === p);
      return { x: pts.map((q) => q.peak_force_n), y: pts.map((q) => q.impact_velocity_m_s) };
    };
    this.chart.setData(alignSeries([...press.map((p) => line(original, p)),
      ...press.map((p) => line(edited, p))]));
  }
}
