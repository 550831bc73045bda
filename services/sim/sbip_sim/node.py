"""Emulator node: ``robot/command`` in; ``robot/state``, ``sim/truth``, ``clock`` out.

The sim is the hardware: it speaks the hardware contract (``robot/state`` and
``robot/command``), and in lockstep mode it is the clock of the whole stack.

Lockstep (default): at every control tick t_k the node publishes ``robot/state``,
``clock`` and ``sim/truth`` stamped t_k (truth at every ``sim.truth_every``-th tick), waits for the ``robot/command`` whose
``header.input_stamp`` is t_k, and plays one control period with it. A command that is
rejected at decoding (NaN, wrong shape, wrong version) still answers its tick, in safe
mode. No command within ``timeouts.lockstep_wait`` seconds (wall) ends the run with exit
code 3. The run stops after the state at ``duration`` has been published.

Realtime: physics steps on its own schedule of absolute deadlines (step k starts at
start + k dt, wall); the latest command is held (zero-order hold). The node wakes at the
deadline of the next state and when a command arrives (sleeping, with the last
``sim.realtime_spin_s`` spun), runs every step whose start time has passed with the command
held until then, and takes the new one for the steps after it: physics never runs ahead
of the wall clock, and a control period costs two wake-ups, not one per step. At most
``sim.realtime_max_catchup`` steps run per wake-up; steps beyond that are dropped (the
schedule shifts, sim time falls behind wall time) and counted. ``deadline_misses`` on
``sim/status`` counts the control periods whose state went out late plus the periods
dropped; the note has both counts and the worst lag of physics behind its schedule. The latency
of every command applied (wall time from publishing the ``robot/state`` stamped S to
receiving the command whose input_stamp is S) goes into the status' latency figures;
the note has its maximum. A command older than ``timeouts.command`` (sim time since the
state it was computed from) or none at all sends the drives to safe mode (joint damping),
reported on ``sim/status`` (state ``safe_mode`` and the reason).

Run: ``sbip service sim --robot anymal_c --terrain soft_anymal`` (``--help`` for flags).
"""

from __future__ import annotations

import argparse
import collections
import logging
import time
from typing import Any

from sbip.cli.args import add_common_args, config_from_args, endpoint_list
from sbip.config.layers import startup_timeout
from sbip.runtime.due import DueInput
from sbip.runtime.node import (
    NS_PER_S,
    LockstepTimeoutError,
    ServiceNode,
    seconds_to_ns,
    setup_logging,
)
from sbip_sim.command_box import CommandBox, command_fields
from sbip_sim.command_guard import CommandLimits
from sbip_sim.emulator import Emulator, SimulationDivergedError

log = logging.getLogger("sbip")

EXIT_LOCKSTEP_TIMEOUT = 3
EXIT_DIVERGED = 5


class SimNode:
    """The emulator behind the bus: publishing, command timing and status.

    Args:
        node: the service node (bus, status, stop event).
        cfg: resolved configuration.
        emulator: the emulator core (built from ``cfg`` if None).
        render: optional renderer with ``capture(emulator)`` and ``close()``.
    """

    def __init__(
        self,
        node: ServiceNode,
        cfg: dict[str, Any],
        emulator: Emulator | None = None,
        render: Any = None,
    ) -> None:
        self.node = node
        self.cfg = cfg
        self.em = emulator if emulator is not None else Emulator(cfg)
        self.render = render
        self.period_ns = seconds_to_ns(1.0 / float(cfg["rates"]["control_hz"]))
        self.duration_ns = seconds_to_ns(float(cfg["duration"]))
        self.timeout_ns = seconds_to_ns(float(cfg["timeouts"]["command"]))
        self.wait_s = float(cfg["timeouts"]["lockstep_wait"])
        # Lockstep: the command due at a state's stamp is the one answering that state
        # (the WBC's output at the control period, latency 0): the due-input rule with an
        # exact stamp; a command that never comes ends the run after lockstep_wait.
        self.command_due = DueInput(self.period_ns, 0)
        self.commands = CommandBox(
            node, self.em.n_joints, limits=CommandLimits.from_config(cfg, self.timeout_ns)
        )
        self.safe_ticks = 0
        sim = cfg["sim"]
        self.max_catchup = int(sim["realtime_max_catchup"])
        self.spin_s = float(sim["realtime_spin_s"])
        self.publish_tolerance = float(sim["realtime_publish_tolerance"])
        self.truth_every = int(sim["truth_every"])
        self._truth_sent = True  # the flags start clear
        # Realtime bookkeeping: publish wall time [ns, time.time_ns like the bus's receive
        # stamps] of the last states by stamp, and the overrun counters.
        self.published_ns: collections.OrderedDict[int, int] = collections.OrderedDict()
        self.lag_max_s = 0.0  # physics behind its wall schedule at a wake-up, worst
        self.command_wakeups = 0
        self.late_periods = 0
        self.dropped_steps = 0
        self.latency_max_s = 0.0
        self._applied_stamp: int | None = None
        node.bus.subscribe("robot/command", self.commands.on_payload)

    # ---- outputs --------------------------------------------------------------------
    def publish_tick(self, t_ns: int) -> None:
        """Publish state, clock and truth stamped ``t_ns`` (truth every ``truth_every``
        ticks and with the last state)."""
        node = self.node
        state = self.em.state()
        with self.commands.cond:
            self.commands.now_ns = t_ns  # commands may answer this state from now on
        if node.mode == "realtime":
            self.published_ns[t_ns] = time.time_ns()
            while len(self.published_ns) > 256:
                self.published_ns.popitem(last=False)
        # The state first: it starts the controllers' tick (the critical path of a
        # lockstep cycle); clock and truth go out while they compute.
        node.publish("robot/state", state, t_ns)
        node.publish("clock", {"dt": self.period_ns / NS_PER_S}, t_ns)
        if self.truth_due(t_ns):
            node.publish("sim/truth", self.em.truth(), t_ns)
            self._truth_sent = True
        if self.render is not None:
            self.render.capture(self.em)

    def truth_due(self, t_ns: int) -> bool:
        """sim/truth goes out at every ``sim.truth_every``-th tick and at the end."""
        tick = t_ns // self.period_ns
        return tick % self.truth_every == 0 or t_ns >= self.duration_ns

    def _new_flag_period(self) -> bool:
        """Whether the next control period starts new latched flags (base/leg contact,
        tau_clamped): only after a truth went out, so a decimated truth reports every
        contact since the one before."""
        sent, self._truth_sent = self._truth_sent, False
        return sent

    def _report(self, safe: bool, reason: str | None) -> None:
        node = self.node
        rt = ""
        if node.mode == "realtime":
            rt = (
                f"realtime: {self.late_periods} periods late, {self.dropped_steps} steps "
                f"dropped, physics lag max {1e3 * self.lag_max_s:.2f} ms, "
                f"{self.command_wakeups} wake-ups on a command, state->command max "
                f"{1e3 * self.latency_max_s:.2f} ms"
            )
        if safe:
            self.safe_ticks += 1
            node.state_note = "safe_mode"
            node.note = f"safe mode ({self.safe_ticks} ticks): {reason}" + (f"; {rt}" if rt else "")
        else:
            node.state_note = "running"
            node.note = rt

    # ---- loops ----------------------------------------------------------------------
    def run(self) -> int:
        """Run until ``duration`` or a stop signal; return the exit code."""
        try:
            if self.node.mode == "lockstep":
                self.run_lockstep()
            else:
                self.run_realtime()
        except LockstepTimeoutError as exc:
            log.error("%s", exc)
            self.node.note = str(exc)
            return EXIT_LOCKSTEP_TIMEOUT
        except SimulationDivergedError as exc:
            log.error("sim: %s", exc)
            self.node.note = str(exc)
            return EXIT_DIVERGED
        if self.node.state_note != "fell":
            self.node.state_note = "done"
        return 0

    def _fell(self) -> bool:
        """True when ``sim.stop_on_fall`` is set and the base touched the terrain."""
        if self.em.cfg["sim"]["stop_on_fall"] and self.em.base_contact:
            self.node.state_note = "fell"
            return True
        return False

    def run_lockstep(self) -> None:
        em, node = self.em, self.node
        period_s = self.period_ns / NS_PER_S
        while not node.stop_event.is_set():
            t_ns = em.time_ns
            published = time.perf_counter()
            self.publish_tick(t_ns)
            if t_ns >= self.duration_ns or self._fell():
                break
            msg, reason = self.commands.wait(
                self.command_due.stamp(t_ns), self.wait_s, node.stop_event
            )
            if node.stop_event.is_set():
                break
            answered = time.perf_counter()
            info = em.step_control(command_fields(msg), clear_flags=self._new_flag_period())
            node.stats.add(time.perf_counter() - answered, period_s, answered - published)
            self._report(info["safe_mode"], reason or info["reason"])

    def run_realtime(self) -> None:
        """Physics on a schedule of absolute deadlines (step k starts at start + k dt), run
        in bursts: the node wakes at a state's deadline or when a command arrives, runs
        every step whose start time has passed with the command held until then, and takes
        the new command for the steps that follow (see ``_wait_for_event``)."""
        em, node = self.em, self.node
        period_s = self.period_ns / NS_PER_S
        steps_per_period = self.period_ns // em.dt_ns
        clock = time.perf_counter
        start = clock()  # wall time at which step k starts: start + k dt
        start_ns = em.time_ns
        busy = 0.0  # compute time of the current control period (sleeps excluded) [s]
        latency: float | None = None
        last_tick: int | None = None
        held: tuple[dict | None, int | None] = (None, None)  # (command, its stamp)
        while not node.stop_event.is_set():
            t_ns = em.time_ns
            t0 = clock()
            at_tick = (t_ns % self.period_ns) == 0
            if at_tick and t_ns != last_tick:
                last_tick = t_ns
                if t_ns > start_ns:
                    # A period is missed when its state goes out later than the tolerance
                    # after its wall deadline, or its physics took longer than the period.
                    late = t0 - (start + (t_ns - start_ns) / NS_PER_S) > self.publish_tolerance
                    node.stats.add(busy, period_s, latency, count_overrun=False)
                    if late or busy > period_s:
                        self.late_periods += 1
                        node.stats.deadline_misses += 1
                busy, latency = 0.0, None
                self.publish_tick(t_ns)
                if t_ns >= self.duration_ns or self._fell():
                    break
            done = (t_ns - start_ns) // em.dt_ns
            due = int((t0 - start) / em.dt) + 1 - done  # steps whose start time has passed
            if due > self.max_catchup:
                # Beyond the budget: drop the excess, the schedule shifts (counted, in
                # whole control periods, on deadline_misses).
                dropped = due - self.max_catchup
                before = self.dropped_steps // steps_per_period
                self.dropped_steps += dropped
                node.stats.deadline_misses += self.dropped_steps // steps_per_period - before
                start += dropped * em.dt
                due = self.max_catchup
            if due >= 1:
                # The steps that started before this wake-up, with the command held until
                # it (a command that arrived during them applies from the next step on),
                # never past the next state.
                batch = min(due, steps_per_period - (done % steps_per_period))
                self.lag_max_s = max(self.lag_max_s, t0 - (start + done * em.dt))
                msg, reason = self._held_command(held, t_ns)
                first = done % steps_per_period == 0
                clear = first and self._new_flag_period()
                info = em.step_control(command_fields(msg), batch * em.dt, clear_flags=clear)
                if first:
                    self._report(info["safe_mode"], reason or info["reason"])
            # A command that arrived before now applies from the next step on.
            with self.commands.cond:
                newest = (self.commands.latest, self.commands.latest_stamp)
            if newest[1] != held[1]:
                held = newest
                latency = self._command_latency()
            busy += clock() - t0
            if due >= 1:
                continue
            next_state = start + (steps_per_period - done % steps_per_period + done) * em.dt
            self._wait_for_event(next_state, held[1])

    def _held_command(
        self, held: tuple[dict | None, int | None], t_ns: int
    ) -> tuple[dict | None, str | None]:
        """The held command if it is still fresh at robot time ``t_ns``."""
        msg, stamp = held
        if msg is None or stamp is None:
            return None, "no command received yet"
        age = t_ns - stamp
        if age < 0 or age > self.timeout_ns:  # (ahead of robot time is refused on arrival)
            return None, f"latest command is {age / 1e6:.0f} ms old (> {self.timeout_ns / 1e6:.0f})"
        return msg, None

    def _wait_for_event(self, deadline: float, held_stamp: int | None) -> None:
        """Sleep until ``deadline`` (perf_counter; the last ``spin_s`` spun) or until a
        command newer than ``held_stamp`` arrives: two wake-ups per control period
        instead of one per physics step, and no physics run ahead of the wall clock."""
        cmds = self.commands
        with cmds.cond:
            while cmds.latest_stamp == held_stamp:
                left = deadline - time.perf_counter() - self.spin_s
                if left <= 0:
                    break
                cmds.cond.wait(left)
            else:
                self.command_wakeups += 1
                return
        while time.perf_counter() < deadline:
            pass

    def _command_latency(self) -> float | None:
        """Latency of the newest command (first application): receive - state publish."""
        with self.commands.cond:
            stamp, recv_ns = self.commands.latest_stamp, self.commands.latest_recv_ns
        self._applied_stamp = stamp
        published = self.published_ns.get(stamp) if stamp is not None else None
        if published is None or recv_ns <= 0:
            return None
        latency = (recv_ns - published) / NS_PER_S
        self.latency_max_s = max(self.latency_max_s, latency)
        return latency


def _plan_listener(render: Any):
    """A bus callback handing each valid plan to the renderer (others are ignored: the
    video only shows them)."""
    from sbip.runtime.messages import MessageError, decode

    def on(key: str, payload: bytes, t_recv: int) -> None:
        try:
            render.on_plan(decode("plan", payload))
        except MessageError:
            pass

    return on


def build_parser() -> argparse.ArgumentParser:
    """Flags of ``sbip service sim``."""
    parser = argparse.ArgumentParser(
        prog="sbip service sim",
        description="MuJoCo hardware emulator: publishes robot/state, sim/truth and clock, "
        "applies robot/command (lockstep: the sim is the clock).",
    )
    add_common_args(parser)
    parser.add_argument(
        "--wait-for",
        default="",
        help="comma-separated services to wait for (liveliness) before the first state",
    )
    parser.add_argument(
        "--wait-timeout",
        type=float,
        default=None,
        help="[s wall] for --wait-for (default config timeouts.startup)",
    )
    parser.add_argument(
        "--render", default=None, help="write an offscreen video of the run (.gif or .mp4)"
    )
    parser.add_argument(
        "--viewer", action="store_true", help="MuJoCo's interactive viewer (needs a display)"
    )
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the emulator service until ``duration`` or a signal; return the exit code."""
    args = build_parser().parse_args(argv)
    setup_logging(args.verbose)
    cfg = config_from_args(args)
    node = ServiceNode.from_args("sim", cfg, args)
    render = None
    try:
        emulator = Emulator(cfg)
        if args.render:
            from sbip_sim.render import Recorder

            sim_cfg = cfg["sim"]
            render = Recorder(
                args.render,
                emulator,
                fps=float(sim_cfg["render_fps"]),
                width=int(sim_cfg["render_width"]),
                height=int(sim_cfg["render_height"]),
            )
        if args.viewer:
            from sbip_sim.viewer import Outputs, Viewer

            render = Outputs(render, Viewer(emulator))
        sim = SimNode(node, cfg, emulator, render)
        if render is not None:  # the video draws the planned footholds (sim manifest)
            node.bus.subscribe("planner/plan", _plan_listener(render))
        node.start()
        wait_for = endpoint_list(args.wait_for) or []
        wait_s = startup_timeout(cfg) if args.wait_timeout is None else args.wait_timeout
        if wait_for and not node.bus.wait_for_peers(wait_for, wait_s):
            missing = sorted(set(wait_for) - set(node.bus.alive_services()))
            log.error("sim: services not up after %.0f s: %s", wait_s, missing)
            node.note = f"services not up: {missing}"
            return EXIT_LOCKSTEP_TIMEOUT
        log.info(
            "sim: %s on %s (kp %.0f N/m, kd %.1f N s/m, mu %.2f, incline %.1f deg), "
            "physics %.0f Hz, control %.0f Hz, %s, %.1f s",
            cfg["robot"]["name"],
            cfg["terrain"]["name"],
            emulator.params.kp,
            emulator.params.kd,
            emulator.params.mu,
            emulator.params.incline_deg,
            emulator.physics_hz,
            emulator.control_hz,
            cfg["mode"],
            cfg["duration"],
        )
        code = sim.run()
        log.info(
            "sim: stopped at t = %.3f s (%d safe-mode ticks), exit %d, %.2f s CPU since start-up",
            emulator.time,
            sim.safe_ticks,
            code,
            node.status_fields()["cpu_s"],
        )
        return code
    finally:
        if render is not None:
            render.close()
        node.close()
