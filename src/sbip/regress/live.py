"""``sbip regress --live``: the service as a real process against ``sbip replay`` of its
recorded inputs, compared with the recorded outputs."""

from __future__ import annotations

import os
import subprocess
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import tomli_w

from sbip.config.layers import deep_merge
from sbip.regress.config import Tolerances, recording_config
from sbip.regress.offline import STATE_KEY, RegressTarget, _Stream, load_target, read_recording
from sbip.regress.result import Comparer, RegressResult
from sbip.runtime.due import seconds_to_ns
from sbip.runtime.messages import MessageError, decode, type_for_key


@dataclass
class _LiveRun:
    """What the steps of one ``run_live`` share: the service's target, the recording's
    ticks and outputs, the private bus and what the service published there."""

    path: str | Path
    service: str
    cfg: dict[str, Any]
    target: RegressTarget
    tick_stamps: list[int]
    streams: dict[str, _Stream]
    base_port: int
    namespace: str
    env: dict[str, str]
    received: dict[str, dict[int, bytes]] = field(default_factory=dict)


def run_live(
    path: str | Path,
    service: str,
    tolerances: Tolerances,
    overrides: dict[str, Any] | None = None,
    rate: float = 1.0,
    timeout: float = 60.0,
) -> RegressResult:
    """Run ``sbip service NAME`` against ``sbip replay`` of its recorded inputs and
    compare what it publishes with the recorded outputs."""
    overrides = overrides or {}
    result = RegressResult(str(path), service, "live", overrides=overrides)
    live = _prepare(path, service, overrides, result.notes)
    returncode, service_log = _run_against_replay(live, rate, timeout)
    if returncode not in (0, -2):
        result.notes.append(f"{service} exited {returncode}: {service_log[-2000:]}")
    _compare(live, result, tolerances)
    if rate <= 0 or rate > 4:
        result.notes.append(
            f"replayed at rate {rate:g}: a service that falls behind by more than its input "
            "history (256 messages) uses wrong inputs; a mismatch may come from that"
        )
    if result.missing_replayed:
        result.notes.append(
            f"{service} published {sum(map(len, live.received.values()))} of "
            f"{len(live.tick_stamps) * len(live.target.outputs)} outputs; log tail: "
            f"{service_log[-800:]}"
        )
    return result


def _prepare(
    path: str | Path, service: str, overrides: dict[str, Any], notes: list[str]
) -> _LiveRun:
    """The recorded config on a private namespace and port block, the service's target
    (for its keys and period only) and the recording's ticks and outputs."""
    from sbip.runtime.processes import free_port_block

    cfg = recording_config(path, overrides, notes)
    target = load_target(service, cfg)  # for its keys and period only
    states, streams = read_recording(path, set(target.outputs))
    period_ns = seconds_to_ns(target.period)
    tick_stamps = sorted({r.stamp for r in states if r.stamp % period_ns == 0})
    base_port = free_port_block()
    namespace = f"regress{os.getpid()}"
    cfg = deep_merge(cfg, {"bus": {"base_port": base_port, "namespace": namespace}})
    return _LiveRun(
        path,
        service,
        cfg,
        target,
        tick_stamps,
        streams,
        base_port,
        namespace,
        dict(os.environ, PYTHONUNBUFFERED="1"),
        {k: {} for k in target.outputs},
    )


def _run_against_replay(live: _LiveRun, rate: float, timeout: float) -> tuple[int, str]:
    """Start the service, replay its inputs to it, collect what it publishes until it
    has every tick's outputs (or ``timeout``), stop it; its exit code and log."""
    from sbip.runtime.bus import Bus, bus_settings

    with tempfile.TemporaryDirectory(prefix="sbip-regress-") as tmp:
        log_file = (Path(tmp) / f"{live.service}.log").open("w+")
        proc = _start_service(live, Path(tmp), log_file)
        # The regress session takes the recorder's slot (its endpoint), so that the replay,
        # which connects to every slot, sees its liveliness directly.
        bus = Bus(bus_settings(live.cfg["bus"], "recorder", live.namespace), "regress")
        try:
            received = live.received
            for key in live.target.outputs:
                bus.subscribe(
                    key, lambda k, payload, t: received[k].setdefault(_stamp(payload), payload)
                )
            bus.announce()
            _replay(live, rate, timeout)
            deadline = time.monotonic() + timeout
            want = len(live.tick_stamps)
            while time.monotonic() < deadline and proc.poll() is None:
                if all(len(received[k]) >= want for k in live.target.outputs):
                    break
                time.sleep(0.05)
        finally:
            if proc.poll() is None:
                proc.send_signal(2)  # SIGINT: the node publishes its last status and exits
                try:
                    proc.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()
            bus.close()
            log_file.seek(0)
            service_log = log_file.read()
            log_file.close()
    return proc.returncode, service_log


def _start_service(live: _LiveRun, tmp: Path, log_file: IO[str]) -> subprocess.Popen:
    """``sbip service NAME`` on the recorded config (written to ``tmp``), logging to
    ``log_file``."""
    from sbip.runtime.processes import sbip_cmd

    cfg_file = tmp / "config.toml"
    cfg_file.write_text(tomli_w.dumps(live.cfg))
    flags = [
        "--robot",
        live.cfg["robot"]["name"],
        "--config",
        str(cfg_file),
        "--namespace",
        live.namespace,
        "--base-port",
        str(live.base_port),
    ]
    return subprocess.Popen(
        sbip_cmd("service", live.service, *flags),
        env=live.env,
        stdout=log_file,
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )


def _replay(live: _LiveRun, rate: float, timeout: float) -> None:
    """``sbip replay`` of the state, clock and the service's inputs, once the service
    and the regress session are up."""
    from sbip.runtime.processes import sbip_cmd

    target = live.target
    topics = [STATE_KEY, "clock", *target.inputs, *target.async_inputs]
    replay = subprocess.run(
        sbip_cmd(
            "replay",
            str(live.path),
            "--topics",
            *topics,
            "--remap",
            live.namespace,
            "--base-port",
            str(live.base_port),
            "--rate",
            str(rate),
            "--wait-for",
            f"{live.service},regress",
        ),
        env=live.env,
        capture_output=True,
        text=True,
        timeout=timeout + 60,
    )
    if replay.returncode != 0:
        raise RuntimeError(f"sbip replay failed ({replay.returncode}): {replay.stderr}")


def _compare(live: _LiveRun, result: RegressResult, tolerances: Tolerances) -> None:
    """Each tick's published output against the recorded one."""
    comparer = Comparer(result, tolerances)
    result.ticks = len(live.tick_stamps)
    for key in live.target.outputs:
        msg_type = type_for_key(key)
        got = live.received[key]
        for t_ns in live.tick_stamps:
            if t_ns not in got:
                result.missing_replayed.append(t_ns)
                continue
            if t_ns not in live.streams[key].records:
                result.missing_recorded.append(t_ns)
                continue
            try:
                replayed = decode(msg_type, got[t_ns])
            except MessageError as exc:
                result.notes.append(f"{key} at {t_ns}: undecodable ({exc})")
                result.missing_replayed.append(t_ns)
                continue
            if replayed["header"].get("input_stamp") != t_ns:
                result.input_stamp_mismatches += 1
            comparer.add(key, t_ns, live.streams[key].get(t_ns), replayed)
            result.compared += 1


def _stamp(payload: bytes) -> int:
    import msgpack

    try:
        return int(msgpack.unpackb(payload, raw=False)["header"]["stamp"])
    except (KeyError, TypeError, ValueError, msgpack.UnpackException):
        return -1
