// "Hear it from the square": the bells as an audience hears a tower from the square below.
// A Web Audio graph between a page's sound and its speakers:
//
//   input ─┬─ bypass (on when the square is off) ───────────────────────────┬─ output
//          └─ delay (distance / 343 m/s) ─ air low-pass ─┬─ direct ─────────┤
//                                                        └─ convolver ─ wet ┘
//
// - Distance delay: distance / SPEED_OF_SOUND_M_S.
// - Air absorption: a 2nd-order low-pass at airCutoffHz(distance). Air absorbs roughly as f²
//   above 1–2 kHz (about 24 dB/km at 4 kHz, 96 dB/km at 8 kHz at 20 °C and 50–70 % humidity,
//   ISO 9613-1); the cut-off is where the path loses 3 dB: f = sqrt(3 dB / (1.5e-9 dB/m/Hz² · d)).
// - The direct sound falls as sqrt(ref / d) beyond ref = 30 m: gentler than the free field's
//   1/d, so that the far square stays listenable; the reverberation does not fall with distance,
//   so the far square sounds wetter, as it does.
// - The belfry and square: a ConvolverNode with a generated impulse response (squareImpulse):
//   early reflections off the tower and the buildings round the square, then a decaying noise
//   tail that darkens as it decays. Deterministic (a seeded generator).
// - wet (0..1): the share of reverberation against the direct sound.

export const SPEED_OF_SOUND_M_S = 343;
export const DISTANCE_RANGE_M = Object.freeze([30, 300]);
const REFERENCE_M = 30;
const MAX_DELAY_S = 1.5;  // the DelayNode's capacity: up to about 500 m

export function airCutoffHz(distanceM) {
  return Math.min(20000, Math.sqrt(3 / (1.5e-9 * Math.max(1, distanceM))));
}

export function directGain(distanceM, wet) {
  return (1 - wet) * Math.sqrt(REFERENCE_M / Math.max(REFERENCE_M, distanceM));
}

// mulberry32: a small seeded generator in [0, 1)
function generator(seed) {
  let a = seed >>> 0;
  return () => {
    a = (a + 0x6d2b79f5) >>> 0;
    let t = a;
    t = Math.imul(t ^ (t >>> 15), t | 1);
    t ^= t + Math.imul(t ^ (t >>> 7), t | 61);
    return ((t ^ (t >>> 14)) >>> 0) / 4294967296;
  };
}

// Early reflections (s after the direct sound, gain): the tower's own walls, the façades round
// the square, the far side of it.
const REFLECTIONS = [[0.009, 0.55], [0.017, 0.42], [0.026, 0.36], [0.038, 0.3], [0.047, 0.22],
  [0.061, 0.2], [0.079, 0.15], [0.094, 0.12], [0.118, 0.09], [0.142, 0.07]];

// The impulse response, one Float32Array per channel, each of unit energy.
export function squareImpulse(sampleRate, { rt60S = 2.6, seconds = null, channels = 2,
  seed = 1877 } = {}) {
  if (!(Number.isFinite(sampleRate) && sampleRate >= 3000)) {
    throw new RangeError(`squareImpulse: sampleRate must be ≥ 3000 Hz, got ${sampleRate}`);
  }
  if (!(Number.isFinite(rt60S) && rt60S > 0 && rt60S <= 20)) {
    throw new RangeError(`squareImpulse: rt60S must be in (0, 20] s, got ${rt60S}`);
  }
  const length = Math.round((seconds ?? rt60S * 1.15) * sampleRate);
  const out = [];
  for (let c = 0; c < channels; c += 1) {
    const rand = generator(seed + 7919 * c);
    const ir = new Float32Array(length);
    const tailStart = 0.02;
    let lp = 0;
    for (let i = 0; i < length; i += 1) {
      const t = i / sampleRate;
      const envelope = Math.exp((-6.907755 * t) / rt60S) * Math.min(1, Math.max(0, (t - 0.004) / tailStart));
      // the tail darkens: a one-pole low-pass closing from about 9 kHz to about 1.5 kHz
      const k = 1 - Math.exp((-2 * Math.PI * (1500 + 7500 * Math.exp(-t / (0.35 * rt60S)))) / sampleRate);
      lp += k * ((rand() * 2 - 1) - lp);
      ir[i] = 0.5 * envelope * lp;
    }
    for (const [delay, gain] of REFLECTIONS) {
      const i = Math.round((delay * (1 + 0.06 * c) + 0.0007 * c) * sampleRate);
      if (i < length) ir[i] += (c % 2 && gain > 0.3 ? -gain : gain) * 0.6;
    }
    let energy = 0;
    for (let i = 0; i < length; i += 1) energy += ir[i] * ir[i];
    const scale = 1 / Math.sqrt(energy || 1);
    for (let i = 0; i < length; i += 1) ir[i] *= scale;
    out.push(ir);
  }
  return out;
}

function checkDistance(m) {
  if (!(Number.isFinite(m) && m >= 0 && m / SPEED_OF_SOUND_M_S <= MAX_DELAY_S)) {
    throw new RangeError(`Square: distance must be 0–${Math.floor(MAX_DELAY_S * SPEED_OF_SOUND_M_S)} m, got ${m}`);
  }
}

function checkWet(w) {
  if (!(Number.isFinite(w) && w >= 0 && w <= 1)) throw new RangeError(`Square: wet must be 0–1, got ${w}`);
}

export class Square {
  // context: a BaseAudioContext (live or offline); enabled: start with the square on.
  constructor(context, { distanceM = 120, wet = 0.35, enabled = false, rt60S = 2.6 } = {}) {
    checkDistance(distanceM);
    checkWet(wet);
    this.context = context;
    this.input = context.createGain();
    this.output = context.createGain();
    this.bypass = context.createGain();
    this.delay = context.createDelay(MAX_DELAY_S);
    this.air = context.createBiquadFilter();
    this.air.type = "lowpass";
    this.air.Q.value = Math.SQRT1_2;
    this.direct = context.createGain();
    this.convolver = context.createConvolver();
    this.convolver.normalize = false;
    const channels = squareImpulse(context.sampleRate, { rt60S });
    const buffer = context.createBuffer(channels.length, channels[0].length, context.sampleRate);
    channels.forEach((data, c) => buffer.copyToChannel(data, c));
    this.convolver.buffer = buffer;
    this.wetGain = context.createGain();

    this.input.connect(this.bypass).connect(this.output);
    this.delay.connect(this.air);
    this.air.connect(this.direct).connect(this.output);
    this.air.connect(this.convolver).connect(this.wetGain).connect(this.output);

    this.distanceM = distanceM;
    this.wet = wet;
    this.enabled = enabled;
    this.routed = false;  // whether input feeds the square's path (not while off: it costs CPU)
    this.unroute = null;
    this.route();
    this.apply(0);
  }

  // Off, the square's path is cut from the input once the glide has faded it out, so that the
  // convolver runs only while it is heard.
  route() {
    clearTimeout(this.unroute);
    if (this.enabled && !this.routed) {
      this.input.connect(this.delay);
      this.routed = true;
    } else if (!this.enabled && this.routed) {
      this.unroute = setTimeout(() => {
        if (!this.enabled && this.routed) { this.input.disconnect(this.delay); this.routed = false; }
      }, 200);
    }
  }

  get delayS() { return this.distanceM / SPEED_OF_SOUND_M_S; }

  // Set every parameter, gliding over `glideS` (0: at once; a glide avoids clicks while a bell
  // rings, and a moving delay glides in pitch as a walking listener would hear).
  apply(glideS = 0.03) {
    const now = this.context.currentTime;
    const set = (param, value) => {
      if (glideS > 0) {
        param.cancelScheduledValues(now);
        param.setValueAtTime(param.value, now);
        param.setTargetAtTime(value, now, glideS / 3);
      } else {
        param.cancelScheduledValues(0);
        param.value = value;
      }
    };
    set(this.delay.delayTime, this.delayS);
    set(this.air.frequency, Math.min(airCutoffHz(this.distanceM), 0.45 * this.context.sampleRate));
    set(this.bypass.gain, this.enabled ? 0 : 1);
    set(this.direct.gain, this.enabled ? directGain(this.distanceM, this.wet) : 0);
    set(this.wetGain.gain, this.enabled ? this.wet : 0);
  }

  setEnabled(on) { this.enabled = Boolean(on); this.route(); this.apply(); }

  setDistance(m) { checkDistance(m); this.distanceM = m; this.apply(0.15); }

  setWet(w) { checkWet(w); this.wet = w; this.apply(); }

  describe() {
    return { enabled: this.enabled, distanceM: this.distanceM, delayS: this.delayS,
      cutoffHz: airCutoffHz(this.distanceM), wet: this.wet, routed: this.routed, active: true,
      directGain: this.enabled ? directGain(this.distanceM, this.wet) : 0 };
  }

  disconnect() { this.output.disconnect(); }
}
