// The bells' sound for a page: the room's voices (GET /api/rooms/{room}/sound) played by one
// AudioWorklet resonator bank (bell_worklet.js, docs/sound.md).
//
//   const sound = await BellSound.create({room, token, context});
//   sound.strike(strikeMsg, when);   // when: AudioContext seconds, 0 = as soon as possible
//   await sound.ringing();           // strikes still ringing
//   await sound.reload();            // after `profile_applied`
//   sound.close();
//
// `sound.output` (a GainNode) is connected to the context's destination; a page may disconnect
// it and route it elsewhere (a belfry's reverberation, a meter). Browsers start an AudioContext
// suspended until a user gesture: call `sound.resume()` from a click.
import { checkVoices, voiceOf } from "./bell_model.js";
import { roomOf, token as pageToken } from "./connection.js";

export const PROCESSOR = "carillon-bell-bank";
export const DEFAULT_GAIN = 0.25;  // of `output`: the model's full scale 1 plays at −12 dBFS
const WORKLET_URL = new URL("./bell_worklet.js", import.meta.url).href;
const loading = new WeakMap();  // context → the addModule promise
const ANSWER_MS = 5000;

// The room's voices; throws an Error with `.status` and `.detail` as connection.js's api().
export async function fetchVoices(room = roomOf(), token = pageToken()) {
  const response = await fetch(`/api/rooms/${encodeURIComponent(room)}/sound`,
    { headers: { Authorization: `Bearer ${token}` } });
  if (!response.ok) {
    let detail = `${response.status} ${response.statusText}`;
    try { detail = (await response.json()).detail ?? detail; } catch { /* not JSON */ }
    const error = new Error(`the sound of room ${room}: ${detail}`);
    error.status = response.status;
    error.detail = detail;
    throw error;
  }
  return checkVoices(await response.json());
}

// Loads the worklet module into a context (once per context).
export function loadWorklet(context) {
  let p = loading.get(context);
  if (!p) {
    p = context.audioWorklet.addModule(WORKLET_URL);
    loading.set(context, p);
  }
  return p;
}

function finite(value, what) {
  if (typeof value !== "number" || !Number.isFinite(value)) {
    throw new TypeError(`${what} must be a finite number, not ${JSON.stringify(value)}`);
  }
  return value;
}

export class BellSound {
  // Options: room and token (default: this page's), context (an AudioContext or
  // OfflineAudioContext; default a new AudioContext({latencyHint: "interactive"}), closed by
  // close()), voices (a voices document instead of fetching it), schedule ([{strike, when}],
  // and {end, when} for a strike_end, in place before the first sample: for offline renders), reportEveryS (the worklet sends
  // its counts this often, read as `sound.last`; 0 = only when asked), gain (of `output`;
  // default DEFAULT_GAIN: one bell at 1 m/s peaks near 0.5 of full scale, a treble bell above
  // 1, and strikes add up).
  static async create({ room = roomOf(), token = pageToken(), context = null, voices = null,
    schedule = [], reportEveryS = 0.25, gain = DEFAULT_GAIN } = {}) {
    finite(gain, "gain");
    const own = !context;
    const ctx = context || new AudioContext({ latencyHint: "interactive" });
    try {
      const table = voices ? checkVoices(voices) : await fetchVoices(room, token);
      await loadWorklet(ctx);
      return new BellSound(ctx, own, table, { room, token, schedule, reportEveryS, gain });
    } catch (err) {
      if (own) ctx.close();
      throw err;
    }
  }

  constructor(context, own, voices, { room, token, schedule, reportEveryS, gain = DEFAULT_GAIN }) {
    this.context = context;
    this.voices = voices;
    this.room = room;
    this._token = token;
    this._own = own;
    this._seq = 0;
    this._asked = 0;
    this._waiting = new Map();  // count id → resolve
    this.errors = [];  // what the worklet refused
    this.last = { strikes: 0, modes: 0, opened: 0, frame: 0, late: 0, lost: 0 };
    this.onCounts = null;  // a page's callback for every count the worklet sends
    this.closed = false;
    const checked = (schedule || []).map(({ strike, end, when }) => (end
      ? { end: this._checkEnd(end), when: this._when(when) }
      : { strike: this._check(strike), when: this._when(when) }));
    this.node = new AudioWorkletNode(context, PROCESSOR, {
      numberOfInputs: 0, numberOfOutputs: 1, outputChannelCount: [1],
      processorOptions: { voices, schedule: checked, reportEveryS },
    });
    this.node.port.onmessage = (e) => this._receive(e.data);
    this.output = new GainNode(context, { gain });
    this.node.connect(this.output);
    this.output.connect(context.destination);
  }

  _receive(msg) {
    if (msg.type === "count") {
      const { type, id, ...counts } = msg;
      this.last = counts;
      this.onCounts?.(counts);
      const resolve = this._waiting.get(id);
      if (resolve) { this._waiting.delete(id); resolve(counts); }
    } else if (msg.type === "error") {
      this.errors.push(msg.message);
      console.warn(`bell sound: ${msg.message}`);
    }
  }

  // A strike message checked (throws naming the field), as the worklet reads it.
  _check(msg) {
    if (msg === null || typeof msg !== "object") throw new TypeError("a strike must be an object");
    if (!Number.isInteger(msg.bell)) throw new TypeError(`strike: bell must be an integer, not ${JSON.stringify(msg.bell)}`);
    voiceOf(this.voices, msg.bell);
    const velocity = finite(msg.velocity_m_s, `strike of bell ${msg.bell}: velocity_m_s`);
    if (velocity < 0) throw new RangeError(`strike of bell ${msg.bell}: velocity_m_s ${velocity} is negative`);
    const contact = msg.contact_s === null || msg.contact_s === undefined ? 0
      : finite(msg.contact_s, `strike of bell ${msg.bell}: contact_s`);
    const seq = Number.isInteger(msg.seq) ? msg.seq : ++this._seq;
    return { bell: msg.bell, seq, velocity_m_s: velocity, contact_s: contact,
      resting: Boolean(msg.resting) };
  }

  // A strike_end checked (throws naming the field): {bell, seq, resting}.
  _checkEnd(msg) {
    if (msg === null || typeof msg !== "object") throw new TypeError("a strike_end must be an object");
    if (!Number.isInteger(msg.bell) || !Number.isInteger(msg.seq)) {
      throw new TypeError("strike_end: bell and seq must be integers");
    }
    return { bell: msg.bell, seq: msg.seq, resting: Boolean(msg.resting) };
  }

  _when(when) {
    const t = when === undefined ? 0 : finite(when, "when");
    if (t < 0) throw new RangeError(`when ${t} is negative (AudioContext seconds; 0 = now)`);
    return t;
  }

  // Plays one strike message ({bell, seq, velocity_m_s, contact_s, resting}) from AudioContext
  // time `when` (s; 0 or past = as soon as possible, on the next sample).
  strike(msg, when = 0) {
    if (this.closed) throw new Error("the bell sound is closed");
    this.node.port.postMessage({ type: "strike", strike: this._check(msg), when: this._when(when) });
  }

  // The end of strike `seq` of `bell` (a strike_end): if its clapper rests, the bell is damped
  // from AudioContext time `when` (0 or past: at once), unless struck again by then.
  end(msg, when = 0) {
    const end = this._checkEnd(msg);
    if (this.closed || !end.resting) return;
    this.node.port.postMessage({ type: "damp", bell: end.bell, seq: end.seq, when: this._when(when) });
  }

  // The worklet's counts now: {strikes (still ringing), modes (resonators), frame, late, lost}.
  counts() {
    if (this.closed) return Promise.resolve({ ...this.last, strikes: 0, modes: 0 });
    const id = ++this._asked;
    return new Promise((resolve, reject) => {
      const timer = setTimeout(() => {
        this._waiting.delete(id);
        reject(new Error("the bell worklet did not answer"));
      }, ANSWER_MS);
      this._waiting.set(id, (c) => { clearTimeout(timer); resolve(c); });
      this.node.port.postMessage({ type: "count", id });
    });
  }

  // How many strikes are still ringing (a Promise of a number).
  async ringing() {
    return (await this.counts()).strikes;
  }

  // Fetches the room's voices again (after `profile_applied`): later strikes use them; what
  // rings keeps its own. Returns the voices.
  async reload() {
    const voices = await fetchVoices(this.room, this._token);
    this.voices = voices;
    if (!this.closed) this.node.port.postMessage({ type: "voices", voices });
    return voices;
  }

  // Stops every ringing strike at once, and drops those scheduled but not begun.
  silence() {
    if (!this.closed) this.node.port.postMessage({ type: "silence" });
  }

  // Resumes a context that the browser started suspended (call it from a user gesture).
  resume() {
    return this.context.state === "suspended" ? this.context.resume() : Promise.resolve();
  }

  // The AudioContext time (s) at which performance.now()/1000 reaches `localS` (to schedule
  // strikes from clock.toLocal(engineT)).
  contextTimeAt(localS) {
    const stamp = this.context.getOutputTimestamp?.();
    if (!stamp || !stamp.performanceTime) return this.context.currentTime + (localS - performance.now() / 1000);
    return stamp.contextTime + (localS - stamp.performanceTime / 1000);
  }

  // Seconds from a sample's computation to the speaker (as far as the browser knows).
  get latencyS() {
    return (this.context.baseLatency || 0) + (this.context.outputLatency || 0);
  }

  close() {
    if (this.closed) return;
    this.closed = true;
    this.node.port.postMessage({ type: "close" });
    this.node.port.onmessage = null;
    for (const resolve of this._waiting.values()) resolve({ ...this.last, strikes: 0, modes: 0 });
    this._waiting.clear();
    this.node.disconnect();
    this.output.disconnect();
    if (this._own && this.context.state !== "closed") this.context.close();
  }
}

export default BellSound;
