"""WBC benchmark: ``sbip bench wbc [--robot R] [--ticks N] [--json] [--profile]``.

Times one control tick from the wire to the wire: decode a ``robot_state`` payload,
build the reference, ``WholeBodyController.step`` (Pinocchio terms, the five levels, the
hierarchical QP, torques (39)) and encode the ``robot_command``. Prints p50, p99 and max
per case (trotting on two stance feet, standing on four; soft SC and rigid RC), with the
split between the codec, the model and matrix build, and the QP levels.

The plant is the controller's own model: the state is integrated with the solved
accelerations (semi-implicit Euler at the control period), so the stance feet follow the
contact model the WBC assumes (fixed for RC, sinking as (55) says for SC) and the solver
sees the contact switches and active constraints of a real gait. The gait is a trot at
``--vx`` with instant contact switches every ``gait.swing_duration``, swing feet on a
cubic/quartic arc of ``planner.step_height``. Without a planner placing the ZMP the
scripted trot drifts, so the state restarts from standing every two gait cycles.
"""

from __future__ import annotations

import argparse
import cProfile
import io
import json
import pstats
import time
from typing import Any

import numpy as np
import pinocchio as pin

from sbip import messages
from sbip.config import resolve
from sbip.robot_model import build_robot_model
from sbip_wbc.controller import Reference, WholeBodyController


def _quantiles(values: list[float]) -> dict[str, float]:
    a = np.asarray(values) * 1e6
    return {
        "p50_us": float(np.percentile(a, 50)),
        "p99_us": float(np.percentile(a, 99)),
        "max_us": float(a.max()),
    }


class _Trot:
    """Scripted trot reference: base at constant speed, diagonal pairs alternating."""

    def __init__(self, cfg: dict[str, Any], wbc: WholeBodyController, q0: np.ndarray, vx: float):
        self.T = float(cfg["gait"]["swing_duration"])
        self.h = float(cfg["planner"]["step_height"])
        self.vx = vx
        feet = cfg["robot"]["feet"]
        pairs = cfg["robot"]["diagonal_pairs"]
        self.pair = [np.array([f in pairs[k] for f in feet]) for k in range(2)]
        self.p0 = np.array(q0[:3])
        self.quat = np.array(q0[3:7])
        self.lift = wbc.foot_positions(q0)  # lift-off position of each foot's current swing
        self.wbc = wbc

    def contact(self, t: float) -> np.ndarray:
        k = int(t // self.T) % 2
        return ~self.pair[k]  # pair k swings

    def reference(self, t: float, q: np.ndarray) -> Reference:
        contact = self.contact(t)
        s = (t % self.T) / self.T
        if s < 1e-9:  # a new swing starts where the foot is
            self.lift[~contact] = self.wbc.foot_positions(q)[~contact]
        ref = Reference(
            base_position=self.p0 + np.array([self.vx * t, 0.0, 0.0]),
            base_velocity=np.array([self.vx, 0.0, 0.0]),
            base_orientation=self.quat,
            foot_positions=self.wbc.foot_positions(q),
        )
        step = 2.0 * self.vx * self.T
        for i in np.flatnonzero(~contact):
            # x: cubic 3s^2 - 2s^3 over the step; z: 16 h s^2 (1 - s)^2 (apex h at s = 1/2)
            T = self.T
            ref.foot_positions[i] = self.lift[i] + [
                step * (3 * s**2 - 2 * s**3),
                0.0,
                16 * self.h * s**2 * (1 - s) ** 2,
            ]
            ref.foot_velocities[i] = [
                step * (6 * s - 6 * s**2) / T,
                0.0,
                16 * self.h * (2 * s - 6 * s**2 + 4 * s**3) / T,
            ]
            ref.foot_accelerations[i] = [
                step * (6 - 12 * s) / T**2,
                0.0,
                16 * self.h * (2 - 12 * s + 12 * s**2) / T**2,
            ]
        return ref


def run_case(
    cfg: dict[str, Any], robot, kind: str, gait: str, ticks: int, vx: float
) -> dict[str, Any]:
    """Time ``ticks`` control ticks of one case; return quantiles and counters."""
    wbc = WholeBodyController(cfg, kind=kind, robot=robot)
    model = robot.model
    dt = 1.0 / cfg["rates"]["control_hz"]
    kp, kd = float(cfg["terrain"]["kp"]), float(cfg["terrain"]["kd"])
    normal = np.array([0.0, 0.0, 1.0])
    q = robot.q_standing.copy()
    v = np.zeros(model.nv)
    trot = _Trot(cfg, wbc, q, vx) if gait == "trot" else None
    restart = int(round(4 * cfg["gait"]["swing_duration"] / dt))  # two gait cycles
    t_start = 0.0
    stand_ref = wbc.standing_reference(q)
    nj = model.nv - 6
    tick_t, step_t, qp_t, codec_t = [], [], [], []
    modes: dict[str, int] = {}
    failures = 0
    tau = np.zeros(nj)
    warmup = 20
    for k in range(ticks + warmup):
        t = k * dt
        if trot is not None and k % restart == 0:
            q, v = robot.q_standing.copy(), np.zeros(model.nv)
            wbc.reset()
            trot = _Trot(cfg, wbc, q, vx)
            t_start = t
        state = {
            "header": messages.make_header("robot_state", int(round(t * 1e9)), k),
            "robot": cfg["robot"]["name"],
            "q": q,
            "v": v,
            "imu_angular_velocity": v[3:6].copy(),
            "imu_linear_acceleration": np.array([0.0, 0.0, 9.81]),
            "imu_orientation": q[3:7].copy(),
            "tau_measured": tau,
        }
        payload = messages.encode("robot_state", state)  # the sim's side, not timed
        t0 = time.perf_counter()
        msg = messages.decode("robot_state", payload)
        t1 = time.perf_counter()
        qm, vm = msg["q"], msg["v"]
        if trot is None:
            ref, contact = stand_ref, np.ones(4, bool)
        else:
            ref, contact = trot.reference(t - t_start, qm), trot.contact(t - t_start)
        t2 = time.perf_counter()
        out = wbc.step(qm, vm, ref, contact, normal, kp, kd, dt)
        t3 = time.perf_counter()
        cmd = {
            "header": messages.make_header(
                "robot_command", msg["header"]["stamp"], k, msg["header"]["stamp"]
            ),
            "tau": out.tau,
        }
        messages.encode("robot_command", cmd)
        t4 = time.perf_counter()
        if k >= warmup:
            tick_t.append(t4 - t0)
            step_t.append(t3 - t2)
            qp_t.append(out.solve_time)
            codec_t.append((t1 - t0) + (t4 - t3))
            for lv in out.levels:
                modes[lv.mode] = modes.get(lv.mode, 0) + 1
        if not out.found:
            failures += 1
            continue
        tau = out.tau
        # Plant: the controller's own model with the solved accelerations.
        v = v + out.v_dot * dt
        q = pin.integrate(model, q, v * dt)
    return {
        "tick": _quantiles(tick_t),
        "wbc_step": _quantiles(step_t),
        "hqp": _quantiles(qp_t),
        "codec": _quantiles(codec_t),
        "ticks": ticks,
        "failures": failures,
        "level_modes": modes,
        "final_base_position": [float(x) for x in q[:3]],
    }


def profile_case(cfg: dict[str, Any], robot, kind: str, gait: str, ticks: int, vx: float) -> str:
    """cProfile of one case: the 25 functions with the most own time."""
    prof = cProfile.Profile()
    prof.enable()
    run_case(cfg, robot, kind, gait, ticks, vx)
    prof.disable()
    buf = io.StringIO()
    pstats.Stats(prof, stream=buf).sort_stats("tottime").print_stats(25)
    return buf.getvalue()


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark; print a table or JSON."""
    parser = argparse.ArgumentParser(prog="sbip bench wbc", description=__doc__.splitlines()[0])
    parser.add_argument("--robot", default="anymal_c", help="robot config name")
    parser.add_argument("--ticks", type=int, default=2000, help="control ticks per case")
    parser.add_argument("--vx", type=float, default=0.15, help="trot speed [m/s]")
    parser.add_argument("--json", action="store_true", help="print JSON")
    parser.add_argument("--profile", action="store_true", help="also print a cProfile of soft/trot")
    args = parser.parse_args(argv)
    cfg = resolve(args.robot)
    robot = build_robot_model(cfg["robot"])
    results = {}
    for gait in ("trot", "stand"):
        for kind in ("soft", "rigid"):
            results[f"{kind}/{gait}"] = run_case(cfg, robot, kind, gait, args.ticks, args.vx)
    report: dict[str, Any] = {
        "robot": args.robot,
        "control_hz": cfg["rates"]["control_hz"],
        "terrain": cfg["terrain"]["name"],
        "cases": results,
    }
    if args.profile:
        report["profile"] = profile_case(cfg, robot, "soft", "trot", args.ticks, args.vx)
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    print(
        f"WBC benchmark, {args.robot}, terrain {cfg['terrain']['name']}, "
        f"{args.ticks} ticks per case [us]"
    )
    print(
        f"{'case':12s} {'tick p50':>9s} {'p99':>7s} {'max':>7s} | {'hqp p50':>8s} {'p99':>7s}"
        f" | {'codec p50':>9s} | fails  level modes"
    )
    for name, r in results.items():
        tk, hq, cd = r["tick"], r["hqp"], r["codec"]
        modes = ", ".join(f"{m} {c}" for m, c in sorted(r["level_modes"].items()))
        print(
            f"{name:12s} {tk['p50_us']:9.0f} {tk['p99_us']:7.0f} {tk['max_us']:7.0f} |"
            f" {hq['p50_us']:8.0f} {hq['p99_us']:7.0f} | {cd['p50_us']:9.0f} |"
            f" {r['failures']:5d}  {modes}"
        )
    if args.profile:
        print(report["profile"])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
