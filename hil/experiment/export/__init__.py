"""A run's trace in the file formats people's tools read (docs/export.md): TRACE30-style text
and CSV (with a sidecar JSON), MAT, HDF5, MCAP and MF4, one module each, all reading the run
directory through `ExportSource` (bounded memory: the trace in chunks), all carrying every
column's unit, the nominal time k T and the real time of each tick, the setup, the
parameter-change log and the software version. `hil export` and the service call `export`.
"""

import importlib
from pathlib import Path

from hil.errors import FieldError, SetupInvalid
from hil.experiment.export.source import ExportSource

# format -> (module, writer function): imported when used, so a text export loads neither
# h5py nor asammdf.
FORMATS = {
    "txt": ("hil.experiment.export.text", "write_txt"),
    "csv": ("hil.experiment.export.text", "write_csv_file"),
    "mat": ("hil.experiment.export.mat", "write_mat"),
    "h5": ("hil.experiment.export.hdf5", "write_h5"),
    "mcap": ("hil.experiment.export.mcap_log", "write_mcap"),
    "mf4": ("hil.experiment.export.mf4", "write_mf4"),
}


def default_path(run_dir, fmt: str) -> Path:
    """Beside the run directory, named after it: runs/x -> runs/x.csv (an export is no file
    of the run's: a rerun into the folder would leave it stale)."""
    run = Path(run_dir).resolve()
    return run.with_name(f"{run.name}.{fmt}")


def export(run_dir, fmt: str, path=None, **options) -> Path:
    """Write the trace of `run_dir` as `fmt` (a key of FORMATS) to `path` (default
    `default_path`); options as ExportSource takes them (channels, from_s, to_s, max_points).
    The path written; hil.errors.SetupInvalid naming the option refused."""
    if fmt not in FORMATS:
        raise SetupInvalid([FieldError("format", f"{fmt!r} is not one of "
                                                 f"{', '.join(FORMATS)}")])
    src = ExportSource(run_dir, **options)
    path = Path(path) if path is not None else default_path(run_dir, fmt)
    module, name = FORMATS[fmt]
    getattr(importlib.import_module(module), name)(src, path)
    return path


__all__ = ["FORMATS", "ExportSource", "default_path", "export"]
