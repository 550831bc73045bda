"""The thin I/O shell every service shares: inputs, lockstep timing, status, shutdown.

A service subclasses nothing: it builds a ``ServiceNode``, declares its inputs (from its
manifest: ``add_manifest_inputs``), and calls
``run_ticks`` with a pure ``tick`` function. The node decodes and validates inputs at the
boundary (a bad message is counted, logged once, and never reaches ``tick``), waits for the
inputs that lockstep mode makes due, times every tick, publishes ``<service>/status``, and
on SIGINT or SIGTERM publishes a last status and closes the session.

Lockstep (the sim is the clock): a service ticks on ``robot/state`` stamps that are
multiples of its period. An input from a producer with period P and configured latency L
is taken at stamp ``floor((t - L) / P) * P`` exactly: the node waits until that message
has arrived, so the result does not depend on machine speed. Realtime: the service ticks
on its own wall-clock timer with the latest inputs.

The tick statistics a status reports are ``sbip.runtime.tick_stats``; the finiteness
checks a service makes on its outputs (``all_finite``) are ``sbip.runtime.finite``,
importable from here too.

Example (an estimator-like service)::

    node = ServiceNode("estimator", cfg)
    node.add_manifest_inputs()  # planner/plan: rates.mpc_hz, latency.plan
    def tick(t_ns, state, inputs):
        out = core.step(state["q"], inputs["planner/plan"])
        return {"estimator/terrain": ("terrain_estimate", out)}
    node.run_ticks(period=1 / cfg["rates"]["control_hz"], tick=tick)
"""

from __future__ import annotations

import collections
import logging
import queue
import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import zenoh

from sbip.runtime.bus import Bus, bus_settings
from sbip.runtime.due import NS_PER_S, Due, DueInput, due_stamp, seconds_to_ns  # noqa: F401 (re-exported)
from sbip.runtime.finite import all_finite, finite_or_none  # noqa: F401 (re-exported)
from sbip.runtime.messages import (
    MessageError,
    decode,
    encode,
    make_header,
    peek_header,
    type_for_key,
)
from sbip.runtime.realtime import GcScheduler, apply_rt
from sbip.runtime.tick_stats import TickStats

log = logging.getLogger("sbip")


class LockstepTimeoutError(RuntimeError):
    """A due input did not arrive within ``timeouts.lockstep_wait`` (producer stuck)."""


@dataclass
class _Input:
    key: str
    msg_type: str
    rule: DueInput
    history: collections.OrderedDict
    latest: dict | None = None


class ServiceNode:
    """Bus session, validated inputs, status and shutdown of one service process.

    Args:
        name: service name (``sim``, ``estimator``, ``planner``, ``wbc`` or a tool name).
        cfg: resolved configuration (``sbip.config.layers.resolve``).
        namespace, listen, connect: bus overrides (else environment, else config).
    """

    def __init__(
        self,
        name: str,
        cfg: dict[str, Any],
        namespace: str | None = None,
        listen: list[str] | None = None,
        connect: list[str] | None = None,
    ) -> None:
        self.name = name
        self.cfg = cfg
        self.mode = cfg["mode"]
        rt_cfg = cfg["realtime"]
        self.rt_cfg = rt_cfg
        # Before the session opens: CPU set and scheduling policy are per thread on Linux
        # and Zenoh's threads inherit them only if they are created after.
        self.rt_note = apply_rt(name, rt_cfg) if rt_cfg["rt"] else ""
        if self.rt_note:
            log.info("%s: %s", name, self.rt_note)
        self.bus = Bus(bus_settings(cfg["bus"], name, namespace, listen, connect), name)
        self.stats = TickStats()
        self.rejected: dict[str, int] = {}
        self.state_note = "running"
        self.note = ""
        self.seq: dict[str, int] = {}
        self.stop_event = threading.Event()
        self._inputs: dict[str, _Input] = {}
        self._state_source = "mocap"
        self._cond = threading.Condition()
        self._states: queue.Queue = queue.Queue()
        self._wait_s = float(cfg["timeouts"]["lockstep_wait"])
        self._status_period = 0.5
        # After the backend left, a state queue empty this long [s] ends the run.
        self._drain_s = 0.5
        self._say_waiting_s = 2.0  # [s wall] a lockstep wait this long is logged, once
        self.gc = GcScheduler(int(rt_cfg["gc_every_ticks"]), float(rt_cfg["gc_idle_budget"]))
        self._cpu_start = 0.0
        self._backend_gone = threading.Event()
        self._watch = None
        # Keys whose first message was validated: later ones are encoded trusted.
        self._checked: set[str] = set()
        self.skipped_states = 0  # robot states off this service's period (subscribe_state)
        self._status_thread = threading.Thread(target=self._status_loop, daemon=True)
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, self._on_signal)

    @classmethod
    def from_args(cls, name: str, cfg: dict[str, Any], args: Any) -> ServiceNode:
        """A node for service ``name`` with the bus flags of ``sbip.cli.args.add_common_args``."""
        from sbip.cli.args import endpoint_list

        return cls(
            name,
            cfg,
            namespace=args.namespace,
            listen=endpoint_list(args.listen),
            connect=endpoint_list(args.connect),
        )

    # ---- inputs -------------------------------------------------------------------
    def reject(self, key: str, reason: str) -> None:
        """Count a rejected message on ``key`` and log it (first few, then every 100th)."""
        count = self.rejected.get(key, 0) + 1
        self.rejected[key] = count
        if count <= 3 or count % 100 == 0:
            log.warning("%s: rejected message on %s (#%d): %s", self.name, key, count, reason)

    def _decode(self, key: str, msg_type: str, payload: bytes) -> dict | None:
        try:
            return decode(msg_type, payload)
        except MessageError as exc:
            self.reject(key, str(exc))
            return None

    def _producer(self, key: str) -> str:
        """Who publishes ``key``, for messages that say what a service waits for."""
        from sbip.runtime.manifest import ManifestError, producer_of

        backend = str(self.cfg["backend"]["service"])
        try:
            name = producer_of(key, backend)
        except (ManifestError, OSError):
            name = None
        return f"the {name}" if name else "its producer"

    def add_input(self, key: str, period: float, latency: float) -> None:
        """Subscribe to ``key`` produced every ``period`` [s], used ``latency`` [s] late."""
        entry = _Input(
            key,
            type_for_key(key),
            DueInput.from_seconds(period, latency),
            collections.OrderedDict(),
        )
        self._inputs[key] = entry

        def _on(rel: str, payload: bytes, t_recv: int) -> None:
            msg = self._decode(rel, entry.msg_type, payload)
            if msg is None:
                return
            with self._cond:
                entry.history[msg["header"]["stamp"]] = msg
                while len(entry.history) > 256:
                    entry.history.popitem(last=False)
                entry.latest = msg
                self._cond.notify_all()

        self.bus.subscribe(key, _on)

    def add_manifest_inputs(self) -> None:
        """Declare the lockstep inputs the service's manifest lists for its config
        (``state/estimate`` too, with ``state.source = "estimate"``: its ``when``)."""
        from sbip.runtime.manifest import service_manifest

        inputs = service_manifest(self.name).lockstep_inputs(self.cfg)
        for key, (period, latency) in inputs.items():
            self.add_input(key, period, latency)

    def use_state_source(self) -> None:
        """Take the base pose and twist from ``state/estimate`` when the config says
        ``state.source = "estimate"`` (see ``sbip.runtime.state_source``; the manifest declares the
        input); call after ``add_manifest_inputs``, before run_ticks."""
        from sbip.runtime.state_source import ESTIMATE_KEY

        self._state_source = str(self.cfg["state"]["source"])
        if self._state_source == "estimate" and ESTIMATE_KEY not in self._inputs:
            raise RuntimeError(f"{self.name}: its manifest does not declare {ESTIMATE_KEY}")

    def subscribe_state(self, period_ns: int | None = None) -> None:
        """Queue every valid ``robot/state`` (lockstep ticks on them in order); with
        ``period_ns``, only those stamped on a multiple of it: a service ticking slower
        than the robot publishes (the planner) neither decodes nor wakes up for the others.
        A payload whose header cannot be read is decoded, so it is rejected with its
        reason."""

        def _on(rel: str, payload: bytes, t_recv: int) -> None:
            if period_ns is not None:
                header = peek_header(payload)
                if header is not None and header[0] is not None and header[0] % period_ns:
                    self.skipped_states += 1
                    return
            msg = self._decode(rel, "robot_state", payload)
            if msg is None:
                return
            msg["_recv_ns"] = t_recv
            self._states.put(msg)

        self.bus.subscribe("robot/state", _on)

    def input_at(self, key: str, t_ns: int) -> dict | None:
        """The input on ``key`` that is due at ``t_ns`` (lockstep: waits for it)."""
        entry = self._inputs[key]
        if self.mode == "realtime":
            return entry.latest
        stamp = entry.rule.stamp(t_ns)
        if stamp is None:
            return None
        started = time.monotonic()
        deadline = started + self._wait_s
        said = False
        with self._cond:
            while stamp not in entry.history:
                if self.stop_event.is_set():
                    return None
                if not said and time.monotonic() - started > self._say_waiting_s:
                    said = True
                    log.info(
                        "%s: waiting for %s at %d ns from %s",
                        self.name,
                        key,
                        stamp,
                        self._producer(key),
                    )
                if self._backend_gone.is_set() and time.monotonic() - started > self._drain_s:
                    log.info(
                        "%s: run over while waiting for %s (from %s) at %d ns",
                        self.name,
                        key,
                        self._producer(key),
                        stamp,
                    )
                    self.stop_event.set()
                    return None
                choice = entry.rule.choose(t_ns, sorted(entry.history))
                if choice.due is Due.BEHIND:
                    raise LockstepTimeoutError(
                        f"{self.name}: {key} at stamp {stamp} ns is older than the "
                        f"{len(entry.history)} messages kept: this service fell behind"
                    )
                if choice.due is Due.OLDER:  # its producer skipped the due stamp
                    return entry.history[choice.stamp]
                left = deadline - time.monotonic()
                if left <= 0:
                    raise LockstepTimeoutError(
                        f"{self.name}: {key} at stamp {stamp} ns did not arrive within "
                        f"{self._wait_s} s (is {self._producer(key)} running?)"
                    )
                self._cond.wait(min(left, 0.1))
            return entry.history[stamp]

    # ---- outputs ------------------------------------------------------------------
    def publish(
        self, key: str, fields: dict[str, Any], stamp: int, input_stamp: int | None = None
    ) -> None:
        """Validate, encode and publish a message on ``key`` (type from the key)."""
        msg_type = type_for_key(key)
        seq = self.seq.get(key, 0)
        self.seq[key] = seq + 1
        msg = {"header": make_header(msg_type, stamp, seq, input_stamp), **fields}
        # The first message of a key is validated against its schema (a node that builds
        # it wrongly fails there, loudly); the node builds every later one the same way,
        # so they skip re-validation. Every consumer still validates every message.
        trusted = key in self._checked
        payload = encode(msg_type, msg, trusted=trusted)
        self._checked.add(key)
        self.bus.publish(key, payload)

    # ---- status and lifecycle -----------------------------------------------------
    def status_fields(self, alive: bool = True) -> dict[str, Any]:
        return {
            "service": self.name,
            "alive": alive,
            "mode": self.mode,
            "state": self.state_note,
            "ticks": self.stats.ticks,
            "deadline_misses": self.stats.deadline_misses,
            "rejected": dict(self.rejected),
            "published": dict(self.bus.published),
            "subscribed": dict(self.bus.subscribed),
            "note": "; ".join(n for n in (self.note, self.rt_note) if n),
            "cpu_s": time.process_time() - self._cpu_start,
            **self.stats.summary(),
        }

    def publish_status(self, alive: bool = True) -> None:
        key = f"{self.name}/status"
        seq = self.seq.get(key, 0)
        self.seq[key] = seq + 1
        msg = {"header": make_header("status", time.time_ns(), seq), **self.status_fields(alive)}
        # Counted before sending so the last status reports itself too.
        published = dict(self.bus.published)
        published[key] = published.get(key, 0) + 1
        msg["published"] = published
        self.bus.publish(key, encode("status", msg))

    def _status_loop(self) -> None:
        while not self.stop_event.wait(self._status_period):
            try:
                self.publish_status()
            except Exception as exc:  # status must never take the service down
                log.warning("%s: status publish failed: %s", self.name, exc)

    def _on_signal(self, signum: int, frame: Any) -> None:
        # Event.set() takes a lock: if the main thread is inside set() (in close()) when
        # the signal lands, setting it here would deadlock. Set it from another thread.
        if not self.stop_event.is_set():
            threading.Thread(target=self.stop_event.set, daemon=True).start()

    def start(self) -> None:
        """Announce liveliness and start the status heartbeat (call once the node's
        inputs are declared, so that a peer that sees it alive can rely on being heard).

        The start-up collection comes first: a full collection of a process holding
        Pinocchio, MuJoCo and the compiled kernels takes tens of milliseconds, and the
        backend starts the robot as soon as every service is alive."""
        self.gc.start()
        self.bus.announce()
        self._status_thread.start()
        self._cpu_start = time.process_time()

    def close(self) -> None:
        """Publish the final status (alive = False) and close the bus session."""
        self.stop_event.set()
        try:
            self.publish_status(alive=False)
            time.sleep(0.05)  # let the last status leave before the session closes
        finally:
            self.bus.close()

    def watch_backend(self) -> None:
        """Stop this node when the robot backend's liveliness token goes away after it was
        seen (the run is over), once the states already received are ticked: a service
        started by hand exits with its run instead of waiting forever."""
        backend = str(self.cfg["backend"]["service"])
        if backend == self.name:
            return

        def _on(sample: Any) -> None:
            if sample.kind == zenoh.SampleKind.DELETE:
                log.info(
                    "%s: the backend '%s' has left: stopping after the last state",
                    self.name,
                    backend,
                )
                self._backend_gone.set()

        self._watch = self.bus.session.liveliness().declare_subscriber(
            self.bus.key(f"alive/{backend}"), _on
        )

    def run_ticks(
        self,
        period: float,
        tick: Callable[[int, dict, dict[str, dict | None]], dict[str, tuple[dict, int | None]]],
    ) -> int:
        """Run a controller-like service until stopped; return its exit code.

        ``tick(t_ns, state, inputs)`` returns ``{key: fields}``; each is published with
        stamp ``t_ns`` and input_stamp the state's stamp. Lockstep: ticks on each state
        whose stamp is a multiple of ``period``. Realtime: wall-clock timer, latest state.
        """
        period_ns = seconds_to_ns(period)
        self.subscribe_state(period_ns)
        self.watch_backend()
        self.start()
        try:
            if self.mode == "lockstep":
                self._run_lockstep(period, period_ns, tick)
            else:
                self._run_realtime(period, period_ns, tick)
        except LockstepTimeoutError as exc:
            log.error("%s", exc)
            return 3
        finally:
            self.close()
        return 0

    def _do_tick(self, period: float, t_ns: int, state: dict, tick: Callable) -> None:
        t0 = time.perf_counter()
        inputs = {key: self.input_at(key, t_ns) for key in self._inputs}
        if self.stop_event.is_set():
            return
        if self._state_source == "estimate":
            from sbip.runtime.state_source import ESTIMATE_KEY, with_estimate

            estimate = inputs.pop(ESTIMATE_KEY)
            if estimate is None:  # realtime, before the first estimate: nothing to act on
                return
            state = with_estimate(state, estimate)
        outputs = tick(t_ns, state, inputs)
        for key, fields in outputs.items():
            self.publish(key, fields, t_ns, input_stamp=state["header"]["stamp"])
        t1 = time.perf_counter()
        latency = (time.time_ns() - state["_recv_ns"]) / 1e9
        # Realtime counts the periods left without a tick instead (see _run_realtime).
        self.stats.add(t1 - t0, period, latency, count_overrun=self.mode == "lockstep")

    def _run_lockstep(self, period: float, period_ns: int, tick: Callable) -> None:
        while not self.stop_event.is_set():
            try:
                state = self._states.get(timeout=self._drain_s)
            except queue.Empty:
                if self._backend_gone.is_set():
                    break  # every state the backend sent has been ticked
                continue
            t_ns = state["header"]["stamp"]
            if t_ns % period_ns:
                continue
            self._do_tick(period, t_ns, state, tick)
            self.gc.idle(period)  # no deadline in lockstep: the next state is a period away

    def _run_realtime(self, period: float, period_ns: int, tick: Callable) -> None:
        # Ticks are triggered by the robot's state stream, not by a free-running timer: a
        # timer out of phase with the robot adds up to a period of latency to every
        # command. A service ticks on the newest state once its stamp reaches the next
        # multiple of its period; states it had no time for are dropped and the periods
        # they leave untouched are counted as missed (deadline_misses).
        last_due: int | None = None
        while not self.stop_event.is_set():
            try:
                state = self._states.get(timeout=self._drain_s)
            except queue.Empty:
                if self._backend_gone.is_set():
                    break
                continue
            while True:  # keep only the newest state
                try:
                    state = self._states.get_nowait()
                except queue.Empty:
                    break
            t_ns = state["header"]["stamp"]
            due = (t_ns // period_ns) * period_ns
            if last_due is not None:
                if due <= last_due:
                    continue
                self.stats.deadline_misses += (due - last_due) // period_ns - 1
            last_due = due
            started = time.perf_counter()
            self._do_tick(period, t_ns, state, tick)
            self.gc.idle(period - (time.perf_counter() - started))


def setup_logging(verbose: bool = False) -> None:
    """One log format for every process: time, level, message, on stderr."""
    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(message)s",
        stream=sys.stderr,
    )
