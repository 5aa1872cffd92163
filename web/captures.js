// Triggers and single captures, as halscope has them (hil/loop/trigger.py): the trigger is
// armed in the loop (POST /api/runs/{id}/captures: symbol, kind, level, mode, points, the
// pre-trigger share, decimation, channels) and each capture is exact to the tick; the newest
// one (GET /api/runs/{id}/captures/latest) is drawn in its own plot, time from the trigger
// tick in s. `latest` is the capture drawn, as the service sent it.

import { ApiError, get, post } from "./api.js";
import { TracePlot } from "./plots.js";

const POLL_MS = 300;

export class Captures {
  // els: {symbol, kind, level, mode, points, pre, decimation, channels, arm, state, plot};
  // say(text) shows a message; runOf() the run the page follows
  constructor(els, say, runOf) {
    this.els = els;
    this.say = say;
    this.runOf = runOf;
    this.armed = null;  // the loop's reply to the last arming
    this.latest = null;
    this.plot = null;
    this.timer = null;
    els.arm.addEventListener("click", () => this.arm());
  }

  setSymbols(symbols) {
    const select = this.els.symbol;
    const was = select.value;
    select.replaceChildren();
    for (const s of symbols) {
      const option = document.createElement("option");
      option.value = s.name;
      option.textContent = s.unit ? `${s.name} (${s.unit})` : s.name;
      select.append(option);
    }
    if (symbols.some((s) => s.name === was)) select.value = was;
  }

  body() {
    const e = this.els;
    const body = { symbol: e.symbol.value, kind: e.kind.value, mode: e.mode.value };
    for (const [key, input] of [["level", e.level], ["points", e.points], ["pre", e.pre],
                                ["decimation", e.decimation]]) {
      if (input.value !== "") body[key] = Number(input.value);
    }
    const channels = e.channels.value.split(",").map((c) => c.trim()).filter(Boolean);
    if (channels.length) body.channels = channels;
    return body;
  }

  async newest(run) {
    try {
      return await get(`/api/runs/${run.id}/captures/latest`);
    } catch (e) {
      if (e instanceof ApiError && e.status === 404) return null;  // none completed yet
      throw e;
    }
  }

  async arm() {
    const run = this.runOf();
    if (!run) {
      this.say("captures: a running run first");
      return;
    }
    const body = this.body();
    try {
      const before = await this.newest(run);
      this.armed = await post(`/api/runs/${run.id}/captures`, body);
      this.text(`armed: ${body.symbol} ${body.kind} ${body.level ?? 0} (${body.mode})`);
      this.watch(run, before ? before.generation : null);
    } catch (e) {
      this.say(`captures: ${e.message}`);
    }
  }

  // Asks for the newest capture until one newer than `seen` arrives or the run ends.
  watch(run, seen) {
    clearTimeout(this.timer);
    const once = async () => {
      if (this.runOf() !== run) return;
      let got = null;
      try {
        got = await this.newest(run);
      } catch (e) {
        this.say(`captures: ${e.message}`);
      }
      if (got && got.generation !== seen) {
        this.show(got);
        if (this.armed && this.armed.config.mode === "single") return;
        seen = got.generation;
      }
      if (!run.record) this.timer = setTimeout(once, POLL_MS);
    };
    this.timer = setTimeout(once, POLL_MS);
  }

  text(value) {
    this.els.state.textContent = value;
  }

  show(capture) {
    this.latest = capture;
    const channels = capture.channels;
    if (this.plot) this.plot.destroy();
    this.plot = new TracePlot(this.els.plot, channels, () => {
      this.plot.destroy();
      this.plot = null;
    });
    const t = capture.ticks.map((k) => (k - capture.trigger_tick) * capture.period_s);
    this.plot.append(t, channels.map((c) => capture.samples[c.name]));
    this.plot.draw(0);
    this.text(`captured: trigger at tick ${capture.trigger_tick}${capture.forced ? " (forced)"
      : ""}, ${capture.ticks.length} points every ${capture.decimation} ticks; t from the `
      + "trigger (s)");
  }
}
