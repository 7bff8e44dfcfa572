// Engine-time scheduling through an adaptive jitter buffer. Pure: no DOM, no audio, no clock of
// its own; every time is passed in (seconds), so it can be tested with synthetic arrivals.
//
// A strike's onset is at engine time t. The page's clock estimate maps it to local time
// (performance.now() seconds): onset = clock.toLocal(t). It arrives at local time `arrival`,
// `lateness` = arrival − onset later (network, server, the engine sending it once the clapper
// has left the bell). It is played at onset + delay, the buffer's delay.
//
// - The delay follows a high percentile of the last `window` latenesses plus a margin, clamped
//   to [minDelayS, maxDelayS].
// - Within a phrase the mapping engine time → local time is frozen (at = t + base), so the
//   intervals between strikes are exactly the engine's, whatever the jitter below the delay and
//   whatever small re-estimates of the clock happen meanwhile.
// - A phrase starts after a silence of `phraseGapS` (engine time) or when the engine's time goes
//   back (a restarted engine). Only there may the delay change: it rises to its target at once,
//   and falls by `shrinkShare` of its excess over the target, at least `shrinkStepS`, per phrase
//   (gradually, so that a calm spell does not leave the next burst of jitter uncovered).
// - A strike arriving later than the buffer is played at once and counted `late`; the delay
//   then rises at once to cover it (the rhythm is already broken at that strike) and the phrase
//   is re-anchored there. One later than `staleS` is not played at all (counted late and stale):
//   a bell sounding seconds after its time is worse than a missing one.
// - If the frozen mapping and the clock's present estimate part by more than `maxSlipS` (the
//   engine's clock drifting against this one), the phrase is re-anchored at that strike.

export const DEFAULTS = Object.freeze({
  minDelayS: 0.04,     // the least delay the buffer keeps
  maxDelayS: 0.4,      // the most
  startDelayS: 0.12,   // before anything has been observed
  marginS: 0.015,      // added to the percentile
  percentile: 0.95,    // of the recent latenesses
  window: 64,          // how many recent latenesses are kept
  phraseGapS: 0.6,     // a silence this long (engine s) ends a phrase
  shrinkShare: 0.25,   // per phrase, the delay falls by this share of its excess over target
  shrinkStepS: 0.01,   // or by this much, whichever is more (but never below the target)
  staleS: 2.0,         // later than this: not played
  maxSlipS: 0.025,     // re-anchor a phrase when the clock estimate moved this far
});

function need(name, value, test, what) {
  if (typeof value !== "number" || !Number.isFinite(value) || !test(value)) {
    throw new RangeError(`JitterBuffer: ${name} must be ${what}, got ${JSON.stringify(value)}`);
  }
}

function checkOptions(o) {
  const unknown = Object.keys(o).filter((k) => !(k in DEFAULTS));
  if (unknown.length) throw new RangeError(`JitterBuffer: unknown option(s) ${unknown.join(", ")}`);
  const all = { ...DEFAULTS, ...o };
  for (const k of ["minDelayS", "marginS", "shrinkStepS", "maxSlipS"]) {
    need(k, all[k], (v) => v >= 0, "a number ≥ 0");
  }
  for (const k of ["phraseGapS", "staleS"]) need(k, all[k], (v) => v > 0, "a number > 0");
  need("maxDelayS", all.maxDelayS, (v) => v >= all.minDelayS, `a number ≥ minDelayS (${all.minDelayS})`);
  need("startDelayS", all.startDelayS, (v) => v >= all.minDelayS && v <= all.maxDelayS,
    `a number within [minDelayS, maxDelayS] = [${all.minDelayS}, ${all.maxDelayS}]`);
  need("percentile", all.percentile, (v) => v > 0 && v <= 1, "a number in (0, 1]");
  need("shrinkShare", all.shrinkShare, (v) => v >= 0 && v <= 1, "a number in [0, 1]");
  need("window", all.window, (v) => Number.isInteger(v) && v >= 1, "an integer ≥ 1");
  return all;
}

// The value at fraction p (0..1] of the sorted values (nearest rank).
export function percentileOf(values, p) {
  if (!values.length) return null;
  const sorted = [...values].sort((a, b) => a - b);
  return sorted[Math.min(sorted.length - 1, Math.max(0, Math.ceil(p * sorted.length) - 1))];
}

export class JitterBuffer {
  constructor(options = {}) {
    this.options = Object.freeze(checkOptions(options));
    this.delayS = this.options.startDelayS;
    this.latenesses = [];     // the last `window` observed latenesses (s)
    this.base = null;         // within a phrase: local play time = t + base
    this.lastT = null;        // engine time of the latest strike placed in the phrase
    this.counts = { placed: 0, late: 0, stale: 0, phrases: 0, slips: 0, unsynced: 0, backlog: 0 };
  }

  // Where the delay is heading: the percentile of recent latenesses plus the margin, clamped.
  get targetS() {
    const o = this.options;
    const p = percentileOf(this.latenesses, o.percentile);
    if (p === null) return this.delayS;
    return Math.min(o.maxDelayS, Math.max(o.minDelayS, p + o.marginS));
  }

  // A live strike: onset at engine time `t`, arrived at local `arrivalS`, `onsetS` the clock's
  // present mapping of t to local time (null while the clock is not known yet). Returns
  // {atS (local time to play), play, late, stale, latenessS, delayS, phraseStart, reanchored
  // (the mapping t → local changed at this strike), synced}.
  place(t, arrivalS, onsetS) {
    need("t", t, () => true, "a finite number (engine s)");
    need("arrivalS", arrivalS, () => true, "a finite number (local s)");
    const o = this.options;
    this.counts.placed += 1;
    if (onsetS === null || onsetS === undefined) {  // no clock yet: the delay after arrival
      this.base = null;  // and the next strike with a clock starts a phrase
      this.counts.unsynced += 1;
      return { atS: arrivalS + this.delayS, play: true, late: false, stale: false,
        latenessS: null, delayS: this.delayS, phraseStart: false, reanchored: true,
        synced: false };
    }
    need("onsetS", onsetS, () => true, "a finite number (local s) or null");
    const latenessS = arrivalS - onsetS;
    this.latenesses.push(latenessS);
    if (this.latenesses.length > o.window) this.latenesses.shift();

    const phraseStart = this.base === null || this.lastT === null ||
      t - this.lastT >= o.phraseGapS || t < this.lastT - o.phraseGapS;
    let reanchored = phraseStart;
    if (phraseStart) {
      const target = this.targetS;
      const fall = Math.max(o.shrinkStepS, o.shrinkShare * (this.delayS - target));
      this.delayS = target >= this.delayS ? target : Math.max(target, this.delayS - fall);
      this.base = onsetS + this.delayS - t;
      this.counts.phrases += 1;
    } else if (Math.abs((t + this.base) - (onsetS + this.delayS)) > o.maxSlipS) {
      this.base = onsetS + this.delayS - t;  // the clocks drifted apart: re-anchor, same delay
      this.counts.slips += 1;
      reanchored = true;
    }
    this.lastT = phraseStart ? t : Math.max(this.lastT, t);

    let atS = t + this.base;
    let late = false;
    let stale = false;
    if (atS < arrivalS) {  // later than the buffer: at once, and cover such lateness from now on
      late = true;
      stale = latenessS > o.staleS;
      this.counts.late += 1;
      if (stale) this.counts.stale += 1;
      atS = arrivalS;
      this.delayS = Math.min(o.maxDelayS, Math.max(this.targetS, latenessS + o.marginS));
      this.base = onsetS + this.delayS - t;
    }
    return { atS, play: !stale, late, stale, latenessS, delayS: this.delayS, phraseStart,
      reanchored: reanchored || late, synced: true };
  }

  // A strike from a resync's backlog: played only if its time is still to come, never observed
  // (its lateness is the outage's, not the network's). Returns {atS, play}.
  placeBacklog(t, arrivalS, onsetS) {
    need("t", t, () => true, "a finite number (engine s)");
    need("arrivalS", arrivalS, () => true, "a finite number (local s)");
    this.counts.backlog += 1;
    if (onsetS === null || onsetS === undefined) return { atS: arrivalS, play: false };
    need("onsetS", onsetS, () => true, "a finite number (local s) or null");
    const inPhrase = this.base !== null && this.lastT !== null &&
      Math.abs(t - this.lastT) < this.options.phraseGapS;
    const atS = inPhrase ? t + this.base : onsetS + this.delayS;
    const play = atS >= arrivalS;
    if (play && inPhrase) this.lastT = Math.max(this.lastT, t);
    return { atS, play };
  }

  stats() {
    return {
      delayS: this.delayS, targetS: this.targetS, ...this.counts,
      latenessP50S: percentileOf(this.latenesses, 0.5),
      latenessP95S: percentileOf(this.latenesses, 0.95),
    };
  }
}

// Local time (performance.now() seconds) to AudioContext time, through a stamp of the two
// clocks at one moment: {contextTime (s), performanceTime (ms)}, as
// AudioContext.getOutputTimestamp() gives (the sample at the speaker now), or a measured
// {currentTime, performance.now()} pair.
export function toAudioTime(localS, stamp) {
  return stamp.contextTime + (localS - stamp.performanceTime / 1000);
}
