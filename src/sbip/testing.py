"""Helpers for tests that start real processes (used by every service's tests)."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

# Re-exported: production code takes them from sbip.runtime.processes, never from this module.
from sbip.runtime.processes import free_port_block, sbip_cmd  # noqa: F401


def run_sbip(
    *args: str, timeout: float = 600, cwd: str | None = None
) -> subprocess.CompletedProcess:
    """Run ``sbip`` to completion, capturing its output."""
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.run(
        sbip_cmd(*args), capture_output=True, text=True, timeout=timeout, env=env, cwd=cwd
    )


class ByStamp:
    """A bus callback that keeps decoded messages of one type by their header stamp.

    Example:
        >>> got = ByStamp("robot_command")
        >>> bus.subscribe("robot/command", got)        # doctest: +SKIP
        >>> got.wait(40, timeout=60.0)                 # doctest: +SKIP
    """

    def __init__(self, msg_type: str) -> None:
        import threading

        self.msg_type = msg_type
        self.messages: dict[int, dict] = {}
        self._cond = threading.Condition()

    def __call__(self, key: str, payload: bytes, t_recv: int) -> None:
        from sbip.runtime.messages import decode

        msg = decode(self.msg_type, payload)
        with self._cond:
            self.messages[msg["header"]["stamp"]] = msg
            self._cond.notify_all()

    def wait(self, n: int, timeout: float) -> int:
        """Block until ``n`` messages arrived or ``timeout`` [s]; return how many did."""
        import time

        deadline = time.monotonic() + timeout
        with self._cond:
            while len(self.messages) < n and time.monotonic() < deadline:
                self._cond.wait(0.5)
            return len(self.messages)

    def __getitem__(self, stamp: int) -> dict:
        return self.messages[stamp]

    def __len__(self) -> int:
        return len(self.messages)


def stop_process(proc: subprocess.Popen, timeout: float = 20.0) -> str:
    """SIGINT a service started with captured output; kill it if it does not stop.

    Returns its combined output.
    """
    import signal

    proc.send_signal(signal.SIGINT)
    try:
        out, _ = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate()
    return out or ""


def standing_state_payload(stamp: int, n_joints: int = 12, robot: str = "anymal_c") -> bytes:
    """An encoded ``robot_state`` at ``stamp`` [ns]: base at the origin, level, at rest."""
    import numpy as np

    from sbip.runtime.messages import encode, make_header

    return encode(
        "robot_state",
        {
            "header": make_header("robot_state", stamp, stamp // 5_000_000),
            "robot": robot,
            "q": np.r_[np.zeros(6), 1.0, np.zeros(n_joints)],
            "v": np.zeros(6 + n_joints),
            "imu_angular_velocity": np.zeros(3),
            "imu_linear_acceleration": np.array([0.0, 0.0, 9.81]),
            "imu_orientation": np.array([0.0, 0.0, 0.0, 1.0]),
            "tau_measured": np.zeros(n_joints),
        },
    )


def cmd_vel_payload(seq: int, vx: float = 0.1) -> bytes:
    """An encoded ``cmd_vel`` stamped ``seq`` microseconds, sequence ``seq``."""
    from sbip.runtime.messages import encode, make_header

    return encode(
        "cmd_vel",
        {"header": make_header("cmd_vel", seq * 1000, seq), "vx": vx, "vy": 0.0, "yaw_rate": 0.0},
    )


def wait_alive(bus, name: str, timeout: float = 15.0) -> None:
    """Assert that service ``name``'s liveliness token shows up on ``bus`` in time."""
    assert bus.wait_for_peers([name], timeout), f"{name} never came up"


def start_recorder(tmp_path, base_port: int, ns: str = "sbip", *flags: str):
    """A recorder process recording ``ns`` to ``tmp_path/rec.mcap`` (more ``flags`` for
    ``sbip service recorder``): (process, path)."""
    path = tmp_path / "rec.mcap"
    proc = subprocess.Popen(
        sbip_cmd(
            "service",
            "recorder",
            "--record",
            str(path),
            "--base-port",
            str(base_port),
            "--namespace",
            ns,
            *flags,
        ),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    return proc, path


def start_stack(path, base_port: int, *flags: str) -> subprocess.Popen:
    """``sbip up`` recording to ``path`` on ``base_port``, output captured (text)."""
    return subprocess.Popen(
        sbip_cmd("up", "--record", str(path), "--base-port", str(base_port), "--no-kpi", *flags),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def wait_recorded_states(path, n: int, timeout: float = 120.0) -> None:
    """Block until the recording being written holds ``n`` robot/state messages."""
    import time

    from sbip.recording.mcap_io import RecordingError, read_messages

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            if path.is_file() and sum(1 for m in read_messages(path, {"robot/state"})) >= n:
                return
        except RecordingError:
            pass  # not even the magic written yet
        time.sleep(0.2)
    raise AssertionError(f"fewer than {n} states recorded in {timeout} s")


def kill_matching(pattern: str) -> int:
    """SIGKILL every process whose command line matches ``pattern``; the time [ns]."""
    import time

    pids = subprocess.run(["pgrep", "-f", pattern], capture_output=True, text=True).stdout.split()
    assert pids, f"no process matches {pattern!r}"
    for pid in pids:
        subprocess.run(["kill", "-9", pid], check=True)
    return time.time_ns()


def decoded_messages(path, key: str) -> list[tuple[int, dict]]:
    """(log time, decoded message) of every valid message of ``key`` in a recording."""
    from sbip.recording.mcap_io import read_messages
    from sbip.runtime.messages import MessageError

    out = []
    for m in read_messages(path, {key}):
        try:
            out.append((m.log_time, m.decode()))
        except MessageError:
            pass
    return out


def rewrite_without(
    src: Path,
    dst: Path,
    topics: set[str],
    metadata: set[str] = frozenset(),
    config: dict | None = None,
    keep=None,
) -> None:
    """Copy an MCAP file without the channels ``topics`` and the metadata ``metadata`` (what
    a recording without, e.g., ``sim/truth`` would hold), with the mcap library;
    ``config``: record this configuration instead of the recorded one; ``keep(topic,
    stamp)``: False drops that message."""
    import json

    from mcap.reader import make_reader
    from mcap.writer import Writer

    with Path(src).open("rb") as fi, Path(dst).open("wb") as fo:
        reader = make_reader(fi)
        summary = reader.get_summary()
        writer = Writer(fo)
        header = reader.get_header()
        writer.start(header.profile, header.library)
        schema_ids: dict[int, int] = {}
        channel_ids: dict[int, int] = {}
        for channel in summary.channels.values():
            if channel.topic in topics:
                continue
            schema = summary.schemas.get(channel.schema_id)
            if channel.schema_id not in schema_ids:
                schema_ids[channel.schema_id] = (
                    writer.register_schema(schema.name, schema.encoding, schema.data)
                    if schema
                    else 0
                )
            channel_ids[channel.id] = writer.register_channel(
                channel.topic,
                channel.message_encoding,
                schema_ids[channel.schema_id],
                channel.metadata,
            )
        for _, channel, message in reader.iter_messages(log_time_order=False):
            if channel.id in channel_ids and (
                keep is None or keep(channel.topic, message.publish_time)
            ):
                writer.add_message(
                    channel_ids[channel.id],
                    message.log_time,
                    message.data,
                    message.publish_time,
                    message.sequence,
                )
        for record in reader.iter_metadata():
            if record.name == "config" and config is not None:
                writer.add_metadata("config", {**record.metadata, "json": json.dumps(config)})
            elif record.name not in metadata:
                writer.add_metadata(record.name, record.metadata)
        writer.finish()
