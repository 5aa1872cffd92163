"""Every export format read back with its own library (numpy.loadtxt, csv, scipy.io.loadmat,
h5py, mcap's reader, asammdf), for the tests that download traces."""

import csv
import io
import json

import h5py
import numpy as np
import scipy.io
from asammdf import MDF
from mcap.reader import make_reader


def read_back(fmt: str, data: bytes, tmp_path, channels) -> dict:
    """An export of `channels` in format `fmt`, read back with the format's own library:
    column name -> values (`tick` among them)."""
    path = tmp_path / f"x.{fmt}"
    path.write_bytes(data)
    if fmt == "txt":
        names = data.decode().splitlines()[1].split()[1:]
        return dict(zip(names, np.loadtxt(path, comments="%").T, strict=True))
    if fmt == "csv":
        rows = list(csv.reader(io.StringIO(data.decode())))
        names = [h.split(" [")[0] for h in rows[0]]
        return dict(zip(names, np.array(rows[1:], dtype=np.float64).T, strict=True))
    if fmt == "mat":
        m = scipy.io.loadmat(path, simplify_cells=True)
        return {channel: np.ravel(m[var]) for var, channel in m["hil_names"].items()}
    if fmt == "h5":
        with h5py.File(path, "r") as f:
            return {k: g[k][()] for g in (f["time"], f["channels"]) for k in g}
    if fmt == "mcap":
        with open(path, "rb") as f:
            rows = [json.loads(m.data) for _, _, m in make_reader(f).iter_messages()]

        def at(obj, name):
            for part in name.split("."):
                obj = obj[part]
            return obj

        return {n: np.array([at(r, n) for r in rows]) for n in ["tick", *channels]}
    mdf = MDF(path)
    try:
        return {n: mdf.get(n).samples.astype(np.float64) for n in ["tick", *channels]}
    finally:
        mdf.close()
