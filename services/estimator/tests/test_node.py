"""The estimator as a real process on a real Zenoh bus, in lockstep, against the core run
in this process on the same inputs (the due-plan rule of ``sbip.runtime.node``)."""

from __future__ import annotations

import subprocess
import time

import numpy as np
import pytest
from sbip_estimator.core import GRAVITY
from sbip_estimator.node import EstimatorTick

from sbip.config.layers import resolve
from sbip.runtime.bus import Bus, BusSettings, service_endpoint
from sbip.runtime.messages import decode, encode, make_header
from sbip.runtime.node import NS_PER_S, due_stamp, seconds_to_ns
from sbip.testing import ByStamp, free_port_block, sbip_cmd, stop_process

NS = "est_test"


def plan_msg(stamp_ns: int, t0: float, contact: np.ndarray) -> dict:
    k, nf = contact.shape
    z = np.zeros
    return {
        "header": make_header("plan", stamp_ns, stamp_ns // seconds_to_ns(0.01)),
        "kind": "soft",
        "t": t0 + 0.05 * np.arange(k),
        "base_position": z((k, 3)),
        "base_velocity": z((k, 3)),
        "base_acceleration": z((k, 3)),
        "base_orientation": np.tile([0.0, 0.0, 0.0, 1.0], (k, 1)),
        "base_angular_velocity": z((k, 3)),
        "foot_positions": z((k, nf, 3)),
        "foot_velocities": z((k, nf, 3)),
        "foot_accelerations": z((k, nf, 3)),
        "contact": contact,
        "phase": z(k),
        "footholds": z((nf, 3)),
        "zmp": z((4, 2)),
        "step_height": 0.1,
        "base_height": 0.5,
        "cmd_vel": z(3),
    }


def state_msg(stamp_ns: int, seq: int, q: np.ndarray, robot: str = "anymal_c") -> dict:
    return {
        "header": make_header("robot_state", stamp_ns, seq),
        "robot": robot,
        "q": q,
        "v": np.zeros(18),
        "imu_angular_velocity": np.zeros(3),
        "imu_linear_acceleration": np.array([0.0, 0.0, GRAVITY]),
        "imu_orientation": np.array([0.0, 0.0, 0.0, 1.0]),
        "tau_measured": np.zeros(12),
    }


@pytest.mark.timeout(120)
def test_node_matches_the_core_in_lockstep():
    cfg = resolve("anymal_c")
    port = free_port_block()
    cfg["bus"]["base_port"] = port
    proc = subprocess.Popen(
        sbip_cmd(
            "service",
            "estimator",
            "--robot",
            "anymal_c",
            "--namespace",
            NS,
            "--base-port",
            str(port),
        ),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    bus = Bus(BusSettings(NS, (), (service_endpoint(cfg["bus"], "estimator"),)), "test")
    got = ByStamp("terrain_estimate")

    try:
        bus.subscribe("estimator/terrain", got)
        assert bus.wait_for_peers(["estimator"], 60.0), "estimator never came up"
        time.sleep(0.3)
        rng = np.random.default_rng(0)
        n_ticks = 60
        dt_ns = seconds_to_ns(1 / cfg["rates"]["control_hz"])
        mpc_ns = seconds_to_ns(1 / cfg["rates"]["mpc_hz"])
        trot = np.array([[1, 0, 0, 1], [0, 1, 1, 0]] * 4, dtype=bool)
        plans = {}
        for j in range(n_ticks * dt_ns // mpc_ns + 1):
            stamp = j * mpc_ns
            plans[stamp] = plan_msg(stamp, stamp / NS_PER_S, np.roll(trot, j % 2, axis=0))
            bus.publish("planner/plan", encode("plan", plans[stamp]))
        time.sleep(0.2)
        states = []
        rm_q = EstimatorTick(None, cfg).robot_model.q_standing
        for i in range(n_ticks):
            q = rm_q.copy()
            q[2] -= 0.0005 * i  # sinking
            q[7:] += rng.normal(0, 0.01, 12)
            robot = "solo12" if i == 30 else "anymal_c"  # one state from the wrong robot
            states.append(state_msg(i * dt_ns, i, q, robot))
            bus.publish("robot/state", encode("robot_state", states[-1]))
        got.wait(n_ticks, timeout=60)
        assert len(got) == n_ticks, f"got {len(got)} of {n_ticks} estimates"
    finally:
        bus.close()
        out = stop_process(proc, timeout=20)
    assert proc.returncode == 0, out

    ref = EstimatorTick(None, cfg)
    latency = cfg["latency"]["plan"]
    for st in states:
        stamp = st["header"]["stamp"]
        due = due_stamp(stamp, mpc_ns, seconds_to_ns(latency))
        plan = None if due is None else decode("plan", encode("plan", plans[due]))
        expected = ref(
            stamp, decode("robot_state", encode("robot_state", st)), {"planner/plan": plan}
        )["estimator/terrain"]
        msg = got[stamp]
        assert msg["header"]["input_stamp"] == stamp
        for key, value in expected.items():
            np.testing.assert_allclose(msg[key], value, rtol=0, atol=1e-12, err_msg=key)
        if due is None:
            assert msg["contact"].all()  # no plan yet: all feet in contact
    # The wrong-robot state was answered with the previous estimate, not used.
    np.testing.assert_allclose(got[30 * dt_ns]["plane"], got[29 * dt_ns]["plane"])
    assert ref.failures == 1
    # The schedule came from the plans: both trot pairs were seen, and swing feet count 0.
    seen = {tuple(m["contact"].tolist()) for m in got.messages.values()}
    assert {(True, False, False, True), (False, True, True, False)} <= seen
    swinging = [m for m in got.messages.values() if not m["contact"].all()]
    assert all((m["penetration"][~m["contact"]] == 0).all() for m in swinging)
