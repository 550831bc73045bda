"""Linearised vs time-varying SBIP: prediction error and closed-loop tracking, in numbers.

``python -m sbip_planner.compare_vertical [--json] [--out FILE]`` (``--out``: the JSON
with the run's context, which ``tools/make_results.py`` turns into the planner README's
tables)

1. Open loop, one footstep: the end-of-step CoM state predicted by each model against a
   tight numerical integration (scipy ``solve_ivp``) of the SBIP (6) + (8), started on the
   periodic orbit of the command, for touchdown penetrations ``f * delta_eq``.
2. Closed loop: an SBIP plant ((6) + (8), the vertical state reset at each touchdown to
   ``(f * delta_eq, 0)``, the ZMP of each footstep the one planned before it) walked for
   ``--duration`` s by the footstep MPC (hard dynamics, ``orbit_mean`` tracking) built on
   each model, re-planned at 100 Hz from the exact measured state. The time-varying model
   is also run with the terrain stiffness mis-estimated by +-30 %. Reported: the mean
   velocity error over the second half and the RMSE of the CoM velocity against the
   command, as in (60).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from scipy.integrate import solve_ivp

from sbip.bench.context import RunContext
from sbip_planner.lip import GRAVITY, StepModel
from sbip_planner.mpc import FootstepMpc, MpcSettings, orbit_velocity_ratio

CASES = {
    # robot: mass [kg], h_CoM [m], per-foot kp [N/m], kd [N s/m], command [m/s]
    "anymal_c soft (2000, 100)": (52.1, 0.50, 2000.0, 100.0, 0.2),
    "anymal_c fig8 t1 (1750, 75)": (52.1, 0.50, 1750.0, 75.0, 0.2),
    "solo12 soft (400, 15)": (2.5, 0.22, 400.0, 15.0, 0.15),
}
TS, N_STANCE, MPC_DT = 0.2, 2, 0.01


def sbip_rhs(h, k, d, m, u):
    def rhs(_t, s):
        force = max(k * s[2] + d * s[3], 0.0)  # the terrain cannot pull (5)
        return [s[1], force / (m * h) * (s[0] - u), s[3], GRAVITY - force / m]

    return rhs


def open_loop(mass, h, kp, kd, v, fractions) -> list[dict]:
    k, d = N_STANCE * kp, N_STANCE * kd
    delta_eq = mass * GRAVITY / k
    lin = StepModel.linear(TS, h)
    kappa = orbit_velocity_ratio(lin)
    length = v * TS
    s0 = np.array([-length / 2, kappa * v])  # periodic orbit of the LIP, ZMP at 0
    out = []
    for f in fractions:
        ref = solve_ivp(
            sbip_rhs(h, k, d, mass, 0.0),
            (0, TS),
            [*s0, f * delta_eq, 0.0],
            rtol=1e-11,
            atol=1e-13,
        ).y[:2, -1]
        tv = StepModel.time_varying(TS, h, k, d, mass, f * delta_eq, 0.0, 20)
        row = {"touchdown_fraction": f}
        for name, model in (("linearised", lin), ("time_varying", tv)):
            a, _ = model.matrices()
            err = a @ s0 - ref
            row[name] = {"position_mm": 1e3 * err[0], "velocity_mm_s": 1e3 * err[1]}
        out.append(row)
    return out


def closed_loop(mass, h, kp, kd, v, fraction, model: str, kp_scale: float, duration: float) -> dict:
    k, d = N_STANCE * kp, N_STANCE * kd
    delta_eq = mass * GRAVITY / k
    td = (fraction * delta_eq, 0.0)
    settings = MpcSettings(3, TS, 1e6, 1e3, 1.0, 0.3, "hard", "orbit_mean")
    mpc = FootstepMpc(settings)
    km, dm = kp_scale * k, d
    s = np.zeros((2, 4))  # axis x only matters; y kept at rest: rows x, y: [pos, vel, delta, rate]
    s[:, 2], s[:, 3] = td
    u = np.zeros(2)
    plan_u1 = u.copy()
    vel, t_log = [], []
    n_ticks = int(round(duration / MPC_DT))
    steps_per_footstep = int(round(TS / MPC_DT))
    for i in range(n_ticks):
        t = i * MPC_DT
        j = i % steps_per_footstep
        if j == 0 and i > 0:
            u = plan_u1.copy()  # the new footstep walks on the ZMP planned for it
            s[:, 2], s[:, 3] = td  # touchdown of the new stance pair
        t_rem = TS - j * MPC_DT
        if model == "linearised":
            cur, fut = StepModel.linear(t_rem, h), StepModel.linear(TS, h)
        else:
            cur = StepModel.time_varying(t_rem, h, km, dm, mass, s[0, 2], s[0, 3], 20)
            fut = StepModel.time_varying(TS, h, km, dm, mass, td[0], td[1], 20)
        sol = mpc.solve(s[:, :2], u, cur, [fut] * 3, np.tile([v, 0.0], (3, 1)))
        plan_u1 = sol.zmp[1].copy()
        for axis in range(2):
            y = solve_ivp(
                sbip_rhs(h, k, d, mass, u[axis]), (0, MPC_DT), s[axis], rtol=1e-9, atol=1e-12
            )
            s[axis] = y.y[:, -1]
        vel.append(s[0, 1])
        t_log.append(t + MPC_DT)
    vel = np.array(vel)
    half = len(vel) // 2
    # mean velocity over whole footsteps of the second half
    i0 = half - half % steps_per_footstep
    mean_v = float(vel[i0:].mean())
    return {
        "mean_velocity_error_pct": 100.0 * (mean_v - v) / v,
        "velocity_rmse_mm_s": 1e3 * float(np.sqrt(np.mean((vel[i0:] - v) ** 2))),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=6.0, help="closed-loop run [s]")
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--out", default=None, help="also write the JSON (with context) here")
    args = parser.parse_args(argv)
    context = RunContext(
        " ".join(
            [
                "python -m sbip_planner.compare_vertical",
                *(argv if argv is not None else sys.argv[1:]),
            ]
        )
    )
    fractions = (0.0, 0.5, 0.8, 1.0)
    results = {}
    for name, (m, h, kp, kd, v) in CASES.items():
        res = {"open_loop": open_loop(m, h, kp, kd, v, fractions), "closed_loop": []}
        for f in (0.0, 0.5, 1.0):
            row = {"touchdown_fraction": f}
            row["linearised"] = closed_loop(m, h, kp, kd, v, f, "linearised", 1.0, args.duration)
            for scale in (1.0, 0.7, 1.3):
                key = "time_varying" if scale == 1.0 else f"time_varying_kp_x{scale:g}"
                row[key] = closed_loop(m, h, kp, kd, v, f, "time_varying", scale, args.duration)
            res["closed_loop"].append(row)
        results[name] = res
    if args.out:
        report = {"context": context.context(), "duration_s": args.duration, "cases": results}
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(report, indent=2) + "\n")
    if args.json:
        print(json.dumps(results, indent=2))
        return 0
    for name, res in results.items():
        m, h, kp, kd, v = CASES[name]
        delta_eq_mm = m * GRAVITY / (N_STANCE * kp) * 1e3
        print(f"\n{name}: m {m} kg, h {h} m, v {v} m/s, delta_eq {delta_eq_mm:.0f} mm")
        print(
            "  open loop, end of one footstep, error vs solve_ivp: position [mm] / velocity [mm/s]"
        )
        for row in res["open_loop"]:
            lin, tv = row["linearised"], row["time_varying"]
            print(
                f"    touchdown {row['touchdown_fraction']:.1f} delta_eq: linearised "
                f"{lin['position_mm']:+7.2f} / {lin['velocity_mm_s']:+8.1f}   time-varying "
                f"{tv['position_mm']:+7.3f} / {tv['velocity_mm_s']:+7.2f}"
            )
        print("  closed loop on the SBIP plant: mean velocity error [%] / velocity RMSE [mm/s]")
        for row in res["closed_loop"]:
            cells = "  ".join(
                f"{k}: {r['mean_velocity_error_pct']:+6.1f} / {r['velocity_rmse_mm_s']:5.1f}"
                for k, r in row.items()
                if k != "touchdown_fraction"
            )
            print(f"    touchdown {row['touchdown_fraction']:.1f}: {cells}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
