"""The estimator's tick without a node: its rejections and note come back as data, in the
order the node counts them."""

from __future__ import annotations

import numpy as np
from sbip_estimator.node import EstimatorTick

from sbip.config.layers import resolve
from sbip.runtime.tick_result import Rejection


def state(tick: EstimatorTick, robot: str = "anymal_c") -> dict:
    return {
        "robot": robot,
        "q": tick.robot_model.q_standing.copy(),
        "v": np.zeros(tick.robot_model.model.nv),
        "imu_linear_acceleration": np.array([0.0, 0.0, 9.81]),
    }


def test_rejections_are_returned_as_data_in_order() -> None:
    tick = EstimatorTick(resolve("anymal_c"))
    good = tick.tick(0, state(tick), {"planner/plan": None})
    assert good.rejections == () and good.note is None
    three_feet = {"t": np.zeros(1), "contact": np.ones((1, 3), dtype=bool)}
    bad = tick.tick(5_000_000, state(tick, "solo12"), {"planner/plan": three_feet})
    assert bad.rejections == (
        Rejection("planner/plan", "plan contact shape (1, 3) unusable"),
        Rejection("robot/state", "state of robot 'solo12', expected 'anymal_c'"),
    )
    assert bad.note == "2 ticks fell back to the last estimate" and tick.failures == 2
    # the last good estimate goes out again, for lockstep consumers of this stamp
    assert bad.outputs["estimator/terrain"] is good.outputs["estimator/terrain"]
    # a bad plan alone: rejected, and the state is still estimated on all feet
    only_plan = tick.tick(10_000_000, state(tick), {"planner/plan": three_feet})
    assert [r.key for r in only_plan.rejections] == ["planner/plan"]
    assert only_plan.outputs["estimator/terrain"]["contact"].all()
    assert (
        only_plan.outputs["estimator/terrain"] is tick.last is not good.outputs["estimator/terrain"]
    )
