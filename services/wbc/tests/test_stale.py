"""Stale inputs (issue 13 item 5): the rule as a pure function of the inputs' ages, and the
ticker's hold / damping / resume behaviour on it."""

from __future__ import annotations

import numpy as np
import pytest
from sbip_wbc.node import WbcTicker
from sbip_wbc.stale import (
    DAMPING,
    RUNNING,
    STALE_PLAN,
    STALE_TERRAIN,
    StaleLimits,
    input_mode,
)

from sbip.config.layers import resolve
from sbip.runtime.messages import make_header

LIMITS = StaleLimits(plan_max_age=0.1, terrain_max_age=0.05, damp_after=0.5)
MS = 1_000_000


@pytest.mark.parametrize(
    ("plan_age", "terrain_age", "mode"),
    [
        (None, None, RUNNING),  # start-up: nothing yet, the start-up stand
        (0.0, 0.0, RUNNING),
        (0.1, 0.05, RUNNING),  # at the limits: still fresh
        (0.1000001, 0.0, STALE_PLAN),
        (0.0, 0.0500001, STALE_TERRAIN),
        (0.2, 0.2, STALE_PLAN),  # a stale plan is named before a stale terrain
        (None, 0.3, STALE_TERRAIN),
        (0.5, 0.0, STALE_PLAN),
        (0.5000001, 0.0, DAMPING),
        (0.0, 0.6, DAMPING),
        (None, 0.6, DAMPING),
        (-0.2, -0.3, RUNNING),  # stamped ahead: the state is late (a loaded host), fresh
        (-0.5, 0.0, RUNNING),
        (-0.5000001, 0.0, DAMPING),  # far ahead: a wrong clock never gets old
        (0.0, -1.0, DAMPING),
        (0.0, -(2.0**62) / 1e9, DAMPING),
        (float("nan"), 0.0, DAMPING),
    ],
)
def test_input_mode_is_a_function_of_the_ages(plan_age, terrain_age, mode):
    assert input_mode(plan_age, terrain_age, LIMITS) == mode


def test_limits_are_checked_and_read_from_the_config():
    cfg = resolve("anymal_c")
    limits = StaleLimits.from_config(cfg["wbc"])
    assert 0.0 < limits.plan_max_age <= limits.damp_after
    with pytest.raises(ValueError):
        StaleLimits(0.1, 0.1, 0.05)  # damping before the hold
    with pytest.raises(ValueError):
        StaleLimits(0.0, 0.1, 0.5)


def standing_plan(ticker: WbcTicker, q: np.ndarray, t0: float, k: int = 8) -> dict:
    """A plan holding the pose of q, all feet down, one control period per sample."""
    feet = ticker.wbc.foot_positions(q)
    z3, z43 = np.zeros((k, 3)), np.zeros((k, 4, 3))
    return {
        "t": t0 + 0.005 * np.arange(k),
        "base_position": np.tile(q[:3], (k, 1)),
        "base_velocity": z3,
        "base_acceleration": z3,
        "base_orientation": np.tile(q[3:7], (k, 1)),
        "base_angular_velocity": z3,
        "foot_positions": np.tile(feet, (k, 1, 1)),
        "foot_velocities": z43,
        "foot_accelerations": z43,
        "contact": np.ones((k, 4), dtype=bool),
        "phase": np.zeros(k),
    }


def terrain_msg(stamp_ns: int, kp: float, kd: float) -> dict:
    return {
        "header": make_header("terrain_estimate", stamp_ns, stamp_ns // (5 * MS)),
        "normal": np.array([0.0, 0.0, 1.0]),
        "kp_est": kp,
        "kd_est": kd,
    }


def _stamped(plan: dict, stamp_ns: int) -> dict:
    return {**plan, "header": make_header("plan", stamp_ns, stamp_ns // (10 * MS))}


def test_ticker_holds_then_damps_then_resumes():
    cfg = resolve(
        "anymal_c",
        overrides={"wbc": {"kind": "rigid", "plan_max_age": 0.1, "damp_after": 0.3}},
    )
    ticker = WbcTicker(cfg)
    q = ticker.robot.q_standing.copy()
    v = np.zeros(18)
    plan = _stamped(standing_plan(ticker, q, 0.0, k=200), 0)

    def tick(t_ms: int, plan_stamp_ms: int | None = None, q_now: np.ndarray = q) -> dict:
        p = plan if plan_stamp_ms is None else _stamped(plan, plan_stamp_ms * MS)
        terrain = terrain_msg(t_ms * MS, 2e4, 1e2)  # fresh terrain every tick
        return ticker.tick(t_ms * MS, {"robot": "anymal_c", "q": q_now, "v": v}, p, terrain)

    out = tick(50)
    assert ticker.mode == RUNNING and set(out) == {"tau"}
    assert ticker.last.found
    # The plan is 0.1 s old at t = 0.1 s: fresh; at 0.105 s it is stale: hold the stance
    # where the robot is (a lower base than the plan's) with all feet down.
    tick(100)
    assert ticker.mode == RUNNING
    q_low = q.copy()
    q_low[2] -= 0.03
    out = tick(105, q_now=q_low)
    assert ticker.mode == STALE_PLAN and set(out) == {"tau"} and ticker.last.found
    np.testing.assert_array_equal(ticker._hold_ref.base_position, q_low[:3])
    held = ticker._hold_ref
    tick(200)  # the hold is latched: the stance of the tick it went stale
    assert ticker._hold_ref is held
    assert "plan_age_s=0.200" in ticker.note() and "mode=stale_plan" in ticker.note()
    # Past damp_after: joint damping, the backend applies -kd v.
    out = tick(305)
    assert ticker.mode == DAMPING
    np.testing.assert_array_equal(out["tau"], np.zeros(12))
    np.testing.assert_array_equal(out["kd"], np.full(12, cfg["sim"]["damping_gain"]))
    # A state that does not fit is answered with the last command: damping still.
    out = ticker.tick(310 * MS, {"robot": "solo12", "q": q, "v": v}, plan, None)
    assert "kd" in out and ticker.rejected == 1
    # A fresh plan: back to tracking it (no damping gains), the hold forgotten.
    out = tick(400, plan_stamp_ms=390)
    assert ticker.mode == RUNNING and set(out) == {"tau"} and ticker.last.found
    assert ticker._hold_ref is None
    assert ticker.mode_changes == 3


def test_stale_terrain_holds_the_stance_with_the_last_estimate():
    cfg = resolve("anymal_c", overrides={"wbc": {"kind": "soft", "terrain_source": "estimate"}})
    ticker = WbcTicker(cfg)
    q = ticker.robot.q_standing.copy()
    v = np.zeros(18)
    terrain = terrain_msg(0, 3e4, 2e2)
    limit_ms = int(round(cfg["wbc"]["terrain_max_age"] * 1000))
    for t_ms in range(0, limit_ms + 1, 5):
        plan = _stamped(standing_plan(ticker, q, t_ms / 1e3), t_ms * MS)
        ticker.tick(t_ms * MS, {"robot": "anymal_c", "q": q, "v": v}, plan, terrain)
        assert ticker.mode == RUNNING
    t_ms = limit_ms + 5
    plan = _stamped(standing_plan(ticker, q, t_ms / 1e3), t_ms * MS)
    ticker.tick(t_ms * MS, {"robot": "anymal_c", "q": q, "v": v}, plan, terrain)
    assert ticker.mode == STALE_TERRAIN and ticker.last.found
    assert ticker._hold_ref is not None


def test_a_normal_lockstep_run_never_goes_stale():
    # Lockstep's due stamps: an input is at most its latency + one producer period old.
    cfg = resolve("anymal_c")
    limits = StaleLimits.from_config(cfg["wbc"])
    plan_worst = cfg["latency"]["plan"] + 1.0 / cfg["rates"]["mpc_hz"]
    terrain_worst = cfg["latency"]["terrain"] + 1.0 / cfg["rates"]["control_hz"]
    assert input_mode(plan_worst, terrain_worst, limits) == RUNNING
