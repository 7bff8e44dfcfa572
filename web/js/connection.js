// The room's stream: one WebSocket per page, JSON events by `type`, binary state frames.
import { CLOSE_CODES, STATE_FRAME } from "./protocol.js";

export function token() {
  return new URLSearchParams(location.search).get("token") || "";
}

export function roomOf() {
  return location.pathname.split("/").filter(Boolean)[1] || "main";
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

// Connect and dispatch: handlers[type](message); handlers.state(frame); reconnects by itself.
export function connect(handlers) {
  let ws;
  let lastSeq = 0;
  const url = `${location.protocol === "https:" ? "wss" : "ws"}://${location.host}` +
    `/ws/${roomOf()}?token=${encodeURIComponent(token())}`;
  const open = () => {
    ws = new WebSocket(url);
    ws.binaryType = "arraybuffer";
    ws.onmessage = (event) => {
      if (typeof event.data !== "string") { handlers.state?.(decodeState(event.data)); return; }
      const msg = JSON.parse(event.data);
      if (msg.type === "welcome" && lastSeq && msg.last_seq > lastSeq) {
        ws.send(JSON.stringify({ type: "resync", from_seq: lastSeq + 1 }));
      }
      if (msg.type === "strike") lastSeq = msg.seq;
      handlers[msg.type]?.(msg);
    };
    ws.onclose = (event) => {
      handlers.closed?.(event);
      const final = [CLOSE_CODES.unauthorised, CLOSE_CODES.forbidden, CLOSE_CODES.no_room];
      if (!final.includes(event.code)) setTimeout(open, 1000);
    };
  };
  open();
  return { send: (msg) => ws.readyState === WebSocket.OPEN && ws.send(JSON.stringify(msg)) };
}
