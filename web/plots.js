// Live trace plots (uPlot): each plot holds its own channels' samples as they arrive, time
// in seconds from the run's start on x. `data` is the plot's own copy, [t, ch1, ch2, ...],
// what uPlot draws and what the page exposes (window.hilConsole.plots[i].data).

import uPlot from "/vendor/uplot/uPlot.esm.js";

const MAX_POINTS = 200000;  // per plot; past it the oldest samples go (a long run at 1 kHz)
const COLOURS = ["#1f77b4", "#d62728", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b",
                 "#e377c2", "#17becf"];
const HEIGHT_PX = 220;

export class TracePlot {
  // channels: [{name, unit}]
  constructor(parent, channels, onRemove) {
    this.channels = channels;
    this.data = [[], ...channels.map(() => [])];
    this.dirty = false;
    this.draws = 0;  // setData calls: a paused view makes none
    this.box = document.createElement("div");
    const head = document.createElement("div");
    head.className = "plot-head";
    const title = document.createElement("span");
    title.textContent = channels.map((c) => (c.unit ? `${c.name} (${c.unit})` : c.name))
      .join(", ");
    const remove = document.createElement("button");
    remove.type = "button";
    remove.textContent = "Remove plot";
    remove.addEventListener("click", () => onRemove(this));
    head.append(title, remove);
    const area = document.createElement("div");
    this.box.append(head, area);
    parent.append(this.box);
    this.uplot = new uPlot({
      width: Math.max(300, parent.clientWidth - 10), height: HEIGHT_PX,
      scales: { x: { time: false } },
      series: [{ label: "t (s)" }, ...channels.map((c, i) => ({
        label: c.unit ? `${c.name} (${c.unit})` : c.name,
        stroke: COLOURS[i % COLOURS.length], width: 1.5,
      }))],
      axes: [{ label: "t (s)" }, {}],
    }, this.data, area);
  }

  clear() {
    this.data = [[], ...this.channels.map(() => [])];
    this.dirty = true;
  }

  // t: the samples' times (s); columns[j]: channel j's values at those times.
  append(t, columns) {
    this.data[0].push(...t);
    columns.forEach((col, j) => this.data[j + 1].push(...col));
    const over = this.data[0].length - MAX_POINTS;
    if (over > 0) this.data.forEach((series) => series.splice(0, over));
    this.dirty = true;
  }

  // Draws what arrived since the last draw; windowS > 0 shows the last windowS seconds.
  draw(windowS) {
    if (!this.dirty) return;
    this.dirty = false;
    this.draws += 1;
    const t = this.data[0];
    if (windowS > 0 && t.length) {
      const end = t[t.length - 1];
      this.uplot.setData(this.data, false);
      this.uplot.setScale("x", { min: Math.max(t[0], end - windowS), max: end });
    } else {
      this.uplot.setData(this.data);
    }
  }

  resize(width) {
    this.uplot.setSize({ width: Math.max(300, width - 10), height: HEIGHT_PX });
  }

  destroy() {
    this.uplot.destroy();
    this.box.remove();
  }
}
