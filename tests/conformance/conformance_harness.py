"""Harness of the robot-backend conformance suite: a backend process and a test peer.

The backend is checked through the bus alone (docs/hardware.md). Choose it with
environment variables:

- ``SBIP_CONFORMANCE_BACKEND``: the name given to ``sbip service NAME`` (default
  ``mujoco``, the emulator; ``sim`` is the same program). A hardware adapter registers
  an ``sbip.backends`` entry point and is checked by its name.
- ``SBIP_CONFORMANCE_COMMAND``: a program to run instead of ``sbip service NAME``
  (an adapter that is not a Python entry point); it gets the same flags.
- ``SBIP_CONFORMANCE_ROBOT``: robot config (default ``anymal_c``).
- ``SBIP_CONFORMANCE_ARGS``: extra flags for the backend and for the config the suite
  resolves, e.g. ``--config my_robot.toml`` (default ``--terrain rigid --incline-deg 10``
  for the emulator, none otherwise). The joint PD of the hold command is
  ``sim.hold_kp`` and ``sim.hold_kd`` of that config.
- ``SBIP_CONFORMANCE_JOINT``: joint that the torque tests drive (default: the first
  knee, ``*_KFE``, else the first joint).
- ``SBIP_CONFORMANCE_LOCKSTEP``: ``1`` to also check lockstep mode (default ``1`` for
  the emulator, ``0`` for other backends: hardware has no lockstep).

On hardware, hang the robot in a harness: the suite holds the joints with a PD and
adds torques of 10 % of ``robot.torque_limit``, briefly the full limit, and lets the
drives fall into damping.
"""

from __future__ import annotations

import argparse
import os
import queue
import shlex
import signal
import subprocess
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import msgpack
import numpy as np
import pytest

from sbip.cli.args import add_common_args, config_from_args
from sbip.model.robot_model import build_robot_model
from sbip.runtime.bus import Bus, BusSettings
from sbip.runtime.messages import MessageError, decode, encode, make_header
from sbip.runtime.node import seconds_to_ns
from sbip.testing import free_port_block, sbip_cmd

EMULATOR_NAMES = ("mujoco", "sim")
PEER_NAME = "conformance"  # the test peer's liveliness name (the backend waits for it)


@dataclass(frozen=True)
class Setup:
    """What the suite runs and the configuration it checks against."""

    backend: str
    robot: str
    flags: tuple[str, ...]
    cfg: dict[str, Any]
    joint_names: tuple[str, ...]
    nq: int
    nv: int
    lower: np.ndarray  # joint position limits [rad]
    upper: np.ndarray
    joint: str  # joint driven by the torque tests
    lockstep: bool

    @property
    def nj(self) -> int:
        return len(self.joint_names)

    @property
    def j(self) -> int:
        return self.joint_names.index(self.joint)

    @property
    def period_ns(self) -> int:
        return seconds_to_ns(1.0 / float(self.cfg["rates"]["control_hz"]))

    @property
    def torque_limit(self) -> float:
        return float(self.cfg["robot"]["torque_limit"])

    @property
    def timeout_ns(self) -> int:
        return seconds_to_ns(float(self.cfg["timeouts"]["command"]))

    @property
    def kp(self) -> float:
        return float(self.cfg["sim"]["hold_kp"])

    @property
    def kd(self) -> float:
        return float(self.cfg["sim"]["hold_kd"])


def load_setup() -> Setup:
    """The backend, robot and configuration that the environment selects."""
    backend = os.environ.get("SBIP_CONFORMANCE_BACKEND", "mujoco")
    robot = os.environ.get("SBIP_CONFORMANCE_ROBOT", "anymal_c")
    # An incline tilts the base, so that the frame checks tell base from world.
    default_args = "--terrain rigid --incline-deg 10" if backend in EMULATOR_NAMES else ""
    flags = tuple(shlex.split(os.environ.get("SBIP_CONFORMANCE_ARGS", default_args)))
    parser = argparse.ArgumentParser()
    add_common_args(parser)
    args, _ = parser.parse_known_args(["--robot", robot, *flags])
    cfg = config_from_args(args)
    rm = build_robot_model(cfg["robot"])
    names = tuple(rm.joint_names)
    lower = np.asarray(rm.model.lowerPositionLimit[7:], dtype=float)
    upper = np.asarray(rm.model.upperPositionLimit[7:], dtype=float)
    knees = [n for n in names if n.endswith("KFE")]
    joint = os.environ.get("SBIP_CONFORMANCE_JOINT", knees[0] if knees else names[0])
    if joint not in names:
        raise pytest.UsageError(f"SBIP_CONFORMANCE_JOINT={joint!r}; joints: {', '.join(names)}")
    lockstep = os.environ.get(
        "SBIP_CONFORMANCE_LOCKSTEP", "1" if backend in EMULATOR_NAMES else "0"
    ) not in ("0", "", "false", "no")
    return Setup(
        backend, robot, flags, cfg, names, rm.model.nq, rm.model.nv, lower, upper, joint, lockstep
    )


@dataclass
class Received:
    """One decoded state and when it arrived (wall, ns)."""

    msg: dict[str, Any]
    t_recv: int

    @property
    def stamp(self) -> int:
        return self.msg["header"]["stamp"]


@dataclass
class Sent:
    """What the peer sent in answer to the state at ``input_stamp``."""

    input_stamp: int
    label: str
    fields: dict[str, np.ndarray] | None
    t_send: int


# A policy maps the state to answer to (label, fields or raw payload), or None: send nothing.
Policy = Callable[[dict[str, Any]], tuple[str, dict | bytes] | None]


@dataclass
class Peer:
    """The test peer: records states and statuses, answers states with its policy."""

    setup: Setup
    namespace: str
    base_port: int
    proc: subprocess.Popen | None = None
    service: str | None = None
    states: list[Received] = field(default_factory=list)
    statuses: list[dict] = field(default_factory=list)
    sent: list[Sent] = field(default_factory=list)
    bad_states: list[str] = field(default_factory=list)
    bad_payloads_sent: int = 0
    hold_target: np.ndarray | None = None  # joint positions the peer holds now
    stand_target: np.ndarray | None = None  # the first pose, the tests return to it

    def __post_init__(self) -> None:
        self.lock = threading.Lock()
        self.cond = threading.Condition(self.lock)
        self.policy: Policy | None = None
        self._inbox: queue.Queue = queue.Queue()
        self._stop = threading.Event()
        self._seq = 0
        dims = {"nj": self.setup.nj, "nq": self.setup.nq, "nv": self.setup.nv}
        self._dims = dims
        # The backend listens on the sim endpoint (a named adapter outside the stack's
        # service list listens nowhere and connects to all): listen on the wbc one.
        listen = (f"tcp/127.0.0.1:{self.base_port + 3}",)
        connect = (f"tcp/127.0.0.1:{self.base_port}",)
        self.bus = Bus(BusSettings(self.namespace, listen, connect), PEER_NAME)
        self.bus.subscribe("robot/state", self._on_state)
        self.bus.subscribe("*/status", self._on_status)
        self.bus.announce()
        self._thread = threading.Thread(target=self._answer_loop, daemon=True)
        self._thread.start()

    # ---- receiving ------------------------------------------------------------------
    def _on_state(self, rel: str, payload: bytes, t_recv: int) -> None:
        try:
            msg = decode("robot_state", payload, self._dims)
        except MessageError as exc:
            with self.cond:
                self.bad_states.append(str(exc))
            return
        with self.cond:
            self.states.append(Received(msg, t_recv))
            self.cond.notify_all()
        self._inbox.put(msg)

    def _on_status(self, rel: str, payload: bytes, t_recv: int) -> None:
        if rel.split("/")[0] == PEER_NAME:
            return
        msg = decode("status", payload)
        msg["_key"], msg["_recv_ns"] = rel, t_recv
        with self.cond:
            self.statuses.append(msg)
            self.cond.notify_all()

    # ---- answering ------------------------------------------------------------------
    def _answer_loop(self) -> None:
        while not self._stop.is_set():
            try:
                state = self._inbox.get(timeout=0.05)
            except queue.Empty:
                continue
            while not self._inbox.empty():  # answer the newest state only (realtime)
                state = self._inbox.get_nowait()
            policy = self.policy
            if policy is not None:
                self.answer(state, policy)

    def answer(self, state: dict, policy: Policy) -> None:
        """Send the policy's answer to ``state`` (input_stamp = its stamp)."""
        out = policy(state)
        if out is None:
            return
        label, body = out
        stamp = state["header"]["stamp"]
        self._seq += 1
        if isinstance(body, bytes):
            payload, fields = body, None
        else:
            msg = {"header": make_header("robot_command", stamp, self._seq, stamp), **body}
            payload, fields = encode("robot_command", msg, {"nj": self.setup.nj}), body
        t_send = time.time_ns()  # before publishing: an answer cannot precede it
        self.bus.publish("robot/command", payload)
        with self.cond:
            self.sent.append(Sent(stamp, label, fields, t_send))

    def send_raw(self, payload: bytes) -> None:
        """Publish a bad payload on robot/command (counted in ``bad_payloads_sent``)."""
        self.bus.publish("robot/command", payload)
        with self.cond:
            self.bad_payloads_sent += 1

    # ---- waiting --------------------------------------------------------------------
    def wait_states(
        self, n: int, timeout: float = 30.0, start: int | None = None
    ) -> list[Received]:
        """Block until ``n`` more states (than now, or than ``start``) arrived; return them."""
        with self.cond:
            start = len(self.states) if start is None else start
            ok = self.cond.wait_for(lambda: len(self.states) >= start + n, timeout)
            got = self.states[start:]
        assert ok, f"only {len(got)} of {n} states within {timeout} s; {self.exit_info()}"
        return got[:n]

    def wait_status(self, pred: Callable[[dict], bool], timeout: float = 5.0) -> dict:
        """The first status (from now on) that satisfies ``pred``."""
        with self.cond:
            start = len(self.statuses)

            def found() -> dict | None:
                return next((s for s in self.statuses[start:] if pred(s)), None)

            self.cond.wait_for(lambda: found() is not None, timeout)
            hit = found()
            seen = [(s["state"], s["note"]) for s in self.statuses[start:]]
        assert hit is not None, f"no such status within {timeout} s; seen {seen}"
        return hit

    def latest_state(self) -> dict:
        with self.cond:
            return self.states[-1].msg

    def exit_info(self) -> str:
        if self.proc is None or self.proc.poll() is None:
            return "backend running"
        return f"backend exited with {self.proc.returncode}"

    @property
    def closed(self) -> bool:
        return self._stop.is_set()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.bus.close()


def hold_policy(setup: Setup, q_des: np.ndarray, tau: np.ndarray | None = None) -> Policy:
    """Joint PD on ``q_des`` with feed-forward ``tau`` (default 0): a valid command."""
    fields = {
        "tau": np.zeros(setup.nj) if tau is None else np.asarray(tau, dtype=float).copy(),
        "q_des": np.asarray(q_des, dtype=float).copy(),
        "v_des": np.zeros(setup.nj),
        "kp": np.full(setup.nj, setup.kp),
        "kd": np.full(setup.nj, setup.kd),
    }
    return lambda state: ("hold", fields)


def nan_payload(stamp: int, seq: int, nj: int) -> bytes:
    """A command with NaN torques, packed by hand (``encode`` refuses to build one)."""
    header = make_header("robot_command", stamp, seq, stamp)
    nan = np.full(nj, np.nan)
    return msgpack.packb(
        {"header": header, "tau": {"dtype": "<f8", "shape": [nj], "data": nan.tobytes()}},
        use_bin_type=True,
    )


def nan_policy(setup: Setup) -> Policy:
    return lambda state: (
        "nan",
        nan_payload(state["header"]["stamp"], state["header"]["seq"], setup.nj),
    )


def drive_law(fields: dict, q: np.ndarray, v: np.ndarray, limit: float) -> np.ndarray:
    """Torque the contract says the drives apply: tau + kp (q_des - q) + kd (v_des - v),
    clamped to the torque limit."""
    tau = (
        fields["tau"] + fields["kp"] * (fields["q_des"] - q) + fields["kd"] * (fields["v_des"] - v)
    )
    return np.clip(tau, -limit, limit)


def start_backend(setup: Setup, base_port: int, namespace: str, *flags: str) -> subprocess.Popen:
    """``sbip service BACKEND`` (or ``SBIP_CONFORMANCE_COMMAND``) with the suite's flags."""
    program = shlex.split(os.environ.get("SBIP_CONFORMANCE_COMMAND", ""))
    cmd = (program or sbip_cmd("service", setup.backend)) + [
        "--robot",
        setup.robot,
        *setup.flags,
        "--namespace",
        namespace,
        "--base-port",
        str(base_port),
        "--wait-for",
        PEER_NAME,
        *flags,
    ]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env
    )


def connect(setup: Setup, mode: str, *flags: str, policy: Policy | None = None) -> Peer:
    """Start the backend in ``mode`` and a peer answering with ``policy``; wait for the
    backend's liveliness token."""
    base_port = free_port_block()
    namespace = f"conformance_{mode}_{os.getpid()}_{base_port}"
    peer = Peer(setup, namespace, base_port)
    peer.policy = policy
    peer.proc = start_backend(setup, base_port, namespace, "--mode", mode, *flags)
    deadline = time.monotonic() + 60.0
    while time.monotonic() < deadline and peer.proc.poll() is None:
        others = [n for n in peer.bus.alive_services() if n != PEER_NAME]
        if others:
            assert len(others) == 1, f"several backends in one namespace: {others}"
            peer.service = others[0]
            return peer
        time.sleep(0.1)
    out = peer.proc.stdout.read() if peer.proc.poll() is not None else ""
    stop(peer)
    pytest.fail(f"backend {setup.backend!r} did not come up ({peer.exit_info()}): {out}")


def stop(peer: Peer, timeout: float = 15.0, exit_by_itself: float = 0.0) -> tuple[int | None, str]:
    """SIGINT the backend (after ``exit_by_itself`` [s] for it to end on its own) and close
    the peer; return (exit code, output)."""
    out = ""
    if peer.proc is not None:
        try:
            # A signal that lands while the process is already closing can hang the shared
            # ServiceNode (see docs/hardware.md): do not send one to a process that ends.
            peer.proc.wait(timeout=exit_by_itself)
        except subprocess.TimeoutExpired:
            peer.proc.send_signal(signal.SIGINT)
        try:
            out, _ = peer.proc.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            peer.proc.kill()
            out, _ = peer.proc.communicate()
    time.sleep(0.3)  # the final status
    peer.close()
    return (None if peer.proc is None else peer.proc.returncode), out
