"""The node's tick: it never reads the motion-capture fields, it keeps lockstep consumers
fed on bad input, and the stack starts it when the controllers need it."""

from __future__ import annotations

import copy

import numpy as np
import pytest
from sbip_state.bench import scripted
from sbip_state.node import StateTick

from sbip.config.layers import resolve
from sbip.runtime.launcher import controllers
from sbip.runtime.state_source import with_estimate


@pytest.fixture(scope="module")
def cfg():
    return resolve("solo12")


def run(cfg, inputs):
    tick = StateTick(None, cfg)
    return [tick(t, s, i)["state/estimate"] for t, s, i in inputs]


def test_motion_capture_fields_are_never_read(cfg) -> None:
    inputs = list(scripted(cfg, 120))
    scrambled = copy.deepcopy(inputs)
    rng = np.random.default_rng(0)
    for _, state, _ in scrambled:  # what a robot without motion capture might send
        state["q"][0:7] = rng.normal(0.0, 10.0, 7)
        state["v"][0:6] = rng.normal(0.0, 10.0, 6)
    a, b = run(cfg, inputs), run(cfg, scrambled)
    for ea, eb in zip(a, b, strict=True):
        for key in ea:
            np.testing.assert_array_equal(ea[key], eb[key], err_msg=key)
    # and the estimate moved: the test would see a field that was read
    assert not np.array_equal(a[0]["base_velocity"], a[-1]["base_velocity"])


def test_wrong_robot_republishes_the_last_estimate(cfg) -> None:
    inputs = list(scripted(cfg, 5))
    tick = StateTick(None, cfg)
    good = [tick(t, s, i)["state/estimate"] for t, s, i in inputs[:4]]
    t, state, inp = inputs[4]
    bad = tick(t, {**state, "robot": "anymal_c"}, inp)["state/estimate"]
    assert bad is good[-1] and tick.failures == 1


def test_with_estimate_writes_base_pose_and_body_twist() -> None:
    q, v = np.arange(19.0), np.arange(18.0)
    c, s = np.cos(0.3), np.sin(0.3)
    est = {
        "base_position": np.array([1.0, 2.0, 0.4]),
        "base_quaternion": np.array([0.0, 0.0, np.sin(0.15), np.cos(0.15)]),  # yaw 0.3
        "base_velocity": np.array([c, s, 0.0]),  # 1 m/s along the base x axis
        "base_angular_velocity": np.array([0.0, 0.0, 0.5]),
    }
    out = with_estimate({"q": q, "v": v, "robot": "x"}, est)
    np.testing.assert_allclose(out["q"][0:7], [1, 2, 0.4, 0, 0, np.sin(0.15), np.cos(0.15)])
    np.testing.assert_allclose(out["v"][0:6], [1, 0, 0, 0, 0, 0.5], atol=1e-12)
    np.testing.assert_array_equal(out["q"][7:], q[7:])
    assert q[0] == 0.0  # the input state is not modified


def test_launcher_starts_the_estimator_when_needed() -> None:
    assert "state" not in controllers(resolve("anymal_c"))
    est = resolve("anymal_c", overrides={"state": {"source": "estimate"}})
    assert controllers(est)[0] == "state"
    assert "state" in controllers(resolve("anymal_c", overrides={"state": {"run": True}}))
