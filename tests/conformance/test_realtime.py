"""A robot backend in realtime mode, checked through the bus alone (docs/hardware.md).

One backend process serves the whole module and the tests run in file order; each starts
by bringing the joints back to the first pose under a valid PD hold (``_ensure_running``),
so a failure leaves the next test a robot that it can use.
"""

from __future__ import annotations

import math
import time
import warnings

import msgpack
import numpy as np
import pytest
from conformance_harness import Peer, Received, Setup, drive_law, hold_policy, nan_policy, stop

from sbip.runtime.messages import encode, make_header
from sbip.runtime.node import seconds_to_ns

pytestmark = pytest.mark.timeout(120)

# Tolerances of a backend running on a shared machine (or a real robot's clock).
RATE_TOLERANCE = 0.15  # wall-clock state rate within 15 % of rates.control_hz
STAMP_TOLERANCE = 0.02  # robot-time step between states within 2 % of the period
QUAT_TOLERANCE = 1e-6
GRAVITY = 9.81
RAMP_TIME = 0.5  # [s] back to the first pose after a fall into damping
SETTLE_TIME = 0.3  # [s] then held there before a test starts
STILL = 0.02  # [m/s, rad/s] velocities of a robot at rest
STILL_ACCELERATION = 0.2  # [m/s^2] (1.2 deg of gravity direction)
MOVING = 0.05  # [m/s, rad/s] a velocity that the frame checks use


def _steady(peer: Peer, state: Received, ticks: int = 3) -> dict | None:
    """The command fields that answered every state of the ``ticks`` periods before
    ``state`` if they were one and the same valid command, else None."""
    period = peer.setup.period_ns
    lo = state.stamp - ticks * period
    with peer.cond:
        recent = [s for s in peer.sent if lo <= s.input_stamp < state.stamp]
        # The zero-order hold runs on the newest command, so states answered
        # just before the window count too.
        before = [s for s in peer.sent if s.input_stamp < lo][-1:]
    window = before + recent
    if len(recent) < ticks - 1 or not window:
        return None
    first = window[0].fields
    if first is None or any(s.fields is not first for s in window):
        return None
    return first


def _law_residual(peer: Peer, states: list[Received]) -> np.ndarray:
    """Per state (with a steady command): max |tau_measured - drive law| [N m]."""
    out = []
    for st in states:
        fields = _steady(peer, st)
        if fields is None:
            continue
        m = st.msg
        law = drive_law(fields, m["q"][7:], m["v"][6:], peer.setup.torque_limit)
        out.append(np.max(np.abs(m["tau_measured"] - law)))
    return np.asarray(out)


def _rotation_xyzw(quat: np.ndarray) -> np.ndarray:
    x, y, z, w = quat
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def _ensure_running(peer: Peer) -> None:
    """Bring the joints back to the first pose (a ramp from where they are), hold them
    there and wait until the backend reports that it is running."""
    setup, target = peer.setup, peer.stand_target
    start = peer.latest_state()["q"][7:].copy()
    hold = hold_policy(setup, target)
    if np.max(np.abs(start - target)) > 0.05:
        ramp_ns, t0 = seconds_to_ns(RAMP_TIME), peer.latest_state()["header"]["stamp"]

        def ramp(state: dict):
            a = (state["header"]["stamp"] - t0) / ramp_ns
            if a >= 1.0:
                return hold(state)
            return "ramp", hold_policy(setup, start + a * (target - start))(state)[1]

        peer.policy = ramp
        peer.wait_states(int((RAMP_TIME + SETTLE_TIME) * setup.cfg["rates"]["control_hz"]))
    peer.policy = hold
    peer.hold_target = target
    peer.wait_status(lambda s: s["state"] == "running", timeout=5.0)


def test_state_stream_rate_stamps_and_fields(realtime: Peer, setup: Setup) -> None:
    n = int(2.0 * setup.cfg["rates"]["control_hz"])  # 2 s of states
    states = realtime.wait_states(n)
    assert not realtime.bad_states, realtime.bad_states[:3]
    stamps = np.array([s.stamp for s in states])
    recv = np.array([s.t_recv for s in states], dtype=float)
    period = setup.period_ns
    # Rate: robot clock (the stamps), and wall clock unless the backend says it fell behind.
    steps = np.diff(stamps)
    assert np.all(steps > 0), "stamps not strictly increasing"
    assert abs(np.median(steps) / period - 1.0) < STAMP_TOLERANCE, np.median(steps)
    hz = float(setup.cfg["rates"]["control_hz"])
    wall_rate = (n - 1) / ((recv[-1] - recv[0]) * 1e-9)
    clock_ratio = (stamps[-1] - stamps[0]) / (recv[-1] - recv[0])
    if abs(wall_rate / hz - 1.0) > RATE_TOLERANCE or abs(clock_ratio - 1.0) > RATE_TOLERANCE:
        # Too slow (a loaded machine): then its status must count the deadline misses.
        with realtime.cond:
            misses = [
                s["deadline_misses"]
                for s in realtime.statuses
                if states[0].t_recv <= s["_recv_ns"] <= states[-1].t_recv + 1e9
            ]
        assert misses and misses[-1] > misses[0], (
            f"{wall_rate:.1f} Hz for {hz:g} Hz (robot clock at {clock_ratio:.2f} x wall) "
            "and no deadline misses reported"
        )
        warnings.warn(
            f"backend at {wall_rate:.1f} Hz for {hz:g} Hz, {misses[-1] - misses[0]} deadline "
            "misses reported (is the machine loaded?)",
            stacklevel=1,
        )
    seqs = [s.msg["header"]["seq"] for s in states]
    assert np.all(np.diff(seqs) > 0), "seq not increasing"
    for st in states:
        m = st.msg
        assert m["robot"] == setup.cfg["robot"]["name"]
        assert m["header"]["input_stamp"] is None  # a measurement, not a computed output
        assert m["q"].shape == (setup.nq,) and m["v"].shape == (setup.nv,)
        assert m["tau_measured"].shape == (setup.nj,)
        assert abs(np.linalg.norm(m["q"][3:7]) - 1.0) < QUAT_TOLERANCE
        assert abs(np.linalg.norm(m["imu_orientation"]) - 1.0) < QUAT_TOLERANCE
        joints = m["q"][7:]
        assert np.all(joints >= setup.lower - 0.05) and np.all(joints <= setup.upper + 0.05)
        assert np.all(np.abs(m["tau_measured"]) <= setup.torque_limit * (1 + 1e-9))


def _at_rest(peer: Peer, n: int, timeout: float = 10.0) -> list[Received]:
    """The next ``n`` states in which the robot is still and not accelerating (by its own
    velocities and their central differences)."""
    dt = peer.setup.period_ns * 1e-9
    found: list[Received] = []
    deadline = time.monotonic() + timeout
    while len(found) < n and time.monotonic() < deadline:
        got = peer.wait_states(10)
        for before, st, after in zip(got[:-2], got[1:-1], got[2:], strict=True):
            if after.stamp - before.stamp != 2 * peer.setup.period_ns:
                continue
            v = st.msg["v"]
            accel = (after.msg["v"][:3] - before.msg["v"][:3]) / (2 * dt)
            if (
                np.linalg.norm(v[:6]) < STILL
                and np.max(np.abs(v[6:])) < STILL
                and np.linalg.norm(accel) < STILL_ACCELERATION
            ):
                found.append(st)
    assert len(found) >= n, f"the robot held by a PD was at rest in {len(found)} states only"
    return found[:n]


def test_imu_reads_gravity_in_the_base_frame_at_rest(realtime: Peer, setup: Setup) -> None:
    # Held still: the specific force is R^T (0, 0, +g) with R from the x y z w quaternion.
    _ensure_running(realtime)
    states = _at_rest(realtime, int(0.25 * setup.cfg["rates"]["control_hz"]))
    up = np.array([0.0, 0.0, GRAVITY])
    for st in states:
        force = st.msg["imu_linear_acceleration"]
        expected = _rotation_xyzw(st.msg["imu_orientation"]).T @ up
        cos = force @ expected / (np.linalg.norm(force) * GRAVITY)
        assert math.degrees(math.acos(np.clip(cos, -1.0, 1.0))) < 3.0, (force, expected)
        assert abs(np.linalg.norm(force) / GRAVITY - 1.0) < 0.05, force
        assert np.linalg.norm(st.msg["imu_angular_velocity"]) < STILL


def test_commands_follow_the_drive_law(realtime: Peer, setup: Setup) -> None:
    _ensure_running(realtime)
    tau = np.zeros(setup.nj)
    tau[setup.j] = 0.05 * setup.torque_limit  # the feed-forward term counts too
    realtime.policy = hold_policy(setup, realtime.hold_target, tau)
    states = realtime.wait_states(100)
    realtime.policy = hold_policy(setup, realtime.hold_target)
    residual = _law_residual(realtime, states)
    assert len(residual) > 50, "too few states answered by one steady command"
    # tau_measured is measured a little before or after q and v: a small slack.
    assert np.median(residual) < 0.01 * setup.torque_limit, residual
    assert np.percentile(residual, 90) < 0.05 * setup.torque_limit, residual


def test_a_torque_moves_its_joint_in_its_direction(realtime: Peer, setup: Setup) -> None:
    _ensure_running(realtime)
    j, target = setup.j, realtime.hold_target
    dtau = 0.1 * setup.torque_limit
    window = int(0.4 * setup.cfg["rates"]["control_hz"])
    early = max(2, window // 8)  # the first 50 ms: the joint accelerates
    scale = dtau / setup.kp  # the static deflection the PD alone would give [rad]
    for sign in (1.0, -1.0):
        # Zero feed-forward, then the torque: compare each with the window before it.
        runs = []
        for tau_j in (0.0, sign * dtau):
            tau = np.zeros(setup.nj)
            tau[j] = tau_j
            realtime.policy = hold_policy(setup, target, tau)
            got = realtime.wait_states(window)
            runs.append(
                (
                    np.array([s.msg["v"][6 + j] for s in got]),
                    np.array([s.msg["q"][7 + j] for s in got]),
                )
            )
        (v0, q0), (v1, q1) = runs
        dv = v1[:early].mean() - v0[-early:].mean()
        dq = q1[window // 2 :].mean() - q0[window // 2 :].mean()
        name = f"{setup.joint}, {sign * dtau:+g} N m"
        assert sign * dv > 0, f"{name}: velocity changed by {dv:+.4f} rad/s"
        assert sign * dq > 0.1 * scale, (
            f"{name}: moved {dq:+.4f} rad (PD alone {sign * scale:+.4f})"
        )
    realtime.policy = hold_policy(setup, target)


def test_torque_is_clamped_to_the_limit(realtime: Peer, setup: Setup) -> None:
    j, limit = setup.j, setup.torque_limit
    tau = np.zeros(setup.nj)
    tau[j] = 3.0 * limit
    for _attempt in range(3):
        _ensure_running(realtime)
        pulse = hold_policy(setup, realtime.hold_target, tau)
        start = len(realtime.states)
        realtime.policy = None
        for _ in range(2):  # two control periods at 3 x the limit, then hold again
            realtime.answer(realtime.wait_states(1)[0].msg, pulse)
        realtime.policy = hold_policy(setup, realtime.hold_target)
        realtime.wait_states(40)
        with realtime.cond:
            after = realtime.states[start:]
        peak = max(s.msg["tau_measured"][j] for s in after)
        if peak > 0.5 * limit:
            break
        # The peer answered too late (a loaded machine) and the pulse went stale: again.
    assert peak == pytest.approx(limit, rel=0.01), peak
    worst = max(np.max(np.abs(s.msg["tau_measured"])) for s in after)
    assert worst <= limit * (1 + 1e-9)


def _safe_mode_onset(
    peer: Peer, hold: list[Received], states: list[Received], last_valid: dict
) -> tuple[Received, float]:
    """The first of ``states`` whose torques no longer follow the last valid command.

    "No longer" is relative to how well they followed it while it was fresh (``hold``),
    so measurement noise of a real drive does not count as a switch. Returns the state
    and the residual threshold [N m].
    """
    limit = peer.setup.torque_limit
    fresh = _law_residual(peer, hold)
    noise = float(np.median(fresh)) if len(fresh) else 0.0
    threshold = max(10.0 * noise, 0.005 * limit)
    for st in states:
        m = st.msg
        law = drive_law(last_valid, m["q"][7:], m["v"][6:], limit)
        if np.max(np.abs(m["tau_measured"] - law)) > threshold:
            return st, threshold
    pytest.fail(f"the torques kept following the last valid command (threshold {threshold})")


def _dissipative(states: list[Received], setup: Setup) -> None:
    """Safe mode is joint damping: measured torques never push the joints."""
    for st in states:
        power = st.msg["tau_measured"] @ st.msg["v"][6:]
        assert power <= 0.01 * setup.torque_limit, (st.stamp, power)


def _check_safe_mode(
    peer: Peer, setup: Setup, hold: list[Received], start: int, last_valid: dict
) -> None:
    status = peer.wait_status(lambda s: s["state"] == "safe_mode", timeout=5.0)
    assert status["service"] == peer.service
    assert peer.proc.poll() is None, peer.exit_info()
    peer.wait_states(20)  # it keeps publishing
    with peer.cond:
        states = peer.states[start:]
        last_stamp = max(s.input_stamp for s in peer.sent if s.fields is last_valid)
    later = [s for s in states if s.stamp > last_stamp]
    onset, threshold = _safe_mode_onset(peer, hold, later, last_valid)
    load = max(float(np.max(np.abs(s.msg["tau_measured"]))) for s in hold)
    if load > 5.0 * threshold:
        # The held command goes stale after timeouts.command (robot time since the state
        # it answered); the first damped state is at most a few periods later.
        age = onset.stamp - last_stamp
        assert setup.timeout_ns <= age <= setup.timeout_ns + 4 * setup.period_ns, age / 1e6
    else:  # joints that carry no load hold still with damping too: nothing to time
        warnings.warn(f"joint torques {load:.3g} N m: safe-mode onset not timed", stacklevel=1)
    _dissipative([s for s in states if s.stamp > onset.stamp], setup)


def test_nan_commands_are_never_applied_and_end_in_safe_mode(realtime: Peer, setup: Setup) -> None:
    _ensure_running(realtime)
    last_valid = realtime.policy(None)[1]
    hold = realtime.wait_states(20)
    start = len(realtime.states)
    realtime.policy = nan_policy(setup)
    _check_safe_mode(realtime, setup, hold, start, last_valid)
    with realtime.cond:
        n_nan = sum(1 for s in realtime.sent if s.label == "nan")
    status = realtime.wait_status(lambda s: True)
    assert status["rejected"].get("robot/command", 0) >= min(n_nan, 1), status["rejected"]
    # Valid commands again: running, and the drive law holds.
    _ensure_running(realtime)
    residual = _law_residual(realtime, realtime.wait_states(40))
    assert len(residual) > 20 and np.median(residual) < 0.01 * setup.torque_limit


def test_a_stale_command_ends_in_safe_mode_and_recovers(realtime: Peer, setup: Setup) -> None:
    _ensure_running(realtime)
    last_valid = realtime.policy(None)[1]
    hold = realtime.wait_states(20)
    start = len(realtime.states)
    realtime.policy = None  # stop sending
    _check_safe_mode(realtime, setup, hold, start, last_valid)
    status = realtime.wait_status(lambda s: s["state"] == "safe_mode")
    assert status["note"], "safe mode without a reason on the status"
    _ensure_running(realtime)
    residual = _law_residual(realtime, realtime.wait_states(40))
    assert len(residual) > 20 and np.median(residual) < 0.01 * setup.torque_limit


def _log3(rotation: np.ndarray) -> np.ndarray:
    """Rotation vector of a rotation matrix."""
    angle = math.acos(np.clip((np.trace(rotation) - 1.0) / 2.0, -1.0, 1.0))
    axis = 0.5 * np.array(
        [
            rotation[2, 1] - rotation[1, 2],
            rotation[0, 2] - rotation[2, 0],
            rotation[1, 0] - rotation[0, 1],
        ]
    )
    return axis if angle < 1e-9 else axis * angle / math.sin(angle)


def test_velocities_are_the_derivatives_of_the_positions_in_their_frames(
    realtime: Peer, setup: Setup
) -> None:
    """v in BASE frame, quaternion x y z w: finite differences of q over all states so far
    (the falls into safe mode above made the robot move)."""
    with realtime.cond:
        states = list(realtime.states)
    dt = setup.period_ns * 1e-9
    errors: dict[str, list[float]] = {"base linear": [], "base angular": [], "gyro": []}
    errors["joints"] = []
    for a, b in zip(states[:-1], states[1:], strict=True):
        if b.stamp - a.stamp != setup.period_ns:
            continue
        qa, qb, va, vb = a.msg["q"], b.msg["q"], a.msg["v"], b.msg["v"]
        ra, rb = _rotation_xyzw(qa[3:7]), _rotation_xyzw(qb[3:7])
        turn = _log3(ra.T @ rb) / dt
        pairs = {
            # Trapezoid rule: the mean of the two velocities, each rotated to the world.
            "base linear": ((qb[:3] - qa[:3]) / dt, (ra @ va[:3] + rb @ vb[:3]) / 2),
            "base angular": (turn, (va[3:6] + vb[3:6]) / 2),
            "gyro": (turn, (a.msg["imu_angular_velocity"] + b.msg["imu_angular_velocity"]) / 2),
            "joints": ((qb[7:] - qa[7:]) / dt, (va[6:] + vb[6:]) / 2),
        }
        for key, (fd, mean) in pairs.items():
            size = np.linalg.norm(fd)
            if size > MOVING:
                errors[key].append(float(np.linalg.norm(fd - mean) / size))
    moved = {key: np.asarray(e) for key, e in errors.items() if len(e) >= 20}
    if not moved:
        pytest.skip("nothing moved: the frame checks need motion")
    for key, err in moved.items():
        # The median ignores the few periods with an impact (a step in velocity).
        assert np.median(err) < 0.05, f"{key}: median relative error {np.median(err):.3f}"


def _garbage(setup: Setup, stamp: int) -> list[bytes]:
    """Payloads a robot/command subscriber must reject, one reason each."""
    header = make_header("robot_command", stamp, 0, stamp)

    def packed(msg: dict) -> bytes:
        return msgpack.packb(msg, use_bin_type=True)

    def arr(n: int) -> dict:
        return {"dtype": "<f8", "shape": [n], "data": np.zeros(n).tobytes()}

    return [
        b"\xc1 not msgpack",
        packed([1, 2, 3]),
        packed({"tau": arr(setup.nj)}),  # no header
        packed({"header": {**header, "type": "robot_state"}, "tau": arr(setup.nj)}),
        packed({"header": {**header, "version": 999}, "tau": arr(setup.nj)}),
        packed({"header": header, "tau": arr(setup.nj - 1)}),  # wrong shape
        packed({"header": header, "tau": arr(setup.nj), "kp": arr(setup.nj + 1)}),
        packed({"header": header, "tau": {"dtype": "<f8", "shape": [setup.nj], "data": b"x"}}),
        packed({"header": header, "tau": arr(setup.nj), "torque": 1.0}),  # unknown field
        packed({"header": header}),  # no tau
    ]


def test_garbage_commands_are_counted_and_change_nothing(realtime: Peer, setup: Setup) -> None:
    _ensure_running(realtime)
    # Two heartbeats, so the count covers everything sent before.
    first = realtime.wait_status(lambda s: True)
    before = realtime.wait_status(lambda s: s["header"]["seq"] > first["header"]["seq"])
    count = before["rejected"].get("robot/command", 0)
    payloads = _garbage(setup, realtime.latest_state()["header"]["stamp"])
    start = len(realtime.states)
    for payload in payloads:
        realtime.send_raw(payload)
    want = count + len(payloads)
    after = realtime.wait_status(lambda s: s["rejected"].get("robot/command", 0) >= want)
    assert after["rejected"]["robot/command"] == want
    realtime.wait_states(20)
    with realtime.cond:
        states = realtime.states[start:]
    # The valid command stream around them was applied as before.
    residual = _law_residual(realtime, states)
    assert np.median(residual) < 0.01 * setup.torque_limit


def _command_payload(setup: Setup, answers: int, seq: int, **fields: np.ndarray) -> bytes:
    msg = {"header": make_header("robot_command", answers, seq, answers), **fields}
    return encode("robot_command", msg, {"nj": setup.nj})


def _refusals(status: dict) -> dict[str, int]:
    return {k: v for k, v in status["rejected"].items() if k.startswith("robot/command:")}


def test_commands_the_contract_refuses_are_counted_and_never_applied(
    realtime: Peer, setup: Setup
) -> None:
    # Valid-looking commands that a backend must refuse: answering a state it has not
    # published (one far ahead, as an attacker would, to stay fresh forever), gains beyond
    # the robot's range, torques beyond the refusal bound. Each is counted by reason.
    _ensure_running(realtime)
    first = realtime.wait_status(lambda s: True)
    before = realtime.wait_status(lambda s: s["header"]["seq"] > first["header"]["seq"])
    now = realtime.latest_state()["header"]["stamp"]
    zero = np.zeros(setup.nj)
    big = np.full(setup.nj, 1e6)
    bad = {
        "ahead_of_robot_time": [
            _command_payload(setup, now + 10**9, 1, tau=zero),
            _command_payload(setup, 2**62, 2, tau=zero),
        ],
        "gain_range": [_command_payload(setup, now, 3, tau=zero, q_des=zero, kp=big, kd=zero)],
        "torque_range": [_command_payload(setup, now, 4, tau=big)],
    }
    start = len(realtime.states)
    for payloads in bad.values():
        for payload in payloads:
            realtime.send_raw(payload)
    want = {
        f"robot/command:{r}": _refusals(before).get(f"robot/command:{r}", 0) + len(p)
        for r, p in bad.items()
    }
    after = realtime.wait_status(
        lambda s: all(_refusals(s).get(k, 0) >= n for k, n in want.items())
    )
    assert {k: _refusals(after)[k] for k in want} == want
    realtime.wait_states(20)
    with realtime.cond:
        states = realtime.states[start:]
    residual = _law_residual(realtime, states)  # the valid hold stream kept driving
    assert np.median(residual) < 0.01 * setup.torque_limit
    # The far-future command cannot keep the robot out of safe mode: stop the valid ones.
    last_valid = realtime.policy(None)[1]
    hold = realtime.wait_states(20)
    start = len(realtime.states)
    realtime.policy = None
    _check_safe_mode(realtime, setup, hold, start, last_valid)


def test_status_and_clean_shutdown(realtime: Peer, setup: Setup) -> None:
    status = realtime.wait_status(lambda s: True)
    assert status["service"] == realtime.service
    assert status["_key"] == f"{realtime.service}/status"
    assert status["mode"] == "realtime" and status["alive"]
    assert isinstance(status["deadline_misses"], int)
    code, out = stop(realtime)
    assert code == 0, out
    with realtime.cond:
        finals = [s for s in realtime.statuses if not s["alive"]]
        n_states = len(realtime.states)
    assert finals, "no final status (alive = false) before exit"
    # Every state it counted reached the peer (reliable delivery, nothing lost).
    assert finals[-1]["published"]["robot/state"] == n_states
