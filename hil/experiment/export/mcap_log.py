"""MCAP (`.mcap`, the mcap library's writer): one message per tick on the topic `/hil/trace`,
JSON encoded with a JSON Schema (`hil.trace`): `tick`, `t`, `t_real` and every channel, nested
at its dots (`left.q1` is `{"left": {"q1": ...}}`, the message path `/hil/trace.left.q1` in
Foxglove and PlotJuggler); a NaN or an infinity is null (JSON has neither); each property's
schema carries its `unit` and `description`. Log and publish time: the tick's real time,
t0_unix_s + t_real, in ns (t_real alone when the run has no t0). Metadata records:
`hil.setup`, `hil.param_log`, `hil.software`, `hil.units`, `hil.export` (JSON text each); the
setup also as the attachment `setup.json`.
"""

import json
import math

from mcap.writer import Writer

from hil.experiment.export.source import ExportSource

TOPIC, SCHEMA = "/hil/trace", "hil.trace"


def _nest(names) -> list[list[str]]:
    return [n.split(".") for n in names]


def _schema(src: ExportSource) -> dict:
    root = {"type": "object", "properties": {}}
    for name, path in zip(src.names, _nest(src.names), strict=True):
        node = root
        for part in path[:-1]:
            node = node["properties"].setdefault(part, {"type": "object", "properties": {}})
        node["properties"][path[-1]] = {"type": ["number", "null"], "unit": src.units[name],
                                        "description": src.descriptions[name]}
    return dict(root, title=SCHEMA)


def write_mcap(src: ExportSource, path):
    t0_ns = round((src.meta["t0_unix_s"] or 0.0) * 1e9)
    paths = _nest(src.names)
    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="", library="hil")
        schema = w.register_schema(SCHEMA, "jsonschema", json.dumps(_schema(src)).encode())
        channel = w.register_channel(TOPIC, "json", schema)
        meta = src.meta
        for key in ("setup", "param_log", "software"):
            w.add_metadata(f"hil.{key}", {"json": json.dumps(meta[key], default=str)})
        w.add_metadata("hil.units", {n: src.units[n] for n in src.names})
        w.add_metadata("hil.export", {"json": src.meta_json()})
        created = round(meta["exported_unix_s"] * 1e9)
        w.add_attachment(created, t0_ns, "setup.json", "application/json",
                         json.dumps(meta["setup"], indent=1).encode())
        seq = 0
        for block in src.blocks():
            for row in block.tolist():
                msg = {}
                for p, v in zip(paths, row, strict=True):
                    node = msg
                    for part in p[:-1]:
                        node = node.setdefault(part, {})
                    node[p[-1]] = v if math.isfinite(v) else None  # JSON has no NaN
                at = t0_ns + round(row[2] * 1e9)
                w.add_message(channel, at, json.dumps(msg).encode(), at, seq)
                seq += 1
        w.finish()
