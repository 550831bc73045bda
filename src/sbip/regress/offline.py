"""``sbip regress FILE --service NAME``: re-run a service's algorithm on a recording.

The service's per-tick core is fed the recorded inputs in recorded order, in process and
without timing, and each output is compared with the one the service published in the
recorded run, field by field, with the tolerances of a TOML file (default
``config/regress_tolerances.toml``). Lockstep runs are deterministic, so a service whose
code has not changed reproduces its outputs to round-off (in practice bit for bit).

The inputs are chosen by the lockstep rule of ``sbip.runtime.due.DueInput`` (the node's too): at a
tick with state stamp t the output of a producer with period P and latency L used is the
one stamped ``floor((t - L) / P) * P``; if the producer skipped that stamp (and a newer one
exists), the newest older one. P and L come from the recorded configuration (the
recording's ``config`` metadata), with ``--set section.key=value`` overrides applied to it
(``--set wbc.base_linear_kp=120`` shows what a gain change does to the outputs).

A service takes part through an entry point of the ``sbip.regress.offline`` group named after it,
``module:function``; the function takes the resolved config and returns a
:class:`RegressTarget` (the runtime never imports a service package directly).

``--live`` runs the service as a real process instead, against ``sbip replay`` of the
recorded inputs and clock under a private namespace, and compares what it publishes (the
distributed path: codec, bus, lockstep waits).

Exit codes: 0 every field within tolerance, 1 a mismatch (key, field, first diverging
stamp, largest error are printed), 2 a bad file, service or argument, 3 a truncated
recording (unless ``--allow-truncated``).

Example:
    sbip regress tests/golden/anymal_soft.mcap --service wbc
    sbip regress tests/golden/solo12_soft.mcap --service planner --set planner.step_height=0.06 --json
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from importlib.metadata import entry_points
from pathlib import Path
from typing import Any

from sbip.analysis.compare import FieldDelta, fields_of
from sbip.config.layers import ConfigError
from sbip.recording.mcap_io import (
    Recorded,
    RecordingError,
    add_allow_truncated,
    open_recording,
    read_messages,
    recording_exit,
)
from sbip.regress.config import (
    Tolerances,
    default_tolerance_file,
    load_tolerances,
    parse_set,
    recording_config,
)
from sbip.runtime.due import Due, DueInput, seconds_to_ns
from sbip.runtime.manifest import service_manifest
from sbip.runtime.messages import MessageError, decode, encode, make_header, type_for_key

ENTRY_GROUP = "sbip.regress"
STATE_KEY = "robot/state"


@dataclass
class RegressTarget:
    """A service's algorithm core as ``sbip regress`` drives it.

    Attributes:
        service: service name (``wbc``, ``planner``, ``estimator``).
        period: tick period [s]; the service ticks on the state stamps that are multiples.
        inputs: lockstep inputs: key -> (producer period [s], latency [s]).
        outputs: keys the tick returns (and the recording holds).
        tick: ``tick(t_ns, state, inputs) -> {key: fields}``, the same function the node
            runs (``inputs`` maps each lockstep input key to its due message or None).
        feed: optional ``feed(key, payload)`` for asynchronous inputs (``async_inputs``),
            called, before a tick, with each message the recorder received before that
            tick's state (the service takes the latest it has, it does not wait).
        async_inputs: keys delivered through ``feed``.
    """

    service: str
    period: float
    inputs: dict[str, tuple[float, float]]
    outputs: tuple[str, ...]
    tick: Callable[[int, dict, dict[str, dict | None]], dict[str, dict[str, Any]]]
    feed: Callable[[str, bytes], None] | None = None
    async_inputs: tuple[str, ...] = ()

    @classmethod
    def from_manifest(
        cls,
        service: str,
        cfg: dict[str, Any],
        tick: Callable[[int, dict, dict[str, dict | None]], dict[str, dict[str, Any]]],
        **extra: Any,
    ) -> RegressTarget:
        """The target of ``service`` with its manifest's period, lockstep inputs and
        outputs (the same the node takes), ticking ``tick``; ``extra``: feed, async_inputs."""
        manifest = service_manifest(service)
        return cls(
            service=service,
            period=manifest.period(cfg),
            inputs=manifest.lockstep_inputs(cfg),
            outputs=manifest.output_keys,
            tick=tick,
            **extra,
        )


def regress_targets() -> dict[str, str]:
    """Installed services with a regress function: name -> ``module:function``."""
    return {ep.name: ep.value for ep in entry_points(group=ENTRY_GROUP)}


def load_target(service: str, cfg: dict[str, Any]) -> RegressTarget:
    """Build the service's RegressTarget for ``cfg`` through its entry point."""
    found = [ep for ep in entry_points(group=ENTRY_GROUP) if ep.name == service]
    if not found:
        known = ", ".join(sorted(regress_targets())) or "none"
        raise ConfigError(
            f"no regress entry point for service {service!r} (group {ENTRY_GROUP!r}); "
            f"installed: {known}"
        )
    return found[0].load()(cfg)


# ---- the in-process replay ------------------------------------------------------------
class _Stream:
    """The recorded messages of one key, by stamp, decoded on first use."""

    def __init__(self, key: str) -> None:
        self.key = key
        self.msg_type = type_for_key(key)
        self.records: dict[int, Recorded] = {}
        self.rejected = 0
        self._decoded: dict[int, dict] = {}
        self._sorted: list[int] | None = None

    def add(self, rec: Recorded, check: bool = False) -> None:
        """Add a record; with ``check``, an invalid one is counted and left out, as the
        node's boundary check rejects it (it never reaches the tick)."""
        if check:
            try:
                self._decoded[rec.stamp] = decode(self.msg_type, rec.payload)
            except MessageError:
                self.rejected += 1
                return
        self.records[rec.stamp] = rec
        self._sorted = None

    @property
    def stamps(self) -> list[int]:
        if self._sorted is None:
            self._sorted = sorted(self.records)
        return self._sorted

    def get(self, stamp: int) -> dict:
        msg = self._decoded.get(stamp)
        if msg is None:
            msg = decode(self.msg_type, self.records[stamp].payload)
            self._decoded[stamp] = msg
        return msg

    def due(self, t_ns: int, rule: DueInput) -> tuple[int | None, bool]:
        """(stamp of the due message or None, whether the input is missing).

        The node's rule (``sbip.runtime.due``): the exact due stamp; if the producer skipped it,
        the newest older one; if nothing at or after the due stamp was recorded, the node
        would have waited: missing. The recording holds every message, so a due stamp
        before the first one recorded means none.
        """
        choice = rule.choose(t_ns, self.stamps)
        if choice.due in (Due.EXACT, Due.OLDER):
            return choice.stamp, False
        return None, choice.due is Due.WAIT


@dataclass
class RegressResult:
    """What one regress run found."""

    file: str
    service: str
    mode: str
    ticks: int = 0
    compared: int = 0
    missing_recorded: list[int] = field(default_factory=list)
    missing_replayed: list[int] = field(default_factory=list)
    input_stamp_mismatches: int = 0
    stopped_at: int | None = None
    stop_reason: str = ""
    notes: list[str] = field(default_factory=list)
    fields: list[FieldDelta] = field(default_factory=list)
    overrides: dict[str, Any] = field(default_factory=dict)
    tolerance_file: str = ""

    @property
    def failures(self) -> list[FieldDelta]:
        return sorted(
            (f for f in self.fields if not f.ok),
            key=lambda f: (f.first_fail_stamp, f.key, f.field),
        )

    @property
    def ok(self) -> bool:
        return (
            not self.failures
            and not self.missing_recorded
            and not self.missing_replayed
            and self.input_stamp_mismatches == 0
            and self.compared > 0
            and self.stopped_at is None
        )

    def as_dict(self) -> dict[str, Any]:
        first = self.failures[0] if self.failures else None
        return {
            "file": self.file,
            "service": self.service,
            "mode": self.mode,
            "ok": self.ok,
            "ticks": self.ticks,
            "compared": self.compared,
            "missing_recorded": self.missing_recorded[:20],
            "n_missing_recorded": len(self.missing_recorded),
            "missing_replayed": self.missing_replayed[:20],
            "n_missing_replayed": len(self.missing_replayed),
            "input_stamp_mismatches": self.input_stamp_mismatches,
            "stopped_at": self.stopped_at,
            "stop_reason": self.stop_reason,
            "notes": self.notes,
            "overrides": self.overrides,
            "tolerance_file": self.tolerance_file,
            "first_failure": first.as_dict() if first else None,
            "failures": [f.as_dict() for f in self.failures],
            "fields": [f.as_dict() for f in self.fields],
        }


class _Comparer:
    """FieldDelta per (key, field) with the tolerances applied."""

    def __init__(self, result: RegressResult, tol: Tolerances) -> None:
        self.result = result
        self.tol = tol
        self.stats: dict[tuple[str, str], FieldDelta] = {}

    def add(self, key: str, stamp: int, recorded: dict, replayed: dict) -> None:
        for name in dict.fromkeys([*fields_of(recorded), *fields_of(replayed)]):
            entry = self.stats.get((key, name))
            if entry is None:
                atol, rtol = self.tol.of(key, name)
                entry = FieldDelta(key, name, atol, rtol)
                self.stats[(key, name)] = entry
                self.result.fields.append(entry)
            entry.add(stamp, recorded.get(name), replayed.get(name))


def _published(key: str, fields: dict[str, Any], t_ns: int, seq: int) -> dict:
    """The message as the node would publish it: validated, encoded, decoded."""
    msg_type = type_for_key(key)
    msg = {"header": make_header(msg_type, t_ns, seq, t_ns), **fields}
    return decode(msg_type, encode(msg_type, msg))


def read_recording(path: str | Path, keys: set[str]) -> tuple[list[Recorded], dict[str, _Stream]]:
    """States in recorded (file) order and the streams of ``keys`` by stamp."""
    states: list[Recorded] = []
    streams = {k: _Stream(k) for k in keys}
    for rec in read_messages(path, keys | {STATE_KEY}):
        if rec.key == STATE_KEY:
            states.append(rec)
        if rec.key in streams:
            streams[rec.key].add(rec, check=True)
    return states, streams


def run_regress(
    path: str | Path,
    service: str,
    tolerances: Tolerances,
    overrides: dict[str, Any] | None = None,
    max_ticks: int | None = None,
) -> RegressResult:
    """Feed the service core the recorded inputs and compare its outputs (in process)."""
    overrides = overrides or {}
    result = RegressResult(str(path), service, "in-process", overrides=overrides)
    cfg = recording_config(path, overrides, result.notes)
    target = load_target(service, cfg)
    # state.source = "estimate": the node writes state/estimate over the state's base pose
    # and twist before the tick (sbip.runtime.node.ServiceNode.use_state_source); so does this.
    from sbip.runtime.state_source import ESTIMATE_KEY, with_estimate

    on_estimate = cfg["state"]["source"] == "estimate" and ESTIMATE_KEY not in target.outputs
    inputs_timing = dict(target.inputs)
    if on_estimate:
        inputs_timing[ESTIMATE_KEY] = (1.0 / cfg["rates"]["control_hz"], cfg["latency"]["state"])
    keys = {*inputs_timing, *target.outputs, *target.async_inputs}
    states, streams = read_recording(path, keys)
    if not states:
        raise ConfigError(f"{path}: no {STATE_KEY} messages")
    for key in target.outputs:
        if not streams[key].records:
            raise ConfigError(f"{path}: no {key} messages: was {service} running?")
    rules = {k: DueInput.from_seconds(p, lat) for k, (p, lat) in inputs_timing.items()}
    period_ns = seconds_to_ns(target.period)
    pending = sorted(
        (r for k in target.async_inputs for r in streams[k].records.values()),
        key=lambda r: r.log_time,
    )
    if pending:
        result.notes.append(
            f"{len(pending)} asynchronous messages ({', '.join(target.async_inputs)}) "
            "delivered by recorder receive time: their tick is approximate"
        )
    comparer = _Comparer(result, tolerances)
    ticked: set[int] = set()
    seq = 0
    rejected_states = 0
    for rec in states:
        t_ns = rec.stamp
        if t_ns % period_ns or t_ns in ticked:
            continue
        if max_ticks is not None and result.ticks >= max_ticks:
            break
        inputs: dict[str, dict | None] = {}
        for key, rule in rules.items():
            stamp, missing = streams[key].due(t_ns, rule)
            if missing:
                result.stopped_at = t_ns
                result.stop_reason = (
                    f"{key} due at stamp {rule.stamp(t_ns)} ns is not recorded "
                    "(the recording ends before it): the node would have waited"
                )
                break
            inputs[key] = None if stamp is None else streams[key].get(stamp)
        if result.stopped_at is not None:
            break
        while pending and pending[0].log_time <= rec.log_time:
            msg = pending.pop(0)
            if target.feed is not None:
                target.feed(msg.key, msg.payload)
        try:
            state = decode("robot_state", rec.payload)
        except MessageError:
            rejected_states += 1  # the node rejects it at the boundary: no tick
            continue
        state["_recv_ns"] = rec.log_time
        if on_estimate:
            estimate = inputs.pop(ESTIMATE_KEY)
            if estimate is None:
                continue  # the node ticks only on an estimate
            state = with_estimate(state, estimate)
        outputs = target.tick(t_ns, state, inputs)
        ticked.add(t_ns)
        result.ticks += 1
        for key in target.outputs:
            if key not in outputs:
                result.missing_replayed.append(t_ns)
                continue
            replayed = _published(key, outputs[key], t_ns, seq)
            if t_ns not in streams[key].records:
                result.missing_recorded.append(t_ns)
                continue
            recorded = streams[key].get(t_ns)
            if recorded["header"].get("input_stamp") != t_ns:
                result.input_stamp_mismatches += 1
            comparer.add(key, t_ns, recorded, replayed)
            result.compared += 1
        seq += 1
    bad = {k: st.rejected for k, st in streams.items() if st.rejected}
    if rejected_states:
        bad[STATE_KEY] = rejected_states
    if bad:
        result.notes.append(f"invalid recorded messages left out (as the node would): {bad}")
    for key in target.outputs:
        extra = sorted(set(streams[key].records) - ticked)
        if extra and result.stopped_at is None and max_ticks is None:
            result.notes.append(
                f"{len(extra)} recorded {key} messages at stamps with no state to tick on "
                f"(first {extra[0]} ns)"
            )
    return result


# ---- report ---------------------------------------------------------------------------
def _t(stamp: int | None) -> str:
    return "-" if stamp is None else f"{stamp / 1e9:.3f} s ({stamp} ns)"


def format_result(r: RegressResult) -> str:
    """Human-readable report: one line per field, then the failures."""
    head = (
        f"regress {r.service} ({r.mode}) on {r.file}: {r.ticks} ticks, {r.compared} outputs "
        f"compared"
    )
    if r.overrides:
        head += f", overrides {json.dumps(r.overrides, sort_keys=True)}"
    lines = [head]
    for f in r.fields:
        where = f" at {f.max_stamp / 1e9:.3f} s" if f.max_stamp is not None and f.max_abs else ""
        lines.append(
            f"  {'ok  ' if f.ok else 'FAIL'} {f.key + '.' + f.field:<40} max |err| {f.max_abs:.3g}"
            f"{where}  (atol {f.atol:g}, rtol {f.rtol:g})"
        )
    for note in r.notes:
        lines.append(f"  note: {note}")
    if r.missing_recorded:
        lines.append(
            f"  FAIL {len(r.missing_recorded)} ticks have no recorded output "
            f"(first at {_t(r.missing_recorded[0])})"
        )
    if r.missing_replayed:
        lines.append(
            f"  FAIL {len(r.missing_replayed)} ticks produced no output "
            f"(first at {_t(r.missing_replayed[0])})"
        )
    if r.input_stamp_mismatches:
        lines.append(
            f"  FAIL {r.input_stamp_mismatches} outputs whose header.input_stamp is not the tick's"
        )
    if r.stopped_at is not None:
        lines.append(f"  FAIL stopped at {_t(r.stopped_at)}: {r.stop_reason}")
    if r.compared == 0:
        lines.append("  FAIL nothing was compared")
    for f in r.failures:
        lines.append(
            f"MISMATCH {f.key} field {f.field}: first diverging stamp {_t(f.first_fail_stamp)}, "
            f"largest error {f.max_abs:.6g} at {_t(f.max_stamp)}, {f.failed} of "
            f"{f.messages} messages outside atol {f.atol:g} + rtol {f.rtol:g}"
        )
    lines.append("OK" if r.ok else "FAILED")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """``sbip regress FILE --service NAME [--tolerances F] [--set k=v ...] [--json] [--live]``."""
    p = argparse.ArgumentParser(
        prog="sbip regress",
        description="Re-run a service on a recording's inputs and compare its outputs with "
        "the recorded ones (in process; --live: as a process against sbip replay).",
        epilog="example: sbip regress tests/golden/anymal_soft.mcap --service wbc "
        "--set wbc.base_linear_kp=120",
    )
    p.add_argument("file", help="lockstep MCAP recording of the stack")
    p.add_argument(
        "--service",
        required=True,
        help="service to check (an 'sbip.regress' entry point: wbc, planner, estimator)",
    )
    p.add_argument("--tolerances", default=None, help="TOML tolerance file")
    p.add_argument(
        "--set",
        dest="sets",
        action="append",
        default=[],
        metavar="SECTION.KEY=VALUE",
        help="override a recorded config value (repeatable; value in TOML syntax)",
    )
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.add_argument("--live", action="store_true", help="run the service as a real process")
    p.add_argument(
        "--rate",
        type=float,
        default=1.0,
        help="--live: replay rate (1 = recorded timing). 0 (as fast as possible) is unsafe: "
        "a node keeps the last 256 messages of each input, so a replay far ahead of it "
        "evicts inputs before they are due",
    )
    p.add_argument(
        "--max-ticks", type=int, default=None, help="in process: stop after this many ticks"
    )
    add_allow_truncated(p)
    args = p.parse_args(argv)
    try:
        tol = load_tolerances(args.tolerances)
        overrides = parse_set(args.sets)
        open_recording(args.file, args.allow_truncated, prog="sbip regress")
        if args.live:
            from sbip.regress.live import run_live

            result = run_live(args.file, args.service, tol, overrides, rate=args.rate)
        else:
            result = run_regress(args.file, args.service, tol, overrides, args.max_ticks)
    except RecordingError as exc:
        return recording_exit("sbip regress", exc)
    except (ConfigError, FileNotFoundError, MessageError, RuntimeError) as exc:
        print(f"sbip regress: {exc}", file=sys.stderr)
        return 2
    result.tolerance_file = str(args.tolerances or default_tolerance_file())
    print(json.dumps(result.as_dict(), sort_keys=True) if args.json else format_result(result))
    return 0 if result.ok else 1
