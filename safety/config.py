"""Settings of the safety monitor (the ``safety:`` section of a robot file).

Defaults follow the anchors in ``references/anchors.md`` §3/§6: MoveIt Servo's 100 ms input
timeout and joint-limit margin idea, its singularity and proximity bands, GELLO's/LeRobot's
engagement mismatch and ramp, UR's stop categories.
"""

from __future__ import annotations

import math
from typing import Literal

from pydantic import Field, model_validator

from drivers import ConfigModel

__all__ = ["EngageConfig", "WorkspaceConfig", "SafetyConfig"]


class EngageConfig(ConfigModel):
    """Entering teleop or assisted execution with the command far from the measured arm."""

    max_mismatch_rad: float = Field(0.05, gt=0, allow_inf_nan=False)
    """Largest commanded-vs-measured joint difference accepted as is [rad]."""
    action: Literal["ramp", "refuse"] = "ramp"
    """Above it: ``ramp`` restarts the command at the measured state and scales the speed up
    from 0 over ``ramp_s``; ``refuse`` raises and stays idle."""
    ramp_s: float = Field(1.5, ge=0, allow_inf_nan=False)
    """Ramp time [s] (LeRobot's teleop ramp)."""


class WorkspaceConfig(ConfigModel):
    """A box the arm's TCP must stay in, in the robot's world frame [m]."""

    min_xyz_m: tuple[float, float, float]
    max_xyz_m: tuple[float, float, float]

    @model_validator(mode="after")
    def _ordered(self) -> WorkspaceConfig:
        if not all(math.isfinite(v) for v in (*self.min_xyz_m, *self.max_xyz_m)):
            raise ValueError("workspace bounds must be finite")
        if any(lo >= hi for lo, hi in zip(self.min_xyz_m, self.max_xyz_m, strict=True)):
            raise ValueError(f"expected min < max on every axis, got min {list(self.min_xyz_m)} max {list(self.max_xyz_m)}")
        return self


class SafetyConfig(ConfigModel):
    """What the monitor checks and how it reacts."""

    position_margin_rad: float = Field(0.02, ge=0, le=0.5, allow_inf_nan=False)
    """Commands stay this far inside each joint's position range [rad]."""
    feedback_position_tolerance_rad: float = Field(0.05, ge=0, le=0.5, allow_inf_nan=False)
    """A measured joint this far outside its position range is not believed (a faulty encoder
    or bus, or an arm moved past its limits by hand) -> emergency stop, and no command stream is
    anchored on it [rad]. Within it (a stop that overshot the range), anchors are clamped into
    the range."""
    feedback_timeout_s: float = Field(0.05, gt=0, allow_inf_nan=False)
    """Arm state older than this: feedback lost -> emergency stop [s]."""
    max_feedback_loss: float = Field(0.5, gt=0, le=1.0, allow_inf_nan=False)
    """Fraction of feedback missing over ``feedback_window_s`` that counts as lost -> emergency stop."""
    feedback_window_s: float = Field(0.5, gt=0, allow_inf_nan=False)
    feedback_rate_hz: float | None = Field(None, gt=0)
    """New arm states expected per second; default: the control rate (every driver here
    delivers one per tick at the robots' default rates)."""
    max_missed_deadlines: int = Field(5, ge=1)
    """This many deadlines missed in a row (a stall of several periods counts as several) -> protective stop."""
    policy_timeout_s: float = Field(0.2, gt=0, allow_inf_nan=False)
    """An assisted-execution source silent for this long: the arm holds [s]."""
    engage: EngageConfig = EngageConfig()
    workspace: dict[str, WorkspaceConfig] = {}
    """Arm name -> TCP box; arms without one are not boxed."""
    slow_distance_m: float = Field(0.05, gt=0, allow_inf_nan=False)
    """Clearance (between the arms, or within one) below which approaching motion slows [m]."""
    stop_distance_m: float = Field(0.01, ge=0, allow_inf_nan=False)
    """Clearance below which approaching motion halts [m]."""
    table_z_m: float | None = Field(0.0, allow_inf_nan=False)
    """Height of the table plane the arms stand on [m]; capsules below it count as collisions
    (``null``: no table check)."""
    allowed_contacts: tuple[tuple[str, str], ...] = ()
    """Capsule pairs that are never checked, each ``[a, b]`` by the names the proximity events
    print (``vx300s_left/gripper_link``; ``table`` for the table): contact there is part of
    the work, as in MoveIt's allowed collision matrix. Every other pair keeps its check."""
    capsule_radius_m: float | None = Field(None, gt=0, le=0.2)
    """Radius of the link capsules [m]; default: the robot's own (see safety/geometry.py)."""
    singularity_lower: float | None = Field(None, gt=1)
    """Condition number above which approaching motion slows; default: the robot's own."""
    singularity_hard: float | None = Field(None, gt=1)
    """Condition number above which approaching motion halts."""
    singularity_joint_space: bool = True
    """Whether the singularity band also slows and halts joint-space sources (an assisted
    policy's joint targets). Teleop's Cartesian commands always get it: its IK asks for ever
    larger joint speeds there. A joint trajectory moves through a singular configuration
    within its joint limits; turn this off for a robot whose tasks cross one (ALOHA: gym-aloha's
    Transfer Cube motion crosses the ViperX wrist singularity, wrist_angle = 0)."""
    event_history: int = Field(1000, ge=10, le=1_000_000)
    """Safety events kept in the ring buffer that is written out when a fault latches."""

    @model_validator(mode="after")
    def _bands(self) -> SafetyConfig:
        if self.stop_distance_m >= self.slow_distance_m:
            raise ValueError(f"stop_distance_m {self.stop_distance_m} must be below slow_distance_m {self.slow_distance_m}")
        lo, hi = self.singularity_lower, self.singularity_hard
        if lo is not None and hi is not None and lo >= hi:
            raise ValueError(f"singularity_lower {lo} must be below singularity_hard {hi}")
        return self
