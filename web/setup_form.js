// A setup as a form built from the setup's JSON Schema (GET /api/schema/setup, the pydantic
// models of hil/experiment/setup_model.py): a control for every leaf of the schema (numbers
// with their units, pairs, 2 x 2 matrices, the unions such as M's number / matrix /
// "worst-case", choices, switches, lists of phases and obstacles, optional tables), each
// wrapped in an element whose data-path is the leaf's field path in the service's syntax
// (`controller.K`, `phases[1].left`), where the service's {field, reason} errors are shown.
// `value()` gives the setup's JSON form back; empty fields are left out (the setup's default).

const KNOWN_UNITS = new Set(["s", "m", "kg", "Hz", "ohm", "N/m", "N s/m", "m/s", "m/s^2",
                             "rad", "rad/s", "N", "N m"]);
const SUFFIX_UNITS = [["_n_per_m", "N/m"], ["_mps", "m/s"], ["_hz", "Hz"], ["_ohm", "ohm"],
                      ["_kg", "kg"], ["_s", "s"], ["_m", "m"]];

// The unit a number is in: the first parenthesised unit of its description (`impedance
// stiffness (N/m); ...`, `(N/m, eq. 5-28)`), else the key's suffix (`tolerance_m`).
export function unitOf(key, description) {
  for (const match of (description || "").matchAll(/\(([^()]*)\)/g)) {
    const first = match[1].split(/[,:;]/)[0].trim();
    if (KNOWN_UNITS.has(first)) return first;
  }
  const found = SUFFIX_UNITS.find(([suffix]) => String(key).endsWith(suffix));
  return found ? found[1] : "";
}

const child = (path, key) => (path ? `${path}.${key}` : key);
const elementId = (path) => `setup.${path}`;

function el(tag, props = {}, ...children) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(props)) {
    if (k === "text") e.textContent = v;
    else if (k === "dataset") Object.assign(e.dataset, v);
    else e[k] = v;
  }
  e.append(...children);
  return e;
}

function numberInput(id, value, { step = "any", label = "" } = {}) {
  const input = el("input", { type: "number", step, id });
  if (label) input.setAttribute("aria-label", label);
  if (typeof value === "number") input.value = String(value);
  return input;
}

const readNumber = (input) => (input.value === "" ? null : Number(input.value));

export class SetupForm {
  // root: the element the form is built into; schema: GET /api/schema/setup
  constructor(root, schema) {
    this.root = root;
    this.schema = schema;
    this.defs = schema.$defs || {};
    this.get = () => undefined;
  }

  // A node with its $ref resolved, the outer node's description and default kept.
  resolve(node) {
    if (!node || !node.$ref) return node || {};
    const target = this.defs[node.$ref.split("/").pop()];
    return { ...target, description: node.description ?? target.description,
             default: node.default ?? target.default };
  }

  // What kind of control a schema node gets, and the node it is built from.
  classify(raw) {
    const node = this.resolve(raw);
    const members = (node.anyOf || []).map((m) => this.resolve(m));
    const nullable = members.some((m) => m.type === "null");
    const rest = members.filter((m) => m.type !== "null");
    if (node.enum) return { kind: "choice", node, nullable: node.enum.includes(null) };
    if (rest.length > 1) return { kind: "union", node, members: rest, nullable };
    const n = rest.length ? { ...rest[0], description: node.description,
                              default: node.default } : node;
    if (n.enum) return { kind: "choice", node: n, nullable };
    // a switch that may also be left unset (expect.fault): a choice of true, false or neither
    if (n.type === "boolean" && nullable) {
      return { kind: "choice", node: { ...n, enum: [true, false] }, nullable };
    }
    if (n.type === "object" && n.properties) return { kind: "table", node: n, nullable };
    if (n.type === "object") return { kind: "free", node: n, nullable };
    if (n.type === "array" && n.prefixItems) {
      return { kind: n.prefixItems[0].type === "array" ? "matrix" : "pair", node: n, nullable };
    }
    if (n.type === "array" && this.resolve(n.items).properties) {
      return { kind: "list", node: n, item: this.resolve(n.items), nullable };
    }
    if (n.type === "array" && n.items && n.items.enum) return { kind: "set", node: n, nullable };
    return { kind: { boolean: "bool", integer: "int", number: "number" }[n.type] || "text",
             node: n, nullable };
  }

  // Builds the form for `setup` (its JSON form, GET /api/setups/{name}).
  load(setup) {
    const body = this.table(this.schema, setup || {}, "");
    this.get = body.get;
    this.top = el("p", { className: "field-error", dataset: { field: "" }, role: "alert" });
    this.root.replaceChildren(this.top, ...body.elements);
  }

  // The form's setup as JSON; `errors` collects what the page itself refuses (a free table
  // that is not JSON) as {field, reason}.
  value(errors = []) {
    return this.get(errors) || {};
  }

  // The object's properties, each a control (or a fieldset of them).
  table(node, value, path) {
    const required = new Set(node.required || []);
    const parts = Object.entries(node.properties).map(([key, sub]) =>
      [key, this.control(key, sub, value ? value[key] : undefined, child(path, key),
                         required.has(key))]);
    return {
      elements: parts.map(([, part]) => part.element),
      get: (errors) => {
        const out = {};
        for (const [key, part] of parts) {
          const v = part.get(errors);
          if (v !== undefined) out[key] = v;
        }
        return out;
      },
    };
  }

  control(key, raw, value, path, required) {
    const c = this.classify(raw);
    const description = c.node.description || "";
    if (c.kind === "table") return this.fieldset(key, c, value, path, description, required);
    if (c.kind === "list") return this.list(key, c, value, path, description);
    const unit = unitOf(key, description);
    const label = el("label", { htmlFor: elementId(path), title: description,
                                text: unit ? `${key} (${unit})` : key });
    const box = el("span", { className: "controls" });
    const leaf = el("div", { className: "leaf", dataset: { path }, title: description },
                    label, box, errorSpan(path));
    const build = {
      number: () => this.number(box, value, path, c, key),
      int: () => this.number(box, value, path, c, key),
      text: () => this.text(box, value, path),
      bool: () => this.bool(box, value, path, c),
      choice: () => this.choice(box, value, path, c, required),
      pair: () => this.pair(box, value, path, key),
      matrix: () => this.matrix(box, value, path, key),
      set: () => this.set(box, value, path, c),
      free: () => this.free(box, value, path),
      union: () => this.union(box, value, path, c, key),
    }[c.kind];
    return { element: leaf, get: build() };
  }

  number(box, value, path, c, key) {
    const input = numberInput(elementId(path), value, { step: c.kind === "int" ? "1" : "any" });
    if (c.node.default !== undefined && c.node.default !== null) {
      input.placeholder = `default ${c.node.default}`;
    }
    input.setAttribute("aria-label", key);
    box.append(input);
    return () => (input.value === "" ? undefined : Number(input.value));
  }

  text(box, value, path) {
    const input = el("input", { type: "text", id: elementId(path) });
    if (typeof value === "string") input.value = value;
    box.append(input);
    return () => (input.value === "" ? undefined : input.value);
  }

  bool(box, value, path, c) {
    const input = el("input", { type: "checkbox", id: elementId(path) });
    input.checked = value === undefined ? Boolean(c.node.default) : Boolean(value);
    box.append(input);
    return () => input.checked;
  }

  choice(box, value, path, c, required) {
    const select = el("select", { id: elementId(path) });
    const values = (c.node.enum || []).filter((v) => v !== null);
    if (!required) {
      const fallback = c.node.default ?? "";
      select.append(el("option", { value: "", text: fallback === "" ? "(default)"
        : `(default: ${fallback})` }));
    }
    for (const v of values) select.append(el("option", { value: String(v), text: String(v) }));
    select.value = value === undefined || value === null ? "" : String(value);
    box.append(select);
    return () => {
      if (select.value === "") return undefined;
      const v = values.find((x) => String(x) === select.value);
      return v === undefined ? select.value : v;
    };
  }

  // [x, y]; both empty: left out; one empty: sent as null, which the service refuses there
  pair(box, value, path, key, id = elementId(path)) {
    const inputs = ["x", "y"].map((axis, i) => numberInput(
      i ? `${id}[1]` : id, Array.isArray(value) ? value[i] : undefined,
      { label: `${key} ${axis}` }));
    inputs.forEach((input, i) => { input.placeholder = i ? "y" : "x"; });
    box.append(...inputs);
    return () => (inputs.every((i) => i.value === "") ? undefined : inputs.map(readNumber));
  }

  matrix(box, value, path, key, id = elementId(path)) {
    const grid = el("span", { className: "matrix" });
    const inputs = [0, 1].map((r) => [0, 1].map((col) => numberInput(
      r || col ? `${id}[${r}][${col}]` : id,
      Array.isArray(value) && Array.isArray(value[r]) ? value[r][col] : undefined,
      { label: `${key} row ${r + 1} column ${col + 1}` })));
    grid.append(...inputs.flat());
    box.append(grid);
    return () => (inputs.flat().every((i) => i.value === "") ? undefined
      : inputs.map((row) => row.map(readNumber)));
  }

  set(box, value, path, c) {
    const chosen = new Set(Array.isArray(value) ? value : c.node.default || []);
    const boxes = c.node.items.enum.map((option, i) => {
      const input = el("input", { type: "checkbox", value: option,
                                  id: i ? `${elementId(path)}.${option}` : elementId(path) });
      input.checked = chosen.has(option);
      box.append(el("label", {}, input, document.createTextNode(` ${option}`)));
      return input;
    });
    return () => boxes.filter((b) => b.checked).map((b) => b.value);
  }

  // a free table (estimation): its JSON text
  free(box, value, path) {
    const area = el("textarea", { id: elementId(path), rows: 2, spellcheck: false });
    area.value = value && Object.keys(value).length ? JSON.stringify(value) : "";
    box.append(area);
    return (errors) => {
      if (area.value.trim() === "") return undefined;
      try {
        return JSON.parse(area.value);
      } catch (e) {
        errors.push({ field: path, reason: `not JSON: ${e.message}` });
        return undefined;
      }
    };
  }

  // One of several shapes (M: a number, a 2 x 2 matrix or "worst-case"; K: a number, a
  // matrix or none): a choice of the shape, then that shape's controls only.
  union(box, value, path, c, key) {
    const shapes = c.members.map((m) => {
      if (m.const !== undefined) return { name: String(m.const), const: m.const };
      if (m.type === "number") return { name: "a number", kind: "number", node: m };
      return { name: m.title || "a matrix", kind: this.classify(m).kind, node: m };
    });
    if (c.nullable) shapes.unshift({ name: "none", none: true });
    const select = el("select", { id: elementId(path) });
    select.setAttribute("aria-label", `${key}: shape`);
    shapes.forEach((s, i) => select.append(el("option", { value: String(i), text: s.name })));
    const inner = el("span", { className: "controls" });
    box.append(select, inner);
    const fits = (s) => (s.none ? value === undefined || value === null
      : s.const !== undefined ? value === s.const
        : s.kind === "number" ? typeof value === "number"
          : Array.isArray(value));
    let pick = Math.max(0, shapes.findIndex(fits));
    if (value === undefined && c.node.default !== undefined && c.node.default !== null) {
      pick = Math.max(0, shapes.findIndex((s) => s.const === c.node.default));
    }
    select.value = String(pick);
    let get = () => undefined;
    const build = (first) => {
      const s = shapes[Number(select.value)];
      inner.replaceChildren();
      const v = first ? value : undefined;
      if (s.none) get = () => undefined;
      else if (s.const !== undefined) get = () => s.const;
      else if (s.kind === "number") {
        const input = numberInput(`${elementId(path)}.value`, v, { label: key });
        inner.append(input);
        get = () => readNumber(input) ?? undefined;
      } else get = this[s.kind](inner, v, path, key, `${elementId(path)}.value`);
    };
    build(true);
    select.addEventListener("change", () => build(false));
    return (errors) => get(errors);
  }

  // A table; an optional one (coupling, start, plant.payload) has a switch and its controls
  // only while it is on.
  fieldset(key, c, value, path, description, required) {
    const fs = el("fieldset", { className: "table", dataset: { path } });
    const legend = el("legend", { title: description, text: key });
    const inner = el("div", { className: "fields" });
    fs.append(legend, errorSpan(path), inner);
    let body = null;
    const build = (v) => {
      body = this.table(c.node, v, path);
      inner.replaceChildren(...body.elements);
    };
    if (!c.nullable || required) {
      build(value || {});
      return { element: fs, get: (errors) => body.get(errors) };
    }
    const on = el("input", { type: "checkbox", id: elementId(path) });
    on.checked = value !== undefined && value !== null;
    legend.append(" ", el("label", { htmlFor: on.id, text: "set" }), " ");
    legend.append(on);
    if (on.checked) build(value);
    on.addEventListener("change", () => {
      if (on.checked) build({});
      else { body = null; inner.replaceChildren(); }
    });
    return { element: fs, get: (errors) => (body && on.checked ? body.get(errors) : undefined) };
  }

  // phases, obstacles: one fieldset an item (`phases[i]`), add and remove.
  list(key, c, value, path, description) {
    const fs = el("fieldset", { className: "list", dataset: { path } });
    const items = el("div", { className: "items" });
    const add = el("button", { type: "button", id: elementId(path) + ".add",
                               text: `Add to ${key}` });
    fs.append(el("legend", { title: description, text: key }), errorSpan(path), items, add);
    let parts = [];
    const build = (values) => {
      parts = values.map((v, i) => {
        const itemPath = `${path}[${i}]`;
        const item = el("fieldset", { className: "table item", dataset: { path: itemPath } });
        const remove = el("button", { type: "button", id: `${elementId(itemPath)}.remove`,
                                      text: `Remove ${key}[${i}]` });
        const body = this.table(c.item, v, itemPath);
        item.append(el("legend", { text: `${key}[${i}]` }), errorSpan(itemPath),
                    el("div", { className: "fields" }, ...body.elements), remove);
        remove.addEventListener("click", () => {
          const now = parts.map((p) => p.get([]));
          now.splice(i, 1);
          build(now);
        });
        return { element: item, get: body.get };
      });
      items.replaceChildren(...parts.map((p) => p.element));
    };
    build(Array.isArray(value) ? value : []);
    add.addEventListener("click", () => build([...parts.map((p) => p.get([])), {}]));
    return { element: fs, get: (errors) => parts.map((p) => p.get(errors)) };
  }

  // The service's {field, reason} errors at their fields: the element of the field's path,
  // else of the nearest enclosing path that has one, else the form's top.
  showErrors(errors) {
    for (const e of this.root.querySelectorAll(".field-error")) e.textContent = "";
    for (const e of this.root.querySelectorAll(".invalid")) e.classList.remove("invalid");
    for (const { field, reason } of errors) {
      let path = field;
      let span = null;
      while (!span) {
        span = path === "" ? this.top
          : this.root.querySelector(`.field-error[data-field="${CSS.escape(path)}"]`);
        if (!span) path = path.replace(/(\[\d+\]|\.?[^.[\]]+)$/, "");
      }
      span.textContent += `${span.textContent ? "; " : ""}${path === field ? "" : `${field}: `}`
        + reason;
      const holder = span.closest("[data-path]");
      if (holder) holder.classList.add("invalid");
    }
  }
}

const SLUG = /^[a-z0-9][a-z0-9._-]{0,63}$/;  // the service's setup names (docs/service.md)

// The editor's wiring: the form in `root`, saved as a new version of the setup named in
// `nameInput` (PUT /api/setups/{name}, created when new); the service's refusal at its fields.
export async function setupEditor(api, { root, nameInput, save, revert }, show, onSaved) {
  const form = new SetupForm(root, await api.get("/api/schema/setup"));
  let stored = null;
  let storedName = null;
  const editor = {
    form,
    // the same setup read again (a new token, a refresh) keeps the edits made to it
    load(name, setup) {
      if (name === storedName && JSON.stringify(setup) === JSON.stringify(stored)) return;
      stored = setup;
      storedName = name;
      nameInput.value = name;
      form.load(setup);
    },
  };
  revert.addEventListener("click", () => {
    if (stored) form.load(stored);
  });
  save.addEventListener("click", async () => {
    const errors = [];
    const setup = form.value(errors);
    const name = nameInput.value.trim();
    if (!SLUG.test(name)) {
      show(`save as: a setup's name must match ${SLUG.source.slice(1, -1)}, got "${name}"`);
      return;
    }
    form.showErrors(errors);
    if (errors.length) {
      show(`setup ${name}: ${errors.map((e) => `${e.field}: ${e.reason}`).join("; ")}`);
      return;
    }
    try {
      const saved = await api.put(`/api/setups/${encodeURIComponent(name)}`, setup);
      show(`setup ${saved.name} saved: version ${saved.version}`);
      onSaved(saved.name);
    } catch (e) {
      form.showErrors(e.body && Array.isArray(e.body.errors) ? e.body.errors : []);
      show(`setup ${name} not saved: ${e.message}`);
    }
  });
  return editor;
}

function errorSpan(path) {
  return el("span", { className: "field-error", dataset: { field: path }, role: "alert" });
}
