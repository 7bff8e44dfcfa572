// A carillon clavier drawn in SVG from a room's instrument (welcome.instrument): the naturals'
// batons in the front row, the sharps' in a raised row behind them, each labelled by its written
// key. Pure DOM: it knows nothing of the connection; a page wires its callbacks.
//
//   const clavier = new Clavier(container, {press, move, release});
//   clavier.setInstrument(instrument);     // (re)draws; instrument.bells as in `welcome`
//   clavier.setTravel(bell, fraction);     // 0 at rest … 1 at full stroke (the drawn depression)
//   clavier.flash(bell, colour);           // a strike's flash
//   clavier.select(bell);                  // highlight (null: none)
//   clavier.setHints(new Map([[bell, "Z"], …]));  // small labels (computer keys in reach)
//   clavier.setHeld(bell, true);           // shown as held by this player
//
// Pointer callbacks (Pointer Events, so mouse, pen and touch alike; one baton per pointer, kept
// while the pointer is down even if it slides off the key):
//   press(bell, {depth, pressure, pointerType, pointerId})   pointerdown on a baton
//   move(bell, {depth, pressure, pointerType, pointerId})    pointermove while down
//   release(bell, {pointerId, cancelled})                    pointerup / pointercancel / lost
// `depth` is where on the baton the pointer is: 0 at its back end (top of the drawing) … 1 at its
// front end (bottom). `pressure` is the device's pressure (0–1) only where it reports one:
// null for a mouse, and for a pen or touch until a value other than the spec's 0.5 default comes.

const SVG = "http://www.w3.org/2000/svg";
const NATURAL_W = 24;   // drawing units
const NATURAL_H = 130;
const SHARP_W = 18;
const SHARP_H = 80;
const ROW_GAP = 10;
const TRAVEL_PX = 10;   // how far a baton at full stroke is drawn moved down
const MARGIN = 4;
const NATURAL_PCS = [0, 2, 4, 5, 7, 9, 11];

const el = (name, attrs = {}) => {
  const node = document.createElementNS(SVG, name);
  for (const [k, v] of Object.entries(attrs)) node.setAttribute(k, String(v));
  return node;
};

// the number of naturals below written MIDI key `m` (a monotonic index of the white keys)
function naturalIndex(m) {
  const octave = Math.floor(m / 12);
  const pc = m - 12 * octave;
  return 7 * octave + NATURAL_PCS.filter((n) => n < pc).length;
}

export const isSharpKey = (m) => !NATURAL_PCS.includes(((m % 12) + 12) % 12);

// "A#3" → "A♯3" for display
export const showKey = (name) => String(name).replace("#", "♯");

export class Clavier {
  constructor(container, { press = () => {}, move = () => {}, release = () => {} } = {}) {
    this.container = container;
    this.callbacks = { press, move, release };
    this.svg = el("svg", { class: "clavier", role: "group" });
    this.svg.setAttribute("aria-label", "clavier");
    container.replaceChildren(this.svg);
    this.keys = new Map();     // bell → {g, body, face, shade, flash, hint, hit, key_midi, …}
    this.pointers = new Map(); // pointerId → {bell, sawPressure}
    this.selected = null;
    this.instrument = null;
    this.svg.addEventListener("pointerdown", (e) => this._down(e));
    this.svg.addEventListener("pointermove", (e) => this._move(e));
    for (const type of ["pointerup", "pointercancel", "lostpointercapture"]) {
      this.svg.addEventListener(type, (e) => this._up(e, type !== "pointerup"));
    }
    this.svg.addEventListener("contextmenu", (e) => e.preventDefault());
  }

  // Draws the instrument's clavier: every bell's baton by its written key.
  setInstrument(instrument) {
    if (!instrument || !Array.isArray(instrument.bells) || !instrument.bells.length) {
      throw new TypeError("clavier: the instrument needs a non-empty list of bells");
    }
    for (const b of instrument.bells) {
      if (!Number.isInteger(b.bell) || !Number.isInteger(b.key_midi)) {
        throw new TypeError(`clavier: bell ${JSON.stringify(b.bell)} needs an integer bell ` +
          "and key_midi");
      }
    }
    this.releaseAll();
    this.instrument = instrument;
    this.keys.clear();
    this.svg.replaceChildren();
    const bells = [...instrument.bells].sort((a, b) => a.key_midi - b.key_midi);
    const lo = bells[0].key_midi;
    const hi = bells[bells.length - 1].key_midi;
    const first = naturalIndex(lo) - (isSharpKey(lo) ? 1 : 0);
    const last = naturalIndex(hi) + 1;
    const width = (last - first) * NATURAL_W + 2 * MARGIN;
    const naturalTop = MARGIN + SHARP_H + ROW_GAP;
    const height = naturalTop + NATURAL_H + TRAVEL_PX + MARGIN;
    this.svg.setAttribute("viewBox", `0 0 ${width} ${height}`);
    this.svg.setAttribute("preserveAspectRatio", "xMidYMin meet");
    // the beams the batons pivot behind: a frame for each row
    this.svg.append(
      el("rect", { class: "beam", x: 0, y: naturalTop - 3, width, height: 3 }),
      el("rect", { class: "beam", x: 0, y: MARGIN - 3, width, height: 3 }));
    const byKey = new Map(bells.map((b) => [b.key_midi, b]));
    const xOf = (m) => MARGIN + (naturalIndex(m) - first) * NATURAL_W;
    // absent keys inside the range: an empty slot, as on a clavier whose bell is missing
    for (let m = lo; m <= hi; m += 1) {
      if (byKey.has(m)) continue;
      const sharp = isSharpKey(m);
      const x = sharp ? xOf(m) - SHARP_W / 2 : xOf(m) + 1;
      this.svg.append(el("rect", { class: "absent", x, y: sharp ? MARGIN : naturalTop,
        width: sharp ? SHARP_W : NATURAL_W - 2, height: sharp ? SHARP_H : NATURAL_H, rx: 3 }));
    }
    const layers = { natural: el("g", { class: "naturals" }), sharp: el("g", { class: "sharps" }) };
    for (const b of bells) {
      const sharp = Boolean(b.sharp ?? isSharpKey(b.key_midi));
      const w = sharp ? SHARP_W : NATURAL_W - 2;
      const h = sharp ? SHARP_H : NATURAL_H;
      const x = sharp ? xOf(b.key_midi) - SHARP_W / 2 : xOf(b.key_midi) + 1;
      const y = sharp ? MARGIN : naturalTop;
      const g = el("g", { class: `baton ${sharp ? "sharp" : "natural"}`, "data-bell": b.bell,
        "data-key": b.key_midi, "data-travel": "0" });
      const title = el("title");
      title.textContent = `bell ${b.bell}: key ${showKey(b.key ?? b.key_midi)}, ` +
        `sounds ${showKey(b.note ?? b.midi)}`;
      const body = el("g", { class: "body" });
      const face = el("rect", { class: "face", x, y, width: w, height: h, rx: 3 });
      const shade = el("rect", { class: "shade", x, y, width: w, height: h, rx: 3, opacity: 0 });
      const flash = el("rect", { class: "flash", x, y, width: w, height: h, rx: 3, opacity: 0 });
      const label = el("text", { class: "label", x: x + w / 2, y: y + h - 6,
        "text-anchor": "middle" });
      label.textContent = showKey(b.key ?? b.key_midi);
      const hint = el("text", { class: "hint", x: x + w / 2, y: y + 12, "text-anchor": "middle" });
      // the pointer's target, and the measure of where on the baton it is: it stays put while
      // the drawn baton moves
      const hit = el("rect", { class: "hit", x, y, width: w, height: h + TRAVEL_PX,
        fill: "transparent" });
      body.append(face, shade, flash, label, hint);
      g.append(title, body, hit);
      layers[sharp ? "sharp" : "natural"].append(g);
      this.keys.set(b.bell, { g, body, face, shade, flash, hint, hit, bell: b.bell,
        key_midi: b.key_midi, sharp, top: y, height: h, travel: 0 });
    }
    this.svg.append(layers.natural, layers.sharp);
    if (this.selected !== null) this.select(this.selected);
    return this.keys.size;
  }

  keyOf(bell) { return this.keys.get(bell)?.g ?? null; }

  // The drawn depression: `fraction` of full stroke (clamped to 0–1).
  setTravel(bell, fraction) {
    const k = this.keys.get(bell);
    if (!k) return;
    const f = Number.isFinite(fraction) ? Math.min(1, Math.max(0, fraction)) : 0;
    if (Math.abs(f - k.travel) < 0.002) return;
    k.travel = f;
    k.body.setAttribute("transform", `translate(0 ${(f * TRAVEL_PX).toFixed(2)})`);
    k.shade.setAttribute("opacity", (0.45 * f).toFixed(3));
    k.g.dataset.travel = f.toFixed(3);
  }

  travelOf(bell) { return this.keys.get(bell)?.travel ?? null; }

  flash(bell, colour = "#e0a030") {
    const k = this.keys.get(bell);
    if (!k) return;
    k.flash.setAttribute("fill", colour);
    k.g.dataset.flash = colour;
    k.flash.getAnimations?.().forEach((a) => a.cancel());
    if (k.flash.animate) {
      k.flash.animate([{ opacity: 0.9 }, { opacity: 0 }], { duration: 450, easing: "ease-out" });
    }
  }

  select(bell) {
    if (this.selected !== null) this.keys.get(this.selected)?.g.classList.remove("selected");
    this.selected = bell ?? null;
    if (this.selected !== null) this.keys.get(this.selected)?.g.classList.add("selected");
  }

  setHeld(bell, held) { this.keys.get(bell)?.g.classList.toggle("held", Boolean(held)); }

  // Small labels on some batons (e.g. the computer keys that reach them); others are cleared.
  setHints(hints = new Map()) {
    for (const [bell, k] of this.keys) {
      const text = hints.get(bell) ?? "";
      k.hint.textContent = text;
      k.g.classList.toggle("in-reach", text !== "");
    }
  }

  // Ends every pointer press (a redraw, a lost window focus).
  releaseAll() {
    for (const [pointerId, p] of [...this.pointers]) {
      this.pointers.delete(pointerId);
      this.setHeld(p.bell, false);
      this.callbacks.release(p.bell, { pointerId, cancelled: true });
    }
  }

  _bellOf(target) {
    const g = target?.closest?.("g.baton");
    return g ? Number(g.dataset.bell) : null;
  }

  _where(e, bell, state) {
    const k = this.keys.get(bell);
    let depth = 0.5;
    if (k) {
      const box = k.hit.getBoundingClientRect();
      const h = box.height * k.height / (k.height + TRAVEL_PX);  // the baton at rest
      if (h > 0) depth = Math.min(1, Math.max(0, (e.clientY - box.top) / h));
    }
    let pressure = null;
    if (e.pointerType !== "mouse" && e.pressure > 0) {
      if (e.pressure !== 0.5) state.sawPressure = true;
      if (state.sawPressure) pressure = Math.min(1, e.pressure);
    }
    return { depth, pressure, pointerType: e.pointerType, pointerId: e.pointerId };
  }

  _down(e) {
    const bell = this._bellOf(e.target);
    if (bell === null || this.pointers.has(e.pointerId)) return;
    if (e.pointerType === "mouse" && e.button !== 0) return;
    e.preventDefault();
    try { this.svg.setPointerCapture(e.pointerId); } catch { /* synthetic pointer */ }
    const state = { bell, sawPressure: false };
    this.pointers.set(e.pointerId, state);
    this.setHeld(bell, true);
    this.callbacks.press(bell, this._where(e, bell, state));
  }

  _move(e) {
    const state = this.pointers.get(e.pointerId);
    if (!state) return;
    this.callbacks.move(state.bell, this._where(e, state.bell, state));
  }

  _up(e, cancelled) {
    const state = this.pointers.get(e.pointerId);
    if (!state) return;
    this.pointers.delete(e.pointerId);
    this.setHeld(state.bell, false);
    this.callbacks.release(state.bell, { pointerId: e.pointerId, cancelled });
  }
}
