"""``sbip regress --live``: the service as a real process against ``sbip replay`` of its
recorded inputs, compared with the recorded outputs."""

from __future__ import annotations

import os
import subprocess
import tempfile
import time
from pathlib import Path
from typing import Any

import tomli_w

from sbip.config.layers import deep_merge
from sbip.regress.config import recording_config
from sbip.regress.offline import (
    STATE_KEY,
    RegressResult,
    Tolerances,
    _Comparer,
    load_target,
    read_recording,
)
from sbip.runtime.due import seconds_to_ns
from sbip.runtime.messages import MessageError, decode, type_for_key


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
    from sbip.runtime.bus import Bus, bus_settings
    from sbip.runtime.processes import free_port_block, sbip_cmd

    overrides = overrides or {}
    result = RegressResult(str(path), service, "live", overrides=overrides)
    cfg = recording_config(path, overrides, result.notes)
    target = load_target(service, cfg)  # for its keys and period only
    states, streams = read_recording(path, set(target.outputs))
    period_ns = seconds_to_ns(target.period)
    tick_stamps = sorted({r.stamp for r in states if r.stamp % period_ns == 0})
    base_port = free_port_block()
    namespace = f"regress{os.getpid()}"
    cfg = deep_merge(cfg, {"bus": {"base_port": base_port, "namespace": namespace}})
    received: dict[str, dict[int, bytes]] = {k: {} for k in target.outputs}
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    with tempfile.TemporaryDirectory(prefix="sbip-regress-") as tmp:
        cfg_file = Path(tmp) / "config.toml"
        cfg_file.write_text(tomli_w.dumps(cfg))
        log_file = (Path(tmp) / f"{service}.log").open("w+")
        flags = [
            "--robot",
            cfg["robot"]["name"],
            "--config",
            str(cfg_file),
            "--namespace",
            namespace,
            "--base-port",
            str(base_port),
        ]
        proc = subprocess.Popen(
            sbip_cmd("service", service, *flags),
            env=env,
            stdout=log_file,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
        # The regress session takes the recorder's slot (its endpoint), so that the replay,
        # which connects to every slot, sees its liveliness directly.
        bus = Bus(bus_settings(cfg["bus"], "recorder", namespace), "regress")
        try:
            for key in target.outputs:
                bus.subscribe(
                    key, lambda k, payload, t: received[k].setdefault(_stamp(payload), payload)
                )
            bus.announce()
            topics = [STATE_KEY, "clock", *target.inputs, *target.async_inputs]
            replay = subprocess.run(
                sbip_cmd(
                    "replay",
                    str(path),
                    "--topics",
                    *topics,
                    "--remap",
                    namespace,
                    "--base-port",
                    str(base_port),
                    "--rate",
                    str(rate),
                    "--wait-for",
                    f"{service},regress",
                ),
                env=env,
                capture_output=True,
                text=True,
                timeout=timeout + 60,
            )
            if replay.returncode != 0:
                raise RuntimeError(f"sbip replay failed ({replay.returncode}): {replay.stderr}")
            deadline = time.monotonic() + timeout
            want = len(tick_stamps)
            while time.monotonic() < deadline and proc.poll() is None:
                if all(len(received[k]) >= want for k in target.outputs):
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
    if proc.returncode not in (0, -2):
        result.notes.append(f"{service} exited {proc.returncode}: {service_log[-2000:]}")
    comparer = _Comparer(result, tolerances)
    result.ticks = len(tick_stamps)
    for key in target.outputs:
        msg_type = type_for_key(key)
        got = received[key]
        for t_ns in tick_stamps:
            if t_ns not in got:
                result.missing_replayed.append(t_ns)
                continue
            if t_ns not in streams[key].records:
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
            comparer.add(key, t_ns, streams[key].get(t_ns), replayed)
            result.compared += 1
    if rate <= 0 or rate > 4:
        result.notes.append(
            f"replayed at rate {rate:g}: a service that falls behind by more than its input "
            "history (256 messages) uses wrong inputs; a mismatch may come from that"
        )
    if result.missing_replayed:
        result.notes.append(
            f"{service} published {sum(map(len, received.values()))} of "
            f"{len(tick_stamps) * len(target.outputs)} outputs; log tail: {service_log[-800:]}"
        )
    return result


def _stamp(payload: bytes) -> int:
    import msgpack

    try:
        return int(msgpack.unpackb(payload, raw=False)["header"]["stamp"])
    except (KeyError, TypeError, ValueError, msgpack.UnpackException):
        return -1
