"""A robot backend in lockstep mode (emulators only: hardware cannot wait), through the
bus alone (docs/time.md): the backend is the clock and waits for each tick's command."""

from __future__ import annotations

import time

import numpy as np
import pytest
from conformance_harness import Peer, Setup, connect, hold_policy, nan_payload, stop

pytestmark = pytest.mark.timeout(120)

DURATION = 0.25  # [s] robot time of each run
NAN_TICK = 10  # answered with NaN torques
LATE_TICK = 5  # answered 0.3 s (wall) late


def _run(setup: Setup) -> tuple[Peer, int | None, str]:
    period = setup.period_ns
    hold = None

    def policy(state: dict):
        nonlocal hold
        stamp = state["header"]["stamp"]
        if hold is None:
            hold = hold_policy(setup, state["q"][7:])
        if stamp == NAN_TICK * period:
            return "nan", nan_payload(stamp, state["header"]["seq"], setup.nj)
        if stamp == LATE_TICK * period:
            time.sleep(0.3)
        return hold(state)

    peer = connect(setup, "lockstep", "--duration", str(DURATION), policy=policy)
    try:
        peer.wait_states(round(DURATION * 1e9 / period) + 1, timeout=60.0, start=0)
    finally:
        # The backend ends by itself after the state at the duration.
        code, out = stop(peer, timeout=30.0, exit_by_itself=20.0)
    return peer, code, out


@pytest.fixture(scope="module")
def runs(setup: Setup) -> list[tuple[Peer, int | None, str]]:
    if not setup.lockstep:
        pytest.skip(f"backend {setup.backend!r}: lockstep not checked (SBIP_CONFORMANCE_LOCKSTEP)")
    return [_run(setup), _run(setup)]


def test_each_state_waits_for_the_command_of_the_one_before(runs, setup: Setup) -> None:
    peer, code, out = runs[0]
    assert code == 0, out
    period = setup.period_ns
    n = round(DURATION * 1e9 / period) + 1
    stamps = [s.stamp for s in peer.states]
    # The backend is the clock: one state per period from 0, ending at the duration.
    assert stamps == [k * period for k in range(n)]
    sent = {s.input_stamp: s for s in peer.sent}
    assert sorted(sent) == stamps[: len(sent)] and len(sent) >= n - 1, "one command per state"
    for before, after in zip(peer.states[:-1], peer.states[1:], strict=True):
        assert after.t_recv > sent[before.stamp].t_send, f"state {after.stamp} came first"
    # The late answer held the clock back (it was sent 0.3 s after its state).
    late = sent[LATE_TICK * period]
    assert late.t_send - peer.states[LATE_TICK].t_recv > 0.25e9


def test_a_nan_command_answers_its_tick_in_safe_mode(runs, setup: Setup) -> None:
    peer, code, out = runs[0]
    assert code == 0, out
    # The tick after the NaN command was played with damping, not the NaN torques.
    after = peer.states[NAN_TICK + 1].msg
    assert np.all(np.isfinite(after["tau_measured"]))
    assert after["tau_measured"] @ after["v"][6:] <= 0.0
    hold = next(s.fields for s in peer.sent if s.fields is not None)
    before = peer.states[NAN_TICK].msg
    law = (
        hold["tau"] + hold["kp"] * (hold["q_des"] - before["q"][7:]) - hold["kd"] * before["v"][6:]
    )
    assert np.max(np.abs(after["tau_measured"] - law)) > 0.01 * setup.torque_limit
    finals = [s for s in peer.statuses if not s["alive"]]
    assert finals and finals[-1]["rejected"].get("robot/command", 0) == 1
    assert finals[-1]["published"]["robot/state"] == len(peer.states)


def test_two_lockstep_runs_publish_identical_states(runs) -> None:
    (a, code_a, out_a), (b, code_b, out_b) = runs
    assert code_a == 0 and code_b == 0, out_a + out_b
    # Same commands (the hold on the first state, which is the same): same states.
    keys = ("q", "v", "imu_angular_velocity", "imu_linear_acceleration", "tau_measured")
    assert len(a.states) == len(b.states)
    for sa, sb in zip(a.states, b.states, strict=True):
        for key in keys:
            assert sa.msg[key].tobytes() == sb.msg[key].tobytes(), (sa.stamp, key)
