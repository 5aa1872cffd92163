// Live parameter edits as a group (POST /api/runs/{id}/params): several writable symbols
// changed together at one tick (the next one, or one given), stepped or ramped over some
// ticks; the loop checks the whole group (a gain matrix stays symmetric positive definite)
// and a refusal shows its reason. `group` is the group being put together, name -> value.

import { post } from "./api.js";

export class ParamGroup {
  // els: {param, value, add, list, tick, ramp, apply}; say(text) shows a message;
  // runOf() the run the page follows
  constructor(els, say, runOf) {
    this.els = els;
    this.say = say;
    this.runOf = runOf;
    this.group = new Map();
    this.units = new Map();
    this.last = null;  // the loop's reply to the last group sent
    els.add.addEventListener("click", () => this.add());
    els.apply.addEventListener("click", () => this.apply());
  }

  // The setup's writable symbols (its symbol table's `writable` entries).
  setSymbols(symbols) {
    const select = this.els.param;
    select.replaceChildren();
    this.units = new Map(symbols.map((s) => [s.name, s.unit || ""]));
    for (const s of symbols) {
      const option = document.createElement("option");
      option.value = s.name;
      option.textContent = s.unit ? `${s.name} (${s.unit})` : s.name;
      select.append(option);
    }
    for (const name of [...this.group.keys()]) if (!this.units.has(name)) this.group.delete(name);
    this.render();
  }

  add() {
    const name = this.els.param.value;
    const text = this.els.value.value;
    const value = Number(text);
    if (!name || text === "" || !Number.isFinite(value)) {
      this.say("a parameter and a number first");
      return;
    }
    this.group.set(name, value);
    this.render();
  }

  render() {
    this.els.list.replaceChildren(...[...this.group].map(([name, value]) => {
      const item = document.createElement("li");
      const remove = document.createElement("button");
      remove.type = "button";
      remove.textContent = `Remove ${name}`;
      remove.addEventListener("click", () => {
        this.group.delete(name);
        this.render();
      });
      const unit = this.units.get(name);
      item.append(document.createTextNode(`${name} = ${value}${unit ? ` ${unit}` : ""} `),
                  remove);
      return item;
    }));
  }

  async apply() {
    const run = this.runOf();
    if (!run || !this.group.size) {
      this.say("a running run and a group of one or more parameters first");
      return;
    }
    const body = { values: Object.fromEntries(this.group) };
    const tick = this.els.tick.value;
    if (tick !== "") body.at_tick = Number(tick);
    const ramp = this.els.ramp.value;
    if (ramp !== "") body.ramp_ticks = Number(ramp);
    const what = [...this.group].map(([n, v]) => `${n} = ${v}`).join(", ");
    try {
      this.last = await post(`/api/runs/${run.id}/params`, body);
      const ramped = body.ramp_ticks ? `, ramped over ${body.ramp_ticks} ticks` : "";
      this.say(`group applied at tick ${this.last.at_tick}${ramped}: ${what}`);
    } catch (e) {
      this.last = null;
      this.say(`group refused (${what}): ${e.message}`);
    }
  }
}
