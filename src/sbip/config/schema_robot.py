"""The robot and its terrain: the sections every robot file (``config/robots/*.toml``)
and a terrain preset (``config/terrains/presets.toml``) set."""

from __future__ import annotations

from typing import Annotated

import msgspec
from msgspec import Meta

from sbip.config.schema_types import Fraction, NonNeg, Pos, PosInt, Section, Vec3, doc


class Robot(Section, kw_only=True):
    name: Annotated[str, doc("a file in config/robots")]
    urdf: Annotated[str, doc("path inside example-robot-data")]
    srdf: Annotated[str, doc("path inside example-robot-data")]
    standing_state: Annotated[str, doc("SRDF group_state used as the start pose")]
    feet: Annotated[
        Annotated[list[str], Meta(min_length=4, max_length=4)],
        doc("foot frames in Pinocchio leg order"),
    ]
    diagonal_pairs: Annotated[list[list[str]], doc("trot diagonal pairs, by foot name")]
    foot_radius: Annotated[Pos, doc("[m] sphere at the foot frame")]
    torque_limit: Annotated[Pos, doc("[N m]")]
    velocity_limit: Annotated[Pos, doc("[rad/s]")]
    drive_max_speed: Annotated[
        Pos,
        doc(
            "[rad/s] the emulated drive gives no torque in a joint's direction of motion above "
            "this speed (a motor's back-EMF limit; braking is kept): an ideal torque source "
            "spins a free leg until MuJoCo diverges (docs/hardware.md)"
        ),
    ]
    base_height: Annotated[Pos, doc("[m] nominal h_CoM")]
    base_box: Annotated[Vec3, doc("[m] base collision box for fall detection (x, y, z)")]
    leg_radius: Annotated[Pos, doc("[m] leg capsule radius (emulator fall detection)")]
    shank_collision_fraction: Annotated[
        Fraction,
        doc(
            "part of the shank, from the knee, that is a fall-detection capsule; the rest "
            "(about m g / kp: twice the static trot sink m g / (2 kp) on the paper's soft "
            "terrain) sinks with the foot (services/sim/README.md, Falls)"
        ),
    ]
    foot_center_offset: Annotated[
        Vec3, doc("[m] foot sphere centre in the foot frame (estimator penetration)")
    ] = msgspec.field(default_factory=lambda: [0.0, 0.0, 0.0])


class Gait(Section, kw_only=True):
    swing_duration: Annotated[Pos, doc("T_s [s]")]
    horizon_steps: Annotated[PosInt, doc("N footsteps of the MPC")]


class Terrain(Section, kw_only=True):
    """A preset of config/terrains/presets.toml, overridden by --kp, --kd, --incline-deg."""

    name: Annotated[str, doc("preset name")]
    kp: Annotated[Pos, doc("[N/m] normal stiffness")]
    kd: Annotated[NonNeg, doc("[N s/m] normal damping")]
    mu: Annotated[Pos, doc("Coulomb friction")]
    incline_deg: Annotated[Annotated[float, Meta(ge=-30, le=30)], doc("[deg] slope")]
