"""The recorder: every message on every key of the stack namespace into one MCAP file.

One channel per key, the key's JSON schema in the schema record, ``msgpack`` as the
message encoding, log time = receive time [ns wall], publish time = header stamp [ns sim].
Chunks are zstd-compressed and flushed every ``flush_period`` seconds, so a file cut off by
SIGKILL is readable up to its last flushed chunk; SIGINT/SIGTERM write the summary and
indexes. The resolved configuration goes in as metadata, so a run can be reproduced from
its file alone. At the end the per-key counts are compared with what each publisher says
it published (its last status): a gap is reported and makes the exit code non-zero.
"""

from __future__ import annotations

import argparse
import collections
import json
import logging
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

import msgpack
from mcap.writer import CompressionType, Writer

from sbip.runtime.bus import Bus, bus_settings
from sbip.runtime.messages import MessageError, load_schema, peek_header, type_for_key
from sbip.runtime.realtime import apply_rt

log = logging.getLogger("sbip.recording.recorder")


# After a stop the recorder writes on for at most this long, then closes the file: half
# the launcher's kill timeout, so a talkative bus never costs the summary.
STOP_BUDGET_S = 10.0


class McapSink:
    """Writes (key, payload, receive time) records to an MCAP file."""

    def __init__(
        self,
        path: str | Path,
        metadata: dict[str, dict[str, str]] | None = None,
        chunk_size: int = 512 * 1024,
        namespace: str = "",
    ) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = self.path.open("wb")  # writer.flush() flushes it
        self._writer = Writer(self._file, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._writer.start(profile="", library="sbip-recorder")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._max_bytes: dict[str, int] = {}  # per key: its type's largest payload
        self.counts: dict[str, int] = {}
        self.rejected = 0
        self.oversize = 0
        self.bad_stamps = 0
        self.namespace = namespace
        for name, data in (metadata or {}).items():
            self._writer.add_metadata(name, data)

    def _channel(self, key: str, msg_type: str) -> int:
        channel = self._channels.get(key)
        if channel is None:
            schema_id = self._schemas.get(msg_type)
            if schema_id is None:
                schema = load_schema(msg_type)
                schema_id = self._writer.register_schema(
                    name=f"sbip/{msg_type}", encoding="jsonschema", data=schema.text.encode()
                )
                self._schemas[msg_type] = schema_id
            channel = self._writer.register_channel(
                topic=key,
                message_encoding="msgpack",
                schema_id=schema_id,
                metadata={"type": msg_type, "namespace": self.namespace},
            )
            self._channels[key] = channel
        return channel

    def write(self, key: str, payload: bytes, recv_ns: int) -> bool:
        """Record one message; False (and counted) if it has no readable header or is
        larger than its type allows. A header stamp outside [0, 2^63) ns is recorded with
        the receive time as publish time and counted in ``bad_stamps``."""
        limit = self._max_bytes.get(key)
        if limit is None:  # first message on this key: its type's size cap, once
            try:
                limit = load_schema(type_for_key(key)).max_bytes
            except MessageError:
                self.rejected += 1
                return False
            self._max_bytes[key] = limit
        if len(payload) > limit:
            self.oversize += 1
            return False
        header = peek_header(payload)
        if header is None:
            self.rejected += 1
            return False
        stamp, seq = header
        if stamp is None:
            self.bad_stamps += 1
            stamp = recv_ns
        channel = self._channels.get(key)
        if channel is None:
            channel = self._channel(key, type_for_key(key))
        self._writer.add_message(
            channel,
            log_time=recv_ns,
            data=payload,
            publish_time=stamp,
            sequence=seq & 0xFFFFFFFF,
        )
        self.counts[key] = self.counts.get(key, 0) + 1
        return True

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        self._writer.add_metadata(name, data)

    def flush(self) -> None:
        """Close the open chunk and push it to the file (survives a later SIGKILL)."""
        self._writer.flush()

    def close(self) -> None:
        """Write summary and indexes and close the file."""
        self._writer.finish()
        self._file.close()


def check_counts(counts: dict[str, int], statuses: dict[str, dict]) -> list[str]:
    """Compare recorded per-key counts with publishers' own counters; return the gaps."""
    expected: dict[str, int] = {}
    for status in statuses.values():
        for key, n in (status.get("published") or {}).items():
            expected[key] = expected.get(key, 0) + int(n)
    gaps = []
    for key, n in sorted(expected.items()):
        if key.endswith("/status"):
            continue  # status is best-effort (droppable QoS)
        got = counts.get(key, 0)
        if got != n:
            gaps.append(f"{key}: recorded {got}, publishers counted {n}")
    return gaps


def run(
    cfg: dict[str, Any],
    path: str,
    namespace: str | None = None,
    listen: list[str] | None = None,
    connect: list[str] | None = None,
    flush_period: float | None = None,
    expect: list[str] | None = None,
    segment: int = 0,
    queue_limit: int | None = None,
) -> int:
    """Record until SIGINT/SIGTERM. Returns 0, or 4 if a lockstep gap was found.

    A later ``segment`` (> 0: restarted after a crash) records the same way but makes no
    gap check: what it missed is the launcher's to report."""
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    bus, sink = _open(cfg, path, namespace, listen, connect, segment)
    # The callback never blocks Zenoh (a slow recorder must not stall the robot's
    # publishers): it stamps the receive time and appends to a deque (atomic, no lock, no
    # wake-up); past ``queue_limit`` waiting messages it drops and counts instead, so
    # memory stays bounded. The main loop drains the deque in batches every
    # ``drain_period``: one wake-up per batch instead of a queue hand-over per message.
    rec_cfg = cfg["recorder"]
    flush_period = float(rec_cfg["flush_period"]) if flush_period is None else flush_period
    queue_limit = int(rec_cfg["queue_limit"]) if queue_limit is None else queue_limit
    inbox: collections.deque = collections.deque()
    dropped = [0]

    def _on(key: str, payload: bytes, t: int) -> None:
        if len(inbox) < queue_limit:
            inbox.append((key, payload, t))
        else:
            dropped[0] += 1

    bus.subscribe("**", _on)
    bus.announce()
    log.info("recording %s/** to %s", bus.settings.namespace, path)
    cpu_start = time.process_time()
    code = 0
    try:
        statuses = _drain_until_stopped(
            stop,
            inbox,
            sink,
            set(expect or []),
            flush_period,
            float(rec_cfg["drain_period"]),
            float(rec_cfg["stop_quiet_s"]),
        )
        code = _finish(cfg, sink, statuses, expect, segment, cpu_start, dropped[0])
    finally:
        sink.close()
        bus.close()
    log.info(
        "recorder: wrote %d messages on %d keys to %s",
        sum(sink.counts.values()),
        len(sink.counts),
        path,
    )
    return code


def _open(
    cfg: dict[str, Any],
    path: str,
    namespace: str | None,
    listen: list[str] | None,
    connect: list[str] | None,
    segment: int,
) -> tuple[Bus, McapSink]:
    """The recorder's bus session and its file, with the run's config as metadata."""
    rt_cfg = cfg["realtime"]
    if rt_cfg["rt"]:  # before the session: Zenoh's threads inherit it
        log.info("recorder: %s", apply_rt("recorder", rt_cfg))
    bus = Bus(bus_settings(cfg["bus"], "recorder", namespace, listen, connect), "recorder")
    # Topics are keys relative to the namespace, so a recording replays into any stack.
    sink = McapSink(
        path,
        metadata={
            "config": {"json": json.dumps(cfg, sort_keys=True)},
            "segment": {"index": str(segment)},
        },
        namespace=bus.settings.namespace,
    )
    return bus, sink


def _drain_until_stopped(
    stop: threading.Event,
    inbox: collections.deque,
    sink: McapSink,
    waiting_for: set[str],
    flush_period: float,
    drain_period: float,
    quiet_s: float,
) -> dict[str, dict]:
    """Write what arrives until a stop and the end of the traffic it asks for; return
    each service's last status. ``waiting_for``: the services whose final status is not
    in yet."""
    statuses: dict[str, dict] = {}
    last_flush = time.monotonic()
    write, pop = sink.write, inbox.popleft
    last_arrival = time.monotonic()
    stopped_at = 0.0
    while True:
        stopping = stop.is_set()  # read before draining: what came before it is written
        drained = len(inbox)
        if drained:
            last_arrival = time.monotonic()
        while inbox:
            key, payload, t = pop()
            if key.startswith("alive/"):
                continue
            if write(key, payload, t) and key.endswith("/status"):
                try:
                    st = msgpack.unpackb(payload, raw=False)
                    statuses[st["service"]] = st
                    if not st.get("alive"):
                        waiting_for.discard(st["service"])
                except (KeyError, TypeError, ValueError, msgpack.UnpackException):
                    pass
        # Stopped: done once a drain finds nothing and every final status is in, or
        # nothing came for quiet_s (a publisher died without one). The tail of a
        # lagging link arrives after the stop; a single quiet drain period lost it.
        if stopping and not drained:
            now = time.monotonic()
            stopped_at = stopped_at or now
            if not waiting_for or now - last_arrival > quiet_s or now - stopped_at > STOP_BUDGET_S:
                return statuses
        if time.monotonic() - last_flush > flush_period:
            sink.flush()
            last_flush = time.monotonic()
        time.sleep(drain_period)


def _finish(
    cfg: dict[str, Any],
    sink: McapSink,
    statuses: dict[str, dict],
    expect: list[str] | None,
    segment: int,
    cpu_start: float,
    dropped: int,
) -> int:
    """Check the counts against the publishers' final statuses and write the
    ``recording`` metadata; 4 for a lockstep gap (first segment only), else 0."""
    code = 0
    gaps = check_counts(sink.counts, {k: v for k, v in statuses.items() if not v.get("alive")})
    if cfg["mode"] == "lockstep" and gaps and not segment:
        for gap in gaps:
            log.error("recorder: lockstep gap: %s", gap)
        code = 4
    else:
        for gap in gaps:
            log.warning("recorder: missed messages: %s", gap)
    missing = sorted(set(expect or []) - {k for k, v in statuses.items() if not v.get("alive")})
    sink.add_metadata(
        "recording",
        {
            "counts": json.dumps(sink.counts, sort_keys=True),
            "rejected": str(sink.rejected),
            "oversize": str(sink.oversize),
            "bad_stamps": str(sink.bad_stamps),
            "cpu_s": f"{time.process_time() - cpu_start:.3f}",
            "dropped_queue_full": str(dropped),
            "gaps": json.dumps(gaps),
            "final_status_missing": json.dumps(missing),
        },
    )
    return code


def main(argv: list[str] | None = None) -> int:
    """``sbip service recorder --record FILE [flags]``."""
    from sbip.cli.args import add_common_args, config_from_args, endpoint_list
    from sbip.runtime.node import setup_logging

    parser = argparse.ArgumentParser(
        prog="sbip service recorder", description="Record every key of the stack to MCAP."
    )
    add_common_args(parser)
    parser.add_argument("--record", required=True, help="output MCAP file")
    parser.add_argument(
        "--expect", default="", help="comma-separated services whose final status must be seen"
    )
    parser.add_argument(
        "--segment", type=int, default=0, help="segment index after a restart (no gap check)"
    )
    parser.add_argument(
        "--standby",
        action="store_true",
        help="start up, then wait for a line 'INDEX PATH' on stdin and record segment INDEX "
        "to PATH (the launcher's warm spare: taking over costs no interpreter start-up); "
        "end of input: exit 0",
    )
    args = parser.parse_args(argv)
    setup_logging(args.verbose)
    cfg = config_from_args(args)
    record, segment = args.record, args.segment
    if args.standby:
        line = sys.stdin.readline().split(maxsplit=1)
        if len(line) != 2:
            return 0
        segment, record = int(line[0]), line[1].strip()
    return run(
        cfg,
        record,
        args.namespace,
        endpoint_list(args.listen),
        endpoint_list(args.connect),
        expect=endpoint_list(args.expect),
        segment=segment,
    )
