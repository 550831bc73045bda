"""The planner's tick without a node: its rejections and note come back as data, and the
node shell applies them."""

from __future__ import annotations

import numpy as np
import pytest
from sbip_planner.node import PlannerTick

from sbip.config.layers import resolve
from sbip.runtime.messages import make_header
from sbip.runtime.tick_result import Rejection, TickResult, apply_to_node


@pytest.fixture(scope="module")
def tick() -> PlannerTick:
    return PlannerTick(resolve("anymal_c"))


def state(tick: PlannerTick, stamp_ns: int, robot: str = "anymal_c") -> dict:
    return {
        "header": make_header("robot_state", stamp_ns, 0),
        "robot": robot,
        "q": tick.robot_model.q_standing.copy(),
        "v": np.zeros(18),
        "imu_linear_acceleration": np.array([0.0, 0.0, 9.81]),
    }


def test_a_rejected_state_is_returned_as_data(tick: PlannerTick) -> None:
    good = tick.tick(0, state(tick, 0), {"estimator/terrain": None})
    assert good.rejections == () and good.note is None
    bad = tick.tick(10_000_000, state(tick, 10_000_000, "solo12"), {"estimator/terrain": None})
    assert bad.rejections == (
        Rejection("robot/state", "state of robot 'solo12', expected 'anymal_c'"),
    )
    assert bad.note == "1 inputs or ticks rejected"
    # the last good plan goes out again, for lockstep consumers of this stamp
    assert bad.outputs["planner/plan"] is good.outputs["planner/plan"]
    garbage = tick.cmd_vel("operator/cmd_vel", b"not a cmd_vel")
    assert garbage.outputs == {} and [r.key for r in garbage.rejections] == ["operator/cmd_vel"]
    assert garbage.note == "2 inputs or ticks rejected" and tick.failures == 2


class _Node:
    """The two members of ``ServiceNode`` that the shell uses."""

    def __init__(self) -> None:
        self.rejected: list[tuple[str, str]] = []
        self.note = "before"

    def reject(self, key: str, reason: str) -> None:
        self.rejected.append((key, reason))


def test_the_shell_counts_rejections_in_order_and_sets_the_note() -> None:
    node = _Node()
    out = {"planner/plan": {}}
    assert apply_to_node(node, TickResult(out)) is out
    assert node.rejected == [] and node.note == "before"  # no note: left as it was
    result = TickResult(out, (Rejection("a", "x"), Rejection("b", "y")), "2 rejected")
    assert apply_to_node(node, result) is out
    assert node.rejected == [("a", "x"), ("b", "y")] and node.note == "2 rejected"
