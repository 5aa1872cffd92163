"""Starting the software stand-in of the rig: the only place in hil that imports firmware_sim.

The stand-in is wired the way the rig description says the real rig is wired, and it powers
up at the description's home pose (where the host clears the counters).
"""

import dataclasses

from drivers.rig import ARMS, RigDescription
from drivers.rig_io import RigIO
from drivers.transport import LockstepBoard, LockstepChain
from firmware_sim.board import AccelWiring, JointWiring, StandIn, StandInConfig
from firmware_sim.plant import PlantConfig


def standin_config(rig: RigDescription, plant: PlantConfig | None = None,
                   **options) -> StandInConfig:
    """A stand-in wired like `rig`; `options` set StandInConfig fields (seed, noise, ...)."""
    joints = []
    for k, j in enumerate(sorted(rig.joints, key=lambda j: (ARMS.index(j.arm), j.joint))):
        joints.append(JointWiring(arm=ARMS.index(j.arm), joint=j.joint - 1,
                                  dac_channel=j.dac_channel, counter_channel=j.counter_channel,
                                  counts_per_rev=j.counts_per_rev, axis=j.axis,
                                  direction=j.direction, origin_counts=0x00F000 + 7919 * k))
    accels = [AccelWiring(arm=ARMS.index(a.arm), axis=a.axis, adc_channel=a.adc_channel,
                          sensor_type=a.sensor, radius=a.radius_m) for a in rig.accels]
    base = StandInConfig()
    # Keep the stand-in's own sensor offsets (the host does not know them: it calibrates).
    biases = [b.bias_g for b in base.accels] + [0.0] * max(0, len(accels) - len(base.accels))
    accels = [dataclasses.replace(a, bias_g=b) for a, b in zip(accels, biases, strict=False)]
    home = tuple(tuple(rig.joint(arm, j).zero_offset_rad for j in (1, 2)) for arm in ARMS)
    plant = dataclasses.replace(plant or PlantConfig(), q0=home)
    return dataclasses.replace(base, plant=plant, joints=tuple(joints), accels=tuple(accels),
                               **options)


def open_lockstep(rig: RigDescription, config: StandInConfig | None = None,
                  period_s: float = 1e-3) -> tuple[RigIO, StandIn]:
    """The rig's drivers on a lockstep transport into a new in-process stand-in."""
    standin = StandIn(config or standin_config(rig), period_s=period_s)
    return RigIO(rig, LockstepBoard(standin), LockstepChain(standin)), standin
