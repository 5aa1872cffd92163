"""The plant's ground truth of the end-effectors (what lockstep runs record as `truth.*`):
the compiled call for both arms against the arm's forward kinematics written out here, on
placements with a rotated base too."""

import math

import numpy as np

from firmware_sim.params import ArmPlacement, RigParams
from firmware_sim.plant import DualArmPlant, PlantConfig


def fk(arm, placement, q1, q2):
    """Elbow at l1 along q1 from the base, end-effector l2 further along q1 + q2."""
    bx, by = placement.base_xy
    a1, a12 = placement.base_angle + q1, placement.base_angle + q1 + q2
    return (bx + arm.l1 * math.cos(a1) + arm.l2 * math.cos(a12),
            by + arm.l1 * math.sin(a1) + arm.l2 * math.sin(a12))


def test_both_end_effectors_match_forward_kinematics():
    rig = RigParams(right_placement=ArmPlacement(base_xy=(0.25, 0.05), base_angle=0.3))
    plant = DualArmPlant(PlantConfig(rig=rig))
    rng = np.random.default_rng(3)
    out = np.full((2, 2), np.nan)
    for _ in range(50):
        plant.q[:] = rng.uniform(-math.pi, math.pi, (2, 2))
        plant.ee_positions_into(out)
        for a in range(2):
            want = fk(rig.arms[a], rig.placements[a], *plant.q[a])
            assert np.allclose(out[a], want, atol=1e-12)
            assert np.array_equal(out[a], plant.ee_position(a))
