"""MF4 (`.mf4`, ASAM MDF 4.10 through asammdf): one channel group whose master channel is the
ticks' real time t_real (s from tick 0's deadline; the file's start time is the run's t0),
then `tick`, `t` (the nominal time k T) and every channel with its unit and description as
the channel comment; the metadata is in the embedded attachments `setup.json`,
`param_log.json` and `export.json` (the whole metadata, also the header's comment text). The
first block makes the group, each next one extends it.

asammdf: `MDF("run.mf4").get("left.q1")` (samples, timestamps, unit); ControlDesk and CANape
open the file directly.
"""

import datetime
import json

import numpy as np
from asammdf import MDF, Signal

from hil.experiment.export.source import ExportSource


def write_mf4(src: ExportSource, path):
    meta = src.meta
    mdf = MDF(version="4.10")
    try:
        t0 = meta["t0_unix_s"]
        if t0 is not None:
            mdf.header.start_time = datetime.datetime.fromtimestamp(t0, datetime.UTC)
        mdf.header.comment = src.meta_json()
        for name, data in (("setup.json", meta["setup"]), ("param_log.json",
                           {"param_log": meta["param_log"],
                            "param_changes": meta["param_changes"]})):
            mdf.attach(json.dumps(data, indent=1, default=str).encode(), file_name=name,
                       mime="application/json", embedded=True)
        mdf.attach(src.meta_json().encode(), file_name="export.json", mime="application/json",
                   embedded=True)
        names = [n for n in src.names if n != "t_real"]
        cols = [src.names.index(n) for n in names]
        group = None
        for block in src.blocks():
            t_real = np.ascontiguousarray(block[:, 2])
            if group is None:
                mdf.append([Signal(np.ascontiguousarray(block[:, c]), t_real, name=n,
                                   unit=src.units[n], comment=src.descriptions[n])
                            for n, c in zip(names, cols, strict=True)],
                           comment=f"hil trace {meta['setup_name']!r}: master t_real (s), the "
                                   "ticks' real time", common_timebase=True)
                group = len(mdf.groups) - 1
            else:
                mdf.extend(group, [(t_real, None)] + [(np.ascontiguousarray(block[:, c]), None)
                                                      for c in cols])
        mdf.save(path, overwrite=True)
    finally:
        mdf.close()
