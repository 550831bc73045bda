"""In-process closed loop of the four algorithm cores, with the lockstep timing rules.

A development tool (not a service): it imports every service's core, which services
themselves never do, to iterate on walking quickly and to print where a run goes wrong.
The distributed stack (``sbip up``) must give the same behaviour.

    .venv/bin/python tools/closed_loop.py --robot anymal_c --duration 5 --vx 0.15
    .venv/bin/python tools/closed_loop.py --robot solo12 --duration 2 --trace 1.0,1.3

``--trace T0,T1`` prints every tick in [T0, T1]: the WBC's stance set (early touchdowns
included), its normal forces beside the emulator's, desired beside true penetrations,
the largest torque, the level-3/4 residuals and the base velocity beside the plan's. The
last line is a summary: fall time, distance, heading/lateral velocity RMSE and mean speed
from the emulator's truth after the command starts.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from sbip_estimator.core import EstimatorParams, TerrainEstimator, contact_at
from sbip_planner.planner import MotionPlanner
from sbip_sim.emulator import Emulator
from sbip_wbc.node import WbcTicker
from sbip_wbc.reference import contact_flags_at, reference_at

from sbip.analysis.kpi import heading_lateral, rmse, yaw_from_quaternion
from sbip.cli.args import add_common_args, config_from_args
from sbip.model.robot_model import build_robot_model
from sbip.runtime.node import due_stamp, seconds_to_ns


def command_at(cfg, t: float) -> np.ndarray:
    c = cfg["command"]
    if t < c["start_time"]:
        return np.zeros(3)
    steps = int((t - c["start_time"]) // c["ramp_period"])
    return np.array([c["vx"] + steps * c["ramp_step"], c["vy"], c["yaw_rate"]])


def main() -> None:
    p = argparse.ArgumentParser()
    add_common_args(p)
    p.add_argument("--print-every", type=float, default=0.5)
    p.add_argument(
        "--delay-ticks",
        type=int,
        default=0,
        help="apply each command this many control ticks late (delay tolerance)",
    )
    p.add_argument(
        "--trace",
        default=None,
        metavar="T0,T1",
        help="print every control tick between T0 and T1 [s]",
    )
    args = p.parse_args()
    trace = tuple(float(x) for x in args.trace.split(",")) if args.trace else None
    if trace is not None and len(trace) != 2:
        p.error("--trace takes T0,T1")
    cfg = config_from_args(args)
    model = build_robot_model(cfg["robot"])
    sim = Emulator(cfg)
    sim.reset()
    est = TerrainEstimator(EstimatorParams.from_config(cfg, model.mass), model)
    planner = MotionPlanner(cfg, cfg["planner"]["kind"], model)
    ticker = WbcTicker(cfg, model)
    wbc = ticker.wbc
    dt = 1.0 / cfg["rates"]["control_hz"]
    p_ctl = seconds_to_ns(dt)
    p_mpc = seconds_to_ns(1.0 / cfg["rates"]["mpc_hz"])
    l_plan = seconds_to_ns(cfg["latency"]["plan"])
    l_ter = seconds_to_ns(cfg["latency"]["terrain"])
    plans: dict[int, dict] = {}
    terrains: dict[int, dict] = {}
    n = int(round(cfg["duration"] / dt))
    samples: list[tuple[float, ...]] = []  # t, world vx, vy, vz, yaw, x (truth)
    fell = None
    pending: list[np.ndarray] = []  # commands not applied yet (--delay-ticks)
    t_wall = time.perf_counter()
    for k in range(n + 1):
        t_ns = k * p_ctl
        t = t_ns / 1e9
        st = sim.state()
        truth = sim.truth()
        ps = due_stamp(t_ns, p_mpc, l_plan)
        plan = plans.get(ps) if ps is not None else None
        contact = np.ones(4, bool) if plan is None else contact_at(plan["t"], plan["contact"], t)
        terrains[t_ns] = est.step(st["q"], st["v"], st["imu_linear_acceleration"], contact)
        ts = due_stamp(t_ns, p_ctl, l_ter)
        terrain = terrains.get(ts) if ts is not None else None
        if t_ns % p_mpc == 0:
            plans[t_ns] = planner.step(
                t, st["q"], st["v"], st["imu_linear_acceleration"], terrain, command_at(cfg, t)
            )
        if plan is None:
            ref, wbc_contact = wbc.standing_reference(st["q"]), np.ones(4, bool)
        else:
            ref, wbc_contact = reference_at(plan, t), contact_flags_at(plan, t)
        ticker.tick(t_ns, st, plan, terrain)
        out = ticker.last
        if trace is not None and trace[0] <= t <= trace[1]:
            print(_trace_line(t, out, truth, ref, wbc_contact | ticker.early))
        yaw = float(yaw_from_quaternion(truth["base_quaternion"]))
        samples.append((t, *truth["base_velocity"], yaw, truth["base_position"][0]))
        if (
            k % int(round(args.print_every / dt)) == 0
            or truth["base_contact"]
            or truth["leg_contact"]
        ):
            bp, bv = truth["base_position"], truth["base_velocity"]
            print(
                f"t={t:5.2f} base=({bp[0]:+.3f},{bp[1]:+.3f},{bp[2]:.3f}) "
                f"v=({bv[0]:+.3f},{bv[1]:+.3f},{bv[2]:+.3f}) contact={truth['contact'].astype(int)} "
                f"plan_c={wbc_contact.astype(int)} found={out.found} "
                f"|tau|max={np.abs(out.tau).max():.1f} fz={out.f_c[:, 2].round(0)} "
                f"pen={truth['penetration'].round(3)} footz={truth['foot_positions'][:, 2].round(3)} refz={ref.foot_positions[:, 2].round(3)} rpy={_rpy(truth['base_quaternion'])}"
            )
        if truth["base_contact"] or truth["leg_contact"]:
            print(
                "FELL at",
                t,
                "base" if truth["base_contact"] else "",
                "leg" if truth["leg_contact"] else "",
            )
            fell = t
            break
        if k == n:
            break
        pending.append(out.tau.copy())
        # Until the first delayed command is due, the drives hold the first one.
        tau = pending.pop(0) if len(pending) > args.delay_ticks else pending[0]
        sim.step_control({"tau": tau}, dt)
    print(f"wall {time.perf_counter() - t_wall:.1f} s for {cfg['duration']} s sim")
    print(_summary(cfg, np.array(samples), fell))


def _trace_line(t, out, truth, ref, stance) -> str:
    lv = out.level_residuals
    return (
        f"  {t:.3f} stance={stance.astype(int)} fz_wbc={out.f_c[:, 2].round(1)} "
        f"fz_sim={truth['contact_forces'][:, 2].round(1)} "
        f"delta_d[mm]={(out.delta_d * 1e3).round(1)} pen[mm]={(truth['penetration'] * 1e3).round(1)} "
        f"|tau|max={np.abs(out.tau).max():.2f} res3={lv[2, 0]:.3g} res4={lv[3, 0]:.3g} "
        f"vx={truth['base_velocity'][0]:+.3f} vx_ref={ref.base_velocity[0]:+.3f}"
    )


def _summary(cfg, samples: np.ndarray, fell: float | None) -> str:
    c = cfg["command"]
    window = samples[samples[:, 0] >= c["start_time"]]
    if len(window) == 0:
        return f"summary: fell={fell} (no sample after the command starts)"
    # Heading/lateral velocities as (60)-(61) score them (sbip.analysis.kpi), not world x/y.
    v_h, v_l = heading_lateral(window[:, 1:4], window[:, 4])
    return (
        f"summary: fell={fell} distance={samples[-1, 5] - samples[0, 5]:.3f} m "
        f"h_rmse={rmse(v_h, c['vx']):.3f} l_rmse={rmse(v_l, c['vy']):.3f} m/s "
        f"mean_vx={window[:, 1].mean():.3f} m/s"
    )


def _rpy(q):
    x, y, z, w = q
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1, 1))
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return np.round(np.degrees([roll, pitch, yaw]), 1)


if __name__ == "__main__":
    main()
