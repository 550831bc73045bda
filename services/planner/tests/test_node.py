"""The planner as a real process on a real Zenoh bus, in lockstep, against the core run in
this process on the same inputs (due terrain by latency.terrain, command profile, then the
operator's cmd_vel)."""

from __future__ import annotations

import subprocess
import time

import numpy as np
import pytest
from sbip_planner.command import command_profile
from sbip_planner.node import PlannerTick

from sbip.config.layers import resolve
from sbip.runtime.bus import Bus, BusSettings, service_endpoint
from sbip.runtime.messages import decode, encode, make_header
from sbip.runtime.node import due_stamp, seconds_to_ns
from sbip.testing import ByStamp, free_port_block, sbip_cmd, stop_process

NS = "planner_test"
GRAVITY = 9.81


def terrain_msg(stamp_ns: int, ground_z: float, delta: float) -> dict:
    return {
        "header": make_header("terrain_estimate", stamp_ns, 0),
        "plane": np.array([0.0, 0.0, ground_z - delta]),
        "normal": np.array([0.0, 0.0, 1.0]),
        "filtered_points": np.zeros((4, 3)),
        "penetration": np.full(4, delta),
        "delta_avg": delta,
        "contact": np.ones(4, dtype=bool),
        "kp_est": 2000.0,
        "kd_est": 100.0,
        "kp_std": 10.0,
        "kd_std": 1.0,
    }


def state_msg(stamp_ns: int, q: np.ndarray, v: np.ndarray, robot: str = "anymal_c") -> dict:
    return {
        "header": make_header("robot_state", stamp_ns, 0),
        "robot": robot,
        "q": q,
        "v": v,
        "imu_angular_velocity": np.zeros(3),
        "imu_linear_acceleration": np.array([0.05, 0.0, GRAVITY]),
        "imu_orientation": np.array([0.0, 0.0, 0.0, 1.0]),
        "tau_measured": np.zeros(12),
    }


def test_command_profile_ramps() -> None:
    c = {
        "vx": 0.1,
        "vy": 0.02,
        "yaw_rate": 0.1,
        "start_time": 1.0,
        "ramp_step": 0.1,
        "ramp_period": 10.0,
    }
    np.testing.assert_allclose(command_profile(c, 0.99), 0.0)
    np.testing.assert_allclose(command_profile(c, 1.0), [0.1, 0.02, 0.1])
    np.testing.assert_allclose(command_profile(c, 10.99), [0.1, 0.02, 0.1])
    np.testing.assert_allclose(command_profile(c, 11.0), [0.2, 0.02, 0.1])
    np.testing.assert_allclose(command_profile(c, 35.0), [0.4, 0.02, 0.1])


@pytest.mark.timeout(180)
def test_node_matches_the_core_in_lockstep() -> None:
    overrides = {"command": {"vx": 0.2, "start_time": 0.1}}
    cfg = resolve("anymal_c", overrides=overrides)
    port = free_port_block()
    cfg["bus"]["base_port"] = port
    proc = subprocess.Popen(
        sbip_cmd(
            "service",
            "planner",
            "--robot",
            "anymal_c",
            "--planner",
            "soft",
            "--namespace",
            NS,
            "--base-port",
            str(port),
            "--vx",
            "0.2",
            "--start-time",
            "0.1",
        ),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    bus = Bus(BusSettings(NS, (), (service_endpoint(cfg["bus"], "planner"),)), "test")
    got = ByStamp("plan")

    dt_ns = seconds_to_ns(1 / cfg["rates"]["control_hz"])
    mpc_ns = seconds_to_ns(1 / cfg["rates"]["mpc_hz"])
    lat_ns = seconds_to_ns(cfg["latency"]["terrain"])
    ref = PlannerTick(None, cfg)
    q0 = ref.robot_model.q_standing
    n_first, n_total = 40, 80  # control ticks: profile for the first 0.2 s, then cmd_vel
    terrains, states = {}, []
    for i in range(n_total):
        stamp = i * dt_ns
        terrains[stamp] = terrain_msg(stamp, -0.034, 0.001 * i)
        q = q0.copy()
        q[0] = 0.001 * i
        v = np.zeros(18)
        v[0] = 0.1
        robot = "solo12" if i == 24 else "anymal_c"  # one state from the wrong robot
        states.append(state_msg(stamp, q, v, robot))

    operator = np.array([0.1, 0.05, 0.2])
    try:
        bus.subscribe("planner/plan", got)
        assert bus.wait_for_peers(["planner"], 60.0), "planner never came up"
        time.sleep(0.3)
        for stamp in sorted(terrains):
            bus.publish("estimator/terrain", encode("terrain_estimate", terrains[stamp]))
        time.sleep(0.2)
        for st in states[:n_first]:
            bus.publish("robot/state", encode("robot_state", st))
        got.wait(n_first // 2, timeout=60)
        cmd = {"header": make_header("cmd_vel", 0, 0), "vx": 0.1, "vy": 0.05, "yaw_rate": 0.2}
        bus.publish("operator/cmd_vel", encode("cmd_vel", cmd))
        time.sleep(0.5)
        for st in states[n_first:]:
            bus.publish("robot/state", encode("robot_state", st))
        got.wait(n_total // 2, timeout=60)
        assert len(got) == n_total // 2, f"got {len(got)} of {n_total // 2} plans"
    finally:
        bus.close()
        out = stop_process(proc, timeout=20)
    assert proc.returncode == 0, out

    for i, st in enumerate(states):
        stamp = st["header"]["stamp"]
        if stamp % mpc_ns:
            continue
        if i == n_first:
            ref._operator_cmd = operator.copy()
        due = due_stamp(stamp, dt_ns, lat_ns)
        terrain = (
            None
            if due is None
            else decode("terrain_estimate", encode("terrain_estimate", terrains[due]))
        )
        expected = ref(
            stamp, decode("robot_state", encode("robot_state", st)), {"estimator/terrain": terrain}
        )
        msg = got[stamp]
        assert msg["header"]["input_stamp"] == stamp
        for key, value in expected["planner/plan"].items():
            if key == "kind":
                assert msg[key] == value
            else:
                np.testing.assert_allclose(msg[key], value, rtol=0, atol=1e-12, err_msg=key)
        if i < n_first:
            np.testing.assert_allclose(msg["cmd_vel"], command_profile(cfg["command"], stamp / 1e9))
        else:
            np.testing.assert_allclose(msg["cmd_vel"], operator)
    # the wrong-robot state was answered with the previous plan, not planned on
    np.testing.assert_allclose(got[24 * dt_ns]["base_position"], got[22 * dt_ns]["base_position"])
    assert ref.failures == 1
    # the soft planner used the estimator's sinking plane
    assert got[(n_total - 2) * dt_ns]["base_position"][0, 2] < got[0]["base_position"][0, 2] - 0.05
    # Decoded terrains are read-only arrays: none reached the compiled kernels (a second,
    # read-only signature would compile at the first tick with a terrain, not at install).
    from numba.core import types
    from sbip_planner import kernels

    for sig in kernels.fill_base.signatures:
        assert all(a.mutable for a in sig if isinstance(a, types.Array)), sig
