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
from typing import Any, NamedTuple

import numpy as np
from sbip_estimator.core import TerrainEstimator, contact_at
from sbip_estimator.params import EstimatorParams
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


def _parse() -> tuple[argparse.Namespace, tuple[float, float] | None]:
    """The command line, and the ``--trace`` window [s] (None: no trace)."""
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
    return args, trace


class Tick(NamedTuple):
    """What one control tick saw and did."""

    t: float  # [s]
    truth: dict  # the emulator's truth before the tick
    out: Any  # the WBC's output (WbcTicker.last)
    ref: Any  # the reference it tracked
    planned_contact: np.ndarray  # [4] the plan's stance set (all feet before a plan)
    early: np.ndarray  # [4] the WBC's early touchdowns


class ClosedLoop:
    """The emulator, the terrain estimator, the planner and the WBC in one process; each
    consumer reads the producer's output due by the lockstep rules (``due_stamp``)."""

    def __init__(self, cfg: dict) -> None:
        self.cfg = cfg
        model = build_robot_model(cfg["robot"])
        self.sim = Emulator(cfg)
        self.sim.reset()
        self.est = TerrainEstimator(EstimatorParams.from_config(cfg, model.mass), model)
        self.planner = MotionPlanner(cfg, cfg["planner"]["kind"], model)
        self.ticker = WbcTicker(cfg, model)
        self.dt = 1.0 / cfg["rates"]["control_hz"]
        self.p_ctl = seconds_to_ns(self.dt)
        self.p_mpc = seconds_to_ns(1.0 / cfg["rates"]["mpc_hz"])
        self.l_plan = seconds_to_ns(cfg["latency"]["plan"])
        self.l_ter = seconds_to_ns(cfg["latency"]["terrain"])
        self.plans: dict[int, dict] = {}
        self.terrains: dict[int, dict] = {}

    def tick(self, k: int) -> Tick:
        """Control tick ``k``: the estimator, the planner when due, the WBC."""
        t_ns = k * self.p_ctl
        t = t_ns / 1e9
        st = self.sim.state()
        truth = self.sim.truth()
        ps = due_stamp(t_ns, self.p_mpc, self.l_plan)
        plan = self.plans.get(ps) if ps is not None else None
        contact = np.ones(4, bool) if plan is None else contact_at(plan["t"], plan["contact"], t)
        self.terrains[t_ns] = self.est.step(
            st["q"], st["v"], st["imu_linear_acceleration"], contact
        )
        ts = due_stamp(t_ns, self.p_ctl, self.l_ter)
        terrain = self.terrains.get(ts) if ts is not None else None
        if t_ns % self.p_mpc == 0:
            self.plans[t_ns] = self.planner.step(
                t, st["q"], st["v"], st["imu_linear_acceleration"], terrain, command_at(self.cfg, t)
            )
        if plan is None:
            ref, wbc_contact = self.ticker.wbc.standing_reference(st["q"]), np.ones(4, bool)
        else:
            ref, wbc_contact = reference_at(plan, t), contact_flags_at(plan, t)
        self.ticker.tick(t_ns, st, plan, terrain)
        return Tick(t, truth, self.ticker.last, ref, wbc_contact, self.ticker.early)


def _status_line(tick: Tick) -> str:
    """The periodic line: the base, the contacts, the WBC's output and the feet."""
    t, truth, out, ref, wbc_contact = tick.t, tick.truth, tick.out, tick.ref, tick.planned_contact
    bp, bv = truth["base_position"], truth["base_velocity"]
    return (
        f"t={t:5.2f} base=({bp[0]:+.3f},{bp[1]:+.3f},{bp[2]:.3f}) "
        f"v=({bv[0]:+.3f},{bv[1]:+.3f},{bv[2]:+.3f}) contact={truth['contact'].astype(int)} "
        f"plan_c={wbc_contact.astype(int)} found={out.found} "
        f"|tau|max={np.abs(out.tau).max():.1f} fz={out.f_c[:, 2].round(0)} "
        f"pen={truth['penetration'].round(3)} footz={truth['foot_positions'][:, 2].round(3)} refz={ref.foot_positions[:, 2].round(3)} rpy={_rpy(truth['base_quaternion'])}"
    )


def run(
    loop: ClosedLoop, args: argparse.Namespace, trace: tuple[float, float] | None
) -> tuple[np.ndarray, float | None]:
    """Walk until the run's end or a fall, printing as asked; the truth samples (t, world
    vx, vy, vz, yaw, x) and the fall time (None: none)."""
    dt = loop.dt
    n = int(round(loop.cfg["duration"] / dt))
    samples: list[tuple[float, ...]] = []
    fell = None
    pending: list[np.ndarray] = []  # commands not applied yet (--delay-ticks)
    for k in range(n + 1):
        tick = loop.tick(k)
        t, truth, out = tick.t, tick.truth, tick.out
        if trace is not None and trace[0] <= t <= trace[1]:
            print(_trace_line(t, out, truth, tick.ref, tick.planned_contact | tick.early))
        yaw = float(yaw_from_quaternion(truth["base_quaternion"]))
        samples.append((t, *truth["base_velocity"], yaw, truth["base_position"][0]))
        fallen = truth["base_contact"] or truth["leg_contact"]
        if k % int(round(args.print_every / dt)) == 0 or fallen:
            print(_status_line(tick))
        if fallen:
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
        loop.sim.step_control({"tau": tau}, dt)
    return np.array(samples), fell


def main() -> None:
    args, trace = _parse()
    cfg = config_from_args(args)
    loop = ClosedLoop(cfg)
    t_wall = time.perf_counter()
    samples, fell = run(loop, args, trace)
    print(f"wall {time.perf_counter() - t_wall:.1f} s for {cfg['duration']} s sim")
    print(_summary(cfg, samples, fell))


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
