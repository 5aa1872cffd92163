"""The rig routes (docs/service.md "The rig"): its status, and the operations between runs:
drive set-up, homing, calibration, jog and move (hil.service.rig)."""

import math
from typing import Annotated, Literal

from fastapi import APIRouter, Request
from pydantic import AllowInfNan, BaseModel, ConfigDict, Field

from hil.experiment.rig_operator import SPEED_MAX, TORQUE_SHARE_MAX

router = APIRouter(prefix="/api", tags=["rig"])
JOINTS = ("left.q1", "left.q2", "right.q1", "right.q2")
Angle = Annotated[float, AllowInfNan(False), Field(ge=-2 * math.pi, le=2 * math.pi)]
Metre = Annotated[float, AllowInfNan(False), Field(ge=-2.0, le=2.0)]


class JogBody(BaseModel):
    """One joint at a speed while renewed (the same request again) at least every 0.2 s."""

    model_config = ConfigDict(extra="forbid")
    joint: Literal[JOINTS] = Field(description="the joint to jog")
    speed_rad_s: Annotated[float, AllowInfNan(False)] = Field(
        ge=-SPEED_MAX, le=SPEED_MAX, description="rad/s, signed; 0 releases the jog")


class MoveBody(BaseModel):
    """A pose to move to at low gain: joint angles or end-effector positions, per arm (an
    arm not named holds)."""

    model_config = ConfigDict(extra="forbid")
    q: dict[Literal["left", "right"], tuple[Angle, Angle]] | None = Field(
        None, description="joint angles [q1, q2] (rad) per arm")
    x: dict[Literal["left", "right"], tuple[Metre, Metre]] | None = Field(
        None, description="end-effector position [x, y] (m) per arm, the home pose's elbow")
    speed_rad_s: Annotated[float, AllowInfNan(False)] | None = Field(
        None, gt=0, le=SPEED_MAX, description="the joints' speed cap (rad/s)")
    torque_share: Annotated[float, AllowInfNan(False)] | None = Field(
        None, gt=0, le=TORQUE_SHARE_MAX, description="the torque cap, share of each "
                                                     "joint's torque limit")


def _ops(request: Request):
    return request.app.state.hil.runs.rig_ops


def _who(request: Request) -> dict:
    return request.scope.get("hil.who", {})


@router.get("/rig", summary="the rig: drives, counters, geometry, limits, homing, session")
def rig_status(request: Request) -> dict:
    return _ops(request).status()


@router.post("/rig/setup", summary="the drives to torque mode with analog command, read back")
def rig_setup(request: Request) -> dict:
    return _ops(request).setup(_who(request))


@router.post("/rig/home", summary="clear the counters at the home pose (kept for every run)")
def rig_home(request: Request) -> dict:
    return _ops(request).home(_who(request))


@router.post("/rig/calibrate", summary="the accelerometers' biases at rest (kept for runs)")
def rig_calibrate(request: Request) -> dict:
    return _ops(request).calibrate(_who(request))


@router.post("/rig/jog", summary="jog one joint while renewed every 0.2 s (0: release)")
def rig_jog(request: Request, body: JogBody) -> dict:
    return _ops(request).jog(body.joint, body.speed_rad_s, _who(request))


@router.post("/rig/move", summary="move to a pose at low gain (homed rigs only)")
def rig_move(request: Request, body: MoveBody) -> dict:
    return _ops(request).move(body.q, body.x, body.speed_rad_s, body.torque_share,
                              _who(request))
