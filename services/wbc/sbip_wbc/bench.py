"""WBC benchmark: ``sbip bench wbc [--robot R] [--ticks N] [--json] [--profile] [--reference|--compare]``.

Times one control tick of the node from the wire to the wire (wall time, and the
thread's CPU time, which other processes on a shared machine disturb less): decode the ``robot_state``
payload, the node's per-tick logic (:class:`sbip_wbc.node.WbcTicker`: plan interpolation,
``WholeBodyController.step`` with Pinocchio terms, the five levels, the hierarchical QP and
the torques (39)) and encode the ``robot_command``. Prints p50, p99 and max per case
(trotting on two stance feet and standing on four; soft SC and rigid RC), with the split
between the codec, the HQP and the rest (model terms, level matrices, interpolation), and
how the levels were solved. Decoding a plan (at the MPC rate, in the subscriber thread) is
timed apart.

The plant is the controller's own model: the state is integrated with the solved
accelerations (semi-implicit Euler at the control period), so the stance feet follow the
contact model the WBC assumes (fixed for RC, sinking as (55) says for SC) and the solver
sees the contact switches and active constraints of a gait. The plan is a scripted trot
at ``--vx`` (instant contact switches every ``gait.swing_duration``, footholds one stride
ahead, swing feet on a cubic/quartic arc of ``planner.step_height``), sampled at the
control rate and published every MPC period as the planner would. Without a planner
placing the ZMP the scripted trot drifts, so it restarts from standing every two cycles.
"""

from __future__ import annotations

import argparse
import cProfile
import io
import os
import pstats
import time
from typing import Any

import numpy as np
import pinocchio as pin

from sbip.bench.context import BenchContext, add_output_args, emit, quantiles_us
from sbip.config.layers import resolve
from sbip.model.robot_model import build_robot_model
from sbip.runtime import messages
from sbip_wbc.node import WbcTicker

GRAVITY = 9.81


class ScriptedTrot:
    """A time-parametrised trot plan from a standing pose (what the planner would send).

    Args:
        cfg: resolved configuration.
        q0: the standing configuration the plan starts from.
        feet0: [4, 3] foot positions at q0.
        vx: forward speed [m/s].
        standing: all feet in contact, base still (the standing case).
    """

    def __init__(
        self, cfg: dict[str, Any], q0: np.ndarray, feet0: np.ndarray, vx: float, standing: bool
    ) -> None:
        self.T = float(cfg["gait"]["swing_duration"])
        self.h = float(cfg["planner"]["step_height"])
        self.vx = 0.0 if standing else vx
        self.standing = standing
        feet = cfg["robot"]["feet"]
        first = cfg["robot"]["diagonal_pairs"][0]
        self.pair = np.array([0 if f in first else 1 for f in feet])  # pair of each foot
        self.q0 = np.array(q0, dtype=float)
        self.feet0 = np.array(feet0, dtype=float)
        self.dt = 1.0 / float(cfg["rates"]["control_hz"])
        self.n = int(round(2 * 2 * self.T / self.dt))  # two steps ahead

    def sample(self, t: np.ndarray) -> dict[str, np.ndarray]:
        """Plan fields at times ``t`` [k] (s since the start)."""
        k = t.size
        T, h, vx = self.T, self.h, self.vx
        step = 2.0 * vx * T  # stride of each foot per swing
        base = np.tile(self.q0[:3], (k, 1))
        base[:, 0] += vx * t
        fp = np.tile(self.feet0, (k, 1, 1))
        fv = np.zeros((k, 4, 3))
        fa = np.zeros((k, 4, 3))
        contact = np.ones((k, 4), dtype=bool)
        if not self.standing:
            n_step = np.floor(t / T).astype(int)  # step index; pair (n_step % 2) swings
            s = t / T - n_step
            for i in range(4):
                swinging = n_step % 2 == self.pair[i]
                swings_done = (n_step + (1 - self.pair[i])) // 2  # completed swings of foot i
                x0 = self.feet0[i, 0] + step * swings_done
                contact[:, i] = ~swinging
                fp[:, i, 0] = x0 + np.where(swinging, step * (3 * s**2 - 2 * s**3), 0.0)
                fp[:, i, 2] += np.where(swinging, 16 * h * s**2 * (1 - s) ** 2, 0.0)
                fv[:, i, 0] = np.where(swinging, step * (6 * s - 6 * s**2) / T, 0.0)
                fv[:, i, 2] = np.where(swinging, 16 * h * (2 * s - 6 * s**2 + 4 * s**3) / T, 0.0)
                fa[:, i, 0] = np.where(swinging, step * (6 - 12 * s) / T**2, 0.0)
                fa[:, i, 2] = np.where(swinging, 16 * h * (2 - 12 * s + 12 * s**2) / T**2, 0.0)
        return {
            "kind": "soft",
            "t": t,
            "base_position": base,
            "base_velocity": np.tile([vx, 0.0, 0.0], (k, 1)),
            "base_acceleration": np.zeros((k, 3)),
            "base_orientation": np.tile(self.q0[3:7], (k, 1)),
            "base_angular_velocity": np.zeros((k, 3)),
            "foot_positions": fp,
            "foot_velocities": fv,
            "foot_accelerations": fa,
            "contact": contact,
            "phase": (t / T) % 1.0,
            "footholds": fp[-1].copy(),
            "zmp": np.zeros((4, 2)),
            "step_height": h,
            "base_height": float(self.q0[2]),
            "cmd_vel": np.array([vx, 0.0, 0.0]),
        }


def _terrain(cfg: dict[str, Any], stamp: int) -> dict[str, Any]:
    return {
        "header": messages.make_header("terrain_estimate", stamp, 0),
        "plane": np.zeros(3),
        "normal": np.array([0.0, 0.0, 1.0]),
        "filtered_points": np.zeros((4, 3)),
        "penetration": np.zeros(4),
        "delta_avg": 0.0,
        "contact": np.ones(4, dtype=bool),
        "kp_est": float(cfg["terrain"]["kp"]),
        "kd_est": float(cfg["terrain"]["kd"]),
        "kp_std": 1.0,
        "kd_std": 1.0,
    }


def run_case(
    cfg: dict[str, Any],
    robot,
    kind: str,
    gait: str,
    ticks: int,
    vx: float,
    reference: bool = False,
    raw: bool = False,
) -> dict[str, Any]:
    """Time ``ticks`` control ticks of one case; return quantiles and counters (and with
    ``raw`` the samples [s] under "_raw"). ``reference``: the original per-tick path."""
    cfg = {**cfg, "wbc": {**cfg["wbc"], "kind": kind}}
    ticker = WbcTicker(cfg, robot, reference=reference)
    model = robot.model
    dt = 1.0 / cfg["rates"]["control_hz"]
    dt_ns = int(round(dt * 1e9))
    mpc_every = int(round(cfg["rates"]["control_hz"] / cfg["rates"]["mpc_hz"]))
    restart = int(round(4 * cfg["gait"]["swing_duration"] / dt))  # two gait cycles
    terrain = messages.decode(
        "terrain_estimate", messages.encode("terrain_estimate", _terrain(cfg, 0))
    )
    samples = _Samples()
    tau = np.zeros(model.nv - 6)
    warmup = 20
    q, v, plan, script, t_start = None, None, None, None, 0.0
    for k in range(ticks + warmup):
        t = k * dt
        if k % restart == 0:
            q, v = robot.q_standing.copy(), np.zeros(model.nv)
            ticker.wbc.reset()
            feet = ticker.wbc.foot_positions(q)
            script = ScriptedTrot(cfg, q, feet, vx, standing=gait == "stand")
            t_start = t
        if k % mpc_every == 0:  # the planner's message, decoded by the subscriber thread
            plan = _plan_message(script, k, t, t_start, dt, dt_ns, samples.plan)
        terrain["header"]["stamp"] = k * dt_ns  # a fresh estimate every tick (not stale)
        payload = messages.encode("robot_state", _state(cfg, k, dt_ns, q, v, tau))
        fields = _timed_tick(ticker, k, dt_ns, payload, plan, terrain, samples, k >= warmup)
        out = ticker.last
        if not out.found:
            samples.failures += 1
            continue
        tau = fields["tau"]
        # Plant: the controller's own model with the solved accelerations.
        v = v + out.v_dot * dt
        q = pin.integrate(model, q, v * dt)
    return samples.report(ticks, raw)


class _Samples:
    """The timings [s] of one case's ticks (after the warm-up), with its counters."""

    def __init__(self) -> None:
        self.tick: list[float] = []
        self.cpu: list[float] = []
        self.hqp: list[float] = []
        self.codec: list[float] = []
        self.plan: list[float] = []  # plan decodes
        self.modes: dict[str, int] = {}
        self.failures = 0

    def report(self, ticks: int, raw: bool) -> dict[str, Any]:
        """Quantiles and counters (with ``raw`` the samples under "_raw")."""
        rest = [a - b - c for a, b, c in zip(self.tick, self.hqp, self.codec, strict=True)]
        extra: dict[str, Any] = {}
        if raw:
            extra["_raw"] = {
                "tick": self.tick,
                "cpu": self.cpu,
                "hqp": self.hqp,
                "codec": self.codec,
            }
        return extra | {
            "tick": quantiles_us(self.tick),
            "tick_cpu": quantiles_us(self.cpu),
            "hqp": quantiles_us(self.hqp),
            "codec": quantiles_us(self.codec),
            "model_and_levels": quantiles_us(rest),
            "plan_decode_per_mpc_tick": quantiles_us(self.plan),
            "ticks": ticks,
            "failures": self.failures,
            "level_modes": self.modes,
        }


def _plan_message(
    script: ScriptedTrot, k: int, t: float, t_start: float, dt: float, dt_ns: int,
    decode_times: list[float],
) -> dict[str, Any]:  # fmt: skip
    """The scripted plan from ``t`` as the planner's message would arrive, decoded (the
    decode timed into ``decode_times``)."""
    fields = script.sample((t - t_start) + dt * np.arange(script.n))
    fields["t"] = fields["t"] + t_start
    payload = messages.encode(
        "plan", {"header": messages.make_header("plan", k * dt_ns, k), **fields}
    )
    t0 = time.perf_counter()
    plan = messages.decode("plan", payload)
    decode_times.append(time.perf_counter() - t0)
    return plan


def _state(
    cfg: dict[str, Any], k: int, dt_ns: int, q: np.ndarray, v: np.ndarray, tau: np.ndarray
) -> dict[str, Any]:
    """The robot's state message of tick k."""
    return {
        "header": messages.make_header("robot_state", k * dt_ns, k),
        "robot": cfg["robot"]["name"],
        "q": q,
        "v": v,
        "imu_angular_velocity": v[3:6].copy(),
        "imu_linear_acceleration": np.array([0.0, 0.0, GRAVITY]),
        "imu_orientation": q[3:7].copy(),
        "tau_measured": tau,
    }


def _timed_tick(
    ticker: WbcTicker, k: int, dt_ns: int, payload: bytes, plan: dict[str, Any],
    terrain: dict[str, Any], samples: _Samples, record: bool,
) -> dict[str, Any]:  # fmt: skip
    """One tick from the wire to the wire: decode the state, tick, encode the command;
    the times go into ``samples`` when ``record``. Returns the command fields."""
    c0 = time.thread_time()
    t0 = time.perf_counter()
    msg = messages.decode("robot_state", payload)
    t1 = time.perf_counter()
    fields = ticker.tick(k * dt_ns, msg, plan, terrain)
    t2 = time.perf_counter()
    cmd = {
        "header": messages.make_header(
            "robot_command", msg["header"]["stamp"], k, msg["header"]["stamp"]
        ),
        **fields,
    }
    messages.encode("robot_command", cmd)
    t3 = time.perf_counter()
    c3 = time.thread_time()
    if record:
        out = ticker.last
        samples.tick.append(t3 - t0)
        samples.cpu.append(c3 - c0)
        samples.hqp.append(out.solve_time)
        samples.codec.append((t1 - t0) + (t3 - t2))
        for lv in out.levels:
            samples.modes[lv.mode] = samples.modes.get(lv.mode, 0) + 1
    return fields


def _compare(
    cfg: dict[str, Any], robot, kind: str, gait: str, ticks: int, vx: float
) -> dict[str, dict[str, Any]]:
    """The reference (" ref") and the lean path (" new") of one case, interleaved A B A B
    in halves, so that the load of a shared machine falls on both alike."""
    parts: dict[str, list[dict[str, Any]]] = {" ref": [], " new": []}
    half = max(ticks // 2, 1)
    for _ in range(2):
        for label, ref in ((" ref", True), (" new", False)):
            parts[label].append(run_case(cfg, robot, kind, gait, half, vx, ref, raw=True))
    out = {}
    for label, runs in parts.items():
        raw = {k: sum((r["_raw"][k] for r in runs), []) for k in runs[0]["_raw"]}
        rest = [a - b - c for a, b, c in zip(raw["tick"], raw["hqp"], raw["codec"], strict=True)]
        modes: dict[str, int] = {}
        for r in runs:
            for m, c in r["level_modes"].items():
                modes[m] = modes.get(m, 0) + c
        out[label] = {
            "tick": quantiles_us(raw["tick"]),
            "tick_cpu": quantiles_us(raw["cpu"]),
            "hqp": quantiles_us(raw["hqp"]),
            "codec": quantiles_us(raw["codec"]),
            "model_and_levels": quantiles_us(rest),
            "plan_decode_per_mpc_tick": runs[0]["plan_decode_per_mpc_tick"],
            "ticks": 2 * half,
            "failures": sum(r["failures"] for r in runs),
            "level_modes": modes,
        }
    return out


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
    add_output_args(parser)
    parser.add_argument("--profile", action="store_true", help="also print a cProfile of soft/trot")
    parser.add_argument(
        "--reference", action="store_true", help="time the original (reference) per-tick path"
    )
    parser.add_argument(
        "--compare",
        action="store_true",
        help="before/after in one run: reference and lean path interleaved (A B A B)",
    )
    args = parser.parse_args(argv)
    ctx = BenchContext("wbc", argv)
    # The plant is the controller's own model, with no terrain: early touchdowns, which
    # compare the feet with the undeformed ground, would switch its scripted swing feet
    # to stance at random (and the solver then sees infeasible force bounds).
    cfg = resolve(args.robot, overrides={"wbc": {"early_contact_phase": 1.0}})
    robot = build_robot_model(cfg["robot"])
    results = {}
    for gait in ("trot", "stand"):
        for kind in ("soft", "rigid"):
            if args.compare:
                for label, r in _compare(cfg, robot, kind, gait, args.ticks, args.vx).items():
                    results[f"{kind}/{gait}{label}"] = r
            else:
                results[f"{kind}/{gait}"] = run_case(
                    cfg, robot, kind, gait, args.ticks, args.vx, reference=args.reference
                )
    report: dict[str, Any] = {
        "robot": args.robot,
        "control_hz": cfg["rates"]["control_hz"],
        "terrain": cfg["terrain"]["name"],
        "cases": results,
    }
    if args.profile:
        report["profile"] = profile_case(cfg, robot, "soft", "trot", args.ticks, args.vx)
    if emit(ctx, report, args):
        return 0
    print(
        f"WBC benchmark, {args.robot}, terrain {cfg['terrain']['name']}, "
        f"{args.ticks} ticks per case [us]; tick = decode state + WbcTicker.tick + encode"
    )
    if args.reference:
        print("reference path (the original per-tick code)")
    print(
        f"{'case':12s} {'tick p50':>9s} {'p99':>6s} {'max':>6s} | {'cpu p50':>7s} {'p99':>5s}"
        f" | {'hqp p50':>7s} {'p99':>5s} | {'rest p50':>8s} {'p99':>5s} | {'codec':>5s} |"
        " fails  level modes"
    )
    for name, r in results.items():
        tk, cp, hq = r["tick"], r["tick_cpu"], r["hqp"]
        ml, cd = r["model_and_levels"], r["codec"]
        modes = ", ".join(f"{m} {c}" for m, c in sorted(r["level_modes"].items()))
        print(
            f"{name:12s} {tk['p50_us']:9.0f} {tk['p99_us']:6.0f} {tk['max_us']:6.0f} |"
            f" {cp['p50_us']:7.0f} {cp['p99_us']:5.0f} |"
            f" {hq['p50_us']:7.0f} {hq['p99_us']:5.0f} | {ml['p50_us']:8.0f} {ml['p99_us']:5.0f}"
            f" | {cd['p50_us']:5.0f} | {r['failures']:5d}  {modes}"
        )
    print(f"load average (1 min) at the end: {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")
    pd = next(iter(results.values()))["plan_decode_per_mpc_tick"]
    print(f"plan decode (once per MPC tick, subscriber thread): p50 {pd['p50_us']:.0f} us")
    if args.profile:
        print(report["profile"])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
