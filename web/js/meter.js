// A level meter on an AnalyserNode: the largest |sample| over the last `windowS` seconds (what
// a page shows in dBFS, and what the tests read to know the sound is not silent).
export class PeakMeter {
  constructor(analyser, windowS) {
    this.analyser = analyser;
    this.windowS = windowS;
    this.data = new Float32Array(analyser.fftSize);
    this.reads = [];  // [s, max |sample|] of recent reads
    this.peak = 0;
    this.max = 0;     // the largest ever read
  }

  // read the analyser now (`nowS`: any clock in seconds); the peak over the window
  read(nowS) {
    this.analyser.getFloatTimeDomainData(this.data);
    let m = 0;
    for (let i = 0; i < this.data.length; i += 1) m = Math.max(m, Math.abs(this.data[i]));
    this.reads.push([nowS, m]);
    while (this.reads.length && this.reads[0][0] < nowS - this.windowS) this.reads.shift();
    this.peak = this.reads.reduce((a, [, p]) => Math.max(a, p), 0);
    this.max = Math.max(this.max, m);
    return this.peak;
  }
}
