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
from sbip.regress.result import Comparer, RegressResult, format_result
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


@dataclass
class _Replay:
    """What the steps of one ``run_regress`` share: the recording, the inputs' rules and
    the ticks done so far."""

    target: RegressTarget
    states: list[Recorded]
    streams: dict[str, _Stream]
    rules: dict[str, DueInput]
    period_ns: int
    pending: list[Recorded]  # asynchronous inputs by recorder receive time
    on_estimate: bool
    comparer: Comparer
    ticked: set[int] = field(default_factory=set)
    seq: int = 0
    rejected_states: int = 0


def run_regress(
    path: str | Path,
    service: str,
    tolerances: Tolerances,
    overrides: dict[str, Any] | None = None,
    max_ticks: int | None = None,
) -> RegressResult:
    """Feed the service core the recorded inputs and compare its outputs (in process)."""
    from sbip.runtime.state_source import ESTIMATE_KEY, with_estimate

    overrides = overrides or {}
    result = RegressResult(str(path), service, "in-process", overrides=overrides)
    run = _prepare(path, service, overrides, tolerances, result)
    for rec in run.states:
        t_ns = rec.stamp
        if t_ns % run.period_ns or t_ns in run.ticked:
            continue
        if max_ticks is not None and result.ticks >= max_ticks:
            break
        inputs = _due_inputs(run, t_ns, result)
        if inputs is None:
            break
        _feed_async(run, rec.log_time)
        try:
            state = decode("robot_state", rec.payload)
        except MessageError:
            run.rejected_states += 1  # the node rejects it at the boundary: no tick
            continue
        state["_recv_ns"] = rec.log_time
        if run.on_estimate:
            estimate = inputs.pop(ESTIMATE_KEY)
            if estimate is None:
                continue  # the node ticks only on an estimate
            state = with_estimate(state, estimate)
        outputs = run.target.tick(t_ns, state, inputs)
        run.ticked.add(t_ns)
        result.ticks += 1
        _compare_outputs(run, result, t_ns, outputs)
        run.seq += 1
    _final_notes(run, result, max_ticks)
    return result


def _prepare(
    path: str | Path,
    service: str,
    overrides: dict[str, Any],
    tolerances: Tolerances,
    result: RegressResult,
) -> _Replay:
    """The recorded config with ``overrides``, the service's target, the recorded streams
    it reads and writes, and the lockstep rule of each input."""
    cfg = recording_config(path, overrides, result.notes)
    target = load_target(service, cfg)
    # state.source = "estimate": the node writes state/estimate over the state's base pose
    # and twist before the tick (sbip.runtime.node.ServiceNode.use_state_source); so does this.
    from sbip.runtime.state_source import ESTIMATE_KEY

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
    pending = sorted(
        (r for k in target.async_inputs for r in streams[k].records.values()),
        key=lambda r: r.log_time,
    )
    if pending:
        result.notes.append(
            f"{len(pending)} asynchronous messages ({', '.join(target.async_inputs)}) "
            "delivered by recorder receive time: their tick is approximate"
        )
    return _Replay(
        target,
        states,
        streams,
        rules,
        seconds_to_ns(target.period),
        pending,
        on_estimate,
        Comparer(result, tolerances),
    )


def _due_inputs(run: _Replay, t_ns: int, result: RegressResult) -> dict[str, dict | None] | None:
    """Each input's due message at ``t_ns`` (None where nothing is due yet); None, with
    the stop recorded in ``result``, if one is due but not recorded."""
    inputs: dict[str, dict | None] = {}
    for key, rule in run.rules.items():
        stamp, missing = run.streams[key].due(t_ns, rule)
        if missing:
            result.stopped_at = t_ns
            result.stop_reason = (
                f"{key} due at stamp {rule.stamp(t_ns)} ns is not recorded "
                "(the recording ends before it): the node would have waited"
            )
            return None
        inputs[key] = None if stamp is None else run.streams[key].get(stamp)
    return inputs


def _feed_async(run: _Replay, log_time: int) -> None:
    """Deliver the asynchronous inputs the recorder received by ``log_time``."""
    pending, feed = run.pending, run.target.feed
    while pending and pending[0].log_time <= log_time:
        msg = pending.pop(0)
        if feed is not None:
            feed(msg.key, msg.payload)


def _compare_outputs(
    run: _Replay, result: RegressResult, t_ns: int, outputs: dict[str, dict[str, Any]]
) -> None:
    """One tick's outputs, as the node would publish them, against the recorded ones."""
    for key in run.target.outputs:
        if key not in outputs:
            result.missing_replayed.append(t_ns)
            continue
        replayed = _published(key, outputs[key], t_ns, run.seq)
        stream = run.streams[key]
        if t_ns not in stream.records:
            result.missing_recorded.append(t_ns)
            continue
        recorded = stream.get(t_ns)
        if recorded["header"].get("input_stamp") != t_ns:
            result.input_stamp_mismatches += 1
        run.comparer.add(key, t_ns, recorded, replayed)
        result.compared += 1


def _final_notes(run: _Replay, result: RegressResult, max_ticks: int | None) -> None:
    """Notes on what the replay left out: invalid recorded messages, outputs recorded at
    stamps with no state to tick on."""
    bad = {k: st.rejected for k, st in run.streams.items() if st.rejected}
    if run.rejected_states:
        bad[STATE_KEY] = run.rejected_states
    if bad:
        result.notes.append(f"invalid recorded messages left out (as the node would): {bad}")
    for key in run.target.outputs:
        extra = sorted(set(run.streams[key].records) - run.ticked)
        if extra and result.stopped_at is None and max_ticks is None:
            result.notes.append(
                f"{len(extra)} recorded {key} messages at stamps with no state to tick on "
                f"(first {extra[0]} ns)"
            )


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
