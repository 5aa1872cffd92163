"""TRACE30-style text (`.txt`) and CSV (`.csv`): the columns `tick t t_real` and the channels,
every float64 written exactly (17 significant digits), through the trace file's writers
(hil.loop.trace_file.write_ascii, write_csv). The metadata (units, setup, parameter-change log,
software version) is the sidecar JSON `FILE.json` beside it.

- text: three `%` comment lines (a title, the names, the units with "-" for none), then one
  line per tick: `numpy.loadtxt(FILE, comments="%")`, MATLAB `load -ascii`;
- CSV: one header row `name [unit]`, then one row per tick: `csv.reader`,
  `numpy.loadtxt(FILE, delimiter=",", skiprows=1)`, `pandas.read_csv`.
"""

from pathlib import Path

from hil.experiment.export.source import ExportSource
from hil.loop.trace_file import write_ascii, write_csv

EXACT = "%.17g"


def sidecar(path) -> Path:
    """The metadata file of the export `path`."""
    return Path(str(path) + ".json")


def _write(src: ExportSource, path, write):
    units = [src.units[n] for n in src.names]
    with open(path, "w") as f:
        write(f, units)
    sidecar(path).write_text(src.meta_json() + "\n")


def write_txt(src: ExportSource, path):
    title = (f"hil trace {src.meta['setup_name']!r}, {src.rows} ticks, period "
             f"{src.period_s:g} s; metadata in {sidecar(path).name}")
    _write(src, path, lambda f, units: write_ascii(f, src.names, units, src.blocks(), title,
                                                   EXACT))


def write_csv_file(src: ExportSource, path):
    _write(src, path, lambda f, units: write_csv(f, src.names, units, src.blocks(), EXACT))
