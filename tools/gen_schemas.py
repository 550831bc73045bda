"""Write the JSON schema files in schemas/ from one compact table (run after editing it).

The files are the source of truth at run time; this script only keeps them consistent.
"""

import json
from pathlib import Path

F8 = "float64"


def arr(shape, desc, dtype=F8):
    return {"description": desc, "x-ndarray": {"dtype": dtype, "shape": shape}}


def num(desc):
    return {"type": "number", "description": desc}


def opt(prop):
    return {**prop, "x-optional": True}


MESSAGES = {
    "robot_state": (
        1,
        "Robot state from encoders, IMU and motion capture (hardware contract).",
        {
            "robot": {"type": "string", "description": "robot name (config file)"},
            "q": arr(
                ["nq"],
                "generalized position, Pinocchio order: base position [m] (world), base quaternion x y z w, joint positions [rad]",
            ),
            "v": arr(
                ["nv"],
                "generalized velocity, Pinocchio order: base linear velocity [m/s] in BASE frame, base angular velocity [rad/s] in BASE frame, joint velocities [rad/s]",
            ),
            "imu_angular_velocity": arr([3], "gyroscope [rad/s], base frame"),
            "imu_linear_acceleration": arr(
                [3], "accelerometer specific force [m/s^2], base frame (reads +g up at rest)"
            ),
            "imu_orientation": arr([4], "base orientation quaternion x y z w (world)"),
            "tau_measured": arr(["nj"], "measured joint torques [N m]"),
        },
    ),
    "robot_command": (
        1,
        "Joint command to the drives (hardware contract). The drive applies tau + kp (q_des - q) + kd (v_des - v), clamped to its torque limit.",
        {
            "tau": arr(["nj"], "feed-forward joint torques [N m], Pinocchio joint order"),
            "q_des": opt(arr(["nj"], "joint position targets [rad]")),
            "v_des": opt(arr(["nj"], "joint velocity targets [rad/s]")),
            "kp": opt(arr(["nj"], "joint stiffness [N m/rad]")),
            "kd": opt(arr(["nj"], "joint damping [N m s/rad]")),
        },
    ),
    "sim_truth": (
        1,
        "Emulator ground truth for scoring only; controllers never read it.",
        {
            "base_position": arr([3], "[m] world"),
            "base_quaternion": arr([4], "x y z w, world"),
            "base_velocity": arr([3], "[m/s] world"),
            "base_angular_velocity": arr([3], "[rad/s] world"),
            "foot_positions": arr(["nf", 3], "foot sphere centres [m], world, config foot order"),
            "foot_velocities": arr(["nf", 3], "[m/s] world"),
            "contact": arr(["nf"], "foot touches the terrain", "bool"),
            "penetration": arr(["nf"], "foot penetration along the terrain normal [m], >= 0"),
            "contact_forces": arr(["nf", 3], "terrain force on each foot [N], world"),
            "base_contact": {"type": "boolean", "description": "base touches the terrain (fall)"},
            "leg_contact": {
                "type": "boolean",
                "description": "a leg (not a foot) touches the terrain (fall)",
            },
            "tau_applied": arr(["nj"], "joint torques applied after clamping [N m]"),
            "tau_clamped": {
                "type": "boolean",
                "description": "the command was clamped to the torque limit",
            },
            "safe_mode": {
                "type": "boolean",
                "description": "no valid command: joint damping applied",
            },
            "terrain_kp": num("terrain stiffness in use [N/m]"),
            "terrain_kd": num("terrain damping in use [N s/m]"),
            "terrain_mu": num("Coulomb friction coefficient"),
            "terrain_incline_deg": num("terrain pitch about the lateral axis [deg]"),
        },
    ),
    "clock": (
        1,
        "Sim time in lockstep mode: header.stamp is the current sim time.",
        {
            "dt": num("control period [s]"),
        },
    ),
    "state_estimate": (
        1,
        "Proprioceptive base state (IMU, encoders, torques, contact schedule, terrain) from the state service; header.input_stamp is the robot/state it answers.",
        {
            "base_position": arr([3], "[m] world (the frame of sim/truth)"),
            "base_quaternion": arr([4], "x y z w, base to world"),
            "base_velocity": arr([3], "[m/s] world"),
            "base_angular_velocity": arr([3], "[rad/s] world (the gyro rotated to the world)"),
            "covariance": arr(
                [9, 9],
                "error covariance of (position [m], orientation [rad, world rotation vector], velocity [m/s]), world",
            ),
            "contact": arr(
                ["nf"],
                "stance set used: scheduled by the plan and confirmed by the estimated normal force",
                "bool",
            ),
            "normal_force": arr(
                ["nf"], "foot normal force estimated from the measured torques [N]"
            ),
            "penetration": arr(
                ["nf"],
                "the filter's penetration of each stance foot [m] (0 for the rigid contact model)",
            ),
        },
    ),
    "terrain_estimate": (
        1,
        "Terrain plane and penetrations from the terrain estimator (paper IV-D).",
        {
            "plane": arr([3], "a, b, c of the plane z = a x + b y + c (world)"),
            "normal": arr([3], "unit plane normal, world"),
            "filtered_points": arr(["nf", 3], "filtered contact points [m], world"),
            "penetration": arr(["nf"], "per-foot penetration along the normal [m]"),
            "delta_avg": num("average penetration of the stance feet [m]"),
            "contact": arr(["nf"], "contact schedule used", "bool"),
            "kp_est": num("online terrain stiffness estimate [N/m]"),
            "kd_est": num("online terrain damping estimate [N s/m]"),
            "kp_std": num("standard deviation of kp_est [N/m]"),
            "kd_std": num("standard deviation of kd_est [N s/m]"),
        },
    ),
    "plan": (
        1,
        "Generalized trajectory from the motion planner, sampled so the WBC can interpolate it at its own rate.",
        {
            "kind": {"type": "string", "description": "soft (SBIP) or rigid (LIP)"},
            "t": arr(["k"], "sample times [s] (sim time)"),
            "base_position": arr(["k", 3], "[m] world"),
            "base_velocity": arr(["k", 3], "[m/s] world"),
            "base_acceleration": arr(["k", 3], "[m/s^2] world"),
            "base_orientation": arr(["k", 4], "x y z w"),
            "base_angular_velocity": arr(["k", 3], "[rad/s] world"),
            "foot_positions": arr(["k", "nf", 3], "[m] world"),
            "foot_velocities": arr(["k", "nf", 3], "[m/s] world"),
            "foot_accelerations": arr(["k", "nf", 3], "[m/s^2] world"),
            "contact": arr(["k", "nf"], "planned contact flags", "bool"),
            "phase": arr(["k"], "gait phase in [0, 1) of the current step"),
            "footholds": arr(["nf", 3], "next footholds [m] world"),
            "zmp": arr(["n", 2], "planned ZMPs x, y [m]: current then N footsteps"),
            "step_height": num("commanded step height [m] (21)"),
            "base_height": num("commanded CoM height above the contact plane [m]"),
            "cmd_vel": arr([3], "reference used: vx, vy [m/s] heading frame, yaw rate [rad/s]"),
        },
    ),
    "cmd_vel": (
        1,
        "Operator velocity reference in the heading frame.",
        {
            "vx": num("[m/s]"),
            "vy": num("[m/s]"),
            "yaw_rate": num("[rad/s]"),
        },
    ),
    "status": (
        1,
        "Service heartbeat and health.",
        {
            "service": {"type": "string", "description": "service name"},
            "alive": {"type": "boolean", "description": "false in the last status before exit"},
            "mode": {"type": "string", "description": "lockstep or realtime"},
            "state": {
                "type": "string",
                "description": "what the service is doing (e.g. running, safe_mode, placeholder)",
            },
            "ticks": {"type": "integer", "description": "control ticks done"},
            "tick_p50_us": num("tick time median [us]"),
            "tick_p99_us": num("tick time 99th percentile [us]"),
            "tick_max_us": num("tick time max [us]"),
            "deadline_misses": {
                "type": "integer",
                "description": "ticks longer than the period (realtime)",
            },
            "latency_p50_us": num("input to output latency median [us] (wall)"),
            "latency_p99_us": num("input to output latency 99th percentile [us] (wall)"),
            "rejected": {"type": "object", "description": "rejected messages per key"},
            "published": {"type": "object", "description": "messages published per key"},
            "note": {"type": "string", "description": "free text"},
        },
    ),
}

HEADER = {
    "type": "object",
    "description": "type and version of the message, stamp [ns] of the data (sim or robot time), sequence number, and for computed outputs the stamp of the input used",
    "required": ["type", "version", "stamp", "seq"],
    "properties": {
        "type": {"type": "string"},
        "version": {"type": "integer"},
        "stamp": {"type": "integer"},
        "seq": {"type": "integer"},
        "input_stamp": {"type": ["integer", "null"]},
    },
}


def main() -> None:
    out = Path(__file__).resolve().parent.parent / "schemas"
    out.mkdir(exist_ok=True)
    for name, (version, desc, props) in MESSAGES.items():
        schema = {
            "$schema": "https://json-schema.org/draft/2020-12/schema",
            "$id": f"sbip/{name}/v{version}",
            "title": name,
            "description": desc
            + " Encoding: msgpack map; numpy arrays as maps {dtype, shape, data} (x-ndarray).",
            "x-version": version,
            "type": "object",
            "required": ["header"] + [k for k, p in props.items() if not p.get("x-optional")],
            "properties": {"header": HEADER, **props},
        }
        (out / f"{name}.json").write_text(json.dumps(schema, indent=2) + "\n")


if __name__ == "__main__":
    main()
