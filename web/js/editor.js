// The curator's page: choose a profile, fork it, edit the instrument and its bells in forms built
// from the profile JSON Schema, watch the edited bell's force curve and free motion against the
// original's as values change, save (versions kept), and apply the profile to the running room.
// docs/editor.md describes it; docs/api.md ("Profiles") the REST routes it uses.
import { api, connect, roomOf } from "./connection.js";
import { SchemaForm, errorsFromServer, formatNumber, getAt, keyOf, validate } from "./schema_form.js";
import { ForceCurveChart, FreeMotionChart, StrikeChart } from "./editor_plots.js";

const CURVE_DEBOUNCE_MS = 150;  // static and free-motion runs while typing (about 15 + 50 ms)
const room = roomOf();
const $ = (id) => document.getElementById(id);

// What the tests (and the screenshot command) read.
const carillon = {
  room, ready: false, profile: null, shipped: false, bell: null, dirty: false,
  curveVersion: 0, strikeVersion: 0, errors: {}, versions: [], applied: null,
  curves: null, strike: null, simulating: 0, message: "",
};
window.carillon = carillon;

let schema = null;
let library = [];  // GET /api/profiles
let stored = null;  // the profile as the server holds it
let draft = null;  // what is being edited
let forms = { instrument: null, defaults: null, bell: null };
let saveErrors = new Map();  // key -> message: the server's refusal of the last save
let simErrors = new Map();  // key -> message: the server's refusal of the last simulation
let generalErrors = [];  // messages naming no field on this page
const charts = {};

// --- documents --------------------------------------------------------------------------------

const clone = (v) => (v === undefined ? undefined : JSON.parse(JSON.stringify(v)));
const isObject = (v) => v !== null && typeof v === "object" && !Array.isArray(v);

function stable(v) {
  if (Array.isArray(v)) return `[${v.map(stable).join(",")}]`;
  if (isObject(v)) {
    return `{${Object.keys(v).filter((k) => v[k] !== undefined).sort()
      .map((k) => `${JSON.stringify(k)}:${stable(v[k])}`).join(",")}}`;
  }
  return JSON.stringify(v);
}

function merge(base, over) {
  const out = { ...base };
  for (const [k, v] of Object.entries(over || {})) {
    out[k] = isObject(v) && isObject(out[k]) ? merge(out[k], v) : v;
  }
  return out;
}

// Set `value` at `path` inside `target`, making the containers on the way; undefined removes
// the value (and the objects left empty by that, except `target` itself).
function setIn(target, path, value) {
  let node = target;
  const trail = [];
  for (let i = 0; i < path.length - 1; i++) {
    const key = path[i];
    if (node[key] === undefined || node[key] === null || typeof node[key] !== "object") {
      if (value === undefined) return;
      node[key] = typeof path[i + 1] === "number" ? [] : {};
    }
    trail.push([node, key]);
    node = node[key];
  }
  const last = path[path.length - 1];
  if (value === undefined) {
    if (Array.isArray(node)) node[last] = null; else delete node[last];
    for (let i = trail.length - 1; i >= 0; i--) {
      const [parent, key] = trail[i];
      const child = parent[key];
      if (isObject(child) && Object.keys(child).length === 0) delete parent[key]; else break;
    }
  } else {
    node[last] = value;
  }
}

const bellEntry = (doc, n) => (doc?.bells || []).find((b) => b.bell === n);

// The changes that turn the stored bell into the edited one, as a partial bell entry for the
// simulation routes: every leaf whose resolved value (defaults, then the bell's own) differs.
// The sound is left out: it does not move the mechanism.
function bellChanges(n) {
  const before = merge(stored.defaults, bellEntry(stored, n));
  const after = merge(draft.defaults, bellEntry(draft, n));
  const diff = (a, b, top) => {
    const out = {};
    for (const k of new Set([...Object.keys(a || {}), ...Object.keys(b || {})])) {
      if (top && (k === "sound" || k === "bell")) continue;
      if (isObject(a?.[k]) && isObject(b?.[k])) {
        const d = diff(a[k], b[k], false);
        if (Object.keys(d).length) out[k] = d;
      } else if (stable(a?.[k]) !== stable(b?.[k])) {
        out[k] = b?.[k] === undefined ? null : b[k];
      }
    }
    return out;
  };
  return diff(before, after, true);
}

// --- errors -----------------------------------------------------------------------------------

function clientErrors() {
  const out = {};
  for (const form of Object.values(forms)) {
    if (form) for (const [k, m] of form.errors) out[k] = m;
  }
  return out;
}

function publishErrors() {
  const server = Object.fromEntries([...saveErrors, ...simErrors]);
  carillon.errors = { ...server, ...clientErrors() };
  for (const form of Object.values(forms)) form?.showServerErrors(server);
  // what names no field shown now: a message in the profile panel (with a way to that bell)
  const shown = new Set(Object.values(forms).flatMap((f) => (f ? [...f.fields.keys()] : [])));
  const list = $("save-errors");
  list.replaceChildren();
  const add = (text, bell) => {
    const item = document.createElement("li");
    item.className = "error-text";
    item.textContent = text;
    if (bell !== undefined) {
      const go = document.createElement("button");
      go.type = "button";
      go.textContent = `show bell ${bell}`;
      go.addEventListener("click", () => selectBell(bell));
      item.append(" ", go);
    }
    list.append(item);
  };
  for (const [key, message] of Object.entries(server)) {
    if (shown.has(key)) continue;
    const m = /^bells\.(\d+)\.(.+)$/.exec(key);
    if (m) add(`bell ${m[1]}: ${m[2]}: ${message}`, Number(m[1]));
    else add(key ? `${key}: ${message}` : message);
  }
  for (const message of generalErrors) add(message);
  updateButtons();
}

function forgetError(key) {
  saveErrors.delete(key);
  simErrors.delete(key);
}

// The schema's complaints about the whole draft, in the page's keys (a bell by its number).
function draftErrors() {
  return validate(schema, schema, draft).map(({ path, message }) => {
    if (path[0] === "bells" && typeof path[1] === "number") {
      const n = draft.bells[path[1]]?.bell;
      if (n !== undefined) return { key: keyOf(["bells", n, ...path.slice(2)]), message };
    }
    return { key: keyOf(path), message };
  });
}

// --- the forms --------------------------------------------------------------------------------

function edited(relPathPrefix, commitKind) {
  return (relPath, value, { commit, changed = true }) => {
    const path = [...relPathPrefix(), ...relPath];
    if (changed) {
      setIn(draft, path, value);
      forgetError(keyOf(displayPath(path)));
    }
    afterEdit(commit, changed, commitKind);
  };
}

// A document path as the page names it: a bell by its number, not its place in the list.
function displayPath(path) {
  if (path[0] === "bells" && typeof path[1] === "number") {
    return ["bells", draft.bells[path[1]]?.bell ?? path[1], ...path.slice(2)];
  }
  return path;
}

function bellIndex(n) { return draft.bells.findIndex((b) => b.bell === n); }

function partialNames() {
  return (draft?.acoustics?.partials || []).map((p) => p?.name)
    .filter((x) => typeof x === "string" && x);
}

let shownPartials = "";

function buildForms() {
  shownPartials = stable(partialNames());
  const defs = schema.$defs || {};
  const mapKeys = (relPath) => (relPath[relPath.length - 1] === "t60_s" ? partialNames() : []);
  forms.instrument = new SchemaForm(schema, schema, {
    prefix: [],
    get: (p) => getAt(draft, p),
    set: edited(() => [], "instrument"),
    skip: (p) => p.length === 1 && ["defaults", "bells", "schema_version"].includes(p[0]),
    readOnly: (p) => p.length === 1 && p[0] === "id",
    onErrors: publishErrors,
  });
  forms.defaults = new SchemaForm(schema, defs.BellPartial, {
    prefix: ["defaults"],
    get: (p) => getAt(draft.defaults, p),
    set: edited(() => ["defaults"], "defaults"),
    skip: (p) => p.length === 1 && ["bell", "note"].includes(p[0]),
    mapKeys,
    onErrors: publishErrors,
  });
  $("instrument-form").replaceChildren(forms.instrument.element);
  $("defaults-form").replaceChildren(forms.defaults.element);
  buildBellForm();
}

function buildBellForm() {
  const n = carillon.bell;
  forms.bell = new SchemaForm(schema, schema.$defs.BellPartial, {
    prefix: ["bells", n],
    get: (p) => getAt(bellEntry(draft, n), p),
    inherited: (p) => getAt(draft.defaults, p),
    set: edited(() => ["bells", bellIndex(n)], "bell"),
    skip: (p) => p.length === 1 && p[0] === "bell",
    mapKeys: (relPath) => (relPath[relPath.length - 1] === "t60_s" ? partialNames() : []),
    onErrors: publishErrors,
  });
  $("bell-form").replaceChildren(forms.bell.element);
  for (const form of Object.values(forms)) form.setDisabled(carillon.shipped);
}

function afterEdit(commit, changed, kind) {
  carillon.dirty = stable(draft) !== stable(stored);
  if (kind === "defaults") forms.bell.refresh();  // inherited values shown there
  if (kind === "instrument" && stable(partialNames()) !== shownPartials) {
    shownPartials = stable(partialNames());  // the t60_s fields are named after the partials
    forms.defaults.render();
    forms.bell.render();
  }
  if (kind === "bell" || kind === "defaults") {
    if (changed) scheduleCurves(CURVE_DEBOUNCE_MS);
    if (commit) scheduleStrike();
  }
  publishErrors();
}

function updateButtons() {
  const errors = Object.keys(carillon.errors).length;
  const editable = !carillon.shipped && draft !== null;
  $("save").disabled = !editable || (!carillon.dirty && !errors);
  $("discard").disabled = !editable || !carillon.dirty;
  $("apply").disabled = draft === null || carillon.dirty;
  $("apply").title = carillon.dirty ? "save first: a room plays the saved profile" : "";
  $("profile-select").disabled = carillon.dirty;
  $("fork").disabled = carillon.dirty;
  $("dirty").textContent = carillon.dirty
    ? `unsaved changes${errors ? `, ${errors} error${errors === 1 ? "" : "s"}` : ""}` : "";
}

// --- profiles ---------------------------------------------------------------------------------

function say(id, text, isError = false) {
  const node = $(id);
  node.textContent = text;
  node.classList.toggle("error-text", isError);
  if (id === "save-status") carillon.message = text;
}

async function loadLibrary() {
  library = await api("/api/profiles");
  const select = $("profile-select");
  select.replaceChildren(...library.map((p) => {
    const option = document.createElement("option");
    option.value = p.id;
    option.textContent = `${p.id} — ${p.name}${p.shipped ? " (shipped)" : ""}`;
    return option;
  }));
  if (carillon.profile) select.value = carillon.profile;
}

async function openProfile(name, { bell } = {}) {
  const doc = await api(`/api/profiles/${encodeURIComponent(name)}`);
  const entry = library.find((p) => p.id === name);
  stored = doc;
  draft = clone(doc);
  carillon.profile = name;
  carillon.shipped = Boolean(entry?.shipped);
  carillon.dirty = false;
  carillon.curves = null;
  carillon.strike = null;
  saveErrors = new Map();
  simErrors = new Map();
  generalErrors = [];
  $("profile-select").value = name;
  $("profile-kind").textContent = carillon.shipped
    ? "shipped: read-only — fork it to edit" : "edited profile";
  $("profile-kind").className = carillon.shipped ? "badge shipped" : "badge edited";
  const numbers = draft.bells.map((b) => b.bell);
  const wanted = bell ?? carillon.bell;
  carillon.bell = numbers.includes(wanted) ? wanted : numbers[0];
  fillBellList();
  buildForms();
  say("save-status", "");
  await loadVersions();
  publishErrors();
  scheduleCurves(0);
  scheduleStrike();
}

function fillBellList() {
  const select = $("bell-select");
  select.replaceChildren(...draft.bells.map((b) => {
    const option = document.createElement("option");
    option.value = String(b.bell);
    const weight = b.weight_kg ?? draft.defaults.weight_kg;
    option.textContent = `bell ${b.bell}${b.note ? ` · ${b.note}` : ""}` +
      `${typeof weight === "number" ? ` · ${formatNumber(weight)} kg` : ""}`;
    return option;
  }));
  select.value = String(carillon.bell);
}

function selectBell(n, how = "") {
  if (!draft || !bellEntry(draft, n)) {
    say("bell-note", `bell ${n} is not in profile ${carillon.profile}`, true);
    return;
  }
  carillon.bell = n;
  $("bell-select").value = String(n);
  say("bell-note", how);
  buildBellForm();
  publishErrors();
  carillon.curves = null;
  carillon.strike = null;
  scheduleCurves(0);
  scheduleStrike();
}

async function fork(event) {
  event.preventDefault();
  const as = $("fork-as").value.trim();
  const title = $("fork-title").value.trim();
  say("fork-error", "");
  const problems = validate(schema, schema.properties.id, as);
  if (!as) { say("fork-error", "give the new profile a name", true); return; }
  if (problems.length) {
    const why = /pattern/.test(problems[0].message)
      ? "is lowercase letters, digits, '-' and '_', starting with a letter or digit"
      : problems[0].message;
    say("fork-error", `a profile name ${why}`, true);
    return;
  }
  const badTitle = title ? validate(schema, schema.properties.name, title) : [];
  if (badTitle.length) { say("fork-error", `the title ${badTitle[0].message}`, true); return; }
  try {
    await api(`/api/profiles/${encodeURIComponent(carillon.profile)}/fork`,
      { method: "POST", body: title ? { as, name: title } : { as } });
  } catch (e) {
    say("fork-error", e.detail ?? e.message, true);
    return;
  }
  $("fork-as").value = "";
  $("fork-title").value = "";
  await loadLibrary();
  await openProfile(as);
  say("save-status", `forked as ${as}`);
}

async function save() {
  if (carillon.shipped || !draft) return;
  const problems = draftErrors();
  const client = clientErrors();
  if (problems.length || Object.keys(client).length) {
    saveErrors = new Map(problems.map((p) => [p.key, p.message]));
    publishErrors();
    const count = new Set([...problems.map((p) => p.key), ...Object.keys(client)]).size;
    say("save-status", `not saved: fix the ${count} error${count === 1 ? "" : "s"} first`, true);
    return;
  }
  say("save-status", "saving…");
  let doc;
  try {
    doc = await api(`/api/profiles/${encodeURIComponent(carillon.profile)}`,
      { method: "PUT", body: draft });
  } catch (e) {
    refused(e, "save-status", "not saved");
    return;
  }
  stored = doc;
  draft = clone(doc);
  carillon.dirty = false;
  saveErrors = new Map();
  generalErrors = [];
  fillBellList();
  buildForms();
  await loadLibrary();
  await loadVersions();
  const latest = carillon.versions[carillon.versions.length - 1];
  say("save-status", `saved at ${new Date().toLocaleTimeString()}` +
    (latest ? ` (the document before is version ${latest.version})` : ""));
  publishErrors();
  scheduleCurves(0);
  scheduleStrike();
}

// A refusal by the server: its errors beside their fields, the detail in `statusId`.
function refused(e, statusId, what) {
  if (e.status === 422) {
    const found = errorsFromServer(e);
    saveErrors = new Map(found.filter((f) => f.key).map((f) => [f.key, f.message]));
    generalErrors = found.filter((f) => !f.key).map((f) => f.message);
  } else {
    generalErrors = [];
  }
  say(statusId, `${what}: ${e.detail ?? e.message}`, true);
  publishErrors();
}

function discard() {
  draft = clone(stored);
  carillon.dirty = false;
  saveErrors = new Map();
  simErrors = new Map();
  generalErrors = [];
  if (!bellEntry(draft, carillon.bell)) carillon.bell = draft.bells[0].bell;
  fillBellList();
  buildForms();
  say("save-status", "changes discarded");
  publishErrors();
  scheduleCurves(0);
  scheduleStrike();
}

async function loadVersions() {
  const name = carillon.profile;
  const versions = await api(`/api/profiles/${encodeURIComponent(name)}/versions`);
  if (name !== carillon.profile) return;
  carillon.versions = versions;
  const entry = library.find((p) => p.id === name);
  const list = $("versions");
  const row = (label, when, bytes, load) => {
    const item = document.createElement("li");
    const text = document.createElement("span");
    text.textContent = `${label} · ${when ? new Date(when).toLocaleString() : "—"}` +
      (bytes ? ` · ${(bytes / 1024).toFixed(1)} kB` : "");
    item.append(text);
    if (load) {
      const button = document.createElement("button");
      button.type = "button";
      button.textContent = "load";
      button.title = "edit this version (save to make it the current one)";
      button.addEventListener("click", load);
      item.append(" ", button);
    }
    return item;
  };
  list.replaceChildren(
    row("current", entry?.updated_at),
    ...versions.slice().reverse().map((v) => {
      const item = row(`version ${v.version}`, v.saved_at, v.bytes, () => loadVersion(v.version));
      item.dataset.version = String(v.version);
      return item;
    }));
  $("versions-note").textContent = versions.length
    ? "each save keeps the document it replaced as the next version"
    : carillon.shipped ? "a shipped profile has no versions" : "no earlier versions yet";
}

async function loadVersion(n) {
  const doc = await api(`/api/profiles/${encodeURIComponent(carillon.profile)}/versions/${n}`);
  draft = { ...clone(doc), id: carillon.profile };
  carillon.dirty = stable(draft) !== stable(stored);
  if (!bellEntry(draft, carillon.bell)) carillon.bell = draft.bells[0].bell;
  fillBellList();
  buildForms();
  say("save-status", `version ${n} loaded: save to make it the current document`);
  publishErrors();
  scheduleCurves(0);
  scheduleStrike();
}

let appliedSinceAsk = false;

async function apply() {
  const name = carillon.profile;
  appliedSinceAsk = false;
  say("apply-status", `applying ${name} to room ${room}…`);
  try {
    const answer = await api(`/api/rooms/${encodeURIComponent(room)}/profile`,
      { method: "POST", body: { profile: name } });
    if (!appliedSinceAsk) {  // the room's profile_applied message says more when it comes
      say("apply-status", `room ${room} took ${answer.profile}` +
        (answer.applied?.how ? ` (${answer.applied.how})` : ""));
    }
  } catch (e) {
    say("apply-status", `not applied: ${e.detail ?? e.message}`, true);
  }
}

function profileApplied(msg) {
  appliedSinceAsk = true;
  carillon.applied = { profile: msg.profile, how: msg.how, t: msg.t };
  const how = { live: "live, without a restart", restarted: "the engine restarted on it",
    stored: "stored: the engine will start on it" }[msg.how] || msg.how;
  say("apply-status", `room ${room} now plays ${msg.profile} — ${how} ` +
    `(${new Date().toLocaleTimeString()})`);
  $("room-profile").textContent = `room ${room} plays ${msg.profile}`;
}

// --- simulations ------------------------------------------------------------------------------

let curveTimer = null;
let curveRun = 0;
let curveAbort = null;
let strikeRun = 0;
let strikeAbort = null;

function simulate(kind, body, signal) {
  return api(`/api/profiles/${encodeURIComponent(carillon.profile)}/simulate/${kind}`,
    { method: "POST", signal,
      body: { bell: carillon.bell, changes: bellChanges(carillon.bell), compare: true, ...body } });
}

function scheduleCurves(delayMs) {
  clearTimeout(curveTimer);
  curveTimer = setTimeout(runCurves, delayMs);
}

function simulationRefused(e, which) {
  if (e.name === "AbortError") return;
  const bellKey = `bells.${carillon.bell}.`;
  if (e.status === 422) {
    const found = errorsFromServer(e);
    simErrors = new Map(found.filter((f) => f.key).map((f) => [f.key, f.message]));
    say("plot-status", `the server refused this bell: ${e.detail}`, true);
  } else {
    say("plot-status", `${which}: ${e.detail ?? e.message}`, true);
  }
  for (const key of simErrors.keys()) if (!key.startsWith(bellKey)) simErrors.delete(key);
  publishErrors();
}

async function runCurves() {
  if (!draft) return;
  const run = ++curveRun;
  curveAbort?.abort();
  const abort = new AbortController();
  curveAbort = abort;
  carillon.simulating += 1;
  try {
    const [statics, free] = await Promise.all([
      simulate("static", {}, abort.signal), simulate("free", {}, abort.signal)]);
    if (run !== curveRun) return;
    charts.force.draw(statics.curve, statics.original.curve);
    charts.free.draw(free, free.original);
    carillon.curves = {
      bell: carillon.bell,
      static: { edited: statics.curve, original: statics.original.curve },
      free: { edited: { t_s: free.t_s, tip_m: free.tip_m },
        original: { t_s: free.original.t_s, tip_m: free.original.tip_m } },
    };
    summary({ row: statics.bells[0], settle: free.settle_s },
      { row: statics.original.bells[0], settle: free.original.settle_s });
    simErrors = new Map();
    say("plot-status", "");
    publishErrors();
    carillon.curveVersion += 1;
  } catch (e) {
    if (run === curveRun) simulationRefused(e, "simulation");
  } finally {
    carillon.simulating -= 1;
  }
}

// The strike response (about 350 ms): when a value is committed, not while it is typed.
async function scheduleStrike() {
  if (!draft) return;
  const run = ++strikeRun;
  strikeAbort?.abort();
  const abort = new AbortController();
  strikeAbort = abort;
  carillon.simulating += 1;
  say("strike-status", "simulating strikes…");
  try {
    const strike = await simulate("strike", {}, abort.signal);
    if (run !== strikeRun) return;
    charts.strike.draw(strike, strike.original);
    carillon.strike = { bell: carillon.bell, edited: strike.threshold_force_n,
      original: strike.original.threshold_force_n };
    setCell("threshold", strike.threshold_force_n, strike.original.threshold_force_n, 2);
    say("strike-status", "");
    carillon.strikeVersion += 1;
  } catch (e) {
    if (run === strikeRun) {
      if (e.name !== "AbortError") say("strike-status", `strike: ${e.detail ?? e.message}`, true);
    }
  } finally {
    carillon.simulating -= 1;
  }
}

function setCell(name, a, b, digits) {
  const fmt = (v) => (typeof v === "number" ? v.toFixed(digits) : "—");
  $(`sum-${name}-edited`).textContent = fmt(a);
  $(`sum-${name}-original`).textContent = fmt(b);
  $(`sum-${name}-edited`).classList.toggle("changed", fmt(a) !== fmt(b));
}

function summary(edit, orig) {
  setCell("hold", edit.row.hold_force_n, orig.row.hold_force_n, 2);
  setCell("break", edit.row.break_force_n, orig.row.break_force_n, 2);
  setCell("settle", edit.settle, orig.settle, 3);
  $("sum-bell").textContent = `bell ${carillon.bell}${edit.row.note ? ` · ${edit.row.note}` : ""}`;
}

// --- the 3D view ------------------------------------------------------------------------------

const VIEW_KEY = "carillon.editor.view3d";

async function showView(on) {
  const box = $("view3d");
  localStorage.setItem(VIEW_KEY, on ? "1" : "0");
  $("toggle-view").textContent = on ? "hide the 3D view" : "show the 3D view";
  if (!on) { box.replaceChildren(); return; }
  const { embedView } = await import("./view3d.js");
  embedView(box, { room, title: "3D view: click a bell to edit it" });
}

// --- start ------------------------------------------------------------------------------------

function connectRoom() {
  const status = $("status");
  const link = connect({
    open: () => { link.send({ type: "subscribe", state: false }); },  // no baton frames needed
    welcome: (m) => {
      status.textContent = `editor · room ${m.room} · ${m.instrument.name}`;
      $("room-profile").textContent = `room ${m.room} plays ${m.instrument.id}`;
    },
    select: (m) => selectBell(m.bell, `bell ${m.bell} selected in the 3D view`),
    profile_applied: profileApplied,
    error: (m) => say("apply-status", `server: ${m.message}`, true),
    closed: (e) => { status.textContent = `disconnected (${e.reason || e.code}) — reconnecting…`; },
  });
  return link;
}

async function start() {
  charts.force = new ForceCurveChart($("chart-force"));
  charts.free = new FreeMotionChart($("chart-free"));
  charts.strike = new StrikeChart($("chart-strike"));
  $("profile-select").addEventListener("change", (e) => openProfile(e.target.value));
  $("bell-select").addEventListener("change", (e) => selectBell(Number(e.target.value)));
  $("fork-form").addEventListener("submit", fork);
  $("save").addEventListener("click", save);
  $("discard").addEventListener("click", discard);
  $("apply").addEventListener("click", apply);
  $("apply").textContent = `Apply to room ${room}`;
  $("toggle-view").addEventListener("click", () => showView(!$("view3d").firstChild));
  connectRoom();
  try {
    [schema] = await Promise.all([api("/api/profiles/schema"), loadLibrary()]);
    let first = library[0]?.id;
    try {
      const here = await api(`/api/rooms/${encodeURIComponent(room)}`);
      if (library.some((p) => p.id === here.profile)) first = here.profile;
    } catch { /* the room's profile is only a starting choice */ }
    if (!first) throw new Error("the server has no profiles");
    await openProfile(first);
    if (localStorage.getItem(VIEW_KEY) === "1") await showView(true);
    carillon.ready = true;
  } catch (e) {
    say("save-status", `the editor could not start: ${e.detail ?? e.message}`, true);
  }
}

start();
