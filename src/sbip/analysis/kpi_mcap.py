"""``sbip kpi FILE``: KPIs of a recording alone (sim or hardware).

Streams used, aligned on the robot/state stamps (with a decimated truth,
``sim.truth_every`` > 1 in the recorded config, on the states it covers):
- measured base velocity and orientation: ``sim/truth`` if recorded (emulator ground
  truth), else ``robot/state`` (motion capture on hardware), or ``state/estimate`` on a
  backend without motion capture (``backend.base_measured = false``: the base fields of
  robot/state are placeholders; scored on the states an estimate answers);
- foot velocities and contact flags (slip): ``sim/truth`` (on hardware slip is NaN unless
  an adapter publishes a truth-like key);
- torques: ``sim/truth.tau_applied``, else ``robot/state.tau_measured``;
- joint velocities: ``robot/state.v[6:]``;
- command: the ``cmd_vel`` the planner used (``planner/plan``), held between plans;
- falls: ``sim/truth``'s base and leg contacts (``fall_source = "truth"``), else the
  measured state (``sbip.analysis.falls``: tilt, base height above the ground under the first
  state's feet, legs folded; ``"state"``); without a recorded config (no robot model for
  the kinematics) ``fell`` is NaN (unknown) and ``fall_source`` None.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from sbip.analysis.falls import fall_limits, fallen_from_state, ground_from_feet
from sbip.analysis.kpi import compute_kpis
from sbip.analysis.rotations import rotate_by_quaternion
from sbip.config.layers import schema_default
from sbip.recording.mcap_io import (
    RecordingError,
    add_allow_truncated,
    open_recording,
    read_messages,
    recorded_config,
    recording_exit,
)
from sbip.runtime.messages import MessageError

KEYS = {"robot/state", "sim/truth", "planner/plan", "operator/cmd_vel", "state/estimate"}


def load_streams(path: str | Path) -> dict[str, Any]:
    """Decoded arrays of the streams the KPIs need, keyed by stream and field."""
    states, truths, cmds = [], [], []
    estimates: dict[int, dict[str, Any]] = {}  # by the robot/state stamp they answer
    rejected = 0
    for rec in read_messages(path, KEYS):
        try:
            msg = rec.decode()
        except MessageError:
            rejected += 1
            continue
        if rec.key == "robot/state":
            states.append(msg)
        elif rec.key == "sim/truth":
            truths.append(msg)
        elif rec.key == "planner/plan":
            cmds.append((msg["header"]["stamp"], msg["cmd_vel"]))
        elif rec.key == "state/estimate":
            estimates[msg["header"]["input_stamp"]] = msg
    if not states:
        raise ValueError(f"{path}: no robot/state messages: not a stack recording?")
    return {
        "states": states,
        "truths": truths,
        "cmds": sorted(cmds, key=lambda c: c[0]),
        "estimates": estimates,
        "rejected": rejected,
    }


def _robot_mass(cfg: dict[str, Any] | None) -> float:
    if cfg is None:
        raise ValueError("recording has no config metadata: pass --mass")
    if "mass" in cfg["robot"]:
        return float(cfg["robot"]["mass"])
    from sbip.model.robot_model import build_robot_model

    return build_robot_model(cfg["robot"]).mass


def _falls_config(cfg: dict[str, Any]) -> dict[str, Any]:
    """The recorded ``[falls]`` section over today's defaults for the recorded robot (a
    recording made before the section existed is scored with today's limits)."""
    from sbip.config.layers import ConfigError, deep_merge, resolve

    try:
        today = resolve(cfg["robot"]["name"], terrain="rigid").get("falls", {})
    except ConfigError:
        today = {}
    return deep_merge(today, cfg.get("falls", {}))


def foot_positions(robot: Any, q: np.ndarray) -> np.ndarray:
    """World foot positions [N, F, 3] of configurations q [N, nq] (Pinocchio)."""
    import pinocchio as pin

    data = robot.model.createData()
    out = np.empty((len(q), len(robot.foot_frame_ids), 3))
    for i, qi in enumerate(q):
        pin.framesForwardKinematics(robot.model, data, qi)
        for j, fid in enumerate(robot.foot_frame_ids):
            out[i, j] = data.oMf[fid].translation
    return out


FALL_LIMIT_KEYS = ("roll_max_deg", "pitch_max_deg", "height_fraction", "leg_fraction")


def state_falls(cfg: dict[str, Any], q: np.ndarray) -> np.ndarray | None:
    """Per-state fall flags [N] from the measured configurations q [N, nq] alone; None
    (unknown) without fall limits for the robot or with a non-finite state."""
    from sbip.model.robot_model import build_robot_model

    falls_cfg = _falls_config(cfg)
    if any(key not in falls_cfg for key in FALL_LIMIT_KEYS) or not np.isfinite(q).all():
        return None
    robot = build_robot_model(cfg["robot"])
    radius = float(cfg["robot"]["foot_radius"])
    standing = foot_positions(robot, robot.q_standing[None])[0]
    standing_height = float(robot.q_standing[2] - standing[:, 2].mean()) + radius
    limits = fall_limits(falls_cfg, standing_height, robot.mass, float(cfg["terrain"]["kp"]))
    feet = foot_positions(robot, q)
    ground = ground_from_feet(feet[0], radius)  # the robot starts standing on the ground
    return fallen_from_state(q[:, :3], q[:, 3:7], feet, ground, limits, radius)["fallen"]


class _Motion(NamedTuple):
    """The measured motion of the scored states, one row per state."""

    q: np.ndarray  # [N, nq] configurations (base from the estimate when scored on it)
    v: np.ndarray  # [N, nv] velocities as robot/state has them (base frame)
    base_velocity: np.ndarray  # [N, 3] world frame
    base_quaternion: np.ndarray  # [N, 4] x y z w
    foot_velocities: np.ndarray  # [N, F, 3] (zeros without sim/truth)
    contact: np.ndarray  # [N, F] (all False without sim/truth)
    tau: np.ndarray  # [N, J]
    base_contact: np.ndarray | None  # [N] (sim/truth only)
    leg_contact: np.ndarray | None


def _scored_states(
    path: str | Path,
    streams: dict[str, Any],
    cfg: dict[str, Any] | None,
    truth_by_stamp: dict[int, dict[str, Any]],
) -> tuple[list[dict[str, Any]], str]:
    """The robot/state messages scored and where their base motion comes from:
    ``sim/truth`` when every one has a truth, ``state/estimate`` on a backend without
    motion capture, else ``robot/state``."""
    states = streams["states"]
    if cfg is not None and int(cfg.get("sim", {}).get("truth_every", 1)) > 1:
        # A decimated sim/truth (sim.truth_every): score at the states it covers.
        covered = [s for s in states if s["header"]["stamp"] in truth_by_stamp]
        states = covered if len(covered) >= 2 else states
    t_ns = np.array([s["header"]["stamp"] for s in states])
    if bool(truth_by_stamp) and all(s in truth_by_stamp for s in t_ns):
        return states, "sim/truth"
    measured = (cfg or {}).get("backend", {}).get("base_measured")
    if measured is None:  # recorded before the key existed
        measured = schema_default("backend", "base_measured")
    if cfg is not None and not measured:
        # No motion capture: the base of robot/state is a placeholder; the estimate is
        # the only measured base motion.
        estimates = streams["estimates"]
        states = [s for s in states if s["header"]["stamp"] in estimates]
        if len(states) < 2:
            raise ValueError(
                f"{path}: backend.base_measured = false and no sim/truth, and fewer than 2 "
                "states have a state/estimate: the base motion is unknown"
            )
        return states, "state/estimate"
    return states, "robot/state"


def _motion(
    states: list[dict[str, Any]],
    t_ns: np.ndarray,
    source: str,
    truth_by_stamp: dict[int, dict[str, Any]],
    estimates: dict[int, dict[str, Any]],
) -> _Motion:
    """The motion of ``states`` (stamped ``t_ns``) measured by ``source``."""
    q = np.array([s["q"] for s in states])
    v = np.array([s["v"] for s in states])
    if source == "sim/truth":
        truths = [truth_by_stamp[s] for s in t_ns]
        return _Motion(
            q,
            v,
            base_velocity=np.array([m["base_velocity"] for m in truths]),
            base_quaternion=np.array([m["base_quaternion"] for m in truths]),
            foot_velocities=np.array([m["foot_velocities"] for m in truths]),
            contact=np.array([m["contact"] for m in truths]),
            tau=np.array([m["tau_applied"] for m in truths]),
            base_contact=np.array([m["base_contact"] for m in truths]),
            leg_contact=np.array([m["leg_contact"] for m in truths]),
        )
    if source == "state/estimate":
        est = [estimates[s] for s in t_ns]
        quat = np.array([m["base_quaternion"] for m in est])
        base_vel = np.array([m["base_velocity"] for m in est])  # world frame, as the truth
        q = q.copy()
        q[:, 0:3] = np.array([m["base_position"] for m in est])
        q[:, 3:7] = quat
    else:
        quat = q[:, 3:7]
        base_vel = rotate_by_quaternion(quat, v[:, :3])  # v is in the base frame (Pinocchio)
    return _Motion(
        q,
        v,
        base_velocity=base_vel,
        base_quaternion=quat,
        foot_velocities=np.zeros((len(states), 4, 3)),
        contact=np.zeros((len(states), 4), bool),
        tau=np.array([s["tau_measured"] for s in states]),
        base_contact=None,
        leg_contact=None,
    )


def _state_falls(
    cfg: dict[str, Any] | None, q: np.ndarray, source: str
) -> tuple[np.ndarray | None, str | None]:
    """Fall flags from the measured state and where they came from (``fall_source``);
    (None, ``"truth"``) when the emulator's contacts tell, (None, None) when unknown."""
    if source == "sim/truth":
        return None, "truth"
    fallen = None if cfg is None else state_falls(cfg, q)
    if fallen is None:
        return None, None
    return fallen, "estimate" if source == "state/estimate" else "state"


def _held_commands(cmds: list[tuple[int, Any]], t_ns: np.ndarray) -> np.ndarray:
    """The planner's ``cmd_vel`` [N, 3] at each stamp, held between plans (0 before the
    first)."""
    cmd = np.zeros((len(t_ns), 3))
    if cmds:
        stamps = np.array([c[0] for c in cmds])
        idx = np.searchsorted(stamps, t_ns, side="right") - 1
        values = np.array([c[1] for c in cmds])
        cmd[idx >= 0] = values[idx[idx >= 0]]
    return cmd


def _add_recording_facts(
    result: dict[str, Any], source: str, rejected: int, cfg: dict[str, Any] | None
) -> None:
    """Complete ``result`` with what the recording adds: slip only from sim/truth, the
    inverse of (63), the source, rejected messages and the recorded configuration."""
    if source != "sim/truth":
        result["slip"] = result["slip_per_m"] = math.nan
    # (63) inverted: squared torque per unit progress, a cost (lower is better). The paper's
    # Table III reads its CoT as a cost ("CoT is significantly reduced" is an improvement),
    # so relative changes are compared on this one.
    cot = result["cot_paper"]
    result["cot_tau2"] = 1.0 / cot if cot > 0 else math.nan
    result["source"] = source
    result["rejected_messages"] = float(rejected)
    if cfg is not None:
        result["robot"] = cfg["robot"]["name"]
        result["planner"] = cfg["planner"]["kind"]
        result["wbc"] = cfg["wbc"]["kind"]
        result["terrain_kp"] = cfg["terrain"]["kp"]
        result["terrain_kd"] = cfg["terrain"]["kd"]


def kpis_from_mcap(path: str | Path, mass: float | None = None, **window: Any) -> dict[str, float]:
    """All KPIs of a recording (see ``sbip.analysis.kpi.compute_kpis`` for definitions)."""
    streams = load_streams(path)
    cfg = recorded_config(path)
    truth_by_stamp = {m["header"]["stamp"]: m for m in streams["truths"]}
    states, source = _scored_states(path, streams, cfg, truth_by_stamp)
    t_ns = np.array([s["header"]["stamp"] for s in states])
    m = _motion(states, t_ns, source, truth_by_stamp, streams["estimates"])
    fallen, fall_source = _state_falls(cfg, m.q, source)
    cmd = _held_commands(streams["cmds"], t_ns)
    if not np.any(np.hypot(cmd[:, 0], cmd[:, 1]) > 1e-9) and window.get("t_start") is None:
        # The run ended (a fall) before the command started: score it from the start.
        window = {**window, "t_start": float(t_ns[0] / 1e9)}
    result = compute_kpis(
        t_ns / 1e9,
        m.base_velocity,
        cmd[:, 0],
        cmd[:, 1],
        m.foot_velocities,
        m.contact,
        m.tau,
        m.v[:, 6:],
        mass if mass is not None else _robot_mass(cfg),
        base_quaternion=m.base_quaternion,
        base_contact=m.base_contact,
        leg_contact=m.leg_contact,
        fallen=fallen,
        fall_source=fall_source,
        **window,
    )
    _add_recording_facts(result, source, streams["rejected"], cfg)
    return result


LABELS = [
    ("h_rmse", "heading velocity RMSE (60) [m/s]"),
    ("l_rmse", "lateral velocity RMSE (61) [m/s]"),
    ("slip", "slip (62) [m]"),
    ("slip_per_m", "slip per metre travelled [m/m]"),
    ("cot_paper", "CoT as printed in (63): progress / sum tau^2, higher is better"),
    ("cot_tau2", "1 / (63): sum tau^2 per unit progress, a cost, lower is better"),
    ("cot_mech", "cost of transport, conventional: sum|tau qdot| dt / (m g d), lower is better"),
    ("distance", "distance travelled [m]"),
    ("mean_speed", "mean speed [m/s]"),
    ("fell", "fell (1: base or leg touched the terrain, or fallen state; nan: unknown)"),
    ("fall_time", "time of the fall [s]"),
]


def service_stats(path: str | Path) -> dict[str, dict[str, Any]]:
    """The last status each service published: tick times, deadline misses, latency."""
    last: dict[str, dict[str, Any]] = {}
    for rec in read_messages(path):
        if rec.key.endswith("/status"):
            try:
                msg = rec.decode()
            except MessageError:
                continue
            optional = ("cpu_s", "latency_max_us")
            last[msg["service"]] = {k: msg.get(k) for k in optional} | {
                k: msg[k]
                for k in (
                    "mode",
                    "ticks",
                    "tick_p50_us",
                    "tick_p99_us",
                    "tick_max_us",
                    "deadline_misses",
                    "latency_p50_us",
                    "latency_p99_us",
                    "rejected",
                    "note",
                )
            }
    return last


def format_stats(stats: dict[str, dict[str, Any]]) -> str:
    lines = [
        "service status (last message):",
        f"  {'service':<10} {'mode':<9} {'ticks':>6} {'tick p50/p99/max [us]':>24} "
        f"{'misses':>7} {'latency p50/p99 [us]':>21}",
    ]
    for name, st in sorted(stats.items()):
        lines.append(
            f"  {name:<10} {st['mode']:<9} {st['ticks']:>6} "
            f"{st['tick_p50_us']:>8.0f}/{st['tick_p99_us']:.0f}/{st['tick_max_us']:.0f}".ljust(53)
            + f" {st['deadline_misses']:>7} {st['latency_p50_us']:>10.0f}/{st['latency_p99_us']:.0f}"
        )
    return "\n".join(lines)


def format_kpis(k: dict[str, Any]) -> str:
    """Human-readable KPI table."""
    lines = [f"KPIs ({k.get('source')}, window {k['t_start']:.2f}-{k['t_end']:.2f} s):"]
    for key, label in LABELS:
        value = k.get(key, math.nan)
        lines.append(f"  {label:<78} {value:.6g}")
    lines.append(
        f"  {'fall detected from (truth: sim/truth, state: robot/state, estimate)':<78} "
        f"{k.get('fall_source') or 'unknown'}"
    )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """``sbip kpi FILE``: exit 0 (KPIs printed), 2 a bad file, 3 a truncated one."""
    p = argparse.ArgumentParser(
        prog="sbip kpi",
        description="KPIs of a recording (paper eqs. (60)-(63)).",
        epilog="example: sbip kpi runs/walk.mcap --json",
    )
    p.add_argument("file", help="MCAP recording")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.add_argument("--mass", type=float, default=None, help="robot mass [kg] if not recorded")
    p.add_argument("--start", type=float, default=None, help="window start [s]")
    p.add_argument("--end", type=float, default=None, help="window end [s]")
    p.add_argument(
        "--status",
        action="store_true",
        help="also print each service's last status (tick times, deadline "
        "misses, state-to-command latency)",
    )
    add_allow_truncated(p)
    args = p.parse_args(argv)
    try:
        open_recording(args.file, args.allow_truncated, prog="sbip kpi")
        k = kpis_from_mcap(args.file, args.mass, t_start=args.start, t_end=args.end)
        stats = service_stats(args.file) if args.status else None
    except RecordingError as exc:
        return recording_exit("sbip kpi", exc)
    except ValueError as exc:  # a readable MCAP file that is not a stack recording
        print(f"sbip kpi: {exc}", file=sys.stderr)
        return 2
    if args.json:
        out = {key: (None if isinstance(v, float) and math.isnan(v) else v) for key, v in k.items()}
        if stats is not None:
            out["status"] = stats
        print(json.dumps(out, sort_keys=True))
    else:
        print(format_kpis(k))
        if stats is not None:
            print(format_stats(stats))
    return 0
