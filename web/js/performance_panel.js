// The performer's "Play a MIDI file" panel: the file posted to the room
// (POST /api/rooms/{room}/performances?transpose=N&fold=true, docs/api.md), a Stop button
// (DELETE), what the server answered (the notes outside the instrument) and what the room says
// as the performance plays and ends (the `performance` message).
import { api } from "./connection.js";

// The answer's notes outside the instrument, for people: "8 of 16 notes outside canberra: C3 ×3,
// F3 ×5 dropped" (or "folded up/down to …").
export function outsideText(answer, instrument = "the instrument") {
  const o = answer.outside;
  if (!o || !o.count) return `all ${answer.file_notes} notes are on ${instrument}`;
  const parts = [];
  if (o.dropped.length) {
    parts.push(`${o.dropped.map((d) => `${d.name} ×${d.notes}`).join(", ")} dropped`);
  }
  if (o.folded.length) {
    parts.push(`${o.folded.map((f) => `${f.name} ×${f.notes} → ${f.to_name}`).join(", ")} folded`);
  }
  return `${o.count} of ${answer.file_notes} notes outside ${instrument}: ${parts.join("; ")}`;
}

export function transposeOf(text) {
  const v = Number(text);
  if (!Number.isInteger(v) || v < -48 || v > 48) {
    throw new Error(`transpose must be a whole number of semitones from −48 to 48, not "${text}"`);
  }
  return v;
}

export class PerformancePanel {
  // els: {file, transpose, fold, play, stop, state, outside, error}; room: the room's id;
  // instrumentName(): the instrument's id for the texts
  constructor(els, room, instrumentName = () => "the instrument") {
    this.els = els;
    this.room = room;
    this.instrumentName = instrumentName;
    this.current = null;   // the room's performance message, or the POST's answer
    this.answer = null;    // the latest POST's answer
    this.errors = [];
    els.play.addEventListener("click", () => this.play());
    els.stop.addEventListener("click", () => this.stop());
    this.showButtons();
  }

  url(query = "") {
    return `/api/rooms/${encodeURIComponent(this.room)}/performances${query}`;
  }

  error(text) {
    if (text) this.errors.push(text);
    this.els.error.textContent = text || "";
    this.els.error.hidden = !text;
  }

  showButtons() {
    const playing = this.current && this.current.state === "playing";
    this.els.stop.disabled = !playing;
  }

  async play() {
    this.error(null);
    const file = this.els.file.files && this.els.file.files[0];
    try {
      if (!file) throw new Error("choose a MIDI file first");
      const transpose = transposeOf(this.els.transpose.value);
      const fold = this.els.fold.checked;
      this.els.play.disabled = true;
      const answer = await api(this.url(`?transpose=${transpose}&fold=${fold}`), {
        method: "POST", body: file, headers: { "Content-Type": "audio/midi" },
      });
      this.answer = answer;
      this.els.outside.textContent = outsideText(answer, this.instrumentName());
      if (!this.current || this.current.id !== answer.id) {
        this.show({ ...answer, strokes: answer.notes, played: 0 });
      }
    } catch (e) {
      this.error(`performance: ${e.message}`);
    } finally {
      this.els.play.disabled = false;
    }
  }

  async stop() {
    this.error(null);
    try {
      await api(this.url(), { method: "DELETE" });
    } catch (e) {
      this.error(`stop: ${e.message}`);
    }
  }

  // the room's `performance` message (or the POST's answer until it comes)
  show(m) {
    this.current = m;
    const notes = `${m.strokes} note${m.strokes === 1 ? "" : "s"}, ${m.duration_s.toFixed(1)} s`;
    this.els.state.textContent = m.state === "playing" ? `playing ${m.id} (${notes}, by the ${m.by})`
      : m.state === "finished" ? `${m.id} finished (${notes})`
        : `${m.id} stopped after ${m.played} of ${m.strokes} notes`
          + (m.stopped_by ? ` (by the ${m.stopped_by})` : "");
    this.showButtons();
  }
}
