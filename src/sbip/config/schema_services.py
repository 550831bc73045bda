"""The tuning of the services that drive the robot: the emulator, the planner, the
whole-body controller, the terrain estimator and the state estimator. Defaults here; a
robot file overrides them, and sets the robot-specific fields that have none."""

from __future__ import annotations

from typing import Annotated, Literal

import msgspec
from msgspec import Meta

from sbip.config.schema_types import Fraction, NonNeg, Pos, PosInt, Section, Vec3, doc


class Sim(Section, kw_only=True):
    """The MuJoCo emulator (services/sim). Defaults at ANYmal scale."""

    seed: Annotated[int, doc("random seed (noise, initial perturbation)")] = 0
    noise: Annotated[bool, doc("add sensor noise to robot/state")] = False
    initial_joint_std: Annotated[
        NonNeg, doc("[rad] seeded perturbation of the initial joint angles (experiments)")
    ] = 0.0
    joint_position_noise: Annotated[NonNeg, doc("[rad] std when noise = true")] = 0.0005
    joint_velocity_noise: Annotated[NonNeg, doc("[rad/s]")] = 0.01
    base_position_noise: Annotated[NonNeg, doc("[m] (motion capture)")] = 0.0005
    base_velocity_noise: Annotated[NonNeg, doc("[m/s]")] = 0.005
    base_orientation_noise: Annotated[
        NonNeg, doc("[rad] motion-capture orientation std when noise = true")
    ] = 0.002
    imu_angular_velocity_noise: Annotated[NonNeg, doc("[rad/s]")] = 0.01
    imu_linear_acceleration_noise: Annotated[NonNeg, doc("[m/s^2]")] = 0.05
    damping_gain: Annotated[NonNeg, doc("[N m s/rad] joint damping in safe mode")] = 2.0
    settle_time: Annotated[
        NonNeg, doc("[s] > 0: hold the standing pose (hold_kp/kd) this long, then t = 0")
    ] = 0.0
    stop_on_fall: Annotated[bool, doc("end the run at the first base contact (Table IV)")] = False
    command_kp_max: Annotated[
        Pos, doc("[N m/rad] a command with a larger joint gain is refused (hardware contract)")
    ] = 1000.0
    command_kd_max: Annotated[Pos, doc("[N m s/rad]")] = 50.0
    command_tau_factor: Annotated[
        Pos,
        doc("a command with |tau| above this x robot.torque_limit is refused (above 1 x: clamped)"),
    ] = 10.0
    hold_kp: Annotated[NonNeg, doc("[N m/rad] joint PD that settles / holds the standing pose")] = (
        300.0
    )
    hold_kd: Annotated[NonNeg, doc("[N m s/rad]")] = 8.0
    terrain_scheme: Annotated[
        Literal["implicit", "explicit"], doc("terrain force integration (services/sim/README.md)")
    ] = "implicit"
    physics_kernel: Annotated[
        Literal["compiled", "reference"],
        doc("compiled (numba, bit-identical) | reference (the numpy code it is tested against)"),
    ] = "compiled"
    realtime_max_catchup: Annotated[
        PosInt, doc("realtime: most physics steps run in one wake-up; the rest are dropped")
    ] = 20
    realtime_spin_s: Annotated[
        NonNeg,
        doc(
            "[s] realtime: sleep until this long before a step deadline, then spin (0: no "
            "spin: on 2 cores a spinning emulator takes the controllers' CPU)"
        ),
    ] = 0.0
    realtime_publish_tolerance: Annotated[
        NonNeg, doc("[s] realtime: a state published later than this counts its period missed")
    ] = 0.001
    truth_every: Annotated[
        PosInt,
        doc(
            "sim/truth at every this many control ticks (1: every state; its base/leg "
            "contact and tau_clamped flags cover every period since the last one)"
        ),
    ] = 1
    friction_stiffness: Annotated[
        Pos, doc("[N/m] tangential stick anchor (eq. (5): rigid tangentially)")
    ] = 1.0e5
    friction_damping: Annotated[NonNeg, doc("[N s/m]")] = 1000.0
    render_fps: Annotated[Pos, doc("--render: frames per second of sim time")] = 25.0
    render_width: Annotated[PosInt, doc("[px]")] = 480
    render_height: Annotated[PosInt, doc("[px]")] = 360


class Planner(Section, kw_only=True):
    """The motion planner (services/planner)."""

    kind: Annotated[Literal["soft", "rigid"], doc("soft (SBIP, SP) | rigid (LIP, RP)")] = "soft"
    mpc_dynamics: Annotated[
        Literal["hard", "soft"],
        doc("hard (equality, the authors' code) | soft (weight q_dyn, paper (16))"),
    ] = "hard"
    velocity_tracking: Annotated[
        Literal["end_of_step", "orbit_mean"],
        doc("end_of_step (paper (14)) | orbit_mean (mean speed = command)"),
    ] = "orbit_mean"
    vertical_model: Annotated[
        Literal["linearised", "time_varying"],
        doc("linearised (paper (9)-(10)) | time_varying (SBIP (6)-(8))"),
    ] = "linearised"
    vertical_substeps: Annotated[
        PosInt, doc("intervals per footstep for the time-varying pendulum")
    ] = 20
    vertical_state: Annotated[
        Literal["force", "penetration"],
        doc("time_varying delta from: force (IMU normal force) | penetration (estimator)"),
    ] = "force"
    pendulum_height: Annotated[
        Literal["planned", "measured"],
        doc("planned (h_CoM of (18)-(19)) | measured (base z above the plane)"),
    ] = "planned"
    zmp0_source: Annotated[
        Literal["stance_feet", "imu", "velocity_difference"],
        doc("stance_feet (midpoint of the stance feet) | imu | velocity_difference (x - h a / g)"),
    ] = "stance_feet"
    acc_filter_beta: Annotated[
        Annotated[float, Meta(ge=0, lt=1)],
        doc("fading-memory filter on the IMU world acceleration, per MPC tick"),
    ] = 0.5
    rigid_ground: Annotated[
        Literal["initial_plane", "zero", "stance_feet", "stand_plane"],
        doc(
            "RP ground: initial_plane (feet at the first tick) | zero | stance_feet "
            "(ablation: plane under the last stance feet) | stand_plane (ablation: feet at "
            "the last tick before the first step)"
        ),
    ] = "initial_plane"
    orient_to_terrain: Annotated[bool, doc("SP: base roll/pitch aligned to the plane")] = False
    foothold_freeze_phase: Annotated[
        Annotated[float, Meta(gt=0, le=1)],
        doc("swing footholds stop following the MPC after this phase"),
    ] = 0.8
    touchdown_velocity: Annotated[NonNeg, doc("[m/s] downward foot velocity at touchdown")] = 0.0
    swing_horizontal_fraction: Annotated[
        Annotated[float, Meta(gt=0, le=1)],
        doc("the swing foot reaches its foothold horizontally at this part of the swing"),
    ] = 1.0
    plan_mpc_periods: Annotated[PosInt, doc("plan covers this many MPC periods + latency.plan")] = 4
    command_deadband: Annotated[NonNeg, doc("|cmd| below this is zero (stand)")] = 1.0e-3
    min_terrain_stiffness: Annotated[
        NonNeg, doc("[N/m] time_varying falls back to linearised below this kp_est")
    ] = 1.0
    # Robot-specific (every robot file sets them).
    q_dyn: Annotated[Pos, doc("dynamics weight (largest)")]
    q_des: Annotated[Pos, doc("velocity tracking weight")]
    q_min: Annotated[Pos, doc("step-length minimisation weight")]
    max_step_length: Annotated[Pos, doc("d [m]")]
    foothold_radius: Annotated[Pos, doc("r [m]")]
    foothold_angle: Annotated[Pos, doc("Delta-gamma [rad]")]
    step_height: Annotated[Pos, doc("h_step bar [m]")]
    step_height_gain: Annotated[NonNeg, doc("h_step = h_bar + gain * delta_avg (paper: 1.0)")]
    step_height_max_increase: Annotated[NonNeg, doc("delta h_max [m]")]
    touchdown_depth: Annotated[
        float, doc("[m] target below the estimated plane (negative: above it)")
    ]
    base_height_max: Annotated[Pos, doc("h_CoM,max [m] (18)")]
    base_thickness: Annotated[Pos, doc("h_base [m] (19)")]
    clearance_min: Annotated[Pos, doc("h_cl [m] (19)")]


class Wbc(Section, kw_only=True):
    """The whole-body controller (services/wbc)."""

    kind: Annotated[Literal["soft", "rigid"], doc("soft (SC) | rigid (RC)")] = "soft"
    terrain_source: Annotated[
        Literal["config", "estimate", "fixed"],
        doc(
            "kp, kd of the soft contact task: [terrain] (config, the paper: known terrain), "
            "the estimator's online estimate (estimate) or contact_kp, contact_kd (fixed)"
        ),
    ] = "config"
    state_prediction: Annotated[
        NonNeg, doc("[s] predict the state this far before planning the command (lockstep)")
    ] = 0.0
    state_prediction_realtime: Annotated[
        NonNeg, doc("[s] the same in realtime until the first latency sample")
    ] = 0.01
    early_contact_phase: Annotated[
        Fraction,
        doc(
            "a swing foot that reaches the ground after this step phase is in stance until "
            "its planned touchdown (1: off)"
        ),
    ] = 0.5
    early_contact_depth: Annotated[
        NonNeg, doc("[m] ... reaches the ground: its sphere this deep below the undeformed ground")
    ] = 0.001
    latency_source: Annotated[
        Literal["emulator", "own", "fixed"],
        doc(
            "realtime prediction horizon: emulator (sim/status latency_p50_us) | own "
            "(receive-to-publish + latency_transport) | fixed (state_prediction_realtime)"
        ),
    ] = "emulator"
    latency_max: Annotated[NonNeg, doc("[s] clamp of the prediction horizon")] = 0.03
    latency_filter: Annotated[
        Fraction, doc("weight of a new sample in the exponential filter (the first: as is)")
    ] = 0.2
    latency_transport: Annotated[
        NonNeg, doc("[s] state + command transport added to the own measurement")
    ] = 0.0005
    qp_backend: Annotated[
        Literal["compiled", "piqp"],
        doc(
            "compiled (one numba call per tick, piqp for a tick it cannot finish) | piqp "
            "(bit for bit the original arithmetic)"
        ),
    ] = "compiled"
    active_set_max_iter: Annotated[
        PosInt, doc("iteration cap of one compiled QP (then that tick is solved with piqp)")
    ] = 500
    plan_max_age: Annotated[
        Pos, doc("[s] robot-time age of the plan past which the WBC holds the stance")
    ] = 0.25
    terrain_max_age: Annotated[Pos, doc("[s] the same for the terrain estimate")] = 0.25
    damp_after: Annotated[
        Pos, doc("[s] either input this old (or stamped this far ahead): joint damping")
    ] = 0.75
    # Robot-specific (every robot file sets them).
    history_init: Annotated[
        Literal["zero", "measured", "rate"],
        doc(
            "desired-penetration history (56)-(57) of a foot touching down: zero (the paper: "
            "from rest at the surface) | measured (its depth below the undeformed ground and "
            "its rate, as if it had sunk at that rate) | rate (its rate from zero depth)"
        ),
    ] = "zero"
    history_source: Annotated[
        Literal["solution", "measured"],
        doc(
            "history (56)-(57) of a foot in stance: solution (the paper: the task's own last "
            "two desired penetrations) | measured (every tick its measured depth and rate, "
            "as history_init = measured, where kd / kp >= a control period)"
        ),
    ] = "solution"
    contact_kp: Annotated[Pos, doc("[N/m] kp of the soft contact task with terrain_source = fixed")]
    contact_kd: Annotated[
        NonNeg, doc("[N s/m] kd of the soft contact task with terrain_source = fixed")
    ]
    base_linear_kp: Annotated[NonNeg, doc("[1/s^2]")]
    base_linear_kd: Annotated[NonNeg, doc("[1/s]")]
    base_angular_kp: Annotated[NonNeg, doc("[1/s^2]")]
    base_angular_kd: Annotated[NonNeg, doc("[1/s]")]
    swing_kp: Annotated[Vec3, doc("[1/s^2] swing foot task (x, y, z)")]
    swing_kd: Annotated[Vec3, doc("[1/s]")]
    sigma: Annotated[NonNeg, doc("regularisation of every level")]
    mu: Annotated[Pos, doc("friction pyramid of the WBC (docs/decisions.md)")]
    friction_sides: Annotated[Annotated[int, Meta(ge=3)], doc("sides of the friction pyramid")]
    normal_force_min: Annotated[NonNeg, doc("[N] in full stance")]
    normal_force_max: Annotated[Pos, doc("[N]")]
    energy_weight: Annotated[NonNeg, doc("level 5: weight of ||tau||^2 (58) [1/(N m)]")]
    force_weight: Annotated[NonNeg, doc("level 5: weight of ||f_c||^2 (59) [1/N]")]
    force_fade_time: Annotated[
        NonNeg, doc("[s] ramp of F_min (50) after touchdown / before lift-off (0: off)")
    ]
    force_fade_max: Annotated[bool, doc("also ramp F_max with the same factor")]
    regularization: Annotated[
        Literal["null", "full"],
        doc("sigma on the task null space only (null) or (32) as printed (full)"),
    ]
    qp_max_iter: Annotated[PosInt, doc("piqp iterations per level")]


class Estimator(Section, kw_only=True):
    """The terrain estimator (services/estimator)."""

    filter_beta: Annotated[
        Annotated[float, Meta(ge=0, lt=1)],
        doc("fading-memory filter gain (23); used when filter_beta_from_terrain = false"),
    ] = 0.95
    filter_beta_from_terrain: Annotated[
        bool,
        doc(
            "(23)'s beta from the terrain: the filter's amplitude gain at the damped natural "
            "frequency of the robot standing on filter_stance_feet feet is filter_attenuation"
        ),
    ] = True
    filter_attenuation: Annotated[
        Annotated[float, Meta(gt=0, lt=1)],
        doc("amplitude ratio of the under-damped oscillation passed on"),
    ] = 0.25
    filter_stance_feet: Annotated[
        Annotated[int, Meta(ge=1, le=4)],
        doc("feet carrying the weight during the oscillation (trot)"),
    ] = 2
    prior_from_terrain: Annotated[
        bool, doc("RLS prior = terrain.kp, terrain.kd (false: kp_prior, kd_prior)")
    ] = True
    kp_prior: Annotated[Pos, doc("[N/m]")] = 2000.0
    kd_prior: Annotated[NonNeg, doc("[N s/m]")] = 100.0
    prior_std_ratio: Annotated[Pos, doc("prior std as a fraction of the prior value")] = 1.0
    rls_forgetting: Annotated[
        Annotated[float, Meta(gt=0, le=1)],
        doc("per control tick: memory of about 1 / (1 - forgetting) ticks"),
    ] = 0.998
    force_noise_ratio: Annotated[Pos, doc("std of the total normal force from the IMU / (m g)")] = (
        0.05
    )
    min_penetration: Annotated[
        NonNeg, doc("[m] no update while the stance penetrations sum to less")
    ] = 0.002
    excitation_std_ratio: Annotated[
        Annotated[float, Meta(gt=0, le=1)],
        doc("report an estimate once its std < ratio * prior std"),
    ] = 0.5
    force_com_correction: Annotated[
        bool, doc("add the legs' share of the CoM acceleration to the IMU's")
    ] = True
    start_settled: Annotated[
        bool,
        doc(
            "first state already resting (sim.settle_time > 0): start at the static sink "
            "m g / (4 kp prior) instead of 0"
        ),
    ] = False


class State(Section, kw_only=True):
    """The proprioceptive state estimator (services/state/README.md)."""

    source: Annotated[
        Literal["mocap", "estimate"],
        doc("where planner, wbc and estimator take the base pose and twist (--state-source)"),
    ] = "mocap"
    run: Annotated[bool, doc("start the state service with sbip up even when source = mocap")] = (
        False
    )
    contact_model: Annotated[
        Literal["soft", "rigid"],
        doc("soft: stance feet sink (terrain spring-damper) | rigid: stance feet still"),
    ] = "soft"
    force_model: Annotated[
        Literal["dynamic", "quasi_static"],
        doc(
            "foot forces from the torques: inverse dynamics (IMU, differenced velocities) or static"
        ),
    ] = "dynamic"
    terrain_source: Annotated[
        Literal["config", "estimate"],
        doc("kp, kd of the sink model: [terrain] or the terrain estimator's online estimate"),
    ] = "config"
    initial_base_xy: Annotated[
        Annotated[list[float], Meta(min_length=2, max_length=2)],
        doc("[m] base x, y at start (not observable from proprioception)"),
    ] = msgspec.field(default_factory=lambda: [0.0, 0.0])
    contact_force_ratio: Annotated[
        NonNeg, doc("a scheduled stance counts once its estimated normal force exceeds this x m g")
    ] = 0.02
    gyro_std: Annotated[Pos, doc("[rad/s] per sample")] = 0.02
    accel_std: Annotated[Pos, doc("[m/s^2] per sample (sensor noise and vibration)")] = 0.2
    contact_walk_std: Annotated[
        Pos, doc("[m/s^(1/2)] random walk of a stance foot's contact point")
    ] = 0.02
    sink_velocity_std_ratio: Annotated[
        Pos, doc("std of the predicted sink velocity / its size (NEES about 3, ANYmal soft run)")
    ] = 0.2
    encoder_std: Annotated[Pos, doc("[rad]")] = 0.001
    encoder_velocity_std: Annotated[Pos, doc("[rad/s]")] = 0.02
    kinematics_std: Annotated[Pos, doc("[m] foot position model error")] = 0.003
    foot_velocity_std: Annotated[
        Pos, doc("[m/s] stance foot velocity model error (rolling, slip)")
    ] = 0.02
    imu_tilt_std: Annotated[Pos, doc("[rad] roll, pitch of the IMU's orientation")] = 0.005
    imu_yaw_std: Annotated[Pos, doc("[rad] its yaw, which may drift: a loose anchor")] = 0.2
    ground_update: Annotated[
        bool, doc("stance feet lie their penetration below the plane found under the feet at start")
    ] = True
    ground_std: Annotated[Pos, doc("[m]")] = 0.005
    swing_position_std: Annotated[Pos, doc("[m] a swing foot's contact point: forgotten")] = 1.0
    initial_velocity_std: Annotated[Pos, doc("[m/s]")] = 0.05
    initial_position_std: Annotated[Pos, doc("[m]")] = 0.01
    initial_orientation_std: Annotated[Pos, doc("[rad]")] = 0.01
