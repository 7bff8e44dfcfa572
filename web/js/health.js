// Health lights: is the instrument fit to play? One light each for the engine's link, its loop's
// lateness, the network's delay and jitter, and the haptic device, each green (ok), amber (warn)
// or red (bad), with its value beside it. Thresholds (docs/player.md):
//
//   engine   connected: green; not connected: red
//   loop     lateness p99 of the engine's 1 ms tick (`health.loop.lateness_us.p99`):
//            < 250 µs green, < 1000 µs amber, else red; ticks missed since the last report make
//            it amber at least; no `health` for 2 s while the engine is connected: amber
//   network  the median round trip of the page's recent pings (`clock.rttMs`, network.js: the
//            last 16, leaving out those the page's own stalls or loading delayed):
//            < 50 ms green, < 150 ms amber, else red; "measuring" (grey) until 4 count, or
//            "page busy" (grey) when the page's own stalls leave too few
//   jitter   how much the one-way delay varies over the same pings (`clock.jitterMs`: the median
//            absolute deviation, the worse direction): < 5 ms green, < 20 ms amber, else red
//   device   none: grey ("none": the simulated batons only); connected with no faults: green;
//            stale (no state for a while): amber; a fault raised, or not connected: red.
//            Without a device a TIMER fault is the engine's loop overrunning: the loop light
//            turns amber (at least) until the next report, the device light stays as it is
//
//   const lights = new HealthLights(container);
//   lights.engine({connected}); lights.health(msg); lights.fault(msg);
//   lights.network(clock);      // connect()'s clock ({rttMs, jitterMs, path}), once a second
//   lights.values               // {engine, loop, network, jitter, device}: {level, text, value}

export const THRESHOLDS = Object.freeze({
  loopLatenessUs: [250, 1000],
  rttMs: [50, 150],
  jitterMs: [5, 20],
  healthStaleMs: 2000,
});

// "ok" below the first threshold, "warn" below the second, "bad" beyond; null for no value
export function grade(value, [ok, warn]) {
  if (value === null || value === undefined || !Number.isFinite(value)) return null;
  return value < ok ? "ok" : value < warn ? "warn" : "bad";
}

export const worse = (a, b) => {
  const rank = { ok: 1, warn: 2, bad: 3 };
  return (rank[b] || 0) > (rank[a] || 0) ? b : a;
};

// the network's two lights from a clock's figures (network.js): the player's and the teacher's
export function networkLevels({ rttMs = null, jitterMs = null } = {}) {
  return { network: grade(rttMs, THRESHOLDS.rttMs), jitter: grade(jitterMs, THRESHOLDS.jitterMs) };
}

const LIGHTS = [
  ["engine", "engine", "the engine process and its link to the server"],
  ["loop", "loop", "lateness (99th percentile) of the engine's 1 ms real-time tick"],
  ["network", "network", "median round trip of this page's recent pings to the server " +
    "(not counting those its own stalls delayed)"],
  ["jitter", "jitter", "how much the one-way delay of the same pings varies (median " +
    "absolute deviation)"],
  ["device", "device", "the haptic device: connected, stale, faults"],
];

export class HealthLights {
  constructor(container, { now = () => performance.now() } = {}) {
    this.now = now;
    this.el = document.createElement("span");
    this.el.className = "lights health";
    this.spans = {};
    this.values = {};
    for (const [name, label, help] of LIGHTS) {
      const span = document.createElement("span");
      span.className = "light";
      span.id = `health-${name}`;
      span.dataset.light = name;
      span.title = help;
      span.textContent = `${label} –`;
      this.el.append(span);
      this.spans[name] = span;
      this.values[name] = { level: null, text: "–", value: null };
    }
    container.append(this.el);
    this.engineConnected = null;
    this.lastHealthAt = null;
    this.lastMissed = null;
    this.loopLevel = null;
    this.device = undefined;  // undefined: not heard yet; null: no device
    this.lastFault = null;
    this.raised = new Set();
    this._timer = setInterval(() => this._stale(), 500);
  }

  _set(name, level, text, value = null) {
    const span = this.spans[name];
    span.classList.remove("ok", "warn", "bad");
    if (level) span.classList.add(level);
    span.textContent = `${LIGHTS.find((l) => l[0] === name)[1]} ${text}`;
    span.dataset.level = level || "none";
    this.values[name] = { level, text, value };
  }

  engine(msg) {
    this.engineConnected = Boolean(msg && msg.connected);
    this._set("engine", this.engineConnected ? "ok" : "bad",
      this.engineConnected ? "connected" : "not connected", this.engineConnected);
    if (!this.engineConnected) this._set("loop", null, "–");
  }

  health(msg) {
    this.lastHealthAt = this.now();
    if (this.engineConnected !== true) this.engine({ connected: true });
    const loop = msg.loop || {};
    const p99 = loop.lateness_us?.p99;
    let level = grade(p99, THRESHOLDS.loopLatenessUs);
    const missed = Number.isFinite(loop.missed_ticks) ? loop.missed_ticks : null;
    const newly = missed !== null && this.lastMissed !== null ? missed - this.lastMissed : 0;
    this.lastMissed = missed;
    let text = Number.isFinite(p99) ? `p99 ${Math.round(p99)} µs` : "no figure";
    if (newly > 0) {
      level = worse(level, "warn");
      text += `, ${newly} missed`;
    }
    this._set("loop", level, text, Number.isFinite(p99) ? p99 : null);
    this.loopLevel = level;
    this.setDevice(msg.device);
  }

  fault(msg) {
    this.lastFault = msg;
    // without a device, TIMER is the engine's own loop overrunning: the loop light shows it
    // (its missed ticks), not the device's
    const device = msg.device === undefined ? this.device : msg.device;
    const raised = (msg.raised || []).filter((f) => device || f !== "TIMER");
    if (raised.length < (msg.raised || []).length) this._overrun(msg.missed_ticks);
    for (const f of raised) this.raised.add(f);
    for (const f of msg.cleared || []) this.raised.delete(f);
    this.setDevice(device);
  }

  _overrun(missed) {
    const text = this.values.loop.text;
    if (/overran/.test(text)) return;
    const ticks = Number.isFinite(missed) ? ` (${missed} ticks)` : "";
    this._set("loop", worse(this.loopLevel, "warn"),
      `${text === "–" ? "" : `${text}, `}overran${ticks}`, this.values.loop.value);
  }

  setDevice(device) {
    this.device = device ?? null;
    if (!this.device) {
      const raised = [...this.raised];
      if (raised.length) this._set("device", "bad", raised.join(", "), raised);
      else this._set("device", null, "none", null);
      return;
    }
    const faults = new Set([...(this.device.faults || []), ...this.raised]);
    if (Array.isArray(this.device.faults)) {
      // the device's own list is the truth once it reports one
      for (const f of [...this.raised]) if (!this.device.faults.includes(f)) this.raised.delete(f);
    }
    const rtt = this.device.round_trip_ms;
    const extra = Number.isFinite(rtt) ? `, ${rtt.toFixed(1)} ms` : "";
    if (faults.size) this._set("device", "bad", [...faults].join(", "), [...faults]);
    else if (this.device.connected === false) this._set("device", "bad", "not connected", false);
    else if (this.device.stale) this._set("device", "warn", `stale${extra}`, "stale");
    else this._set("device", "ok", `${this.device.name || "connected"}${extra}`, "ok");
  }

  network(clock) {
    const f = clock?.path ? clock.path.figures()
      : { rttMs: clock?.rttMs ?? null, jitterMs: clock?.jitterMs ?? null, exchanges: 0 };
    const levels = networkLevels(f);
    // pongs have come but too few count: yet (the page is loading), or the page is too busy
    const none = f.busy ? "page busy" : f.exchanges ? "measuring" : "–";
    for (const [name, value] of [["network", f.rttMs], ["jitter", f.jitterMs]]) {
      const known = Number.isFinite(value);
      this._set(name, levels[name], known ? `${value.toFixed(1)} ms` : none, known ? value : null);
    }
  }

  // the page lost its connection: nothing is known
  disconnected() {
    for (const name of ["engine", "loop", "network", "jitter"]) this._set(name, null, "–");
    this.engineConnected = null;
    this.lastHealthAt = null;
  }

  _stale() {
    if (this.engineConnected !== true) return;
    const since = this.lastHealthAt === null ? null : this.now() - this.lastHealthAt;
    if (since !== null && since > THRESHOLDS.healthStaleMs) {
      this._set("loop", worse(this.loopLevel, "warn"),
        `no report for ${(since / 1000).toFixed(0)} s`, null);
    }
  }

  destroy() {
    clearInterval(this._timer);
    this.el.remove();
  }
}
