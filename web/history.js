// The runs' history rows (GET /api/runs, docs/service.md): id, setup, state, created, fault,
// who started it, notes, and the downloads of each run in every format the service offers.

import { token } from "./api.js";

// What a run's row offers to download: the exports (docs/service.md), the figure, the trace.
const DOWNLOADS = [["csv", "trace.csv"], ["txt", "trace.txt"], ["mat", "trace.mat"],
                   ["h5", "trace.h5"], ["mcap", "trace.mcap"], ["mf4", "trace.mf4"],
                   ["png", "figure.png"], ["svg", "figure.svg"], ["htr", "files/trace.htr"]];

// A download through fetch, so the tab's token goes with it (a link cannot carry it).
async function download(runId, file, say) {
  try {
    const headers = token() ? { authorization: `Bearer ${token()}` } : {};
    const response = await fetch(`/api/runs/${runId}/${file}`, { headers, cache: "no-store" });
    if (!response.ok) throw new Error(`HTTP ${response.status}`);
    const url = URL.createObjectURL(await response.blob());
    const a = document.createElement("a");
    a.href = url;
    a.download = `run-${runId}-${file.split("/").pop()}`;
    document.body.append(a);
    a.click();
    a.remove();
    setTimeout(() => URL.revokeObjectURL(url), 60000);
    say(`run ${runId}: ${a.download}`);
  } catch (e) {
    say(`run ${runId} ${file}: ${e.message}`);
  }
}

// One run's row of the history: every cell is text, the notes included; the overlay's
// checkbox first, the downloads last.
export function runRow(run, overlay, say) {
  const tr = document.createElement("tr");
  const cells = [run.id, run.setup_name, run.state, (run.created_utc || "").slice(0, 19),
                 run.fault ? `${run.fault} ${run.fault_detail || ""}` : "", run.started_by,
                 run.notes];
  cells.forEach((value, i) => {
    const td = document.createElement("td");
    td.textContent = value === null || value === undefined ? "" : String(value);
    if (i === cells.length - 1) td.className = "notes";
    tr.append(td);
  });
  const files = document.createElement("td");
  for (const [label, file] of DOWNLOADS) {
    const button = document.createElement("button");
    button.type = "button";
    button.className = "file";
    button.dataset.file = file;
    button.textContent = label;
    button.addEventListener("click", () => download(run.id, file, say));
    files.append(button);
  }
  tr.dataset.run = String(run.id);
  tr.prepend(overlay.cell(run, say));
  tr.append(files);
  return tr;
}
