// The room's stream: one WebSocket per page, JSON events by `type`, binary state frames, and the
// engine clock as this page sees it (ping/pong every second).
import { CLOSE_CODES, SERVER_TYPES, STATE_FRAME } from "./protocol.js";
import { NetworkPath } from "./network.js";

export function token() {
  return new URLSearchParams(location.search).get("token") || "";
}

export function roomOf() {
  return location.pathname.split("/").filter(Boolean)[1] || "main";
}

// The message types the server may send (protocol.js, generated from the schema): a known type
// the page has no handler for is ignored on purpose; any other type is reported, never dropped
// silently (a server newer than this page, or a bug).
const KNOWN_TYPES = new Set(SERVER_TYPES);

// fetch() of the app's REST API with this page's token; throws an Error with the server's detail.
export async function api(path, options = {}) {
  const headers = { Authorization: `Bearer ${token()}`, ...(options.headers || {}) };
  let body = options.body;
  if (body !== undefined && typeof body !== "string" && !(body instanceof Blob)) {
    body = JSON.stringify(body);
    headers["Content-Type"] = "application/json";
  }
  const response = await fetch(path, { ...options, headers, body });
  if (!response.ok) {
    let detail = `${response.status} ${response.statusText}`;
    let errors;
    try {
      const body = await response.json();
      detail = body.detail ?? detail;
      errors = body.errors;  // [{loc, msg}] where the server names each field
    } catch { /* not JSON */ }
    const error = new Error(typeof detail === "string" ? detail : JSON.stringify(detail));
    error.status = response.status;
    error.detail = detail;
    error.errors = errors;
    throw error;
  }
  const type = response.headers.get("Content-Type") || "";
  return type.includes("json") ? response.json() : response;
}

export function decodeState(buffer) {
  const view = new DataView(buffer);
  const n = view.getUint16(16, true);
  const at = STATE_FRAME.header_bytes;
  const f32 = (k) => new Float32Array(buffer.slice(at + 4 * n * k, at + 4 * n * (k + 1)));
  return {
    seq: view.getUint32(4, true), t: view.getFloat64(8, true), n,
    baton: f32(0), crank: f32(1), clapper: f32(2), force: f32(3),
    flags: new Uint8Array(buffer.slice(at + 16 * n, at + 17 * n)),
  };
}

// The engine's clock seen from this page: offset (engine s − performance.now() s) of the
// exchange with the shortest round trip among the last eight. `path`: the network's delay and
// jitter (network.js: rttMs and jitterMs are its figures, null while it is measuring).
export class EngineClock {
  constructor() {
    this.samples = [];  // {rtt, offset}
    this.offset = null;
    this.path = new NetworkPath();
  }

  observe(pong, receivedS) {
    this.path.observe(pong, receivedS);  // the network is there with or without an engine
    if (pong.engine_t === null || pong.engine_t === undefined) return;
    const rtt = receivedS - pong.client_t;
    if (!(rtt >= 0)) return;
    this.samples.push({ rtt, offset: pong.engine_t - (pong.client_t + rtt / 2) });
    if (this.samples.length > 8) this.samples.shift();
    const best = this.samples.reduce((a, b) => (b.rtt < a.rtt ? b : a));
    this.offset = best.offset;
  }

  get rttMs() { return this.path.figures().rttMs; }

  get jitterMs() { return this.path.figures().jitterMs; }

  // forget the estimates (the engine restarted: its time begins again)
  reset() {
    this.samples = [];
    this.offset = null;
  }

  get ready() { return this.offset !== null; }

  // how far off engineNow() may be: half the best round trip (s), or null before any pong
  get uncertaintyS() {
    return this.samples.length ? Math.min(...this.samples.map((s) => s.rtt)) / 2 : null;
  }

  // engine time (s) now, or null before the first pong
  engineNow() { return this.ready ? performance.now() / 1000 + this.offset : null; }

  // performance.now() seconds at which engine time `engineT` happens here
  toLocal(engineT) { return this.ready ? engineT - this.offset : null; }
}

// Connect and dispatch: handlers[type](message); handlers.state(frame); handlers.open();
// handlers.closed(event). Reconnects by itself (not after a refusal) and resyncs by `seq`.
export function connect(handlers, { pingEveryMs = 1000 } = {}) {
  let ws;
  let contiguous = 0;  // every strike up to this seq has been handled
  const above = new Set();  // strikes handled beyond a gap
  let asked = 0;  // the from_seq of the last resync asked for
  let retractedAfter = null;  // closed with 4410: the strikes after this seq were not the room's
  let pingId = 0;
  let timer = null;
  const clock = new EngineClock();
  const url = `${location.protocol === "https:" ? "wss" : "ws"}://${location.host}` +
    `/ws/${roomOf()}?token=${encodeURIComponent(token())}`;
  const send = (msg) => {
    if (ws && ws.readyState === WebSocket.OPEN) { ws.send(JSON.stringify(msg)); return true; }
    return false;
  };
  const ping = () => {
    const clientT = performance.now() / 1000;
    if (!send({ type: "ping", id: ++pingId, client_t: clientT })) return false;
    clock.path.sent(clientT);  // the network's figures watch the page while it is out
    return true;
  };
  const resync = () => {
    if (asked !== contiguous + 1) { asked = contiguous + 1; send({ type: "resync", from_seq: asked }); }
  };
  // whether a strike is new (and note it); a gap before it asks for the missing ones
  const fresh = (seq) => {
    if (seq <= contiguous || above.has(seq)) return false;
    above.add(seq);
    while (above.delete(contiguous + 1)) contiguous += 1;
    if (above.size) resync();
    return true;
  };
  const open = () => {
    ws = new WebSocket(url);
    ws.binaryType = "arraybuffer";
    ws.onopen = () => {
      asked = 0;
      ping();
      clearInterval(timer);
      timer = setInterval(ping, pingEveryMs);
      handlers.open?.();
    };
    ws.onmessage = (event) => {
      if (typeof event.data !== "string") { handlers.state?.(decodeState(event.data)); return; }
      let msg = JSON.parse(event.data);
      if (!KNOWN_TYPES.has(msg?.type)) {
        console.error(`connection: unknown message type ${JSON.stringify(msg?.type)} from the ` +
                      `server (protocol.js knows ${SERVER_TYPES.join(", ")})`);
        return;
      }
      if (msg.type === "welcome") {
        if (retractedAfter !== null) {  // the strikes past it were never the room's: forget
          for (const seq of above) if (seq > retractedAfter) above.delete(seq);
          contiguous = Math.min(contiguous, retractedAfter);
          retractedAfter = null;
          if (msg.last_seq > contiguous) resync();  // the room's own, from it on
        } else if (!contiguous && !above.size) contiguous = msg.last_seq;  // first visit
        else if (msg.last_seq > contiguous) resync();
      }
      if (msg.type === "pong") clock.observe(msg, performance.now() / 1000);
      if (msg.type === "engine") { clock.reset(); ping(); }  // a new engine: a new time line
      if (msg.type === "strike" && !fresh(msg.seq)) return;
      if (msg.type === "strikes") {
        const lost = Math.max(0, msg.first_held - 1 - contiguous);  // no longer held: gone
        if (lost) { contiguous = msg.first_held - 1; while (above.delete(contiguous + 1)) contiguous += 1; }
        msg = { ...msg, lost, strikes: msg.strikes.filter((s) => fresh(s.seq)) };
        // a page: the next one from next_seq (null once the page reaches the latest strike)
        if (msg.next_seq != null) { asked = msg.next_seq; send({ type: "resync", from_seq: asked }); }
      }
      handlers[msg.type]?.(msg);
    };
    ws.onclose = (event) => {
      clearInterval(timer);
      if (event.code === CLOSE_CODES.retracted) {  // reason: "strikes after N were retracted ..."
        const after = /^strikes after (\d+)/.exec(event.reason ?? "");
        retractedAfter = after ? Number(after[1]) : 0;
      }
      handlers.closed?.(event);
      const final = [CLOSE_CODES.unauthorised, CLOSE_CODES.forbidden, CLOSE_CODES.no_room];
      if (!final.includes(event.code)) setTimeout(open, 1000);
    };
  };
  open();
  return { send, clock, get lastSeq() { return contiguous; }, get socket() { return ws; } };
}
