"""The lockstep due-input rule (sbip.runtime.due): one suite for its one class and its users.

The rule against a brute force over random periods, latencies and lost stamps; the node
(``ServiceNode.input_at``), regress (``_Stream.due``) and the emulator's command wait
against the rule on the same messages.
"""

from __future__ import annotations

import signal
import threading

import numpy as np
import pytest

from sbip.config.layers import resolve
from sbip.recording.mcap_io import Recorded
from sbip.regress.offline import _Stream
from sbip.runtime.due import Due, DueInput, due_stamp
from sbip.runtime.node import LockstepTimeoutError, ServiceNode


def brute_force(t: int, period: int, latency: int, received: list[int]) -> tuple[int | None, Due]:
    # The latest multiple of the period at least `latency` old, by enumeration.
    candidates = [k * period for k in range(0, t // period + 2) if k * period <= t - latency]
    if not candidates:
        return None, Due.NONE
    due = max(candidates)
    if due in received:
        return due, Due.EXACT
    if not any(s > due for s in received):
        return due, Due.WAIT
    older = [s for s in received if s < due]
    return (max(older), Due.OLDER) if older else (due, Due.BEHIND)


def test_rule_matches_brute_force():
    rng = np.random.default_rng(7)
    for _ in range(300):
        period = int(rng.choice([5, 10, 20])) * 1_000_000
        latency = int(rng.choice([0, 5, 10, 15])) * 1_000_000
        n = int(rng.integers(1, 30))
        received = sorted(int(k) * period for k in range(n) if rng.random() > 0.3 or k == 0)
        received = received[int(rng.integers(0, 2)) :]  # sometimes the first is gone
        rule = DueInput(period, latency)
        for t in range(0, (n + 2) * period, 2_500_000):
            choice = rule.choose(t, received)
            assert (choice.stamp, choice.due) == brute_force(t, period, latency, received), (
                period,
                latency,
                received,
                t,
            )
            assert rule.stamp(t) == due_stamp(t, period, latency)


def test_rule_in_seconds_is_exact():
    rule = DueInput.from_seconds(1 / 100, 0.005)
    assert (rule.period_ns, rule.latency_ns) == (10_000_000, 5_000_000)
    assert rule.stamp(4_999_999) is None
    assert rule.stamp(5_000_000) == 0
    assert rule.stamp(14_999_999) == 0
    assert rule.stamp(15_000_000) == 10_000_000


@pytest.fixture
def node():
    cfg = resolve("solo12", "rigid", overrides={"timeouts": {"lockstep_wait": 0.05}})
    handlers = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    node = ServiceNode("wbc", cfg, namespace="due-rule", listen=[], connect=[])
    yield node
    node.bus.close()
    for sig, handler in handlers.items():
        signal.signal(sig, handler)


def test_node_and_regress_pick_what_the_rule_picks(node):
    # A skipped producer stamp (newest older one), the first ticks (none yet), the end.
    period, latency = 0.01, 0.01
    rule = DueInput.from_seconds(period, latency)
    node.add_input("planner/plan", period, latency)
    stamps = [s * 10_000_000 for s in range(12) if s not in (3, 4, 7)]  # 30, 40, 70 ms lost
    stream = _Stream("planner/plan")
    for s in stamps:
        stream.add(Recorded("planner/plan", b"", 0, s))
        node._inputs["planner/plan"].history[s] = {"header": {"stamp": s}}
    for t in range(0, 115_000_000, 5_000_000):
        got = node.input_at("planner/plan", t)
        want, missing = stream.due(t, rule)
        assert not missing
        assert (got["header"]["stamp"] if got else None) == want, t
        assert want == rule.choose(t, stamps).stamp if t >= 10_000_000 else want is None
    assert stream.due(45_000_000, rule) == (20_000_000, False)  # 30 ms skipped: 20 ms
    # Past the last stamp the node waits (and times out); regress says missing.
    t = 135_000_000
    assert rule.choose(t, stamps).due is Due.WAIT
    assert stream.due(t, rule) == (None, True)
    with pytest.raises(LockstepTimeoutError, match="did not arrive"):
        node.input_at("planner/plan", t)


def test_node_that_fell_behind_says_so(node):
    # Only newer stamps than the due one are kept: the node cannot answer, it fails loudly;
    # regress, which holds the whole recording, reads it as "none before the first".
    node.add_input("planner/plan", 0.01, 0.01)
    for s in (50_000_000, 60_000_000):
        node._inputs["planner/plan"].history[s] = {"header": {"stamp": s}}
    with pytest.raises(LockstepTimeoutError, match="fell behind"):
        node.input_at("planner/plan", 30_000_000)
    stream = _Stream("planner/plan")
    for s in (50_000_000, 60_000_000):
        stream.add(Recorded("planner/plan", b"", 0, s))
    assert stream.due(30_000_000, DueInput(10_000_000, 10_000_000)) == (None, False)


def test_emulator_waits_for_the_command_the_rule_makes_due():
    from sbip_sim.node import CommandBox, SimNode

    over = {"timeouts": {"lockstep_wait": 0.2}, "sim": {"physics_kernel": "reference"}}
    cfg = resolve("solo12", "rigid", overrides=over)  # reference kernel: no numba compile
    handlers = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    node = ServiceNode("sim", cfg, namespace="due-rule-sim", listen=[], connect=[])
    try:
        sim = SimNode(node, cfg)  # a real emulator (MuJoCo), no peers
        assert sim.command_due == DueInput(5_000_000, 0)
        # Its states are stamped at the control period: the command due is the answer to
        # the state just published, exactly.
        for k in range(5):
            assert sim.command_due.stamp(k * sim.period_ns) == k * sim.period_ns
    finally:
        node.bus.close()
        for sig, handler in handlers.items():
            signal.signal(sig, handler)
    box = CommandBox(None, 12)
    stop = threading.Event()
    header = {"stamp": 5_000_000, "input_stamp": 5_000_000}
    box._store(5_000_000, {"header": header, "tau": np.zeros(12)}, None)
    box._store(10_000_000, {"header": dict(header, stamp=10_000_000)}, None)
    msg, reason = box.wait(sim.command_due.stamp(5_000_000), 0.2, stop)
    assert msg["header"]["stamp"] == 5_000_000 and reason is None
    # Only the answer to that state does: the next state's command never came.
    with pytest.raises(LockstepTimeoutError, match="15000000"):
        box.wait(sim.command_due.stamp(15_000_000), 0.05, stop)
