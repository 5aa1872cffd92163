// The console's page (web/README.md): run control, the e-stop (button and the Escape key,
// the focus anywhere), the link to the service, live trace plots and the XY view, all fed by
// the service's API (docs/service.md) and the run's stream (docs/stream.md). Every text a
// user wrote (notes, names, fault details, the service's messages) goes in as textContent.

import * as api from "./api.js";
import { Captures } from "./captures.js";
import { runRow } from "./history.js";
import { Overlay } from "./overlay.js";
import { ParamGroup } from "./params.js";
import { TracePlot } from "./plots.js";
import { JOINT_CHANNELS, RigPanel } from "./rig.js";
import { setupEditor } from "./setup_form.js";
import { openStream } from "./stream.js";
import { PHASE_CHANNEL, XY_CHANNELS, XYView } from "./xy.js";

const $ = (id) => document.getElementById(id);
export const ESTOP_KEY = "Escape";
const POLL_MS = 200;
const DEFAULT_PLOT = ["left.x", "left.y", "right.x", "right.y"];
const ENDED = new Set(["done", "stopped", "faulted", "interrupted", "invalid"]);

const hc = {
  estopKey: ESTOP_KEY, linkUp: false, health: null, setup: null, symbols: [], ticked: new Set(),
  plots: [], xy: new XYView($("xy")), run: null, paused: false,
  overlay: new Overlay($("overlay-xy"), $("overlay-plot"), $("overlay-legend")),
  stream: { state: "none", samples: 0, lost: 0, end: null, channels: [] },
};
hc.group = new ParamGroup({
  param: $("group-param"), value: $("group-value"), add: $("group-add"), list: $("group-list"),
  tick: $("group-tick"), ramp: $("group-ramp"), apply: $("group-apply"),
}, show, () => hc.run);
hc.captures = new Captures({
  symbol: $("cap-symbol"), kind: $("cap-kind"), level: $("cap-level"), mode: $("cap-mode"),
  points: $("cap-points"), pre: $("cap-pre"), decimation: $("cap-decimation"),
  channels: $("cap-channels"), arm: $("cap-arm"), state: $("cap-state"),
  plot: $("capture-plot"),
}, show, () => hc.run);
hc.rig = new RigPanel({
  kind: $("rig-kind"), homed: $("rig-homed"), calibration: $("rig-calibration"),
  session: $("rig-session"), motion: $("rig-motion"), run: $("rig-run"), last: $("rig-last"),
  drives: $("rig-drives"), joints: $("rig-joints"), truthHead: $("rig-truth-head"),
  truth: $("rig-truth"), setup: $("rig-setup"), home: $("rig-home"),
  calibrate: $("rig-calibrate"), op: $("rig-op"), jogSpeed: $("jog-speed"),
  jogButtons: [...document.querySelectorAll("button.jog")], jogState: $("jog-state"),
  moveForm: $("move-form"), moveBy: $("move-by"), moveFill: $("move-fill"),
  moveGo: $("move-go"), moveSpeed: $("move-speed"), moveTorque: $("move-torque"),
  moveError: $("move-error"), moveState: $("move-state"),
  move: Object.fromEntries(["left", "right"].map((arm) => [arm, {
    inputs: [$(`move-${arm}-0`), $(`move-${arm}-1`)],
    labels: [...$(`move-${arm}`).querySelectorAll(".move-unit")],
    error: $(`move-${arm}`).querySelector(".field-error"),
  }])),
}, show, hc.xy);
window.hilConsole = hc;  // the page's state, for the lab's own scripts and the tests

function show(text) {
  $("message").textContent = text;
}

function text(id, value) {
  $(id).textContent = value === null || value === undefined || value === "" ? "–" : String(value);
}

// -- the e-stop ---------------------------------------------------------------------------
async function estop() {
  if (!hc.linkUp) show("E-STOP: no connection to the service, trying anyway; use the rig's "
                       + "hardware e-stop");
  try {
    // No token: a stop never waits for one (and a stale token would make the door refuse it).
    await api.call("POST", "/api/estop", undefined, { auth: false, timeoutMs: 2000 });
    show("E-STOP sent: zero torque, drives disabled; E-stop reset (with a token) to go on");
  } catch (e) {
    show(`E-STOP NOT CONFIRMED (${e.message}): use the rig's hardware e-stop`);
  }
}

async function estopReset() {
  try {
    await api.post("/api/estop/reset");
    show("e-stop reset");
  } catch (e) {
    show(`e-stop reset: ${e.message}`);
  }
}

// -- the link to the service ------------------------------------------------------------
function onHealth(up, health) {
  hc.linkUp = up;
  hc.health = health;
  $("lost").hidden = up;
  $("link").textContent = up ? "service: connected" : "service: NO CONNECTION";
  $("link").className = up ? "link up" : "link down";
  $("estop").title = up ? "E-stop: zero torque, drives disabled (key: Escape)"
    : "no connection: this e-stop cannot reach the rig";
  if (!up) return;
  $("health").textContent = `rig ${health.rig} (${health.profile}), ${health.state}`;
  if (health.run && (!hc.run || hc.run.id !== health.run)) attach(health.run);
  else if (health.run && streamBroke()) restartStream();
}

// -- setups and symbols -----------------------------------------------------------------
async function loadSetups(keep = $("setup").value) {
  const select = $("setup");
  let setups;
  try {
    setups = await api.get("/api/setups");
  } catch (e) {
    show(`setups: ${e.message}`);
    return;
  }
  select.replaceChildren();
  for (const s of setups) {
    const option = document.createElement("option");
    option.value = s.name;
    option.textContent = s.setup_name ? `${s.name} (${s.setup_name})` : s.name;
    select.append(option);
  }
  if (setups.some((s) => s.name === keep)) select.value = keep;
  if (!setups.length) show("no setups stored yet: POST /api/setups (docs/service.md)");
  else await chooseSetup(select.value);
}

async function chooseSetup(name) {
  try {
    const path = `/api/setups/${encodeURIComponent(name)}`;
    const [stored, table] = await Promise.all([api.get(path), api.get(`${path}/symbols`)]);
    hc.setup = stored.setup;
    hc.symbols = table.symbols;
  } catch (e) {
    show(`setup ${name}: ${e.message}`);
    return;
  }
  if (hc.editor) hc.editor.load(name, hc.setup);
  hc.xy.setSetup(hc.setup);
  hc.xy.draw();
  renderSymbols();
  fillSymbols($("param"), hc.symbols.filter((x) => x.writable));
  hc.group.setSymbols(hc.symbols.filter((x) => x.writable));
  hc.captures.setSymbols(hc.symbols);
  fillSymbols($("overlay-signal"), hc.symbols, "none");
  if (!hc.plots.length) {
    const found = DEFAULT_PLOT.filter((n) => hc.symbols.some((s) => s.name === n));
    if (found.length) addPlot(found);
  }
}

// A <select> of symbols, keeping its choice when the new table has it; `none`: a first
// option meaning no symbol.
function fillSymbols(select, symbols, none = "") {
  const was = select.value;
  select.replaceChildren();
  const options = symbols.map((s) => [s.name, s.unit ? `${s.name} (${s.unit})` : s.name]);
  for (const [value, label] of none ? [["", none], ...options] : options) {
    const option = document.createElement("option");
    option.value = value;
    option.textContent = label;
    select.append(option);
  }
  if (symbols.some((s) => s.name === was)) select.value = was;
}

function unitOf(name) {
  const s = hc.symbols.find((x) => x.name === name);
  return s ? s.unit : "";
}

function renderSymbols() {
  const query = $("search").value.trim().toLowerCase();
  const list = $("symbols");
  list.replaceChildren();
  for (const s of hc.symbols) {
    if (query && !s.name.toLowerCase().includes(query)
        && !(s.unit || "").toLowerCase().includes(query)) continue;
    const item = document.createElement("li");
    const label = document.createElement("label");
    const box = document.createElement("input");
    box.type = "checkbox";
    box.value = s.name;
    box.checked = hc.ticked.has(s.name);
    box.addEventListener("change", () => {
      if (box.checked) hc.ticked.add(s.name); else hc.ticked.delete(s.name);
    });
    const unit = document.createElement("span");
    unit.className = "unit";
    unit.textContent = s.unit ? ` ${s.unit}` : "";
    label.title = s.description || "";
    label.append(box, document.createTextNode(` ${s.name}`), unit);
    item.append(label);
    list.append(item);
  }
}

// -- plots and the stream ---------------------------------------------------------------
function addPlot(names) {
  if (!names.length) {
    show("tick one or more symbols first");
    return;
  }
  const plot = new TracePlot($("plots"), names.map((n) => ({ name: n, unit: unitOf(n) })),
                             removePlot);
  hc.plots.push(plot);
  if (hc.run) restartStream();
}

function removePlot(plot) {
  hc.plots = hc.plots.filter((p) => p !== plot);
  plot.destroy();
  if (hc.run) restartStream();
}

let socket = null;
let generation = 0;
let retryAt = 0;
const RETRY_MS = 2000;
const BAD_QUERY = 4422;  // the stream refused its parameters: asking again would not help

// The run still goes but its stream closed before its end (a dropped link): open it again,
// at most every RETRY_MS; the replay from tick 0 fills in what the page missed.
function streamBroke() {
  if (socket || hc.stream.end || hc.stream.state === "opening" || hc.stream.refused) return false;
  if (performance.now() < retryAt) return false;
  retryAt = performance.now() + RETRY_MS;
  return true;
}

function closeStream() {
  generation += 1;
  if (socket) {
    socket.onclose = null;
    socket.onmessage = null;
    socket.close();
    socket = null;
  }
}

// (Re)opens the run's stream for every plot's channels and the XY view's (the paths, the
// phase index and the arms' joint angles), from the run's first tick: the plots and the XY view are refilled from
// the replay, then go on live.
async function restartStream() {
  closeStream();
  const mine = generation;
  const run = hc.run;
  const known = new Set(hc.symbols.map((s) => s.name));
  const drawn = [...XY_CHANNELS, PHASE_CHANNEL, ...JOINT_CHANNELS].filter((n) => known.has(n));
  const names = [...new Set([...hc.plots.flatMap((p) => p.channels.map((c) => c.name)),
                             ...drawn])];
  hc.plots.forEach((p) => p.clear());
  hc.xy.clear();
  hc.stream = { state: "opening", samples: 0, lost: 0, end: null, channels: names };
  if (!run || !names.length) return;
  const decimation = Math.max(1, Math.round(Number($("decimation").value) || 1));
  let index = null;
  let period = hc.setup ? hc.setup.period_s : 0.001;
  const handlers = {
    start(msg) {
      period = msg.period_s || period;
      const order = msg.channels.map((c) => c.name);
      index = (name) => order.indexOf(name);
      hc.stream.state = "live";
    },
    frame(f) {
      if (!index) return;
      const width = 1 + f.c;
      const column = (name) => {
        const j = 1 + index(name);
        const out = new Array(f.n);
        for (let i = 0; i < f.n; i++) out[i] = f.rows[i * width + j];
        return out;
      };
      const ticks = new Array(f.n);
      for (let i = 0; i < f.n; i++) ticks[i] = f.rows[i * width];
      const t = ticks.map((tick) => tick * period);
      for (const plot of hc.plots) plot.append(t, plot.channels.map((c) => column(c.name)));
      const arms = {};
      for (const arm of ["left", "right"]) {
        if (index(`${arm}.x`) >= 0) arms[arm] = [column(`${arm}.x`), column(`${arm}.y`)];
      }
      hc.xy.appendFrame(ticks, index(PHASE_CHANNEL) >= 0 ? column(PHASE_CHANNEL) : null, arms);
      if (f.n && JOINT_CHANNELS.every((n) => index(n) >= 0)) {  // the arms at the last tick
        const last = (f.n - 1) * width;
        hc.rig.streamed(JOINT_CHANNELS.map((n) => f.rows[last + 1 + index(n)]), f.rows[last]);
      }
      hc.stream.samples += f.n;
      hc.stream.lost = f.lost;
    },
    end(msg) {
      hc.stream.end = msg;
      hc.stream.lost = msg.lost;
      hc.stream.state = `ended (${msg.state})`;
    },
    error(reason) {
      show(`stream: ${reason}`);
    },
    closed(event) {
      if (mine !== generation) return;
      socket = null;
      if (event.code === BAD_QUERY) hc.stream.refused = true;
      if (!hc.stream.end) {
        hc.stream.state = event.reason ? `closed: ${event.reason}` : "closed";
      }
    },
  };
  try {
    const ws = await openStream(run.id, names, { decimation, fromTick: 0 }, handlers);
    if (mine !== generation) ws.close();
    else socket = ws;
  } catch (e) {
    if (mine === generation) {
      hc.stream.state = "failed";
      hc.stream.refused = e instanceof api.ApiError;  // the service said no: not the link
      retryAt = performance.now() + RETRY_MS;
      show(`stream: ${e.message}`);
    }
  }
}

function frame() {
  if (!hc.paused) {
    const windowS = Number($("window").value) || 0;
    hc.plots.forEach((p) => p.draw(windowS));
    hc.xy.draw();
  }
  text("stream-state", hc.stream.state);
  text("samples", hc.stream.samples);
  text("lost-samples", hc.stream.lost);
  $("lost-samples").style.color = hc.stream.lost ? "#c00" : "";
  requestAnimationFrame(frame);
}

// -- the run ----------------------------------------------------------------------------
function attach(id) {
  hc.run = { id, state: "idle" };
  text("run-id", id);
  restartStream();
  pollRun();
}

let polling = false;

async function pollRun() {
  const run = hc.run;
  if (!run || polling || ENDED.has(run.state)) return;
  polling = true;
  try {
    const row = await api.get(`/api/runs/${run.id}`);
    if (hc.run !== run) return;
    const ended = !ENDED.has(run.state) && ENDED.has(row.state);
    Object.assign(run, row);
    if (ended) loadRuns();
    text("run-state", row.state);
    const record = row.record || {};
    text("run-tick", row.tick ?? record.ticks);
    text("run-overruns", row.overruns ?? record.overruns);
    text("run-late", row.late_ticks ?? record.late_ticks);
    text("run-lateness", row.lateness_us === undefined ? null : row.lateness_us.toFixed(0));
    text("run-fault", row.fault ? `${row.fault} ${row.fault_detail || ""}` : null);
    $("notes-shown").textContent = row.notes || "";
  } catch (e) {
    if (hc.linkUp) show(`run ${run.id}: ${e.message}`);
  } finally {
    polling = false;
  }
}

async function start() {
  const body = { setup: $("setup").value };
  const duration = Number($("duration").value);
  if ($("duration").value !== "" && duration > 0) body.duration_s = duration;
  try {
    const run = await api.post("/api/runs", body);
    show(`run ${run.id} started`);
    attach(run.id);
    loadRuns();
  } catch (e) {
    show(`start: ${e.message}`);
  }
}

async function move(op) {
  if (!hc.run) {
    show("no run to " + op);
    return;
  }
  try {
    await api.post(`/api/runs/${hc.run.id}/${op}`);
    show(`${op}: done`);
  } catch (e) {
    show(`${op}: ${e.message}`);
  }
}

// One parameter of the running loop, changed at the next tick (POST /api/runs/{id}/params);
// the loop's refusal is shown as its reason.
async function applyParam() {
  const name = $("param").value;
  const value = Number($("param-value").value);
  if (!hc.run || !name || $("param-value").value === "" || !Number.isFinite(value)) {
    show("a running run, a parameter and a number first");
    return;
  }
  try {
    const reply = await api.post(`/api/runs/${hc.run.id}/params`, { values: { [name]: value } });
    show(`${name} = ${value} at tick ${reply.at_tick}`);
  } catch (e) {
    show(`${name}: ${e.message}`);
  }
}

async function saveNotes() {
  if (!hc.run) {
    show("no run to note");
    return;
  }
  try {
    const row = await api.put(`/api/runs/${hc.run.id}/notes`, { notes: $("notes").value });
    $("notes-shown").textContent = row.notes;
    show("notes saved");
    loadRuns();
  } catch (e) {
    show(`notes: ${e.message}`);
  }
}

// The history, newest first (GET /api/runs; web/history.js draws its rows).
async function loadRuns() {
  let page;
  try {
    page = await api.get("/api/runs?limit=50");
  } catch (e) {
    show(`runs: ${e.message}`);
    return;
  }
  $("runs").replaceChildren(...page.runs.map((run) => runRow(run, hc.overlay, show)));
}

// The setup's form needs the setup's schema, which beyond loopback needs the token too: made
// at the start and, when that failed, once a token is given.
async function makeEditor() {
  if (hc.editor) return;
  try {
    hc.editor = await setupEditor(api, {
      root: $("setup-form"), nameInput: $("setup-save-name"), save: $("setup-save"),
      revert: $("setup-revert"),
    }, show, (name) => loadSetups(name));
    // a setup chosen while the schema was on its way: the form shows it too
    if (hc.setup) hc.editor.load($("setup").value, hc.setup);
  } catch (e) {
    show(`the setup form: ${e.message}`);
  }
}

// -- wiring -------------------------------------------------------------------------------
// Capture phase on window: the key reaches this before any field, the focus anywhere.
window.addEventListener("keydown", (event) => {
  if (event.key === ESTOP_KEY) {
    event.preventDefault();
    if (!event.repeat) estop();
  }
}, { capture: true });
$("estop").addEventListener("click", estop);
$("estop-reset").addEventListener("click", estopReset);
$("token").value = api.token();
$("token").addEventListener("input", () => api.setToken($("token").value.trim()));
// bound beyond loopback, reads need the token too: read again once one is given
$("token").addEventListener("change", async () => {
  await makeEditor();
  loadSetups();
  loadRuns();
});
$("refresh-runs").addEventListener("click", loadRuns);
$("overlay-show").addEventListener("click", async () => {
  if (!hc.overlay.chosen.size) {
    show("tick one or more finished runs in the history first");
    return;
  }
  try {
    await hc.overlay.show($("overlay-signal").value);
    show(`overlay of ${hc.overlay.data.legend.join("; ")}`);
  } catch (e) {
    show(`overlay: ${e.message}`);
  }
});
$("overlay-clear").addEventListener("click", () => { hc.overlay.clear(); loadRuns(); });
$("setup").addEventListener("change", () => chooseSetup($("setup").value));
$("search").addEventListener("input", renderSymbols);
$("add-plot").addEventListener("click", () => addPlot([...hc.ticked]));
$("decimation").addEventListener("change", () => { if (hc.run) restartStream(); });
$("pause").addEventListener("click", () => {
  hc.paused = !hc.paused;
  $("pause").setAttribute("aria-pressed", String(hc.paused));
  $("pause").textContent = hc.paused ? "Resume view" : "Pause view";
  hc.plots.forEach((p) => { p.dirty = true; });
});
$("start").addEventListener("click", start);
for (const op of ["hold", "resume", "stop"]) $(op).addEventListener("click", () => move(op));
$("save-notes").addEventListener("click", saveNotes);
$("apply").addEventListener("click", applyParam);
window.addEventListener("resize", () => {
  hc.plots.forEach((p) => p.resize($("plots").clientWidth));
  hc.overlay.resize();
});

api.watchHealth(onHealth);
setInterval(pollRun, POLL_MS);
requestAnimationFrame(frame);
loadRuns();
makeEditor().finally(() => loadSetups());
