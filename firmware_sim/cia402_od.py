"""The object dictionary of the stand-in's CiA-402 drive, and its EDS files (CiA 306).

`build_dictionary` is the one description of every object the drive implements: its type,
access, PDO mapping and power-on value (the `default`). The EDS files shipped beside this
module are exported from it with canopen (`write_eds`), one per motor of Table D-1, since the
motor's rated torque 0x6076 is the one object that differs between a shoulder's drive and an
elbow's; the PDO COB-IDs are written relative to the node id (`$NODEID+0x200`), so one file
serves every node. `python -m firmware_sim.cia402_od` writes them again; a test checks that
the shipped files are what this module writes.
"""

import io
import sys
from pathlib import Path

import canopen
from canopen.objectdictionary import (
    INTEGER8,
    INTEGER16,
    INTEGER32,
    UNSIGNED8,
    UNSIGNED16,
    UNSIGNED32,
    ODArray,
    ODRecord,
    ODVariable,
)
from canopen.objectdictionary.eds import export_eds

from firmware_sim.params import ArmParams

# Objects mapped in the fixed PDOs (docs/wire.md): the EDS marks them PDO-mappable.
RPDO_MAP = (0x60400010, 0x60710010)  # controlword, target torque
TPDO_MAP = (0x60410010, 0x60770010, 0x60640020)  # statusword, torque actual, position actual
MAPPED = {m >> 16 for m in RPDO_MAP + TPDO_MAP}
# The EDS files: the drive of each joint's motor, rated torque 0x6076 in mN m (Table D-1).
EDS_DIR = Path(__file__).resolve().parent
MOTORS = {name: round(tau * 1000) for name, tau in zip(("shoulder", "elbow"),
                                                          ArmParams().tau_max, strict=True)}
# CiA 306 [FileInfo]: fixed, so the files are the same whenever they are written.
FILE_INFO = {"FileVersion": 1, "FileRevision": 0, "EdsVersion": "4.0",
             "CreationDate": "12-18-2026", "CreationTime": "12:00PM",
             "ModificationDate": "12-18-2026", "ModificationTime": "12:00PM",
             "CreatedBy": "hil firmware_sim.cia402_od"}


def _var(index, subindex, name, data_type, access="rw", default=0):
    v = ODVariable(name, index, subindex)
    v.data_type = data_type
    v.access_type = access
    v.default = default
    v.pdo_mappable = subindex == 0 and index in MAPPED
    return v


def build_dictionary(node_id: int, rated_torque_mnm: int) -> canopen.ObjectDictionary:
    """The drive's object dictionary (every object the stand-in implements), each object's
    default its power-on value."""
    od = canopen.ObjectDictionary()
    od.node_id = node_id
    info = od.device_information
    info.vendor_name, info.vendor_number = "hil stand-in", 0
    info.product_name, info.product_number = "CiA-402 torque drive (stand-in)", 0x0402
    info.revision_number = 1
    info.simple_boot_up_slave, info.granularity = True, 0  # fixed PDO mapping
    info.nr_of_RXPDO = info.nr_of_TXPDO = 1
    info.allowed_baudrates = {1_000_000}
    plain = [
        (0x1000, "Device type", UNSIGNED32, "ro", 0x00020192),  # CiA 402 servo drive
        (0x1001, "Error register", UNSIGNED8, "ro", 0),
        (0x1005, "COB-ID SYNC", UNSIGNED32, "ro", 0x80),
        (0x1017, "Producer heartbeat time", UNSIGNED16, "rw", 0),
        (0x1019, "Synchronous counter overflow value", UNSIGNED8, "ro", 240),
        (0x2100, "SYNC timeout", UNSIGNED16, "rw", 100),  # ms, manufacturer specific
        (0x603F, "Error code", UNSIGNED16, "ro", 0),
        (0x6007, "Abort connection option code", INTEGER16, "rw", 3),
        (0x6040, "Controlword", UNSIGNED16, "rw", 0),
        (0x6041, "Statusword", UNSIGNED16, "ro", 0),
        (0x605A, "Quick stop option code", INTEGER16, "rw", 2),
        (0x6060, "Modes of operation", INTEGER8, "rw", 0),
        (0x6061, "Modes of operation display", INTEGER8, "ro", 0),
        (0x6064, "Position actual value", INTEGER32, "ro", 0),
        (0x6071, "Target torque", INTEGER16, "rw", 0),
        (0x6072, "Max torque", UNSIGNED16, "rw", 1000),
        (0x6076, "Motor rated torque", UNSIGNED32, "ro", rated_torque_mnm),
        (0x6077, "Torque actual value", INTEGER16, "ro", 0),
        (0x6087, "Torque slope", UNSIGNED32, "rw", 10000),  # per mille / s
        (0x6502, "Supported drive modes", UNSIGNED32, "ro", (1 << 3) | (1 << 9)),
    ]
    for index, name, dtype, access, default in plain:
        od.add_object(_var(index, 0, name, dtype, access, default))
    hb = ODArray("Consumer heartbeat time", 0x1016)
    hb.add_member(_var(0x1016, 0, "Number of entries", UNSIGNED8, "ro", 1))
    hb.add_member(_var(0x1016, 1, "Consumer 1", UNSIGNED32, "rw", 0))  # node << 16 | ms
    od.add_object(hb)
    ident = ODRecord("Identity object", 0x1018)
    for sub, name, value in ((0, "Number of entries", 2), (1, "Vendor-ID", 0),
                             (2, "Product code", 0x0402)):
        ident.add_member(_var(0x1018, sub, name, UNSIGNED32 if sub else UNSIGNED8, "ro",
                              value))
    od.add_object(ident)
    pdos = [(0x1400, 0x200, None), (0x1600, None, RPDO_MAP),
            (0x1800, 0x180, None), (0x1A00, None, TPDO_MAP)]
    for index, cob, mapping in pdos:
        rec = ODRecord(f"PDO parameter {index:04X}", index)
        entries = (cob + node_id, 1) if mapping is None else mapping
        rec.add_member(_var(index, 0, "Number of entries", UNSIGNED8, "ro", len(entries)))
        for sub, value in enumerate(entries, 1):
            dtype = UNSIGNED8 if mapping is None and sub == 2 else UNSIGNED32
            v = _var(index, sub, f"Entry {sub}", dtype, "ro", value)
            if mapping is None and sub == 1:  # the COB-ID: relative to the node id
                v.default_raw, v.relative = f"$NODEID+0x{cob:X}", True
            rec.add_member(v)
        od.add_object(rec)
    return od


def eds_path(motor: str) -> Path:
    """The shipped EDS file of the drive of `motor` ("shoulder" or "elbow")."""
    return EDS_DIR / f"cia402_{motor}.eds"


def eds_text(motor: str) -> str:
    """The EDS file of the drive of `motor`, as canopen exports the drive's dictionary."""
    od = build_dictionary(1, MOTORS[motor])
    od.comments = (f"The hil stand-in's CiA-402 drive with the {motor} motor of Table D-1 "
                   f"(0x6076 = {MOTORS[motor]} mN m).\nObjects and behaviour: docs/wire.md.")
    out = io.StringIO()
    export_eds(od, out, file_info=dict(FILE_INFO, FileName=eds_path(motor).name,
                                       Description=f"hil stand-in CiA-402 drive, {motor}"))
    return out.getvalue()


def write_eds() -> list[Path]:
    """Write every motor's EDS file beside this module; the paths written."""
    paths = []
    for motor in MOTORS:
        eds_path(motor).write_text(eds_text(motor))
        paths.append(eds_path(motor))
    return paths


if __name__ == "__main__":
    for path in write_eds():
        print(path, file=sys.stderr)
