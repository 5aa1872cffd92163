// The XY view: both end-effectors' paths so far in the plane (from the streamed left.x/y,
// right.x/y), the setup's per-phase targets, the straight segment of each phase begun (from
// where the arm was at the phase's first streamed tick to its target), the payload's string
// between the end-effectors at the newest sample, and the obstacles with their repulsion
// radius. What is drawn is what hil/experiment/figure.py draws of a run. Equal scales on both
// axes; the frame fits what there is to draw.

const ARMS = { left: "#1f77b4", right: "#d62728" };
const ARM_LINKS = { left: "rgba(31, 119, 180, 0.35)", right: "rgba(214, 39, 40, 0.35)" };
const PAYLOAD = "#2ca02c";
export const XY_CHANNELS = ["left.x", "left.y", "right.x", "right.y"];
// The setup controller's phase index: a phase begins at a sample whose index differs from
// the sample before (figure.py's PHASE).
export const PHASE_CHANNEL = "exp.phase";
const MARGIN_PX = 24;

function range(values) {
  let lo = Infinity, hi = -Infinity;
  for (const v of values) {
    if (v < lo) lo = v;
    if (v > hi) hi = v;
  }
  return [lo, hi];
}

export class XYView {
  constructor(canvas) {
    this.canvas = canvas;
    this.clear();
    this.targets = { left: [], right: [] };
    this.phases = [];  // per phase {left, right}: its target [x m, y m] for the arm, or null
    this.payload = false;
    this.obstacles = [];
    this.arms = null;  // {arm: [base, elbow, end-effector]} ([x m, y m] each), as drawn
    this.armsLabel = "";
  }

  clear() {
    this.paths = { left: { x: [], y: [] }, right: { x: [], y: [] } };
    this.phaseStarts = {};  // phase index: {tick, at: {arm: [x m, y m]}} at its first sample
    this.lastPhase = null;
    this.dirty = true;
  }

  // The setup's JSON form (GET /api/setups/{name}): its phases' targets, its obstacles.
  setSetup(setup) {
    this.targets = { left: [], right: [] };
    this.phases = [];
    for (const phase of (setup && setup.phases) || []) {
      const targets = {};
      for (const arm of ["left", "right"]) {
        targets[arm] = Array.isArray(phase[arm]) ? phase[arm] : null;
        if (targets[arm]) this.targets[arm].push(phase[arm]);
      }
      this.phases.push(targets);
    }
    this.payload = Boolean(setup && setup.plant && setup.plant.payload);
    this.obstacles = ((setup && setup.obstacles) || []).map((o) => ({
      position: o.position, radius: o.radius_m || 0, influence: o.influence_m || 0,
    }));
    this.dirty = true;
  }

  append(arm, xs, ys) {
    this.paths[arm].x.push(...xs);
    this.paths[arm].y.push(...ys);
    this.dirty = true;
  }

  // One frame of the stream: its `ticks`, the phase index at each (null when the setup's
  // controller publishes none: the run is then phase 0 from its first sample, as in
  // figure.py) and {arm: [xs, ys]} (m) of the arms streamed.
  appendFrame(ticks, phase, arms) {
    for (let i = 0; i < ticks.length; i++) {
      const p = phase ? phase[i] : 0;
      if (p === this.lastPhase) continue;
      this.lastPhase = p;
      if (p in this.phaseStarts) continue;  // a phase begun again keeps its first start
      const at = {};
      for (const [arm, [xs, ys]] of Object.entries(arms)) at[arm] = [xs[i], ys[i]];
      this.phaseStarts[p] = { tick: ticks[i], at };
    }
    for (const [arm, [xs, ys]] of Object.entries(arms)) this.append(arm, xs, ys);
  }

  // The straight segment of each phase begun and each arm the phase gives a target:
  // {phase, arm, tick (the phase's first sample), start, end (the target)}, [x m, y m].
  get segments() {
    const out = [];
    for (const [p, start] of Object.entries(this.phaseStarts)) {
      const targets = this.phases[p];
      if (!targets) continue;
      for (const arm of ["left", "right"]) {
        if (targets[arm] && start.at[arm]) {
          out.push({ phase: Number(p), arm, tick: start.tick, start: start.at[arm],
                     end: targets[arm] });
        }
      }
    }
    return out;
  }

  // The payload's string at the newest sample: [left end-effector, right end-effector]
  // ([x m, y m] each), or null (no payload in the setup, or no sample of both arms yet).
  get payloadLine() {
    const { left, right } = this.paths;
    if (!this.payload || !left.x.length || !right.x.length) return null;
    const n = left.x.length - 1, m = right.x.length - 1;
    return [[left.x[n], left.y[n]], [right.x[m], right.y[m]]];
  }

  // Both arms' points (web/rig.js armPoints) and what they were drawn from; kept through a
  // clear(): the arms stand somewhere whether or not a path is drawn.
  setArms(arms, label) {
    this.arms = arms;
    this.armsLabel = label;
    this.dirty = true;
  }

  bounds() {
    const xs = [], ys = [];
    for (const arm of ["left", "right"]) {
      const p = this.paths[arm];
      if (p.x.length) { xs.push(...range(p.x)); ys.push(...range(p.y)); }
      for (const [x, y] of this.targets[arm]) { xs.push(x); ys.push(y); }
    }
    for (const points of Object.values(this.arms || {})) {
      for (const [x, y] of points) { xs.push(x); ys.push(y); }
    }
    for (const o of this.obstacles) {
      const r = Math.max(o.radius, o.influence);
      xs.push(o.position[0] - r, o.position[0] + r);
      ys.push(o.position[1] - r, o.position[1] + r);
    }
    if (!xs.length) return null;
    return { x0: Math.min(...xs), x1: Math.max(...xs), y0: Math.min(...ys), y1: Math.max(...ys) };
  }

  draw() {
    if (!this.dirty) return;
    this.dirty = false;
    const ctx = this.canvas.getContext("2d");
    const { width, height } = this.canvas;
    ctx.clearRect(0, 0, width, height);
    const b = this.bounds();
    if (!b) return;
    const span = Math.max(b.x1 - b.x0, b.y1 - b.y0, 0.05);  // m
    const scale = Math.min(width - 2 * MARGIN_PX, height - 2 * MARGIN_PX) / span;  // px/m
    const cx = (b.x0 + b.x1) / 2, cy = (b.y0 + b.y1) / 2;
    const px = (x) => width / 2 + (x - cx) * scale;
    const py = (y) => height / 2 - (y - cy) * scale;  // y up, as in the thesis's figures
    for (const o of this.obstacles) {
      ctx.strokeStyle = "#999";
      ctx.setLineDash([4, 3]);
      ctx.beginPath();
      ctx.arc(px(o.position[0]), py(o.position[1]), o.influence * scale, 0, 2 * Math.PI);
      ctx.stroke();
      ctx.setLineDash([]);
      ctx.fillStyle = "#bbb";
      ctx.beginPath();
      ctx.arc(px(o.position[0]), py(o.position[1]), Math.max(2, o.radius * scale), 0,
              2 * Math.PI);
      ctx.fill();
    }
    for (const [arm, points] of Object.entries(this.arms || {})) {
      ctx.strokeStyle = ARM_LINKS[arm];
      ctx.lineWidth = 5;
      ctx.lineCap = "round";
      ctx.beginPath();
      points.forEach(([x, y], i) => (i ? ctx.lineTo(px(x), py(y)) : ctx.moveTo(px(x), py(y))));
      ctx.stroke();
      ctx.lineCap = "butt";
      ctx.fillStyle = "#333";
      ctx.fillRect(px(points[0][0]) - 4, py(points[0][1]) - 4, 8, 8);  // the shoulder's base
      ctx.beginPath();
      ctx.arc(px(points[1][0]), py(points[1][1]), 3, 0, 2 * Math.PI);  // the elbow
      ctx.fill();
    }
    const line = this.payloadLine;
    if (line) {
      ctx.strokeStyle = PAYLOAD;
      ctx.lineWidth = 1.5;
      ctx.beginPath();
      ctx.moveTo(px(line[0][0]), py(line[0][1]));
      ctx.lineTo(px(line[1][0]), py(line[1][1]));
      ctx.stroke();
    }
    for (const { arm, start, end } of this.segments) {
      ctx.strokeStyle = ARMS[arm];
      ctx.lineWidth = 1;
      ctx.setLineDash([1, 3]);
      ctx.beginPath();
      ctx.moveTo(px(start[0]), py(start[1]));
      ctx.lineTo(px(end[0]), py(end[1]));
      ctx.stroke();
      ctx.setLineDash([]);
    }
    for (const [arm, colour] of Object.entries(ARMS)) {
      const p = this.paths[arm];
      ctx.strokeStyle = colour;
      ctx.lineWidth = 1.5;
      ctx.beginPath();
      for (let i = 0; i < p.x.length; i++) {
        if (i === 0) ctx.moveTo(px(p.x[i]), py(p.y[i]));
        else ctx.lineTo(px(p.x[i]), py(p.y[i]));
      }
      ctx.stroke();
      for (const [x, y] of this.targets[arm]) {
        ctx.strokeStyle = colour;
        ctx.beginPath();
        ctx.moveTo(px(x) - 5, py(y) - 5); ctx.lineTo(px(x) + 5, py(y) + 5);
        ctx.moveTo(px(x) - 5, py(y) + 5); ctx.lineTo(px(x) + 5, py(y) - 5);
        ctx.stroke();
      }
    }
    ctx.fillStyle = "#555";
    ctx.font = "12px system-ui, sans-serif";
    ctx.fillText(`x: targets, dotted: straight paths${this.payload ? ", green: string" : ""}`,
                 6, height - 22);
    ctx.fillText(`${(span * 100).toFixed(1)} cm across`, 6, height - 6);
    if (this.arms) ctx.fillText(this.armsLabel, 6, 14);
  }
}
