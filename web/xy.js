// The XY view: both end-effectors' paths so far in the plane (from the streamed left.x/y,
// right.x/y), the setup's per-phase targets and its obstacles with their repulsion radius.
// Equal scales on both axes; the frame fits what there is to draw.

const ARMS = { left: "#1f77b4", right: "#d62728" };
const ARM_LINKS = { left: "rgba(31, 119, 180, 0.35)", right: "rgba(214, 39, 40, 0.35)" };
export const XY_CHANNELS = ["left.x", "left.y", "right.x", "right.y"];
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
    this.obstacles = [];
    this.arms = null;  // {arm: [base, elbow, end-effector]} ([x m, y m] each), as drawn
    this.armsLabel = "";
  }

  clear() {
    this.paths = { left: { x: [], y: [] }, right: { x: [], y: [] } };
    this.dirty = true;
  }

  // The setup's JSON form (GET /api/setups/{name}): its phases' targets, its obstacles.
  setSetup(setup) {
    this.targets = { left: [], right: [] };
    for (const phase of (setup && setup.phases) || []) {
      for (const arm of ["left", "right"]) {
        if (Array.isArray(phase[arm])) this.targets[arm].push(phase[arm]);
      }
    }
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
    ctx.fillText(`${(span * 100).toFixed(1)} cm across; x: targets`, 6, height - 6);
    if (this.arms) ctx.fillText(this.armsLabel, 6, 14);
  }
}
