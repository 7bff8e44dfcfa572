// Forms from a JSON Schema (the profile's, GET /api/profiles/schema), and validation against it.
//
// The pure part (no DOM): deref, unwrap, validate, parseText, unitOf, labelOf, formatNumber,
// keyOf, errorsFromServer. The DOM part: SchemaForm builds one field per scalar of a schema node
// (objects as fieldsets, enums as selects, arrays with add/remove), checks each value as it is
// typed and shows the error beside its field; only a valid value is handed on (options.set).
//
// Supported keywords: $ref (to "#/..."), anyOf (X or null is shown as an optional X), type,
// const, enum, minimum, maximum, exclusiveMinimum, exclusiveMaximum, minLength, maxLength,
// pattern, required, properties, additionalProperties, items, prefixItems, minItems, maxItems.

// --- the schema ---------------------------------------------------------------------------------

function lookup(root, ref) {
  if (typeof ref !== "string" || !ref.startsWith("#")) throw new Error(`unsupported $ref ${ref}`);
  const parts = ref.slice(1).split("/").filter(Boolean)
    .map((p) => decodeURIComponent(p).replace(/~1/g, "/").replace(/~0/g, "~"));
  const found = parts.reduce((node, key) => (node == null ? undefined : node[key]), root);
  if (found === undefined) throw new Error(`$ref ${ref} names nothing in the schema`);
  return found;
}

// The node with its $ref followed (the referring node's own title/description kept).
export function deref(root, node) {
  let seen = 0;
  while (node && typeof node === "object" && node.$ref) {
    if (++seen > 32) throw new Error(`$ref ${node.$ref} loops`);
    const { $ref, ...own } = node;
    node = { ...lookup(root, $ref), ...own };
  }
  return node || {};
}

// {node, nullable}: "X or null" (anyOf [X, {type: null}]) seen as an optional X. The outer
// node's title, description and default are kept.
export function unwrap(root, node) {
  node = deref(root, node);
  if (Array.isArray(node.anyOf)) {
    const { anyOf, ...outer } = node;
    const branches = anyOf.map((b) => deref(root, b));
    const rest = branches.filter((b) => b.type !== "null");
    const nullable = rest.length < branches.length;
    if (rest.length === 1) return { node: { ...rest[0], ...outer }, nullable };
    return { node: { ...outer, anyOf: rest }, nullable };
  }
  if (Array.isArray(node.type) && node.type.includes("null")) {
    const types = node.type.filter((t) => t !== "null");
    return { node: { ...node, type: types.length === 1 ? types[0] : types }, nullable: true };
  }
  return { node, nullable: node.type === "null" };
}

// --- validation -------------------------------------------------------------------------------

const isObject = (v) => v !== null && typeof v === "object" && !Array.isArray(v);

function typeOk(type, value) {
  switch (type) {
    case "null": return value === null;
    case "boolean": return typeof value === "boolean";
    case "integer": return typeof value === "number" && Number.isInteger(value);
    case "number": return typeof value === "number" && Number.isFinite(value);
    case "string": return typeof value === "string";
    case "array": return Array.isArray(value);
    case "object": return isObject(value);
    default: return true;
  }
}

const TYPE_WORDS = {
  null: "empty", boolean: "true or false", integer: "a whole number", number: "a number",
  string: "text", array: "a list", object: "a group of values",
};

const show = (v) => (typeof v === "string" ? JSON.stringify(v) : String(v));

// Every way `value` breaks schema `node`: [{path: [...], message}] (path inside `value`);
// [] when it is valid. `root` is the whole schema (for $ref).
export function validate(root, node, value, path = []) {
  node = deref(root, node);
  if (node === true || (isObject(node) && Object.keys(node).length === 0)) return [];
  if (node === false) return [{ path, message: "no value is allowed here" }];
  if (Array.isArray(node.anyOf)) {
    const tries = node.anyOf.map((b) => validate(root, b, value, path));
    if (tries.some((t) => t.length === 0)) return [];
    const real = node.anyOf.map((b) => deref(root, b)).map((b, i) => [b, tries[i]])
      .filter(([b]) => b.type !== "null");
    if (real.length === 1) return real[0][1];  // "X or null": X's own complaint
    return [{ path, message: "does not match any of the allowed forms" }];
  }
  if ("const" in node && value !== node.const) return [{ path, message: `must be ${show(node.const)}` }];
  if (Array.isArray(node.enum) && !node.enum.some((e) => e === value)) {
    return [{ path, message: `must be one of ${node.enum.map(show).join(", ")}` }];
  }
  if (node.type !== undefined) {
    const types = Array.isArray(node.type) ? node.type : [node.type];
    if (!types.some((t) => typeOk(t, value))) {
      const got = typeof value === "number" && !Number.isFinite(value) ? "not a finite number" : "";
      return [{ path, message: got || `must be ${types.map((t) => TYPE_WORDS[t] || t).join(" or ")}` }];
    }
  }
  const errors = [];
  const fail = (message) => errors.push({ path, message });
  if (typeof value === "number") {
    if (node.minimum !== undefined && value < node.minimum) fail(`must be at least ${node.minimum}`);
    if (node.exclusiveMinimum !== undefined && value <= node.exclusiveMinimum) {
      fail(`must be greater than ${node.exclusiveMinimum}`);
    }
    if (node.maximum !== undefined && value > node.maximum) fail(`must be at most ${node.maximum}`);
    if (node.exclusiveMaximum !== undefined && value >= node.exclusiveMaximum) {
      fail(`must be less than ${node.exclusiveMaximum}`);
    }
  }
  if (typeof value === "string") {
    const length = [...value].length;
    if (node.minLength !== undefined && length < node.minLength) {
      fail(node.minLength === 1 ? "must not be empty" : `must have at least ${node.minLength} characters`);
    }
    if (node.maxLength !== undefined && length > node.maxLength) {
      fail(`must have at most ${node.maxLength} characters`);
    }
    if (node.pattern !== undefined && !new RegExp(node.pattern, "u").test(value)) {
      fail(`must match the pattern ${node.pattern}`);
    }
  }
  if (Array.isArray(value)) {
    if (node.minItems !== undefined && value.length < node.minItems) {
      fail(`must have at least ${node.minItems} item${node.minItems === 1 ? "" : "s"}`);
    }
    if (node.maxItems !== undefined && value.length > node.maxItems) {
      fail(`must have at most ${node.maxItems} item${node.maxItems === 1 ? "" : "s"}`);
    }
    const prefix = Array.isArray(node.prefixItems) ? node.prefixItems : [];
    value.forEach((item, i) => {
      const itemNode = i < prefix.length ? prefix[i] : node.items;
      if (itemNode !== undefined) errors.push(...validate(root, itemNode, item, [...path, i]));
    });
  }
  if (isObject(value)) {
    for (const key of node.required || []) {
      if (value[key] === undefined) errors.push({ path: [...path, key], message: "a value is required" });
    }
    const props = node.properties || {};
    for (const [key, item] of Object.entries(value)) {
      if (item === undefined) continue;
      if (key in props) errors.push(...validate(root, props[key], item, [...path, key]));
      else if (node.additionalProperties === false) {
        errors.push({ path: [...path, key], message: `${show(key)} is not a field here` });
      } else if (isObject(node.additionalProperties)) {
        errors.push(...validate(root, node.additionalProperties, item, [...path, key]));
      }
    }
  }
  return errors;
}

// --- typed text -------------------------------------------------------------------------------

const NUMBER_TEXT = /^[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?$/;

// What a field's text means for scalar schema `node`: {value} (undefined: left empty, the field
// is unset) or {error}. `required`: an empty field is an error rather than unset.
export function parseText(root, node, text, { required = false } = {}) {
  const { node: inner } = unwrap(root, node);
  const types = Array.isArray(inner.type) ? inner.type : [inner.type];
  const trimmed = String(text ?? "").trim();
  if (trimmed === "") {
    if (required) return { error: "a value is required" };
    return { value: undefined };
  }
  let value;
  if (types.includes("number") || types.includes("integer")) {
    if (!NUMBER_TEXT.test(trimmed)) return { error: `${show(trimmed)} is not a number` };
    value = Number(trimmed);
    if (!Number.isFinite(value)) return { error: `${trimmed} is too large` };
    if (!types.includes("number") && !Number.isInteger(value)) return { error: "must be a whole number" };
  } else if (types.includes("boolean")) {
    if (trimmed !== "true" && trimmed !== "false") return { error: "must be true or false" };
    value = trimmed === "true";
  } else {
    value = String(text);
  }
  const errors = validate(root, node, value);
  return errors.length ? { error: errors[0].message } : { value };
}

// --- labels, units, numbers -------------------------------------------------------------------

// Property-name endings that are SI units (the profile's naming rule), longest first.
const UNITS = [
  ["n_s_per_m", "N·s/m"], ["db_per_octave", "dB/octave"], ["n_per_rad", "N/rad"],
  ["n_per_m", "N/m"], ["s_per_m", "s/m"], ["kg_m2", "kg·m²"], ["kg_m", "kg·m"], ["m_s", "m/s"],
  ["semitones", "semitones"], ["kg", "kg"], ["rad", "rad"], ["db", "dB"], ["hz", "Hz"],
  ["m", "m"], ["n", "N"], ["s", "s"],
];

// {unit, stem}: the unit a property name ends with ("preload_n" -> N), and the name without it.
export function unitOf(name) {
  const text = String(name);
  for (const [suffix, unit] of UNITS) {
    if (text.endsWith(`_${suffix}`) && text.length > suffix.length + 1) {
      return { unit, stem: text.slice(0, -suffix.length - 1), words: suffix.split("_").length };
    }
  }
  return { unit: "", stem: text, words: 0 };
}

const capital = (s) => s.charAt(0).toUpperCase() + s.slice(1);

// The field's label: the schema's title without its unit words ("Stiffness N Per M" ->
// "Stiffness"), or the property name in words.
export function labelOf(name, node = {}) {
  const { stem, words } = unitOf(name);
  if (typeof node.title === "string" && node.title) {
    const parts = node.title.split(/\s+/);
    const kept = words && parts.length > words ? parts.slice(0, -words) : parts;
    return kept.map((p, i) => (i ? p.toLowerCase() : p)).join(" ");
  }
  return capital(String(stem).replace(/_/g, " "));
}

// A number as a field shows it: the shortest text that reads back as the same number (a value
// shown rounded would change when typed back).
export function formatNumber(v) {
  if (v === undefined || v === null) return "";
  return String(v);
}

// A path as one key: ["bells", 4, "spring", "preload_n"] -> "bells.4.spring.preload_n".
export const keyOf = (path) => path.map(String).join(".");

// The server's refusal (an Error from api(): .status, .detail, and .errors when the response
// had them) as [{key, message}] in the editor's keys: a bell's field ["bell", 4, ...] is
// "bells.4...." (4 is the bell number); a request's own field ["body", ...] keeps its path
// inside the body. Without `errors`, the detail's "bell N: a.b: message" parts are read.
export function errorsFromServer(error) {
  let list = Array.isArray(error?.errors) ? error.errors : null;
  if (!list && typeof error?.detail === "string") {
    // "; " separates the errors, but a message may hold one too: a part that names no field
    // continues the part before it
    const parts = [];
    for (const part of error.detail.split("; ")) {
      if (parts.length && !/^(?:[^:\s]+|bell [^:]+): /.test(part)) parts[parts.length - 1] += `; ${part}`;
      else parts.push(part);
    }
    list = parts.map((part) => {
      const rest = part.replace(/^[a-z0-9][a-z0-9_-]*: (?=.*: )/, "");
      const bell = /^bell (\d+): ([^:\s]+): /.exec(rest);
      const field = /^([^:\s]+): /.exec(rest);
      const split = (p) => p.split(".").map((x) => (/^\d+$/.test(x) ? Number(x) : x));
      if (bell) return { loc: ["bell", Number(bell[1]), ...split(bell[2])], msg: rest };
      if (field) return { loc: split(field[1]), msg: rest };
      return { loc: [], msg: rest };
    });
  }
  if (!list) return [{ key: "", message: String(error?.message ?? error) }];
  return list.map(({ loc = [], msg = "" }) => {
    let path = Array.isArray(loc) ? loc : [];
    if (path[0] === "bell") path = ["bells", ...path.slice(1)];
    else if (path[0] === "body") path = path.slice(1);
    // the message without the "bell 4: spring.preload_n: " it begins with (the field says it)
    let message = String(msg).replace(/^bell [^:]+: /, "");
    const dotted = keyOf(path[0] === "bells" ? path.slice(2) : path);
    if (dotted && message.startsWith(`${dotted}: `)) message = message.slice(dotted.length + 2);
    return { key: keyOf(path), message: message || String(msg) };
  });
}

// --- the form ---------------------------------------------------------------------------------

const el = (tag, attrs = {}, ...children) => {
  const node = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) {
    if (v === undefined || v === null || v === false) continue;
    if (k === "class") node.className = v;
    else if (k === "text") node.textContent = v;
    else if (k.startsWith("on")) node.addEventListener(k.slice(2), v);
    else node.setAttribute(k, v === true ? "" : v);
  }
  node.append(...children.filter((c) => c !== null && c !== undefined));
  return node;
};

const getAt = (value, path) => path.reduce((v, k) => (v == null ? undefined : v[k]), value);

function scalarType(node) {
  const types = Array.isArray(node.type) ? node.type : [node.type];
  return types.find((t) => ["number", "integer", "string", "boolean"].includes(t));
}

// One form over one schema node.
//   options.prefix: the path of the node in the document (keys of fields and errors)
//   options.get(relPath): the value now (undefined: unset)
//   options.inherited(relPath): the value an unset field falls back to (shown greyed), or undefined
//   options.set(relPath, value, {commit, changed}): a valid value typed (undefined: unset it);
//     commit is true on the change event (the field left or Enter), false while typing; changed
//     is false for a commit of the value already set
//   options.mapKeys(relPath, node): the keys to offer for an object of additionalProperties
//   options.skip(relPath): leave this property out
//   options.readOnly(relPath): show it without letting it change
//   options.onErrors(): the client errors changed
export class SchemaForm {
  constructor(root, node, options = {}) {
    this.root = root;
    this.node = node;
    this.options = { prefix: [], get: () => undefined, inherited: () => undefined,
      set: () => {}, mapKeys: () => [], skip: () => false, readOnly: () => false,
      onErrors: () => {}, ...options };
    this.errors = new Map();  // key -> message, as typed here
    this.serverErrors = new Map();  // key -> message, from the server
    this.fields = new Map();  // key -> {input, error, relPath, node, refresh}
    this.element = el("div", { class: "schema-form" });
    this.disabled = false;
    this.render();
  }

  key(relPath) { return keyOf([...this.options.prefix, ...relPath]); }

  render() {
    this.fields.clear();
    const had = this.errors.size;
    this.errors.clear();
    this.redrawArray = new Map();
    this.element.replaceChildren(...this.build([], this.node, { top: true }));
    this.applyDisabled();
    this.showServerErrors(this.serverErrors);
    if (had) this.options.onErrors();
  }

  // DOM nodes for the node at relPath.
  build(relPath, schemaNode, { top = false, required = false, name } = {}) {
    const { node, nullable } = unwrap(this.root, schemaNode);
    const propName = name ?? relPath[relPath.length - 1] ?? "";
    if (node.type === "object" || node.properties) {
      return [this.buildObject(relPath, node, top, propName)];
    }
    if (node.type === "array") return [this.buildArray(relPath, node, propName)];
    if ("const" in node) return [];  // nothing to choose
    return [this.buildScalar(relPath, node, { nullable, required, name: propName })];
  }

  buildObject(relPath, node, top, propName) {
    const children = [];
    const required = new Set(node.required || []);
    for (const [key, child] of Object.entries(node.properties || {})) {
      const path = [...relPath, key];
      if (this.options.skip(path)) continue;
      children.push(...this.build(path, child, { required: required.has(key) }));
    }
    if (isObject(node.additionalProperties)) {
      const present = Object.keys(this.options.get(relPath) || {});
      const inherited = Object.keys(this.options.inherited(relPath) || {});
      const keys = [...new Set([...this.options.mapKeys(relPath, node), ...present, ...inherited])];
      const { unit } = unitOf(propName);
      for (const key of keys) {
        children.push(...this.build([...relPath, key], { ...node.additionalProperties, unit },
          { name: key }));
      }
      if (!keys.length) children.push(el("p", { class: "help", text: "nothing to set here" }));
    }
    if (top) return el("div", { class: "group top" }, ...children);
    const desc = deref(this.root, node).description;
    return el("fieldset", { class: "group", "data-path": this.key(relPath) },
      el("legend", { text: labelOf(propName, {}), title: desc }),
      desc ? el("p", { class: "help", text: desc }) : null, ...children);
  }

  buildArray(relPath, node, propName) {
    const box = el("fieldset", { class: "group array", "data-path": this.key(relPath) });
    const draw = () => {
      for (const k of [...this.fields.keys()]) {
        if (k.startsWith(`${this.key(relPath)}.`)) { this.fields.delete(k); this.errors.delete(k); }
      }
      const items = this.options.get(relPath) || [];
      const prefix = Array.isArray(node.prefixItems) ? node.prefixItems : [];
      const fixed = prefix.length > 0 && node.items === undefined;
      const remove = (i) => (fixed ? null : el("button", { type: "button", class: "remove",
        title: "remove this item", "data-remove": this.key([...relPath, i]), text: "✕",
        onclick: () => this.setArray(relPath, items.filter((__, j) => j !== i), draw) }));
      const columns = this.tableColumns(node.items);
      let body;
      if (columns && !fixed) {
        // objects of scalars (the partials): a table, one row per item
        const required = new Set(unwrap(this.root, node.items).node.required || []);
        const head = el("tr", {}, ...columns.map(([k, c]) => {
          const unit = unitOf(k).unit;
          return el("th", { scope: "col", title: c.description,
            text: `${labelOf(k, c)}${unit ? ` (${unit})` : ""}` });
        }), el("th"));
        const rows = items.map((_, i) => el("tr", { class: "entry" },
          ...columns.map(([k, c, nullable]) => el("td", {}, this.buildScalar([...relPath, i, k], c,
            { nullable, required: required.has(k), name: k }))),
          el("td", {}, remove(i))));
        body = [el("div", { class: "table-wrap" },
          el("table", { class: "items" }, el("thead", {}, head), el("tbody", {}, ...rows)))];
      } else {
        body = items.map((_, i) => {
          const itemNode = i < prefix.length ? prefix[i] : node.items;
          const inner = unwrap(this.root, itemNode).node;
          return el("div", { class: inner.type === "object" ? "item object" : "item" },
            ...this.buildItem([...relPath, i], itemNode, `${i + 1}`), remove(i));
        });
      }
      const legendText = labelOf(propName, node);
      const add = fixed || (node.maxItems !== undefined && items.length >= node.maxItems) ? null
        : el("button", { type: "button", class: "add", "data-add": this.key(relPath),
          text: `add ${legendText.toLowerCase().replace(/s$/, "")}`,
          onclick: () => this.setArray(relPath, [...items, this.blank(node.items)], draw) });
      const parts = [el("legend", { text: legendText, title: node.description }),
        node.description ? el("p", { class: "help", text: node.description }) : null,
        ...body, add];
      box.replaceChildren(...parts.filter(Boolean));
      this.applyDisabled();
    };
    this.redrawArray.set(this.key(relPath), draw);
    draw();
    return box;
  }

  // [[name, scalar schema, nullable]] when items are objects of scalars only, else null.
  tableColumns(itemNode) {
    if (!itemNode) return null;
    const { node } = unwrap(this.root, itemNode);
    if (node.type !== "object" || !node.properties) return null;
    const columns = Object.entries(node.properties).map(([k, c]) => {
      const { node: inner, nullable } = unwrap(this.root, c);
      return [k, inner, nullable];
    });
    const scalar = (c) => ["number", "integer", "string", "boolean"].includes(scalarType(c)) &&
      c.type !== "object" && c.type !== "array";
    return columns.every(([, c]) => scalar(c)) ? columns : null;
  }

  buildItem(path, itemNode, name) {
    const { node } = unwrap(this.root, itemNode);
    if (node.type === "array" && Array.isArray(node.prefixItems)) {
      // a tuple: its members side by side
      return node.prefixItems.map((p, j) => this.buildScalar([...path, j], unwrap(this.root, p).node,
        { nullable: false, required: true, name: j === 0 ? name : "" }));
    }
    if (node.type === "object") {
      const required = new Set(node.required || []);
      return Object.entries(node.properties || {}).map(([k, child]) => this.build([...path, k], child,
        { required: required.has(k) })).flat();
    }
    return [this.buildScalar(path, node, { nullable: false, required: true, name })];
  }

  // A new item of an array: empty, its required fields to be filled in.
  blank(itemNode) {
    const { node } = unwrap(this.root, itemNode || {});
    if (node.type === "object") return {};
    if (node.type === "array") return [];
    if (node.type === "string") return "";
    return null;
  }

  setArray(relPath, items, draw) {
    this.options.set(relPath, items, { commit: true, changed: true });
    draw();
    this.options.onErrors();
  }

  buildScalar(relPath, node, { nullable, required, name }) {
    const key = this.key(relPath);
    const type = scalarType(node) || "string";
    const { unit: nameUnit } = unitOf(name);
    const unit = node.unit || nameUnit;
    const readOnly = this.options.readOnly(relPath);
    const label = el("label", { for: `f-${key}`, text: labelOf(name, node), title: node.description });
    let input;
    if (Array.isArray(node.enum) || type === "boolean") {
      const choices = Array.isArray(node.enum) ? node.enum : [true, false];
      input = el("select", { id: `f-${key}`, name: key },
        required ? null : el("option", { value: "", text: "—" }),
        ...choices.map((c) => el("option", { value: JSON.stringify(c), text: String(c) })));
    } else {
      input = el("input", { id: `f-${key}`, name: key, type: "text", autocomplete: "off",
        spellcheck: "false", inputmode: type === "string" ? undefined : "decimal" });
    }
    if (readOnly) input.readOnly = true;
    const error = el("span", { class: "error-text", "data-error-for": key, role: "alert" });
    const hint = el("span", { class: "hint" });
    const reset = el("button", { type: "button", class: "reset", title: "unset: use the default",
      text: "↺", hidden: true });
    const wide = type === "string" && input.tagName === "INPUT";
    const wrap = el("div", { class: wide ? "field text" : "field", "data-path": key },
      label, input, el("span", { class: "unit", text: unit }), reset, hint, error,
      node.description ? el("small", { class: "help", text: node.description }) : null);
    const field = { input, error, relPath, node, wrap };
    const parse = () => {
      if (input.tagName === "SELECT") {
        return input.value === "" ? { value: undefined } : { value: JSON.parse(input.value) };
      }
      return parseText(this.root, node, input.value, { required });
    };
    const shown = (value) => {
      if (value === undefined || value === null) return "";
      if (input.tagName === "SELECT") return JSON.stringify(value);
      return typeof value === "number" ? formatNumber(value) : String(value);
    };
    field.refresh = (force = false) => {
      const own = this.options.get(relPath);
      const fallback = this.options.inherited(relPath);
      const inherited = own === undefined && fallback !== undefined;
      if (force || (document.activeElement !== input && !this.errors.has(key))) {
        if (input.tagName === "SELECT") {
          input.value = shown(own);
          const blank = input.querySelector('option[value=""]');
          if (blank) blank.textContent = fallback !== undefined ? `— (default: ${fallback})` : "—";
        } else {
          input.value = shown(own);
          const standard = node.default !== undefined && node.default !== null ? shown(node.default) : "";
          input.placeholder = fallback !== undefined ? shown(fallback) : standard;
        }
        if (force) this.setError(key, null);
      }
      wrap.classList.toggle("inherited", inherited);
      wrap.title = inherited ? "not set here: the default applies (type to set it)" : "";
      reset.hidden = readOnly || own === undefined || required;
      const value = own !== undefined ? own : fallback;
      hint.textContent = unit === "rad" && typeof value === "number"
        ? `≈ ${(value * 180 / Math.PI).toFixed(1)}°` : "";
    };
    const handle = (commit) => {
      if (readOnly) return;
      const { value, error: problem } = parse();
      this.serverErrors.delete(key);
      if (problem !== undefined) {
        this.setError(key, problem);
        this.options.onErrors();
        return;
      }
      this.setError(key, null);
      this.options.onErrors();
      const changed = JSON.stringify(this.options.get(relPath)) !== JSON.stringify(value);
      if (commit || changed) this.options.set(relPath, value, { commit, changed });
      field.refresh(commit);
    };
    input.addEventListener("input", () => handle(false));
    input.addEventListener("change", () => handle(true));
    reset.addEventListener("click", () => {
      this.serverErrors.delete(key);
      this.setError(key, null);
      this.options.set(relPath, undefined, { commit: true, changed: true });
      this.options.onErrors();
      field.refresh(true);
    });
    this.fields.set(key, field);
    field.refresh(true);
    return wrap;
  }

  setError(key, message) {
    const field = this.fields.get(key);
    if (message) this.errors.set(key, message); else this.errors.delete(key);
    const text = message || this.serverErrors.get(key) || "";
    if (field) {
      field.error.textContent = text;
      field.wrap.classList.toggle("invalid", Boolean(text));
      field.input.setAttribute("aria-invalid", text ? "true" : "false");
    }
  }

  // The server's errors {key: message} (those of fields this form has are shown beside them);
  // returns the keys this form showed.
  showServerErrors(errors) {
    this.serverErrors = new Map(errors instanceof Map ? errors : Object.entries(errors || {}));
    const shown = [];
    for (const [key, field] of this.fields) {
      const message = this.errors.get(key) || this.serverErrors.get(key) || "";
      field.error.textContent = message;
      field.wrap.classList.toggle("invalid", Boolean(message));
      if (this.serverErrors.has(key)) shown.push(key);
    }
    return shown;
  }

  // Values changed from outside (another form, a loaded version): show them again. A field
  // being typed in, or holding a bad value, keeps its text unless `force`.
  refresh(force = false) {
    for (const draw of (this.redrawArray || new Map()).values()) draw();
    for (const field of this.fields.values()) field.refresh(force);
  }

  fieldPath(key) {
    return key.split(".").slice(this.options.prefix.length)
      .map((p) => (/^\d+$/.test(p) ? Number(p) : p));
  }

  setDisabled(disabled) { this.disabled = disabled; this.applyDisabled(); }

  applyDisabled() {
    for (const control of this.element.querySelectorAll("input, select, button")) {
      control.disabled = this.disabled;
    }
  }
}

// Read a value at a path (exported for the editor and tests).
export { getAt };
