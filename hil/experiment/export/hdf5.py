"""HDF5 (`.h5`, h5py): one 1-D float64 dataset per column, chunked and written block by block.

    /time/tick, /time/t, /time/t_real    the time columns (attribute `unit`)
    /channels/<name>                     each channel (attributes `unit`, `description`)
    /meta/setup, /meta/param_log, /meta/param_changes, /meta/software, /meta/run
                                         JSON text (scalar strings)
    /meta/export                         the whole metadata as JSON text
    root attributes                      format, version, setup_name, period_s, t0_unix_s

pandas: `f = h5py.File("run.h5"); pd.DataFrame({k: v[:] for k, v in f["channels"].items()},
index=f["time/t"][:])`. MATLAB: `h5read("run.h5", "/channels/left.q1")`,
`jsondecode(h5read("run.h5", "/meta/setup"))`.
"""

import json

import h5py

from hil.experiment.export.source import TIME_COLUMNS, ExportSource

CHUNK_ROWS = 1 << 14
META_KEYS = ("setup", "param_log", "param_changes", "software", "run")


def write_h5(src: ExportSource, path):
    # The chunk cache of each dataset holds the chunk being filled, no more: the memory is
    # that of one block of the trace, however many channels.
    with h5py.File(path, "w", rdcc_nbytes=2 * CHUNK_ROWS * 8) as f:
        f.attrs.update({"format": src.meta["format"], "version": src.meta["version"],
                        "setup_name": src.meta["setup_name"] or "",
                        "period_s": src.period_s,
                        "t0_unix_s": src.meta["t0_unix_s"] if src.meta["t0_unix_s"] is not None
                        else float("nan")})
        meta = f.create_group("meta")
        for key in META_KEYS:
            meta.create_dataset(key, data=json.dumps(src.meta[key], default=str))
        meta.create_dataset("export", data=src.meta_json())
        datasets = []
        for n in src.names:
            where = f"time/{n}" if n in TIME_COLUMNS else f"channels/{n}"
            d = f.create_dataset(where, shape=(src.rows,), dtype="<f8",
                                 chunks=(max(1, min(src.rows, CHUNK_ROWS)),))
            d.attrs["unit"] = src.units[n]
            d.attrs["description"] = src.descriptions[n]
            datasets.append(d)
        row = 0
        for block in src.blocks():
            for i, d in enumerate(datasets):
                d[row:row + len(block)] = block[:, i]
            row += len(block)
