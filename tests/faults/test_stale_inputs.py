"""Stale inputs with real processes (issue 13 item 5): the planner dies in a realtime
stack; the WBC names the stale plan within ``wbc.plan_max_age``, holds the stance, damps
the joints past ``wbc.damp_after``, says so on its status, and the robot stops walking."""

import re

import numpy as np

from sbip.config.layers import resolve
from sbip.recording.mcap_io import read_messages
from sbip.testing import (
    decoded_messages,
    kill_matching,
    start_stack,
    wait_recorded_states,
)


def test_realtime_dead_planner_holds_then_damps(tmp_path, base_port, fault_report):
    cfg = resolve("anymal_c")
    wcfg, dt = cfg["wbc"], 1.0 / cfg["rates"]["control_hz"]
    path = tmp_path / "stale.mcap"
    # --rt: on 2 cores the robot's side needs the CPU first to walk in realtime at all
    # (docs/decisions.md); without it a loaded CI host can fell the robot before the kill.
    # 20 s: the kill waits for 500 recorded states, and under --rt the recorder (lowest
    # priority) lags the robot by seconds (8.5 s seen on a loaded CI host: the kill at
    # 11 s robot time), so the kill may come late in robot time; 20 s leaves >= 5 s after.
    duration = 20.0
    proc = start_stack(path, base_port, "--mode", "realtime", "--rt", "--duration", f"{duration:g}")
    try:
        wait_recorded_states(path, 500)  # 2.5 s of robot time: walking since command.start_time
        killed = kill_matching(f"service planner.*--base-port {base_port}")
        out, err = proc.communicate(timeout=120)
    finally:
        proc.kill()
    assert proc.returncode != 0 and err.count("planner died") == 1, err
    plans = [m.stamp for m in read_messages(path, {"planner/plan"})]
    last_plan = plans[-1] / 1e9  # robot time of the last plan (its header stamp)
    states = [(m.stamp / 1e9, m.decode()["q"]) for m in read_messages(path, {"robot/state"})]
    assert states[-1][0] >= duration - 0.1  # the backend ran to --duration
    fell = [m.stamp / 1e9 for m in read_messages(path, {"sim/truth"}) if m.decode()["base_contact"]]
    assert not fell or fell[0] > last_plan, (
        f"the robot fell at {fell[0]:.2f} s, before the planner was killed: realtime walking "
        "itself failed on this host, so the stale-plan behaviour cannot be judged"
    )

    # The WBC's log: each mode change with the robot time and the inputs' ages.
    log = (path.with_suffix(".logs") / "wbc.log").read_text()
    changes = re.findall(r"wbc: (\w+) at t = ([\d.]+) s \(plan_age_s=([\d.]+)", log)
    # (A loaded host may stall an input past its limit before the kill: held, then resumed.)
    before = [c for c in changes if float(c[1]) <= last_plan]
    changes = [c for c in changes if float(c[1]) > last_plan]
    assert [c[0] for c in changes] == ["stale_plan", "damping"], log[-2000:]
    t_stale, age_stale = float(changes[0][1]), float(changes[0][2])
    t_damp, age_damp = float(changes[1][1]), float(changes[1][2])
    # Named at the first tick past the limit (ticks on every state: one period of slack,
    # plus the states dropped by a tick that came late on this loaded machine).
    assert wcfg["plan_max_age"] < age_stale <= wcfg["plan_max_age"] + 4 * dt, changes
    assert wcfg["damp_after"] < age_damp <= wcfg["damp_after"] + 4 * dt, changes
    assert abs((t_stale - last_plan) - age_stale) < 1e-6

    # The commands: tracking until damp_after, then joint damping (tau = 0, kd) to the end.
    commands = [(m.stamp / 1e9, m.decode()) for m in read_messages(path, {"robot/command"})]
    damped = [(t, c) for t, c in commands if "kd" in c]
    assert damped and abs(damped[0][0] - t_damp) < 1e-6
    assert all(t >= t_damp for t, _ in damped)
    after = [c for t, c in commands if t >= t_damp]
    assert all("kd" in c and not np.any(c["tau"]) for c in after)
    np.testing.assert_array_equal(after[-1]["kd"], cfg["sim"]["damping_gain"])

    # The status says so: state "damping" (from the WBC's next status on), ages in the note.
    status = [msg for t, msg in decoded_messages(path, "wbc/status") if msg["alive"] and t > killed]
    states_seen = [msg["state"] for msg in status]
    assert "damping" in states_seen, states_seen
    damping_status = next(msg for msg in status if msg["state"] == "damping")
    assert "mode=damping" in damping_status["note"] and "plan_age_s=" in damping_status["note"]

    # The robot does not walk on: base travel from the damping onwards vs while walking.
    t = np.array([s[0] for s in states])
    xy = np.array([s[1][:2] for s in states])
    walk = (t > last_plan - 1.0) & (t <= last_plan)
    speed_walking = np.linalg.norm(xy[walk][-1] - xy[walk][0]) / (t[walk][-1] - t[walk][0])
    later = t >= t_damp + 1.0  # after the damped collapse onto the belly
    assert later.sum() > 200, f"too little robot time after damping at {t_damp:.2f} s"
    travel_after = float(np.linalg.norm(xy[later][-1] - xy[later][0]))
    span_after = float(t[later][-1] - t[later][0])
    assert travel_after < 0.2 * speed_walking * span_after, (travel_after, speed_walking)
    fault_report(
        "planner SIGKILLed mid-run (realtime): stale plan",
        f"WBC holds the stance past plan_max_age = {wcfg['plan_max_age']} s, damps past "
        f"damp_after = {wcfg['damp_after']} s, says so on status, the robot stops walking",
        f"stale_plan at plan age {age_stale * 1e3:.0f} ms, damping at {age_damp * 1e3:.0f} ms "
        f"(robot time), status state 'damping', base travel {travel_after * 100:.1f} cm in "
        f"the last {span_after:.1f} s (walking: {speed_walking * 100:.0f} cm/s), "
        f"{len(after)} damping commands to the end; {len(before) // 2} hold(s) before the kill",
    )
