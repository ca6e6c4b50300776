"""`rig` (params.yaml): the arm as built, and the simulator's whole rig (`rig` with `simulate.rig`)."""

from __future__ import annotations

from typing import Annotated

from pydantic import Field, field_validator

from pipeline.params.base import (
    N_JOINTS,
    NonNegative,
    PerJoint,
    Positive,
    Strict,
    all_non_negative,
    all_positive,
)


class LinkParams(Strict):
    """One flexible link: a solid round bar modelled with geometrically exact 3-D beam elements."""

    name: str
    material: str
    length_m: Positive
    radius_m: Positive
    youngs_modulus_pa: Positive
    shear_modulus_pa: Positive
    density_kg_m3: Positive
    elements: Annotated[int, Field(ge=1, le=64)] = 4
    # structural damping proportional to stiffness (Rayleigh beta), in seconds
    stiffness_damping_s: NonNegative = 2e-4
    shear_correction: Annotated[float, Field(gt=0, le=1)] = 0.9


class JointParams(Strict):
    """Per-joint drive train: motor rotor, harmonic drive (a torsional spring) and the servo loop."""

    names: Annotated[list[str], Field(min_length=N_JOINTS, max_length=N_JOINTS)] = [
        "joint1",
        "joint2",
        "joint3",
    ]
    gear_ratio: PerJoint
    motor_inertia_kg_m2: PerJoint
    drive_input_inertia_kg_m2: PerJoint
    drive_stiffness_nm_per_rad: PerJoint
    drive_damping_nms_per_rad: PerJoint
    position_gain_per_s: PerJoint
    velocity_loop_bandwidth_rad_s: PerJoint
    motor_mass_kg: PerJoint
    rated_motor_torque_nm: PerJoint

    _positive = field_validator(
        "gear_ratio",
        "motor_inertia_kg_m2",
        "drive_stiffness_nm_per_rad",
        "position_gain_per_s",
        "velocity_loop_bandwidth_rad_s",
        "rated_motor_torque_nm",
    )(all_positive)
    _non_negative = field_validator(
        "drive_input_inertia_kg_m2", "drive_damping_nms_per_rad", "motor_mass_kg"
    )(all_non_negative)


class JointLimitParams(Strict):
    """What one joint can physically do, for ingest's plausibility checks (pipeline.sources.plausibility):
    a recorded position beyond its range, or a step faster than its speed, is not the joint's motion."""

    position_rad: Annotated[list[float], Field(min_length=2, max_length=2)] | None = Field(
        None, description="[lowest, highest] angle the joint reaches, rad"
    )
    speed_rad_s: Positive | None = Field(None, description="the fastest the joint turns, rad/s")

    @field_validator("position_rad")
    @classmethod
    def _ordered(cls, value: list[float] | None) -> list[float] | None:
        if value is not None and not value[0] < value[1]:
            raise ValueError(f"position_rad {value}: [lowest, highest] with lowest < highest")
        return value


# The flexible arm's joints: cabled revolute joints that do not turn a full circle (±π), driven by servo
# motors rated 3000 rpm through 100:1 harmonic drives (simulate.rig.joints): π rad/s link side at most.
FLEXARM_JOINT_LIMITS = {
    name: JointLimitParams(position_rad=[-3.141593, 3.141593], speed_rad_s=3.141593)
    for name in ("joint1", "joint2", "joint3")
}


class RigGeometryParams(Strict):
    """The arm as built (params.yaml `rig`): the shoulder's height and each link's length, section and
    material. `simulate` builds its model from it and `align` reads it for the forward kinematics and the
    wave priors, so a real rig describes its own here and needs no `simulate` section. (A link's `elements`,
    damping and shear correction are the simulator's and are ignored by `align`.)"""

    shoulder_height_m: Positive = 0.5
    links: Annotated[list[LinkParams], Field(min_length=2, max_length=2)]
    # by joint name: ingest checks recorded joint positions against them (ingest.limits.joints)
    joint_limits: dict[str, JointLimitParams] = Field(default_factory=lambda: dict(FLEXARM_JOINT_LIMITS))

    @property
    def reach_m(self) -> float:
        """How far the tip gets from the shoulder: the links end to end."""
        return sum(link.length_m for link in self.links)


class SimRigParams(Strict):
    """What only the simulated rig needs beyond its geometry (`simulate.rig`): loads and drive trains."""

    gravity_m_s2: NonNegative = 9.81
    tip_mass_kg: NonNegative = 0.1
    joints: JointParams


class RigParams(Strict):
    """The simulator's whole rig: `rig` (geometry) and `simulate.rig` (loads, drives), put together by
    `effective_rig`."""

    shoulder_height_m: Positive = 0.5
    gravity_m_s2: NonNegative = 9.81
    tip_mass_kg: NonNegative = 0.1
    links: Annotated[list[LinkParams], Field(min_length=2, max_length=2)]
    joints: JointParams
