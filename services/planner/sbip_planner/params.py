"""The planner's settings, read once from the resolved config (:class:`PlannerParams`)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

KINDS = ("soft", "rigid")


@dataclass
class PlannerParams:
    """Planner settings read once from the resolved config."""

    kind: str
    swing_duration: float
    horizon: int
    control_dt: float
    n_samples: int
    base_height: float
    base_height_max: float
    base_thickness: float
    clearance_min: float
    step_height: float
    step_height_gain: float
    step_height_max_increase: float
    touchdown_depth: float
    touchdown_velocity: float
    swing_horizontal_fraction: float
    foothold_radius: float
    foothold_angle: float
    foothold_freeze_phase: float
    foot_radius: float
    vertical_model: str
    vertical_substeps: int
    vertical_state: str
    pendulum_height: str
    zmp0_source: str
    acc_filter_beta: float
    rigid_ground: str
    orient_to_terrain: bool
    command_deadband: float
    min_terrain_stiffness: float

    @classmethod
    def from_config(cls, cfg: dict[str, Any], kind: str | None = None) -> PlannerParams:
        """Read ``[gait]``, ``[planner]``, ``[robot]``, ``[rates]`` and ``[latency]``."""
        p = cfg["planner"]
        kind = kind or p["kind"]
        if kind not in KINDS:
            raise ValueError(f"planner kind must be one of {KINDS}, got {kind!r}")
        control_hz = float(cfg["rates"]["control_hz"])
        mpc_hz = float(cfg["rates"]["mpc_hz"])
        # Cover plan_mpc_periods MPC periods plus the configured plan latency, so a
        # consumer that holds a plan that long can still interpolate.
        span = float(p["plan_mpc_periods"]) / mpc_hz + float(cfg["latency"]["plan"])
        n_samples = int(math.ceil(span * control_hz - 1e-9)) + 1
        # Ranges and choices are checked once, when the config is resolved.
        freeze = float(p["foothold_freeze_phase"])
        horizontal = float(p["swing_horizontal_fraction"])
        # A foothold stops moving once the foot holds it horizontally.
        freeze = min(freeze, horizontal)
        beta = float(p["acc_filter_beta"])
        return cls(
            kind=kind,
            swing_duration=float(cfg["gait"]["swing_duration"]),
            horizon=int(cfg["gait"]["horizon_steps"]),
            control_dt=1.0 / control_hz,
            n_samples=n_samples,
            base_height=float(cfg["robot"]["base_height"]),
            base_height_max=float(p["base_height_max"]),
            base_thickness=float(p["base_thickness"]),
            clearance_min=float(p["clearance_min"]),
            step_height=float(p["step_height"]),
            step_height_gain=float(p["step_height_gain"]),
            step_height_max_increase=float(p["step_height_max_increase"]),
            touchdown_depth=float(p["touchdown_depth"]),
            touchdown_velocity=float(p["touchdown_velocity"]),
            swing_horizontal_fraction=horizontal,
            foothold_radius=float(p["foothold_radius"]),
            foothold_angle=float(p["foothold_angle"]),
            foothold_freeze_phase=freeze,
            foot_radius=float(cfg["robot"]["foot_radius"]),
            vertical_model=p["vertical_model"],
            vertical_substeps=int(p["vertical_substeps"]),
            vertical_state=p["vertical_state"],
            pendulum_height=p["pendulum_height"],
            zmp0_source=p["zmp0_source"],
            acc_filter_beta=beta,
            rigid_ground=p["rigid_ground"],
            orient_to_terrain=bool(p["orient_to_terrain"]),
            command_deadband=float(p["command_deadband"]),
            min_terrain_stiffness=float(p["min_terrain_stiffness"]),
        )
