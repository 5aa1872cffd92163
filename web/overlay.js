// Overlays of finished runs, as the thesis compares them: up to six runs' end-effector paths
// on one XY figure and one chosen signal over time on one plot, curves a, b, c ... with a
// legend naming each run (its id and setup). Each run comes decimated from the service's
// export, GET /api/runs/{id}/trace.csv?channels=...&max_points=... (docs/service.md).
// `data` holds what is drawn (window.hilConsole.overlay): per run its ticks, times and columns,
// and the XY curves, one per run and arm.

import uPlot from "/vendor/uplot/uPlot.esm.js";
import { token } from "./api.js";
import { XY_CHANNELS } from "./xy.js";

export const MAX_RUNS = 6;
export const MAX_POINTS = 2000;  // per run: enough for a figure, small to download
const COLOURS = ["#1f77b4", "#d62728", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b"];
const LETTERS = "abcdef";
const OVERLAYABLE = new Set(["done", "stopped", "faulted", "interrupted"]);  // ended, traced
const MARGIN_PX = 28;
const HEIGHT_PX = 240;

// The export's CSV (docs/export.md): a header row `name [unit]`, one row a tick.
export function parseTraceCsv(text) {
  const lines = text.split("\n").filter((line) => line && line[0] !== "#");
  const names = lines[0].split(",").map((h) => h.replace(/ \[.*\]$/, ""));
  const columns = Object.fromEntries(names.map((n) => [n, new Array(lines.length - 1)]));
  for (let i = 1; i < lines.length; i++) {
    const cells = lines[i].split(",");
    names.forEach((n, j) => { columns[n][i - 1] = Number(cells[j]); });
  }
  return columns;
}

async function fetchTrace(runId, channels) {
  const query = new URLSearchParams({ channels: channels.join(","),
                                      max_points: String(MAX_POINTS) });
  const headers = token() ? { authorization: `Bearer ${token()}` } : {};
  const response = await fetch(`/api/runs/${runId}/trace.csv?${query}`,
                               { headers, cache: "no-store" });
  if (!response.ok) {
    let reason = `HTTP ${response.status}`;
    try {
      const body = await response.json();
      reason = body.errors ? body.errors.map((e) => `${e.field}: ${e.reason}`).join("; ")
        : `${response.status}: ${body.detail}`;
    } catch { /* not JSON: the status says enough */ }
    throw new Error(reason);
  }
  return parseTraceCsv(await response.text());
}

export class Overlay {
  // canvas: the XY figure; plotBox: where the signal's plot goes; legend: an <ol>
  constructor(canvas, plotBox, legend) {
    this.canvas = canvas;
    this.plotBox = plotBox;
    this.legend = legend;
    this.chosen = new Map();  // run id -> the history's row of it, in the order ticked
    this.data = { runs: [], curves: [], signal: null, legend: [] };
    this.uplot = null;
  }

  // Tick or untick a run; false (and nothing chosen) when it would be the seventh.
  choose(run, on) {
    if (!on) {
      this.chosen.delete(run.id);
      return true;
    }
    if (this.chosen.size >= MAX_RUNS && !this.chosen.has(run.id)) return false;
    this.chosen.set(run.id, run);
    return true;
  }

  // The history row's cell: a checkbox for a run whose trace can be overlaid; `say` shows
  // the refusal of a seventh.
  cell(run, say) {
    const td = document.createElement("td");
    if (!OVERLAYABLE.has(run.state) || run.trace_pruned) return td;
    const box = document.createElement("input");
    box.type = "checkbox";
    box.className = "overlay-pick";
    box.id = `overlay-pick-${run.id}`;
    box.checked = this.chosen.has(run.id);
    box.setAttribute("aria-label", `overlay run ${run.id}`);
    box.addEventListener("change", () => {
      if (!this.choose(run, box.checked)) {
        box.checked = false;
        say(`run ${run.id}: at most ${MAX_RUNS} runs on one overlay; untick one first`);
      }
    });
    td.append(box);
    return td;
  }

  // Downloads every chosen run and draws them; `signal` (a channel name, or "") over time.
  async show(signal) {
    const runs = [...this.chosen.values()];
    const channels = [...XY_CHANNELS, ...(signal && !XY_CHANNELS.includes(signal) ? [signal]
      : [])];
    const traces = await Promise.all(runs.map((r) => fetchTrace(r.id, channels)
      .catch((e) => { throw new Error(`run ${r.id}: ${e.message}`); })));
    this.data = {
      signal: signal || null,
      runs: runs.map((r, i) => ({ letter: LETTERS[i], id: r.id, setup: r.setup_name,
                                  ticks: traces[i].tick, t: traces[i].t,
                                  columns: traces[i] })),
      curves: [],
      legend: runs.map((r, i) => `${LETTERS[i]}: run ${r.id} (${r.setup_name}, ${r.state})`),
    };
    this.data.runs.forEach((r, i) => {
      for (const arm of ["left", "right"]) {
        this.data.curves.push({ letter: r.letter, run: r.id, arm, colour: COLOURS[i],
                                x: r.columns[`${arm}.x`], y: r.columns[`${arm}.y`] });
      }
    });
    this.drawLegend();
    this.drawXY();
    this.drawSignal();
  }

  clear() {
    this.chosen.clear();
    this.data = { runs: [], curves: [], signal: null, legend: [] };
    this.drawLegend();
    this.drawXY();
    this.drawSignal();
  }

  drawLegend() {
    this.legend.replaceChildren(...this.data.legend.map((line, i) => {
      const item = document.createElement("li");
      const swatch = document.createElement("span");
      swatch.className = `swatch c${i}`;
      item.append(swatch, document.createTextNode(line));  // the setup's name: a user's text
      return item;
    }));
  }

  drawXY() {
    const ctx = this.canvas.getContext("2d");
    const { width, height } = this.canvas;
    ctx.clearRect(0, 0, width, height);
    const xs = this.data.curves.flatMap((c) => c.x);
    const ys = this.data.curves.flatMap((c) => c.y);
    if (!xs.length) return;
    const x0 = Math.min(...xs), x1 = Math.max(...xs), y0 = Math.min(...ys), y1 = Math.max(...ys);
    const span = Math.max(x1 - x0, y1 - y0, 0.05);  // m
    const scale = Math.min(width - 2 * MARGIN_PX, height - 2 * MARGIN_PX) / span;  // px/m
    const px = (x) => width / 2 + (x - (x0 + x1) / 2) * scale;
    const py = (y) => height / 2 - (y - (y0 + y1) / 2) * scale;  // y up, as the thesis draws
    ctx.font = "bold 13px system-ui, sans-serif";
    for (const c of this.data.curves) {
      ctx.strokeStyle = c.colour;
      ctx.lineWidth = 1.5;
      ctx.setLineDash(c.arm === "right" ? [5, 3] : []);
      ctx.beginPath();
      c.x.forEach((x, i) => (i ? ctx.lineTo(px(x), py(c.y[i])) : ctx.moveTo(px(x), py(c.y[i]))));
      ctx.stroke();
      const last = c.x.length - 1;
      ctx.fillStyle = c.colour;
      ctx.fillText(c.letter, px(c.x[last]) + 4, py(c.y[last]) - 4);
    }
    ctx.setLineDash([]);
    ctx.fillStyle = "#555";
    ctx.font = "12px system-ui, sans-serif";
    ctx.fillText(`${(span * 100).toFixed(1)} cm across; left solid, right dashed`, 6,
                 height - 6);
  }

  drawSignal() {
    if (this.uplot) {
      this.uplot.destroy();
      this.uplot = null;
    }
    const signal = this.data.signal;
    if (!signal || !this.data.runs.length) return;
    // one time axis for every run: uPlot.join puts null where a run has no sample
    const joined = uPlot.join(this.data.runs.map((r) => [r.t, r.columns[signal]]));
    this.uplot = new uPlot({
      width: Math.max(300, this.plotBox.clientWidth - 10), height: HEIGHT_PX,
      scales: { x: { time: false } },
      series: [{ label: "t (s)" }, ...this.data.runs.map((r, i) => ({
        label: `${r.letter}: ${signal}`, stroke: COLOURS[i], width: 1.5, spanGaps: true,
      }))],
      axes: [{ label: "t (s)" }, { label: signal }],
    }, joined, this.plotBox);
  }

  resize() {
    if (this.uplot) {
      this.uplot.setSize({ width: Math.max(300, this.plotBox.clientWidth - 10),
                           height: HEIGHT_PX });
    }
  }
}
