"""Command-line flags shared by the launcher and every service, mapped onto config."""

from __future__ import annotations

import argparse
from typing import Any

from sbip.config.layers import resolve


def add_common_args(parser: argparse.ArgumentParser) -> None:
    """Flags that select and override the configuration of a run."""
    # The order is the --help order and the order ``sbip up`` forwards them in.
    g = parser.add_argument_group("scenario")
    _add_terrain_args(g)
    _add_controller_args(g)
    _add_command_args(g)
    _add_run_args(g)
    b = parser.add_argument_group("bus")
    b.add_argument(
        "--namespace", default=None, help="key prefix of this stack (env SBIP_NAMESPACE)"
    )
    b.add_argument(
        "--bus-mode",
        choices=("peer", "client"),
        default=None,
        help="peer: a mesh of the services; client: through [bus] router (env SBIP_BUS_MODE)",
    )
    b.add_argument("--listen", default=None, help="comma-separated endpoints (env SBIP_LISTEN)")
    b.add_argument("--connect", default=None, help="comma-separated endpoints (env SBIP_CONNECT)")
    b.add_argument(
        "--base-port", type=int, default=None, help="first port of the stack's endpoints"
    )
    r = parser.add_argument_group("real time")
    r.add_argument(
        "--rt",
        action="store_true",
        default=None,
        help="pin each service to its CPUs and run it SCHED_FIFO (config [realtime]); "
        "without the privilege it runs on normally and says so on its status",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")


def _add_terrain_args(g: argparse._ArgumentGroup) -> None:
    """The robot and its ground."""
    g.add_argument("--robot", default="anymal_c", help="robot config name (anymal_c, solo12)")
    g.add_argument(
        "--terrain",
        default=None,
        help="terrain preset (rigid, soft_anymal, soft_solo, fig8_t1, ...); "
        "default: the paper's soft preset for the robot",
    )
    g.add_argument("--kp", type=float, default=None, help="terrain stiffness [N/m]")
    g.add_argument("--kd", type=float, default=None, help="terrain damping [N s/m]")
    g.add_argument("--mu", type=float, default=None, help="terrain friction coefficient")
    g.add_argument("--incline-deg", type=float, default=None, help="terrain pitch [deg]")


def _add_controller_args(g: argparse._ArgumentGroup) -> None:
    """Which planner, WBC and state estimate run."""
    g.add_argument(
        "--planner",
        choices=("soft", "rigid"),
        default=None,
        help="soft = SBIP planner (SP), rigid = LIP planner (RP)",
    )
    g.add_argument(
        "--rigid-ground",
        default=None,
        help="the ground RP plans on: initial_plane (the undeformed plane, default), zero or "
        "stance_feet (the contact plane under the last stance feet: the RC+RPcp baseline)",
    )
    g.add_argument(
        "--wbc",
        choices=("soft", "rigid"),
        default=None,
        help="soft = soft contact WBC (SC), rigid = rigid contact WBC (RC)",
    )
    g.add_argument(
        "--state-source",
        choices=("mocap", "estimate"),
        default=None,
        help="base pose and twist for planner, wbc and estimator: mocap (robot/state) or "
        "estimate (state/estimate of the state service, which then runs too)",
    )
    g.add_argument(
        "--contact-model",
        choices=("soft", "rigid"),
        default=None,
        help="stance feet of the state estimator: soft (they sink) or rigid (they stay)",
    )
    g.add_argument(
        "--with-state",
        action="store_true",
        default=None,
        help="run the state estimator even with --state-source mocap (to score it)",
    )


def _add_command_args(g: argparse._ArgumentGroup) -> None:
    """The velocity command the robot follows."""
    g.add_argument("--vx", type=float, default=None, help="heading velocity command [m/s]")
    g.add_argument("--vy", type=float, default=None, help="lateral velocity command [m/s]")
    g.add_argument("--yaw-rate", type=float, default=None, help="yaw rate command [rad/s]")
    g.add_argument(
        "--ramp-step",
        type=float,
        default=None,
        help="add this to vx every --ramp-period seconds (Table IV)",
    )
    g.add_argument("--ramp-period", type=float, default=None, help="[s]")
    g.add_argument(
        "--start-time", type=float, default=None, help="[s] stand still before the command starts"
    )


def _add_run_args(g: argparse._ArgumentGroup) -> None:
    """Mode, length, rates, noise and the config file of a run."""
    g.add_argument("--mode", choices=("lockstep", "realtime"), default=None)
    g.add_argument("--duration", type=float, default=None, help="run length [s] (sim time)")
    g.add_argument("--control-hz", type=float, default=None, help="f_WBC [Hz]")
    g.add_argument("--mpc-hz", type=float, default=None, help="f_MPC [Hz]")
    g.add_argument("--physics-hz", type=float, default=None, help="MuJoCo step rate [Hz]")
    g.add_argument("--seed", type=int, default=None, help="sensor noise / initial state seed")
    g.add_argument("--noise", action="store_true", default=None, help="enable sensor noise")
    g.add_argument(
        "--initial-joint-std",
        type=float,
        default=None,
        help="[rad] seeded perturbation of the initial joint angles",
    )
    g.add_argument(
        "--stop-on-fall",
        action="store_true",
        default=None,
        help="end the run when the base touches the terrain (Table IV)",
    )
    g.add_argument("--config", default=None, help="TOML file merged over the defaults")


def overrides_from_args(args: argparse.Namespace) -> dict[str, Any]:
    """The nested config overrides that the given flags ask for (unset flags omitted)."""
    table = {
        "kp": ("terrain", "kp"),
        "kd": ("terrain", "kd"),
        "mu": ("terrain", "mu"),
        "incline_deg": ("terrain", "incline_deg"),
        "planner": ("planner", "kind"),
        "rigid_ground": ("planner", "rigid_ground"),
        "wbc": ("wbc", "kind"),
        "state_source": ("state", "source"),
        "contact_model": ("state", "contact_model"),
        "with_state": ("state", "run"),
        "vx": ("command", "vx"),
        "vy": ("command", "vy"),
        "yaw_rate": ("command", "yaw_rate"),
        "ramp_step": ("command", "ramp_step"),
        "ramp_period": ("command", "ramp_period"),
        "start_time": ("command", "start_time"),
        "mode": (None, "mode"),
        "duration": (None, "duration"),
        "control_hz": ("rates", "control_hz"),
        "mpc_hz": ("rates", "mpc_hz"),
        "physics_hz": ("rates", "physics_hz"),
        "seed": ("sim", "seed"),
        "noise": ("sim", "noise"),
        "stop_on_fall": ("sim", "stop_on_fall"),
        "initial_joint_std": ("sim", "initial_joint_std"),
        "namespace": ("bus", "namespace"),
        "base_port": ("bus", "base_port"),
        "bus_mode": ("bus", "mode"),
        "rt": ("realtime", "rt"),
    }
    out: dict[str, Any] = {}
    for attr, (section, key) in table.items():
        value = getattr(args, attr, None)
        if value is None:
            continue
        if section is None:
            out[key] = value
        else:
            out.setdefault(section, {})[key] = value
    return out


def config_from_args(args: argparse.Namespace) -> dict[str, Any]:
    """Resolve and validate the configuration the flags describe (ConfigError if bad)."""
    return resolve(args.robot, args.terrain, args.config, overrides_from_args(args))


def endpoint_list(value: str | None) -> list[str] | None:
    """Split a comma-separated endpoint flag (None stays None)."""
    if value is None:
        return None
    return [v.strip() for v in value.split(",") if v.strip()]


def service_args(name: str, argv: list[str] | None, description: str) -> argparse.Namespace:
    """Parse the flags of ``sbip service NAME``."""
    parser = argparse.ArgumentParser(prog=f"sbip service {name}", description=description)
    add_common_args(parser)
    return parser.parse_args(argv)
