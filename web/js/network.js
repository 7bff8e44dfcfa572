// The network between this page and the server, as the page's pings see it: the figures of the
// health lights (docs/player.md, "Health lights"), one definition for every page.
//
// Each ping is an exchange: sent at `client_t` (this page's clock, s), stamped by the server at
// `server_t` (its monotonic clock, s) and received back at r. Its round trip is r − client_t;
// its one-way delays are server_t − client_t (up) and r − server_t (down), each off by the same
// unknown constant (the offset between the two clocks), which a spread does not see.
//
// An exchange counts only if the page itself was free while it was in flight: one sent before
// the page's load event, overlapped by a long task (a main-thread task of 50 ms or more, from the
// browser's Long Tasks API where it has one), or during which the page's main thread was seen
// busy for BUSY_MS or more at a stretch (a zero-delay timer chain runs while a ping is out, in
// every browser: `sent()`), measures the page's own stall (a pong waits for the page to handle
// it), not the network. A page so busy that too few count says so (`busy`).
//
//   network (rttMs)     the median round trip of the counted exchanges among the last 16
//                       (of the last 32 s: a page cut off from the server knows nothing new)
//   jitter  (jitterMs)  the median absolute deviation of the one-way delays from their median,
//                       over the same exchanges, each direction apart: the larger of the two
//
// Both are null until 4 exchanges count (the lights then read "measuring", or "page busy" when
// 4 have come since the page loaded and too few of them count).
//
//   const path = new NetworkPath();
//   path.sent(clientT);                             // as each ping goes (client_t)
//   path.observe(pong, performance.now() / 1000);   // each pong {client_t, server_t}
//   path.figures()   // {rttMs, jitterMs, counted, exchanges, busy}

export const WINDOW = 16;  // exchanges (a ping a second: about 16 s)
export const STALE_S = 32;  // an exchange older than this is forgotten
export const MIN_COUNTED = 4;
export const BUSY_MS = 20;

// the page's long tasks, [startS, endS] on performance.now() / 1000, oldest first
const longTasks = [];
const observing = typeof PerformanceObserver !== "undefined" &&
  (PerformanceObserver.supportedEntryTypes || []).includes("longtask");
if (observing) {
  new PerformanceObserver((list) => {
    for (const e of list.getEntries()) {
      longTasks.push([e.startTime / 1000, (e.startTime + e.duration) / 1000]);
    }
    if (longTasks.length > 4096) longTasks.splice(0, longTasks.length - 4096);
  }).observe({ type: "longtask", buffered: true });  // buffered: those before this module ran
}

// when the page's load event ended (performance.now() s); Infinity while it has not
function pageLoadedS() {
  const nav = performance.getEntriesByType?.("navigation")?.[0];
  if (nav) return nav.loadEventEnd > 0 ? nav.loadEventEnd / 1000 : Infinity;
  return globalThis.document?.readyState === "complete" || !globalThis.document ? 0 : Infinity;
}

export function median(values) {
  if (!values.length) return null;
  const v = [...values].sort((a, b) => a - b);
  const m = v.length >> 1;
  return v.length % 2 ? v[m] : (v[m - 1] + v[m]) / 2;
}

// the median absolute deviation from the median
export function spread(values) {
  const m = median(values);
  return m === null ? null : median(values.map((x) => Math.abs(x - m)));
}

export class NetworkPath {
  // `stalls()`: the page's stalls, [[startS, endS]]; `loadedS()`: when the page had loaded
  constructor({ window = WINDOW, minCounted = MIN_COUNTED, stalls = () => longTasks,
    loadedS = pageLoadedS, nowS = () => performance.now() / 1000 } = {}) {
    this.window = window;
    this.minCounted = minCounted;
    this.stalls = stalls;
    this.loadedS = loadedS;
    this.nowS = nowS;
    this.exchanges = [];  // {sentS, serverS, receivedS, busyS}
    this.out = new Map();  // pings out: client_t → the longest the page was busy since (s)
    this.seenS = null;  // when the probe last ran
  }

  // a ping goes at `clientT`: watch the page's main thread until its pong is handled
  sent(clientT) {
    this.out.set(clientT, 0);
    for (const t of this.out.keys()) if (clientT - t > 5) this.out.delete(t);  // never answered
    if (this.seenS === null) { this.seenS = this.nowS(); this._probe(); }
  }

  // how long the page went without getting to the probe, counted from the ping's going
  _gap(clientT, now) { return now - Math.max(this.seenS, clientT); }

  _probe() {
    const now = this.nowS();
    for (const [t, busy] of this.out) this.out.set(t, Math.max(busy, this._gap(t, now)));
    this.seenS = now;
    if (this.out.size) setTimeout(() => this._probe(), 0);
    else this.seenS = null;
  }

  observe(pong, receivedS) {
    const sentS = pong?.client_t;
    if (!Number.isFinite(sentS) || !Number.isFinite(receivedS) || receivedS < sentS) return;
    const serverS = Number.isFinite(pong.server_t) ? pong.server_t : null;
    let busyS = null;  // unknown: a ping this path did not see go
    if (this.out.has(sentS)) {
      const since = this.seenS === null ? 0 : this._gap(sentS, receivedS);  // the pong waited?
      busyS = Math.max(this.out.get(sentS), since);
      this.out.delete(sentS);
    }
    this.exchanges.push({ sentS, serverS, receivedS, busyS });
    if (this.exchanges.length > this.window) this.exchanges.shift();
  }

  // the exchanges of the window not yet stale
  recent() {
    const since = this.nowS() - STALE_S;
    return this.exchanges.filter((x) => x.receivedS >= since);
  }

  // of those, the ones during which the page was free
  counted() {
    const loaded = this.loadedS();
    const stalls = this.stalls();
    return this.recent().filter((x) => x.sentS >= loaded &&
      !(x.busyS !== null && x.busyS * 1000 >= BUSY_MS) &&
      !stalls.some(([a, b]) => a < x.receivedS && b > x.sentS));
  }

  figures() {
    const counted = this.counted();
    const recent = this.recent();
    const loaded = this.loadedS();
    const out = { rttMs: null, jitterMs: null, counted: counted.length,
      exchanges: recent.length, busy: false };
    if (counted.length < this.minCounted) {
      out.busy = recent.filter((x) => x.sentS >= loaded).length >= this.minCounted;
      return out;
    }
    out.rttMs = median(counted.map((x) => (x.receivedS - x.sentS) * 1000));
    // a pong without the server's clock: its round trip halved for both legs
    const up = counted.map((x) => (x.serverS === null
      ? (x.receivedS - x.sentS) / 2 : x.serverS - x.sentS) * 1000);
    const down = counted.map((x) => (x.serverS === null
      ? (x.receivedS - x.sentS) / 2 : x.receivedS - x.serverS) * 1000);
    out.jitterMs = Math.max(spread(up), spread(down));
    return out;
  }
}
