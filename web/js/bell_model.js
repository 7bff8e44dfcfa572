// The bell sound model (server/sound/model.py's module docstring writes out every formula): the modes
// of one strike and its splash, computed from the room's voices (GET /api/rooms/{room}/sound,
// server.sound.model.voices). Pure functions: no DOM, no audio nodes; imported by the AudioWorklet
// (bell_worklet.js) and by pages. Each function follows its Python namesake line for line
// (_bell_table, contact_spectrum, _strike_amps, modes_for, splash), in float64 like numpy, so
// the two agree to rounding. What the model draws from each bell's seed (its doublets and
// clang) comes drawn, in the voices.

export const VOICES_VERSION = 2;
const LN1000 = Math.log(1000.0);

// Throws an Error naming what is wrong with a voices document; returns it when usable.
export function checkVoices(voices) {
  const where = "voices";
  if (voices === null || typeof voices !== "object") throw new TypeError(`${where}: not an object`);
  if (voices.version !== VOICES_VERSION) {
    throw new Error(`${where}: version ${voices.version}, this page reads version ${VOICES_VERSION}`);
  }
  for (const key of ["NOMINAL_AMPLITUDE", "SPLASH_Q", "SPLASH_MIN_S", "SPLASH_MAX_S",
    "DROP_BELOW_DB", "CULL_DB", "NYQUIST_SHARE", "TOP_OCTAVE_SEMITONES"]) {
    if (!Number.isFinite(voices.model?.[key])) throw new Error(`${where}: model.${key} is missing`);
  }
  const ac = voices.acoustics;
  if (!ac || !Array.isArray(ac.partials) || !ac.partials.length) {
    throw new Error(`${where}: acoustics.partials is missing or empty`);
  }
  for (const key of ["t60_max_s", "splash_db", "splash_s", "resting_damping_factor"]) {
    if (!Number.isFinite(ac[key])) throw new Error(`${where}: acoustics.${key} is missing`);
  }
  ac.partials.forEach((p, i) => {
    for (const key of ["ratio", "ratio_cents_per_octave", "level_db", "slope_db_per_octave",
      "t0_s", "b", "t60_min_s"]) {
      if (!Number.isFinite(p[key])) throw new Error(`${where}: acoustics.partials[${i}].${key} is missing`);
    }
  });
  if (!Array.isArray(voices.bells) || !voices.bells.length) throw new Error(`${where}: no bells`);
  voices.bells.forEach((b, i) => {
    for (const key of ["bell", "strike_hz", "reference_contact_s"]) {
      if (!Number.isFinite(b[key])) throw new Error(`${where}: bells[${i}].${key} is missing`);
    }
    if (!b.doublets || typeof b.doublets !== "object") {
      throw new Error(`${where}: bells[${i}].doublets is missing`);
    }
    if (!Array.isArray(b.clang)) throw new Error(`${where}: bells[${i}].clang is missing`);
  });
  return voices;
}

// The voices entry of a bell by its number; throws naming the bell if the instrument lacks it.
export function voiceOf(voices, bellNumber) {
  const found = voices.bells.find((b) => b.bell === bellNumber);
  if (!found) throw new RangeError(`bell ${bellNumber}: ${voices.instrument} has no such bell`);
  return found;
}

// The bell's partial that sets the splash level: the one named "nominal", else the loudest.
function nominalPartial(partials) {
  let nominal = partials[0];
  for (const p of partials) if (p.level_db > nominal.level_db) nominal = p;
  for (const p of partials) if (p.name === "nominal") nominal = p;
  return nominal;
}

// Every candidate mode of one bell (server.sound.model._bell_table): {bell, freq, decay, level (linear,
// against the nominal, reference strike), names, nominalLevel, nominalHz, contactRef}.
export function bellTable(voices, bellNumber, sampleRate) {
  const voice = voiceOf(voices, bellNumber);
  const { model } = voices;
  const ac = voices.acoustics;
  const fs = voice.strike_hz;
  const top = Boolean(voice.top_octave);
  const octaves = Math.log2(fs / 440.0);
  const overrides = voice.t60_s || {};
  const doublets = voice.doublets;
  const nominal = nominalPartial(ac.partials);
  const freq = [];
  const decay = [];
  const level = [];
  const names = [];
  let nominalLevel = 0.0;
  let nominalHz = 0.0;
  for (const p of ac.partials) {
    const ratio = top && p.top_octave_ratio !== null && p.top_octave_ratio !== undefined
      ? p.top_octave_ratio : p.ratio * 2.0 ** (p.ratio_cents_per_octave * octaves / 1200.0);
    const f = ratio * fs;
    const lin = 10.0 ** ((p.level_db + p.slope_db_per_octave * octaves) / 20.0);
    const t60 = Object.prototype.hasOwnProperty.call(overrides, p.name)
      ? overrides[p.name] : p.t0_s * (fs / 200.0) ** (-p.b);
    const alpha = LN1000 / Math.min(Math.max(t60, p.t60_min_s), ac.t60_max_s);
    if (p === nominal) { nominalLevel = lin; nominalHz = f; }
    if (Object.prototype.hasOwnProperty.call(doublets, p.name)) {
      const [beat, depth] = doublets[p.name];
      const twin = 10.0 ** (-depth / 20.0);
      freq.push(f - beat / 2.0, f + beat / 2.0);
      level.push(lin / (1.0 + twin), lin * twin / (1.0 + twin));
      decay.push(alpha, alpha);
      names.push(p.name, `${p.name}+`);
    } else {
      freq.push(f);
      level.push(lin);
      decay.push(alpha);
      names.push(p.name);
    }
  }
  voice.clang.forEach(([ratio, levelDb, t60], k) => {
    freq.push(ratio * fs);
    level.push(10.0 ** (levelDb / 20.0));
    decay.push(LN1000 / t60);
    names.push(`clang${k + 1}`);
  });
  const keep = freq.map((f) => f < model.NYQUIST_SHARE * sampleRate);
  const pick = (xs) => xs.filter((_, i) => keep[i]);
  return {
    bell: bellNumber, freq: Float64Array.from(pick(freq)), decay: Float64Array.from(pick(decay)),
    level: Float64Array.from(pick(level)), names: pick(names), nominalLevel, nominalHz,
    contactRef: voice.reference_contact_s,
  };
}

// The Hertzian contact's spectrum E(f tau) (server.sound.model.contact_spectrum): the half-sine's
// cos(pi x) / (1 - 4x^2) up to x = f tau = 1, written (pi/2) sinc(1/2 - x) / (1 + 2x) as numpy's
// sinc computes it; its lobes' envelope 1 / (4x^2 - 1) above.
export function contactSpectrum(f, contactS) {
  const x = f * contactS;
  if (x <= 1.0) {
    const d = 0.5 - x;
    const y = Math.PI * (d === 0 ? 1.0e-20 : d);
    return 0.5 * Math.PI * (Math.sin(y) / y) / (1.0 + 2.0 * x);
  }
  return 1.0 / Math.max(4.0 * x * x - 1.0, 3.0);
}

// The contact time a strike's modes use: its own contact when it is a real impact, else the
// Hertzian tau_ref * v^(-1/5).
export function strikeContact(table, velocity, contactS, resting) {
  const v = Math.max(velocity, 0.0);
  return contactS > 0.0 && !resting ? contactS : table.contactRef * Math.max(v, 1e-6) ** -0.2;
}

// Amplitudes of every candidate mode of a table (0 where dropped), the nominal's amplitude and
// the contact time used (server.sound.model._strike_amps).
export function strikeAmps(table, velocity, contactS, resting, model) {
  const v = Math.max(velocity, 0.0);
  const tauRef = table.contactRef;
  const tau = strikeContact(table, velocity, contactS, resting);
  const gain = model.NOMINAL_AMPLITUDE * v;
  const n = table.freq.length;
  const amps = new Float64Array(n);
  let loudest = -Infinity;
  for (let i = 0; i < n; i++) {
    const f = table.freq[i];
    amps[i] = gain * table.level[i] * (contactSpectrum(f, tau) / contactSpectrum(f, tauRef));
    if (amps[i] > loudest) loudest = amps[i];
  }
  const nominalAmp = gain * table.nominalLevel * contactSpectrum(table.nominalHz, tau)
    / contactSpectrum(table.nominalHz, tauRef);
  if (n) {
    const floor = loudest * 10.0 ** (-model.DROP_BELOW_DB / 20.0);
    for (let i = 0; i < n; i++) if (!(amps[i] >= floor)) amps[i] = 0.0;
  }
  return { amps, nominalAmp, contact: tau };
}

// The modes of one strike (server.sound.model.modes_for): {freq, amp, decay, phase, names}; typed
// arrays in Hz, full scale 1, 1/s, rad.
export function modesFor(voices, bellNumber, velocity, contactS, sampleRate = 48000,
  resting = false) {
  const table = bellTable(voices, bellNumber, sampleRate);
  const { amps } = strikeAmps(table, velocity, contactS, resting, voices.model);
  const on = [];
  for (let i = 0; i < amps.length; i++) if (amps[i] > 0.0) on.push(i);
  return {
    freq: Float64Array.from(on, (i) => table.freq[i]),
    amp: Float64Array.from(on, (i) => amps[i]),
    decay: Float64Array.from(on, (i) => table.decay[i]),
    phase: new Float64Array(on.length),
    names: on.map((i) => table.names[i]),
  };
}

// Python's round(): half to even.
export function roundHalfEven(x) {
  const r = Math.round(x);
  return Math.abs(x % 1) === 0.5 && r % 2 !== 0 ? r - 1 : r;
}

// lowbias32, all mod 2^32 (unsigned 32-bit in, unsigned out).
export function lowbias32(x) {
  x = (x ^ (x >>> 16)) >>> 0;
  x = Math.imul(x, 0x7feb352d) >>> 0;
  x = (x ^ (x >>> 15)) >>> 0;
  x = Math.imul(x, 0x846ca68b) >>> 0;
  return (x ^ (x >>> 16)) >>> 0;
}

// Samples in a strike transient at this rate, for a contact of `contactS` on this bell.
export function splashLength(voices, bellNumber, contactS, sampleRate) {
  const { model } = voices;
  const ratio = contactS / voiceOf(voices, bellNumber).reference_contact_s;
  const d = Math.min(Math.max(voices.acoustics.splash_s * ratio, model.SPLASH_MIN_S),
    model.SPLASH_MAX_S);
  return Math.max(1, roundHalfEven(d * sampleRate));
}

// The strike transient of one strike whose contact lasted `contactS` (server.sound.model.splash):
// Float64Array, full scale 1, deterministic in bell and seq; its RMS before the envelope is
// splash_db under a sine of `nominalAmp`.
export function splash(voices, bellNumber, seq, nominalAmp, contactS, sampleRate = 48000) {
  const { model } = voices;
  const n = splashLength(voices, bellNumber, contactS, sampleRate);
  const seed = (((65536 * bellNumber + seq) % 2 ** 32) + 2 ** 32) % 2 ** 32;
  const w = 2.0 * Math.PI * Math.min(1.0 / contactS, model.NYQUIST_SHARE * sampleRate)
    / sampleRate;
  const alpha = Math.sin(w) / (2.0 * model.SPLASH_Q);
  const a0 = 1.0 + alpha;
  const b0 = alpha / a0;
  const b2 = -alpha / a0;
  const a1 = -2.0 * Math.cos(w) / a0;
  const a2 = (1.0 - alpha) / a0;
  const z = new Float64Array(n);
  let s0 = 0.0;  // direct form II transposed, from rest (as scipy.signal.lfilter)
  let s1 = 0.0;
  let energy = 0.0;
  const base = Math.imul(seed, 0x9E3779B1);
  for (let k = 0; k < n; k++) {
    const x = lowbias32((base + Math.imul(k, 0x85EBCA77)) >>> 0);
    const u = x / 2 ** 31 - 1.0;
    const y = b0 * u + s0;
    s0 = 0.0 * u + s1 - a1 * y;
    s1 = b2 * u - a2 * y;
    z[k] = y;
    energy += y * y;
  }
  const rms = Math.sqrt(energy / n);
  if (rms === 0.0) return new Float64Array(n);
  const g = nominalAmp / Math.sqrt(2.0) * 10.0 ** (voices.acoustics.splash_db / 20.0) / rms;
  for (let k = 0; k < n; k++) {
    const env = (1.0 - k / n) ** 2;
    z[k] = g * env * z[k];
  }
  return z;
}
