"""The CiA-402 drive as CANopen tools see it: the shipped EDS files against the emulated
dictionary, and canopen's own CiA 402 client (BaseNode402, loaded from the EDS) driving the
stand-in's drives through python-can-remote: NMT, the 402 state machine, cyclic synchronous
torque on canopen's periodic PDOs, quick stop, NMT stopped and the NMT resets."""

import dataclasses
import time

import can
import canopen
import pytest
from canopen.profiles.p402 import BaseNode402
from server_thread import running

from drivers.cia402 import RemoteBus
from drivers.rig import RigDescription, thesis_joints
from firmware_sim.cia402 import EMCY_WARNING, ENABLED
from firmware_sim.cia402_od import MOTORS, eds_path, eds_text
from hil.standin import open_server, plant_config, standin_config

pytestmark = pytest.mark.timeout(90)
CYCLE_S = 0.005  # canopen's SYNC and RPDO period here (threads of this process)
WARNING, FOLLOWS_TARGET = 1 << 7, 1 << 12  # statusword bits (CiA 402)


def can_rig() -> RigDescription:
    return RigDescription(joints=tuple(dataclasses.replace(j, drive="cia402", axis=k + 1)
                                       for k, j in enumerate(thesis_joints())))


def variables(od: canopen.ObjectDictionary) -> dict:
    """(index, subindex) -> (data type, access, default, PDO-mappable) of every variable."""
    out = {}
    for obj in od.values():
        members = [obj] if isinstance(obj, canopen.objectdictionary.ODVariable) else \
            list(obj.subindices.values())
        for v in members:
            out[(v.index, v.subindex)] = (v.data_type, v.access_type, v.default, v.pdo_mappable)
    return out


@pytest.fixture(scope="module")
def server():
    """The stand-in process's hardware (its CAN server), running free in a thread."""
    cfg = standin_config(can_rig(), plant_config(), noise=False)
    with running(open_server(can_rig(), cfg)) as srv:
        yield srv


# -- the EDS files ----------------------------------------------------------------------------
@pytest.mark.parametrize("motor", sorted(MOTORS))
def test_the_shipped_eds_is_what_the_dictionary_exports(motor):
    assert eds_path(motor).read_text() == eds_text(motor), (
        "regenerate with: python -m firmware_sim.cia402_od")


def test_every_object_of_the_eds_is_the_emulated_drives_and_back(server):
    drives = {d.node_id: d for d in server.standin.drives.values()}
    assert sorted(drives) == [1, 2, 3, 4]
    for node_id, drive in drives.items():
        motor = "shoulder" if node_id in (1, 3) else "elbow"
        loaded = variables(canopen.import_od(str(eds_path(motor)), node_id))
        emulated = variables(drive.node.object_dictionary)
        assert loaded.keys() == emulated.keys(), (node_id, loaded.keys() ^ emulated.keys())
        for key, want in emulated.items():
            assert loaded[key] == want, (node_id, f"0x{key[0]:04X}:{key[1]}")
    # Read off the running drive, not the file: the COB-IDs are the node's, the rated torque
    # the motor's (Table D-1: 88.2 N m shoulder, 9.8 N m elbow).
    assert drives[3].node.sdo[0x1400][1].raw == 0x203
    assert drives[3].node.sdo[0x1800][1].raw == 0x183
    assert drives[2].node.sdo[0x6076].raw == 9800 and drives[1].node.sdo[0x6076].raw == 88200


# -- canopen's CiA 402 client over python-can-remote --------------------------------------------
@pytest.fixture
def client(server):
    """(BaseNode402 of node 1 built from the shoulder's EDS, its network, the stand-in's
    drive) on a python-can-remote connection to the server; node 1 reset to power-on."""
    can = server.connection()["can"]
    network = canopen.Network(RemoteBus(can["channel"]))
    network.NOTIFIER_CYCLE = 0.05
    network.connect()
    node = BaseNode402(1, str(eds_path("shoulder")))
    network.add_node(node)
    node.sdo.RESPONSE_TIMEOUT = 0.3
    for name in ("TIMEOUT_SWITCH_STATE_FINAL", "TIMEOUT_SWITCH_STATE_SINGLE",
                 "TIMEOUT_CHECK_TPDO", "TIMEOUT_SWITCH_OP_MODE"):
        setattr(node, name, 5.0)  # generous: this VM can stall for tens of ms
    reset(node, "RESET")
    yield node, network, server.standin.drive(0, 0)
    network.sync.stop()
    node.nmt.state = "RESET"
    network.disconnect()


def reset(node, command: str):
    """NMT reset node or reset communication, and its boot-up message seen."""
    boots = []
    node.nmt.add_heartbeat_callback(lambda state: boots.append(state) if state == 0 else None)
    node.nmt.state = command
    deadline = time.monotonic() + 5
    while not boots:
        assert time.monotonic() < deadline, f"no boot-up after NMT {command}"
        time.sleep(0.005)


def heartbeat(node, timeout_s=2.0) -> str:
    return node.nmt.wait_for_heartbeat(timeout_s)


def statusword(node) -> int:
    return node.check_statusword()  # the next TPDO's


def test_basenode402_to_operation_enabled_in_cyclic_torque_and_quick_stop(client):
    node, network, drive = client
    node.sdo["Producer heartbeat time"].raw = 50
    assert heartbeat(node) == "PRE-OPERATIONAL"
    node.setup_402_state_machine()  # reads both PDOs' layout by SDO
    assert [v.index for v in node.rpdo[1]] == [0x6040, 0x6071]
    assert [v.index for v in node.tpdo[1]] == [0x6041, 0x6077, 0x6064]
    node.sdo["Quick stop option code"].raw = 6  # braked, then stays in quick stop active
    node.op_mode = "CYCLIC SYNCHRONOUS TORQUE"
    assert node.op_mode == "CYCLIC SYNCHRONOUS TORQUE" and drive.mode == 10
    node.rpdo[1]["Controlword"].raw = 0
    node.rpdo[1]["Target torque"].raw = 0
    node.nmt.state = "OPERATIONAL"
    assert heartbeat(node) == "OPERATIONAL"
    node.rpdo[1].start(CYCLE_S)  # canopen's periodic RPDO: every change below updates it
    network.sync.start(CYCLE_S)
    node.state = "SWITCHED ON"
    assert not statusword(node) & FOLLOWS_TARGET  # not following yet: not enabled
    node.state = "OPERATION ENABLED"
    assert node.state == "OPERATION ENABLED" and drive.state == ENABLED
    assert statusword(node) & FOLLOWS_TARGET  # mode 10, enabled: the target is followed
    # 20 per mille of 88.2 N m: less than the shoulder's stiction, the arm stays put.
    node.rpdo[1]["Target torque"].raw = 20
    deadline = time.monotonic() + 5
    while node.tpdo[1]["Torque actual value"].raw != 20:
        assert time.monotonic() < deadline, node.tpdo[1]["Torque actual value"].raw
        statusword(node)
    assert node.sdo["Target torque"].raw == 20
    assert drive.torque_actual == pytest.approx(20 / 1000 * 88.2)
    node.state = "QUICK STOP ACTIVE"
    sw = statusword(node)
    assert node.state == "QUICK STOP ACTIVE" and not sw & FOLLOWS_TARGET
    assert abs(drive.torque_actual) < 0.5  # braking a joint at rest: no torque to speak of


def test_the_warning_bit_while_a_warning_is_latched(client):
    node, network, drive = client
    node.setup_402_state_machine()
    node.nmt.state = "OPERATIONAL"
    network.sync.start(CYCLE_S)
    assert not statusword(node) & WARNING
    drive.warn(EMCY_WARNING)  # the drive runs on with 0x603F latched
    assert node.emcy.wait(EMCY_WARNING, 2) is not None
    assert statusword(node) & WARNING and node.state == "SWITCH ON DISABLED"
    assert node.sdo["Statusword"].raw & WARNING
    node.sdo["Controlword"].raw = 0x80  # fault reset (rising edge) clears it
    assert not statusword(node) & WARNING and node.sdo["Error code"].raw == 0


def test_a_stopped_node_answers_nmt_and_heartbeat_only(client):
    node, network, drive = client
    node.sdo["Producer heartbeat time"].raw = 50
    node.nmt.state = "STOPPED"
    assert heartbeat(node) == "STOPPED"  # its heartbeat goes on
    with pytest.raises(canopen.SdoCommunicationError):  # no SDO answer: a timeout
        node.sdo.upload(0x6041, 0)
    drive.warn(EMCY_WARNING)
    time.sleep(0.2)
    assert not node.emcy.log  # nor any EMCY
    node.nmt.state = "PRE-OPERATIONAL"  # NMT still works, and SDO is back with it
    assert heartbeat(node) == "PRE-OPERATIONAL"
    assert node.sdo["Error code"].raw == EMCY_WARNING


def test_reset_communication_restores_0x1000_to_0x1fff_and_reset_node_everything(client):
    node, network, drive = client
    node.sdo["Producer heartbeat time"].raw = 50
    node.sdo["Consumer heartbeat time"][1].raw = 0x7F << 16 | 500
    node.sdo["Quick stop option code"].raw = 6
    node.sdo["Modes of operation"].raw = 10
    node.sdo["Controlword"].raw = 0x06
    assert heartbeat(node) == "PRE-OPERATIONAL"
    reset(node, "RESET COMMUNICATION")
    # The communication objects are at their power-on values: no heartbeat (0x1017 = 0).
    assert node.sdo["Producer heartbeat time"].raw == 0
    assert node.sdo["Consumer heartbeat time"][1].raw == 0
    with pytest.raises(canopen.nmt.NmtError):
        heartbeat(node, 0.3)
    # The drive profile's objects and its state are not communication: they stay.
    assert node.sdo["Quick stop option code"].raw == 6
    assert node.sdo["Modes of operation display"].raw == 10
    assert node.sdo["Statusword"].raw & 0x6F == 0x21  # ready to switch on
    node.sdo["Producer heartbeat time"].raw = 50
    reset(node, "RESET")
    with pytest.raises(canopen.nmt.NmtError):
        heartbeat(node, 0.3)
    od = node.object_dictionary
    for name in ("Producer heartbeat time", "Quick stop option code", "Modes of operation",
                 "Max torque", "Torque slope", "SYNC timeout", "Abort connection option code"):
        assert node.sdo[name].raw == od[name].default, name
    assert node.sdo["Statusword"].raw & 0x4F == 0x40  # switch on disabled


def test_python_can_remotes_own_periodic_task_cannot_be_updated(server):
    # The bug drivers.cia402.RemoteBus works around (docs/wire.md): should a release of
    # python-can-remote fix it, this fails, and the workaround and its docs can go.
    bus = can.Bus(interface="remote", channel=server.connection()["can"]["channel"])
    network = canopen.Network(bus)
    network.connect()
    try:
        task = network.send_periodic(0x201, b"\x00\x00\x00\x00", CYCLE_S)
        with pytest.raises(TypeError):
            task.update(b"\x06\x00\x00\x00")
    finally:
        network.disconnect()
