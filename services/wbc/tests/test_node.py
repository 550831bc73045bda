"""The WBC node: plan interpolation, start-up and failure behaviour of its tick, and the
node as a real process on a real Zenoh bus in lockstep against the tick run here."""

from __future__ import annotations

import subprocess
import time

import numpy as np
import pinocchio as pin
import pytest
from sbip_wbc.node import WbcTicker
from sbip_wbc.reference import (
    contact_flags_at,
    measured_history,
    reference_at,
    with_early_touchdowns,
)

from sbip.config.layers import resolve
from sbip.model.plane import sphere_depth
from sbip.runtime.bus import Bus, BusSettings, service_endpoint
from sbip.runtime.messages import decode, encode, make_header
from sbip.runtime.node import NS_PER_S, due_stamp, seconds_to_ns
from sbip.testing import ByStamp, free_port_block, sbip_cmd, stop_process

NS = "wbc_test"


def standing_plan(ticker: WbcTicker, q: np.ndarray, t0: float, k: int = 8, dt: float = 0.005):
    """A plan holding the pose of q, the base rising 2 mm per sample, all feet down."""
    feet = ticker.wbc.foot_positions(q)
    t = t0 + dt * np.arange(k)
    base = np.tile(q[:3], (k, 1))
    base[:, 2] += 0.002 * np.arange(k)
    return {
        "kind": "soft",
        "t": t,
        "base_position": base,
        "base_velocity": np.tile([0.0, 0.0, 0.4], (k, 1)),
        "base_acceleration": np.zeros((k, 3)),
        "base_orientation": np.tile(q[3:7], (k, 1)),
        "base_angular_velocity": np.zeros((k, 3)),
        "foot_positions": np.tile(feet, (k, 1, 1)),
        "foot_velocities": np.zeros((k, 4, 3)),
        "foot_accelerations": np.zeros((k, 4, 3)),
        "contact": np.ones((k, 4), dtype=bool),
        "phase": np.zeros(k),
        "footholds": feet.copy(),
        "zmp": np.zeros((4, 2)),
        "step_height": 0.1,
        "base_height": 0.5,
        "cmd_vel": np.zeros(3),
    }


def test_reference_interpolates_the_plan():
    t = np.array([0.0, 0.01, 0.02])
    q0 = np.array([0.0, 0.0, 0.0, 1.0])
    q1 = pin.Quaternion(pin.rpy.rpyToMatrix(0.0, 0.0, 0.2)).coeffs()
    plan = {
        "t": t,
        "base_position": np.array([[0.0, 0, 0], [1.0, 2, 3], [2.0, 4, 6]]),
        "base_velocity": np.zeros((3, 3)),
        "base_acceleration": np.zeros((3, 3)),
        "base_orientation": np.array([q0, -q1, -q1]),  # same rotation, other hemisphere
        "base_angular_velocity": np.array([[0.0, 0, 0], [0, 0, 1.0], [0, 0, 1.0]]),
        "foot_positions": np.arange(36, dtype=float).reshape(3, 4, 3),
        "foot_velocities": np.zeros((3, 4, 3)),
        "foot_accelerations": np.zeros((3, 4, 3)),
        "contact": np.array([[1, 1, 1, 1], [1, 0, 0, 1], [0, 1, 1, 0]], dtype=bool),
    }
    ref = reference_at(plan, 0.0025)  # a quarter of the first interval
    np.testing.assert_allclose(ref.base_position, [0.25, 0.5, 0.75])
    np.testing.assert_allclose(ref.foot_positions, plan["foot_positions"][0] + 0.25 * 12.0)
    np.testing.assert_allclose(ref.base_angular_velocity, [0, 0, 0.25])
    np.testing.assert_allclose(ref.base_angular_acceleration, [0, 0, 100.0])  # 1 / 0.01
    # A quarter of the way from identity to 0.2 rad of yaw (nlerp: within 1e-4 rad).
    yaw = pin.rpy.matrixToRpy(pin.Quaternion(ref.base_orientation).toRotationMatrix())[2]
    assert yaw == pytest.approx(0.05, abs=1e-4)
    np.testing.assert_array_equal(contact_flags_at(plan, 0.0149), [1, 0, 0, 1])
    np.testing.assert_array_equal(contact_flags_at(plan, 0.02), [0, 1, 1, 0])


def test_ticker_stands_before_a_plan_and_keeps_the_last_command_on_failure():
    # RC: its forces answer the reference at once (SC's start from a zero penetration).
    cfg = resolve("anymal_c", overrides={"wbc": {"kind": "rigid"}})
    ticker = WbcTicker(cfg)
    q = ticker.robot.q_standing.copy()
    v = np.zeros(18)
    t0 = ticker.tick(0, {"robot": "anymal_c", "q": q, "v": v}, None, None)["tau"]
    assert ticker.last.found
    # The standing reference is the first tick's pose: a later, lower state is pushed up.
    q_low = q.copy()
    q_low[2] -= 0.02
    ticker.tick(5_000_000, {"robot": "anymal_c", "q": q_low, "v": v}, None, None)
    assert ticker.last.found
    np.testing.assert_array_equal(ticker._stand_ref.base_position, q[:3])
    assert ticker.last.f_c[:, 2].sum() > 1.05 * ticker.robot.mass * 9.81  # pushed up
    good = ticker.tau.copy()
    bad = v.copy()
    bad[9] = np.nan
    out = ticker.tick(10_000_000, {"robot": "anymal_c", "q": q, "v": bad}, None, None)
    assert not ticker.last.found and ticker.failures == 1
    np.testing.assert_array_equal(out["tau"], good)
    # A state of another robot is not used: the last command again.
    out = ticker.tick(15_000_000, {"robot": "solo12", "q": q, "v": v}, None, None)
    assert ticker.rejected == 1
    np.testing.assert_array_equal(out["tau"], good)
    assert np.all(np.isfinite(t0))


def _soft_ticks(
    overrides: dict, n: int = 6, sink: float = 0.05, terrain: str | None = None
) -> np.ndarray:
    """The soft WBC's torques over ``n`` standing ticks of an ANYmal C sinking at ``sink``
    [m/s] from its first tick on ``terrain`` (a preset; default the robot's), stacked."""
    cfg = resolve("anymal_c", terrain, overrides=overrides)
    ticker = WbcTicker(cfg)
    q, v = ticker.robot.q_standing.copy(), np.zeros(18)
    v[2] = -sink  # sinking: the soft task's kp, kd shape the forces
    terrain = terrain_msg(0, 123.0, 4.0)  # an estimate neither source below may use
    taus = []
    for i in range(n):
        q[2] -= sink * 0.005
        state = {"robot": "anymal_c", "q": q.copy(), "v": v}
        taus.append(ticker.tick(i * 5_000_000, state, None, terrain)["tau"].copy())
        assert ticker.last.found
    return np.array(taus)


def test_a_fixed_contact_model_replaces_the_terrains_kp_kd():
    """terrain_source = "fixed" (the authors' public configuration: the WBC's own kp, kd)
    gives the commands of "config" on a terrain with those kp, kd, not the terrain's."""
    fixed = _soft_ticks(
        {"wbc": {"terrain_source": "fixed", "contact_kp": 1500.0, "contact_kd": 300.0}}
    )
    same = _soft_ticks({"terrain": {"kp": 1500.0, "kd": 300.0}})
    np.testing.assert_array_equal(fixed, same)
    terrains = _soft_ticks({})  # [terrain] of anymal_c's default: other kp, kd
    assert np.abs(fixed - terrains).max() > 1e-3


def test_the_measured_history_is_a_feet_depth_and_its_rate():
    """(56)-(57) seeded as measured: delta_{k-1} the sphere's depth below the plane (0 above
    it), (delta_{k-1} - delta_{k-2}) / dt its sinking rate -n'v, on a tilted plane."""
    ground = np.array([0.1, -0.05, 0.02])  # z = 0.1 x - 0.05 y + 0.02
    feet = np.array([[0.3, 0.2, 0.0], [0.3, -0.2, 0.1], [-0.3, 0.2, 0.05], [-0.3, -0.2, 0.0]])
    vel = np.array([[0.0, 0.0, -1.0], [0.2, 0.0, 0.3], [0.0, 0.0, 0.0], [0.5, -0.5, -0.2]])
    s1, s2 = np.empty(4), np.empty(4)
    measured_history(ground, feet, vel, 0.03, 0.005, s1, s2)
    np.testing.assert_allclose(s1, np.maximum(sphere_depth(ground, feet, 0.03), 0.0))
    assert s1[1] == 0.0 and s1[0] > 0.0  # above the plane / in it
    n = np.array([-0.1, 0.05, 1.0]) / np.sqrt(1 + 0.01 + 0.0025)
    np.testing.assert_allclose((s1 - s2) / 0.005, -(vel @ n), rtol=1e-12)
    r1, r2 = np.empty(4), np.empty(4)
    measured_history(ground, feet, vel, 0.03, 0.005, r1, r2, depth=False)  # "rate"
    np.testing.assert_array_equal(r1, 0.0)
    np.testing.assert_allclose(r2, s2 - s1, rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize("history", ["measured", "rate"])
def test_a_measured_history_changes_only_what_a_moving_foot_touches_down_with(history):
    """At rest on the start plane the seeds are zero: the commands of the zero history; a
    sinking stance (the robot moving down from its first tick) gets other forces on soft
    ground, and none on rigid ground (kd / kp = 1e-4 s, below a control period: a landing
    there is an impact, the zero history stays)."""
    seeded = {"wbc": {"history_init": history}}
    soft = "soft_anymal"
    np.testing.assert_allclose(
        _soft_ticks(seeded, sink=0.0, terrain=soft),
        _soft_ticks({}, sink=0.0, terrain=soft),
        rtol=0,
        atol=1e-9,
    )
    assert np.abs(_soft_ticks(seeded, terrain=soft) - _soft_ticks({}, terrain=soft)).max() > 1e-3
    rigid = "rigid"
    np.testing.assert_array_equal(
        _soft_ticks(seeded, terrain=rigid), _soft_ticks({}, terrain=rigid)
    )


def test_a_measured_history_source_gives_every_stance_tick_its_measured_history():
    """wbc.history_source = "measured": every tick's (56)-(57) history is the feet's measured
    depth and rate (the touchdown seeds of history_init = "measured", at every tick), not
    the task's own last solutions; rigid ground keeps the solutions (an impact there)."""
    every = {"wbc": {"history_source": "measured"}}
    touchdown = {"wbc": {"history_init": "measured"}}
    soft = "soft_anymal"
    a, b = _soft_ticks(every, terrain=soft), _soft_ticks(touchdown, terrain=soft)
    np.testing.assert_array_equal(a[0], b[0])  # the first tick is a touchdown of all four
    assert np.abs(a[1:] - b[1:]).max() > 1e-3
    np.testing.assert_array_equal(
        _soft_ticks(every, terrain="rigid"), _soft_ticks({}, terrain="rigid")
    )
    cfg = resolve("anymal_c", soft, overrides=every)
    ticker = WbcTicker(cfg)
    seen = []
    step = ticker.wbc.step

    def recording_step(*args, **kwargs):
        seen.append((ticker.wbc.delta_prev1.copy(), ticker.wbc.delta_prev2.copy()))
        return step(*args, **kwargs)

    ticker.wbc.step = recording_step
    q, v = ticker.robot.q_standing.copy(), np.zeros(18)
    v[2] = -0.05
    for i in range(4):
        q[2] -= 0.05 * 0.005
        ticker.tick(i * 5_000_000, {"robot": "anymal_c", "q": q.copy(), "v": v}, None, None)
        feet = ticker.wbc.foot_positions(q)
        s1, s2 = np.empty(4), np.empty(4)
        velocities = np.tile([0.0, 0.0, -0.05], (4, 1))
        measured_history(ticker.ground, feet, velocities, 0.03, 0.005, s1, s2)
        if i:  # from the second tick the solution's shift would differ from these
            np.testing.assert_allclose(seen[-1][0], s1, atol=1e-12)
            np.testing.assert_allclose(seen[-1][1], s2, atol=1e-9)


def terrain_msg(stamp_ns: int, kp: float, kd: float) -> dict:
    return {
        "header": make_header("terrain_estimate", stamp_ns, stamp_ns // 5_000_000),
        "plane": np.zeros(3),
        "normal": np.array([0.0, 0.0, 1.0]),
        "filtered_points": np.zeros((4, 3)),
        "penetration": np.zeros(4),
        "delta_avg": 0.0,
        "contact": np.ones(4, dtype=bool),
        "kp_est": kp,
        "kd_est": kd,
        "kp_std": 1.0,
        "kd_std": 1.0,
    }


def state_msg(stamp_ns: int, seq: int, q: np.ndarray, v: np.ndarray, robot: str) -> dict:
    return {
        "header": make_header("robot_state", stamp_ns, seq),
        "robot": robot,
        "q": q,
        "v": v,
        "imu_angular_velocity": np.zeros(3),
        "imu_linear_acceleration": np.array([0.0, 0.0, 9.81]),
        "imu_orientation": q[3:7].copy(),
        "tau_measured": np.zeros(12),
    }


@pytest.mark.timeout(180)
def test_node_matches_the_ticker_in_lockstep():
    cfg = resolve("anymal_c")
    port = free_port_block()
    cfg["bus"]["base_port"] = port
    proc = subprocess.Popen(
        sbip_cmd(
            "service", "wbc", "--robot", "anymal_c", "--namespace", NS, "--base-port", str(port)
        ),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    bus = Bus(BusSettings(NS, (), (service_endpoint(cfg["bus"], "wbc"),)), "test")
    got = ByStamp("robot_command")

    ref_ticker = WbcTicker(cfg)
    q0 = ref_ticker.robot.q_standing.copy()
    n_ticks = 40
    dt_ns = seconds_to_ns(1 / cfg["rates"]["control_hz"])
    mpc_ns = seconds_to_ns(1 / cfg["rates"]["mpc_hz"])
    plans, terrains, states = {}, {}, []
    rng = np.random.default_rng(1)
    try:
        bus.subscribe("robot/command", got)
        assert bus.wait_for_peers(["wbc"], 90.0), "wbc never came up"
        time.sleep(0.3)
        for j in range(n_ticks * dt_ns // mpc_ns + 1):
            stamp = j * mpc_ns
            fields = standing_plan(ref_ticker, q0, stamp / NS_PER_S)
            plans[stamp] = {"header": make_header("plan", stamp, j), **fields}
            bus.publish("planner/plan", encode("plan", plans[stamp]))
        for i in range(n_ticks):
            stamp = i * dt_ns
            terrains[stamp] = terrain_msg(stamp, 2000.0 + 10.0 * i, 100.0)
            bus.publish("estimator/terrain", encode("terrain_estimate", terrains[stamp]))
        time.sleep(0.2)
        for i in range(n_ticks):
            q = q0.copy()
            q[2] -= 0.0002 * i
            v = rng.normal(0.0, 0.01, 18)
            robot = "solo12" if i == 25 else "anymal_c"  # one state of the wrong robot
            states.append(state_msg(i * dt_ns, i, q, v, robot))
            bus.publish("robot/state", encode("robot_state", states[-1]))
        got.wait(n_ticks, timeout=90)
        assert len(got) == n_ticks, f"got {len(got)} of {n_ticks} commands"
    finally:
        bus.close()
        out = stop_process(proc, timeout=30)
    assert proc.returncode == 0, out

    lat_plan = seconds_to_ns(cfg["latency"]["plan"])
    lat_ter = seconds_to_ns(cfg["latency"]["terrain"])
    for st in states:
        stamp = st["header"]["stamp"]
        dp = due_stamp(stamp, mpc_ns, lat_plan)
        dt_due = due_stamp(stamp, dt_ns, lat_ter)
        plan = None if dp is None else decode("plan", encode("plan", plans[dp]))
        ter = None if dt_due is None else terrains[dt_due]
        expected = ref_ticker.tick(
            stamp, decode("robot_state", encode("robot_state", st)), plan, ter
        )["tau"]
        msg = got[stamp]
        assert msg["header"]["input_stamp"] == stamp
        np.testing.assert_allclose(msg["tau"], expected, rtol=0, atol=1e-9)
    assert ref_ticker.rejected == 1
    np.testing.assert_array_equal(got[25 * dt_ns]["tau"], got[24 * dt_ns]["tau"])
    assert ref_ticker.failures == 0


def test_early_touchdown_flags_latch_from_the_phase_until_the_planned_touchdown():
    planned = np.array([False, True, True, False])
    latched = np.zeros(4, dtype=bool)
    deep = np.array([0.004, 0.0, 0.0, 0.0005])  # foot 0 4 mm below the ground, foot 3 0.5 mm
    early = with_early_touchdowns(planned, 0.4, deep, latched, 0.5, 0.001)
    np.testing.assert_array_equal(early, planned)  # too early in the swing
    early = with_early_touchdowns(planned, 0.6, deep, latched, 0.5, 0.001)
    np.testing.assert_array_equal(early, [True, True, True, False])  # 0.5 mm is not contact
    # Latched until its planned touchdown, even when it comes out of the ground again.
    early = with_early_touchdowns(planned, 0.7, np.zeros(4), latched, 0.5, 0.001)
    np.testing.assert_array_equal(early, [True, True, True, False])
    next_step = np.array([True, False, False, True])
    early = with_early_touchdowns(next_step, 0.0, np.zeros(4), latched, 0.5, 0.001)
    np.testing.assert_array_equal(early, next_step)
    assert not latched.any()


def trot_plan(plan: dict, phase: float) -> dict:
    """The standing plan with the first diagonal pair (FL, HR) in swing at ``phase``."""
    plan = dict(plan)
    k = len(plan["t"])
    plan["contact"] = np.tile([False, True, True, False], (k, 1))
    plan["phase"] = np.full(k, phase)
    plan["base_velocity"] = np.zeros((k, 3))
    plan["base_position"] = np.tile(plan["base_position"][0], (k, 1))
    return plan


@pytest.mark.parametrize("kind", ["soft", "rigid"])
def test_a_swing_foot_that_lands_late_in_its_swing_is_a_stance_foot(kind):
    """Feet 4 mm below the ground of the first tick: the swinging pair is only a stance pair
    (with the force bounds (50) on it) after early_contact_phase."""
    cfg = resolve("anymal_c", overrides={"wbc": {"kind": kind}})
    f_min = cfg["wbc"]["normal_force_min"]
    ticker = WbcTicker(cfg)
    q = ticker.robot.q_standing.copy()
    v = np.zeros(18)
    ticker.tick(0, {"robot": "anymal_c", "q": q, "v": v}, None, None)  # latches the ground
    sunk = q.copy()
    sunk[2] -= 0.004
    state = {"robot": "anymal_c", "q": sunk, "v": v}
    plan = standing_plan(ticker, q, 0.005)
    ticker.tick(5_000_000, state, trot_plan(plan, 0.3), None)
    assert ticker.last.found
    np.testing.assert_array_equal(ticker.last.f_c[[0, 3]], 0.0)  # still swinging
    ticker.tick(10_000_000, state, trot_plan(plan, 0.6), None)
    assert ticker.last.found
    assert (ticker.last.f_c[[0, 3], 2] > f_min - 1e-6).all()
    np.testing.assert_array_equal(ticker.early, [True, False, False, True])
    # Switched off, the same foot keeps swinging.
    off = WbcTicker(
        resolve("anymal_c", overrides={"wbc": {"kind": kind, "early_contact_phase": 1.0}})
    )
    off.tick(0, {"robot": "anymal_c", "q": q, "v": v}, None, None)
    off.tick(10_000_000, state, trot_plan(plan, 0.6), None)
    np.testing.assert_array_equal(off.last.f_c[[0, 3]], 0.0)


def test_bad_early_contact_settings_are_refused():
    for key, value in (("early_contact_phase", 1.5), ("early_contact_depth", -0.001)):
        with pytest.raises(ValueError, match=key):
            WbcTicker(resolve("anymal_c", overrides={"wbc": {key: value}}))
