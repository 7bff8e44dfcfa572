// The sound lab (/static/sound_lab.html?room=ROOM&token=TOKEN, any role's token): audition a
// room's bells through the same AudioWorklet the pages play, and see each strike's modes.
// window.carillon: {ready, voices, sound, strikes, error, modes(bell, v, contact, resting),
// renderOffline({schedule, seconds, sampleRate}) → {samples (base64 little-endian float32),
// wallS, counts}}: the parity test and `carillon bench sound` render through it.
import { BellSound, fetchVoices } from "./bell_sound.js";
import { modesFor, voiceOf } from "./bell_model.js";

const params = new URLSearchParams(location.search);
const room = params.get("room") || "main";
const token = params.get("token") || "";
const $ = (id) => document.getElementById(id);
const state = { ready: false, voices: null, sound: null, strikes: 0, error: null };
window.carillon = state;

function toBase64(floats) {
  const bytes = new Uint8Array(floats.buffer, floats.byteOffset, floats.byteLength);
  let text = "";
  for (let i = 0; i < bytes.length; i += 0x8000) {
    text += String.fromCharCode.apply(null, bytes.subarray(i, i + 0x8000));
  }
  return btoa(text);
}

// Renders strikes offline ({strike, when} in context seconds) through the worklet, mono.
state.renderOffline = async ({ schedule, seconds, sampleRate = 48000, voices = null }) => {
  const context = new OfflineAudioContext(1, Math.ceil(seconds * sampleRate), sampleRate);
  const sound = await BellSound.create({ room, token, context, voices: voices || state.voices,
    schedule, reportEveryS: 0, gain: 1 });
  const started = performance.now();
  const buffer = await context.startRendering();
  const wallS = (performance.now() - started) / 1000;
  sound.close();
  return { samples: toBase64(buffer.getChannelData(0)), wallS, sampleRate };
};

state.modes = (bell, velocity, contact = 0, resting = false, sampleRate = 48000) => {
  const m = modesFor(state.voices, bell, velocity, contact, sampleRate, resting);
  return { freq: [...m.freq], amp: [...m.amp], decay: [...m.decay], names: m.names };
};

function showError(err) {
  state.error = String(err?.message || err);
  $("error").textContent = state.error;
  $("error").hidden = false;
}

function current() {
  const contact = $("contact").value === "" ? 0 : Number($("contact").value);
  return { bell: Number($("bell").value), velocity_m_s: Number($("velocity").value),
    contact_s: contact, resting: $("resting").checked };
}

function drawModes() {
  const s = current();
  const rate = state.sound ? state.sound.context.sampleRate : 48000;
  const m = modesFor(state.voices, s.bell, s.velocity_m_s, s.contact_s, rate, s.resting);
  const voice = voiceOf(state.voices, s.bell);
  $("velocity-out").textContent = `${s.velocity_m_s.toFixed(2)} m/s`;
  $("summary").textContent = `bell ${voice.bell} (${voice.note}), strike note ` +
    `${voice.strike_hz.toFixed(2)} Hz, ${m.names.length} modes at ${rate} Hz; levels in dB ` +
    "of full scale";
  const body = $("modes").tBodies[0];
  body.replaceChildren(...m.names.map((name, i) => {
    const row = document.createElement("tr");
    const cells = [name, m.freq[i].toFixed(2), (20 * Math.log10(m.amp[i])).toFixed(1),
      (Math.log(1000) / m.decay[i]).toFixed(2)];
    for (const text of cells) {
      const td = document.createElement("td");
      td.textContent = text;
      row.append(td);
    }
    return row;
  }));
}

async function strike(event) {
  event.preventDefault();
  $("error").hidden = true;
  try {
    if (!state.sound) {
      state.sound = await BellSound.create({ room, token });
      state.sound.onCounts = (c) => {
        $("ringing").textContent = `${c.strikes} ringing (${c.modes} modes)`;
      };
      drawModes();  // at the context's own sample rate
    }
    await state.sound.resume();
    state.sound.strike({ ...current(), seq: ++state.strikes });
  } catch (err) {
    showError(err);
  }
}

async function start() {
  try {
    state.voices = await fetchVoices(room, token);
  } catch (err) {
    $("status").textContent = `no sound: ${err.message}`;
    showError(err);
    return;
  }
  const select = $("bell");
  for (const b of state.voices.bells) {
    const option = document.createElement("option");
    option.value = String(b.bell);
    option.textContent = `${b.bell} · ${b.note} · ${b.strike_hz.toFixed(1)} Hz`;
    select.append(option);
  }
  for (const id of ["bell", "velocity", "contact", "resting"]) $(id).addEventListener("input", drawModes);
  $("strike-form").addEventListener("submit", strike);
  $("silence").addEventListener("click", () => state.sound?.silence());
  drawModes();
  $("status").textContent = `room ${room}: ${state.voices.name}, ${state.voices.bells.length} bells`;
  state.ready = true;
}

start();
