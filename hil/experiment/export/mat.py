"""MAT (`.mat`, MATLAB level 5 through scipy.io.savemat): one column vector per channel, its
MATLAB name the channel's with every character outside [A-Za-z0-9_] as `_` (`left.q1` is
`left_q1`); `tick`, `t`, `t_real` the time columns; `hil_names` and `hil_units` structs map
each variable to its channel's name and unit; `hil_meta` the metadata as JSON text
(`jsondecode(hil_meta)` in MATLAB).

MATLAB: `S = load("run.mat"); plot(S.t, S.left_q1)`. The variables are written one group at a
time: a group is as many channels as fit in GROUP_BYTES, read in one pass over the trace, so
the file is written without the trace in memory twice.
"""

import re

import numpy as np
import scipy.io

from hil.experiment.export.source import ExportSource

GROUP_BYTES = 16 << 20
NAME_MAX = 63  # MATLAB's namelengthmax


def matlab_names(names) -> dict[str, str]:
    """channel -> a distinct MATLAB variable name."""
    out, taken = {}, {"hil_names", "hil_units", "hil_meta"}
    for n in names:
        v = re.sub(r"\W", "_", n, flags=re.ASCII)
        v = v if v[:1].isalpha() else "c_" + v
        v, base, k = v[:NAME_MAX], v[:NAME_MAX - 4], 1
        while v in taken:
            k += 1
            v = f"{base}_{k}"
        taken.add(v)
        out[n] = v
    return out


def write_mat(src: ExportSource, path):
    var = matlab_names(src.names)
    per_group = max(1, GROUP_BYTES // (8 * max(1, src.rows)))
    with open(path, "wb") as f:
        # Level 5 files are a header and then variables one after another: each savemat on
        # the open file appends its variables (the header only at offset 0).
        scipy.io.savemat(f, {"hil_meta": src.meta_json(),
                             "hil_names": {var[n]: n for n in src.names},
                             "hil_units": {var[n]: src.units[n] for n in src.names}})
        for g in range(0, len(src.names), per_group):
            group = src.names[g:g + per_group]
            cols = np.empty((src.rows, len(group)))
            idx = [src.names.index(n) for n in group]
            row = 0
            for block in src.blocks():
                cols[row:row + len(block)] = block[:, idx]
                row += len(block)
            scipy.io.savemat(f, {var[n]: cols[:, [i]] for i, n in enumerate(group)},
                             oned_as="column")
