// The rig panel (docs/service.md "The rig"): the rig's status from GET /api/rig every
// STATUS_MS, the operations between runs (drive set-up, homing, calibration), the jog held on
// a button or a key and renewed while held, the move to a pose; and both arms at their pose
// for the XY view, from the measured angles and the geometry the service gives. Every text
// the service sent goes in as textContent.

import * as api from "./api.js";

export const ARMS = ["left", "right"];  // the order of the rig's [arm, joint] lists
export const JOINT_CHANNELS = ["left.q1", "left.q2", "right.q1", "right.q2"];
const STATUS_MS = 500;
const JOG_RENEW_MS = 100;  // the service stops a jog not renewed within 0.2 s
const OPERATION_MS = 180000;  // a set-up, homing or calibration starts a rig session
const JOG_CALL_MS = 60000;  // the first jog may start the session too
const DEG = 180 / Math.PI;

// Both arms' points [base, elbow, end-effector] ([x m, y m] each) at the joint angles `q`
// ([[q1, q2] rad] in ARMS order) from the rig's `geometry` (GET /api/rig: each arm's `base`
// [x m, y m, angle rad] and `link_lengths_m`).
export function armPoints(geometry, q) {
  const out = {};
  ARMS.forEach((arm, a) => {
    const { base, link_lengths_m: [l1, l2] } = geometry.arms[arm];
    const a1 = base[2] + q[a][0];
    const a12 = a1 + q[a][1];
    const elbow = [base[0] + l1 * Math.cos(a1), base[1] + l1 * Math.sin(a1)];
    out[arm] = [[base[0], base[1]], elbow,
                [elbow[0] + l2 * Math.cos(a12), elbow[1] + l2 * Math.sin(a12)]];
  });
  return out;
}

const fmt = (v, digits = 4) => (typeof v === "number" && Number.isFinite(v)
  ? v.toFixed(digits) : "–");
const angle = (v) => (typeof v === "number" ? `${fmt(v)} (${fmt(v * DEG, 1)}°)` : "–");

function cell(row, value) {
  const td = document.createElement("td");
  td.textContent = value;
  row.append(td);
}

const onOff = (v) => (v === true ? "on" : v === false ? "off" : "–");

export class RigPanel {
  // els: the panel's elements by name (console.js); say(text) shows a message; xy the XY
  // view the arms are drawn in.
  constructor(els, say, xy) {
    this.els = els;
    this.say = say;
    this.xy = xy;
    this.status = null;  // the last GET /api/rig
    this.pose = null;  // what the arms are drawn from: {source, q, tick}
    this.arms = null;  // the points drawn (armPoints)
    this.op = null;  // the last operation: {op, state: working|done|refused, text}
    this.jog = { held: null, speed: 0, renewals: 0, releases: 0, error: null };
    this.busy = false;
    this.polling = false;
    this.wake = null;
    for (const op of ["setup", "home", "calibrate"]) {
      els[op].addEventListener("click", () => this.operate(op));
    }
    for (const button of els.jogButtons) this.wireJog(button);
    window.addEventListener("blur", () => this.release());
    document.addEventListener("visibilitychange", () => { if (document.hidden) this.release(); });
    els.moveBy.addEventListener("change", () => this.labelMove());
    els.moveFill.addEventListener("click", () => this.fillMove());
    els.moveGo.addEventListener("click", () => this.move());
    this.labelMove();
    this.poll();
    setInterval(() => this.poll(), STATUS_MS);
  }

  // -- the status -------------------------------------------------------------------------
  async poll() {
    if (this.polling) return;
    this.polling = true;
    try {
      this.onStatus(await api.call("GET", "/api/rig", undefined, { timeoutMs: 2000 }));
    } catch (e) {
      this.els.kind.textContent = `no rig status: ${e.message}`;
    } finally {
      this.polling = false;
    }
  }

  onStatus(s) {
    this.status = s;
    this.render(s);
    const session = s.session || {};
    // between runs the session's measured angles; while a run holds the rig the stream's
    // (streamed), else the last drawn stays
    if (s.run === null && Array.isArray(session.q)) {
      this.drawArms({ source: "rig status", q: session.q, tick: session.tick });
    }
  }

  // The streamed left.q1 ... right.q2 of a run (rad, JOINT_CHANNELS order) at `tick`.
  streamed(values, tick) {
    if (!this.status) return;
    this.drawArms({ source: "stream", q: [values.slice(0, 2), values.slice(2, 4)], tick });
  }

  drawArms(pose) {
    if (!this.status || !this.status.geometry) return;
    this.pose = pose;
    this.arms = armPoints(this.status.geometry, pose.q);
    this.xy.setArms(this.arms, `arms at the measured pose (${pose.source}, tick ${pose.tick})`);
  }

  render(s) {
    const e = this.els;
    e.kind.textContent = `${s.kind}${s.name && s.name !== s.kind ? ` (${s.name})` : ""}, `
      + `profile ${s.profile}${s.persistent ? "" : ": nothing outlives a run"}`;
    const h = s.homing || {};
    e.homed.textContent = h.homed === true ? `homed ${h.utc || ""} by ${h.by || "–"}`
      : h.homed === false ? "NOT homed: Home before a move or a run" : (h.why || "–");
    e.homed.className = h.homed === false ? "warn" : "";
    const c = s.calibration;
    e.calibration.textContent = c
      ? `${Object.entries(c.accel_bias || {}).map(([k, v]) => `${k} ${fmt(v)}`).join(", ")} `
        + `m/s² (${c.utc || ""} by ${c.by || "–"})`
      : "none kept (a run measures its own biases at rest)";
    const session = s.session || {};
    e.session.textContent = !s.session ? "–"
      : `${session.state}${session.tick === undefined ? "" : `, tick ${session.tick}`}`
        + `${session.ended ? `: ${session.ended}` : ""}`;
    e.motion.textContent = session.motion || "–";
    e.run.textContent = s.run === null || s.run === undefined ? "none" : String(s.run);
    const last = s.last_operation;
    e.last.textContent = last
      ? `${last.op} ${last.ok ? "done" : "FAILED"} ${last.utc} by ${last.by || "–"}`
        + `${last.reason ? `: ${last.reason}` : ""}${last.joint
          ? ` (${last.joint} at ${last.speed_rad_s} rad/s)` : ""}`
      : "none";
    e.drives.replaceChildren(...(s.drives || []).map((d) => {
      const row = document.createElement("tr");
      for (const v of [d.axis, `${d.arm}.q${d.joint}`, d.drive, onOff(d.torque_mode),
                       onOff(d.analog_mode), onOff(d.servo)]) cell(row, String(v ?? "–"));
      return row;
    }));
    const truth = s.standin;
    e.truthHead.hidden = !truth;
    e.joints.replaceChildren(...JOINT_CHANNELS.map((name, i) => {
      const [a, j] = [Math.floor(i / 2), i % 2];
      const at = (m) => (Array.isArray(m) ? m[a][j] : undefined);
      const row = document.createElement("tr");
      cell(row, name);
      cell(row, angle(at(session.q)));
      cell(row, angle(at(session.ref)));
      cell(row, angle(at(session.goal)));
      cell(row, fmt(at(session.qd)));
      if (truth) cell(row, angle(at(truth.q)));
      return row;
    }));
    e.truth.textContent = truth ? `stand-in: ${truth.note}, at t = ${fmt(truth.t, 3)} s` : "";
  }

  // -- operations ---------------------------------------------------------------------------
  async operate(op) {
    if (this.busy) {
      this.say(`rig: ${this.op.op} is still working`);
      return;
    }
    const names = { setup: "drive set-up", home: "homing", calibrate: "calibration" };
    this.busy = true;
    this.showOp({ op, state: "working", text: `${names[op]}: working…` });
    try {
      const got = await api.call("POST", `/api/rig/${op}`, undefined, { timeoutMs: OPERATION_MS });
      this.showOp({ op, state: "done", text: `${names[op]}: ${this.answer(op, got)}` });
    } catch (e) {
      this.showOp({ op, state: "refused", text: `${names[op]} refused: ${explain(e)}` });
    } finally {
      this.busy = false;
      this.poll();
    }
  }

  answer(op, got) {
    if (op === "home") return `homed at ${got.utc}`;
    if (op === "calibrate") {
      return `biases ${Object.entries(got.accel_bias).map(([k, v]) => `${k} ${fmt(v)}`)
        .join(", ")} m/s², kept for every run`;
    }
    return `read back and compared: ${Object.entries(got.drives || {}).map(([k, d]) =>
      `${k} torque ${onOff(d.torque_mode)}, analog ${onOff(d.analog_mode)}`).join("; ")}`;
  }

  showOp(op) {
    this.op = op;
    this.els.op.textContent = op.text;
    this.els.op.className = `shown ${op.state}`;
  }

  // -- jog: held on a button (pointer) or on a key (Space / Enter), renewed while held ------
  wireJog(button) {
    const joint = button.dataset.joint;
    const sign = Number(button.dataset.sign);
    button.addEventListener("pointerdown", (event) => {
      if (event.button === 0) this.hold(joint, sign);
    });
    for (const name of ["pointerup", "pointerleave", "pointercancel", "blur"]) {
      button.addEventListener(name, () => this.release());
    }
    button.addEventListener("keydown", (event) => {
      if (event.key !== " " && event.key !== "Enter") return;
      event.preventDefault();  // no click, no scrolling
      if (!event.repeat) this.hold(joint, sign);
    });
    button.addEventListener("keyup", (event) => {
      if (event.key === " " || event.key === "Enter") {
        event.preventDefault();
        this.release();
      }
    });
    button.addEventListener("contextmenu", (event) => event.preventDefault());
  }

  jogSpeed() {
    const max = (this.status && this.status.jog && this.status.jog.max_speed_rad_s) || 0.5;
    const text = this.els.jogSpeed.value;
    const v = Number(text);
    if (text === "" || !Number.isFinite(v) || v <= 0 || v > max) {
      throw new Error(`the jog speed is a number of rad/s above 0 and at most ${max}`);
    }
    return v;
  }

  hold(joint, sign) {
    let speed;
    try {
      speed = sign * this.jogSpeed();
    } catch (e) {
      this.jogText(e.message, true);
      return;
    }
    const was = this.jog.held;
    Object.assign(this.jog, { held: joint, speed, error: null });
    this.jogText(`jogging ${joint} at ${speed > 0 ? "+" : ""}${speed} rad/s (renewed every `
                 + `${JOG_RENEW_MS} ms while held)`);
    if (!was) this.jogLoop();
  }

  release() {
    if (!this.jog.held) return;
    this.jog.held = null;
    if (this.wake) this.wake();
  }

  // One request at a time, so the release is never overtaken by a renewal still on its way.
  async jogLoop() {
    let joint = this.jog.held;
    while (this.jog.held) {
      joint = this.jog.held;
      const sent = performance.now();
      try {
        await api.call("POST", "/api/rig/jog", { joint, speed_rad_s: this.jog.speed },
                       { timeoutMs: JOG_CALL_MS });
        this.jog.renewals += 1;
      } catch (e) {
        this.jog.held = null;
        this.jog.error = explain(e);
        this.jogText(`jog ${joint} refused: ${this.jog.error}`, true);
        return;
      }
      const left = JOG_RENEW_MS - (performance.now() - sent);
      if (left > 0 && this.jog.held) {
        await new Promise((resolve) => {
          this.wake = resolve;
          setTimeout(resolve, left);
        });
        this.wake = null;
      }
    }
    try {
      await api.call("POST", "/api/rig/jog", { joint, speed_rad_s: 0 },
                     { timeoutMs: JOG_CALL_MS });
      this.jog.releases += 1;
      if (!this.jog.held) this.jogText(`${joint} released: stopped where it is`);
    } catch (e) {
      this.jogText(`release of ${joint}: ${explain(e)} (an unrenewed jog stops within 0.2 s)`,
                   true);
    }
  }

  jogText(text, bad = false) {
    this.els.jogState.textContent = text;
    this.els.jogState.className = bad ? "warn" : "muted";
  }

  // -- move to a pose -------------------------------------------------------------------------
  labelMove() {
    const byX = this.els.moveBy.value === "x";
    const units = byX ? ["x (m)", "y (m)"] : ["q1 (rad)", "q2 (rad)"];
    for (const arm of ARMS) {
      const m = this.els.move[arm];
      m.labels.forEach((l, k) => { l.textContent = units[k]; });
      m.error.dataset.field = `${this.els.moveBy.value}.${arm}`;
    }
    this.clearMoveErrors();
  }

  // The move's fields from the arms' measured pose (angles, or the end-effectors' points).
  fillMove() {
    if (!this.pose) {
      this.say("no measured pose yet (the rig session is not running)");
      return;
    }
    const byX = this.els.moveBy.value === "x";
    ARMS.forEach((arm, a) => {
      const values = byX ? this.arms[arm][2] : this.pose.q[a];
      this.els.move[arm].inputs.forEach((input, k) => { input.value = values[k].toFixed(4); });
    });
  }

  clearMoveErrors() {
    for (const span of this.els.moveForm.querySelectorAll(".field-error")) span.textContent = "";
  }

  // The service's {field, reason} at the field's error element, else the nearest enclosing
  // field's (`x.right[0]` at `x.right`), else the form's own.
  showMoveErrors(errors) {
    for (const { field, reason } of errors) {
      let path = field;
      let span = null;
      while (!span) {
        span = path === "" ? this.els.moveError
          : this.els.moveForm.querySelector(`.field-error[data-field="${CSS.escape(path)}"]`);
        if (!span) path = path.replace(/(\[\d+\]|\.?[^.[\]]+)$/, "");
      }
      span.textContent += `${span.textContent ? "; " : ""}${path === field ? "" : `${field}: `}`
        + reason;
    }
  }

  async move() {
    this.clearMoveErrors();
    const by = this.els.moveBy.value;
    const body = { [by]: {} };
    const errors = [];
    for (const arm of ARMS) {
      const texts = this.els.move[arm].inputs.map((i) => i.value.trim());
      if (texts.every((t) => t === "")) continue;  // this arm holds
      const values = texts.map(Number);
      if (texts.some((t) => t === "") || !values.every(Number.isFinite)) {
        errors.push({ field: `${by}.${arm}`, reason: "two numbers, or both empty (holds)" });
      } else body[by][arm] = values;
    }
    if (!errors.length && !Object.keys(body[by]).length) {
      errors.push({ field: "", reason: "give one arm's pose or both" });
    }
    for (const [key, input] of [["speed_rad_s", this.els.moveSpeed],
                                ["torque_share", this.els.moveTorque]]) {
      const text = input.value.trim();
      if (text === "") continue;  // the rig operator's default
      const v = Number(text);
      if (!Number.isFinite(v)) errors.push({ field: key, reason: "a number" });
      else body[key] = v;
    }
    if (errors.length) {
      this.showMoveErrors(errors);
      return;
    }
    this.els.moveError.textContent = "";
    this.els.moveState.textContent = "moving: working…";
    try {
      const got = await api.post("/api/rig/move", body);
      const goal = Object.entries(got.goal).map(([arm, q]) =>
        `${arm} [${q.map((v) => angle(v)).join(", ")}]`).join("; ");
      this.els.moveState.textContent = `moving at tick ${got.tick} to the goal (rad) ${goal}`;
    } catch (e) {
      this.els.moveState.textContent = "";
      const list = e.body && Array.isArray(e.body.errors) ? e.body.errors
        : [{ field: "", reason: explain(e) }];
      this.showMoveErrors(list);
    }
  }
}

// A refusal in the operator's words: unhomed says what to do first.
function explain(e) {
  if (e.body && e.body.state === "unhomed") {
    return `the rig is not homed: Home first (${e.message})`;
  }
  return e.message;
}
