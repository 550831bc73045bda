"""WBC node: ``robot/state``, ``planner/plan``, ``estimator/terrain`` in; ``robot/command`` out.

Ticks at ``rates.control_hz`` on the state stamps (lockstep) or a wall timer (realtime).
The plan due by ``latency.plan`` is interpolated at the tick time (``sbip_wbc.reference``);
the terrain normal and stiffness come from the estimate due by ``latency.terrain`` (its
online kp, kd when ``wbc.terrain_source`` is ``"estimate"``, else the configured terrain
values; before the first estimate a flat plane and the configured values, which are the
estimator's prior). Before the first plan the robot holds its standing posture: all four
feet in contact, the base where it was at the first tick. A solver failure keeps the last
safe command. Status: tick times (the node's), QP solve times and failure counts (note).

Stale inputs (robot time: the state's stamp minus the input's header stamp): a plan older
than ``wbc.plan_max_age`` or a terrain estimate older than ``wbc.terrain_max_age`` makes
the WBC hold the stance (a standing reference at the feet where they are when it goes
stale; the terrain keeps its last value); an input older than ``wbc.damp_after`` makes it
send joint damping (tau = 0, kd = ``sim.damping_gain``). The status says so (state
"stale_plan", "stale_terrain" or "damping", the ages in the note); fresh inputs resume
the plan. The rule (:func:`sbip_wbc.stale.input_mode`) is the same in lockstep and
realtime.

:class:`WbcTicker` is the node's pure per-tick logic (no I/O: what the tests, the bench and
``sbip regress`` drive); :func:`main` is the Zenoh node around it.

Run: ``sbip service wbc --robot anymal_c --wbc soft`` (``--help`` for flags).
"""

from __future__ import annotations

import collections
import logging
import time
from typing import Any

import numpy as np
import pinocchio as pin

from sbip.cli.args import config_from_args, service_args
from sbip.model.plane import ground_under_spheres, sphere_depth
from sbip.model.robot_model import RobotModel, build_robot_model
from sbip.runtime.messages import MessageError, decode
from sbip.runtime.node import ServiceNode, setup_logging
from sbip_wbc import plan_kernel
from sbip_wbc.controller import WholeBodyController
from sbip_wbc.controller_reference import step_reference
from sbip_wbc.controller_types import Reference, WbcOutput
from sbip_wbc.latency import LatencyEstimator
from sbip_wbc.reference import (
    PlanCursor,
    contact_flags_at,
    force_scale,
    measured_history,
    phase_at,
    reference_at,
    with_early_touchdowns,
)
from sbip_wbc.stale import (
    DAMPING,
    RUNNING,
    STALE_PLAN,
    STALE_TERRAIN,
    StaleLimits,
    input_age,
    input_mode,
)

log = logging.getLogger("sbip")


class WbcTicker:
    """The pure per-tick logic of the node (no I/O): inputs in, command fields out.

    Args:
        cfg: the resolved configuration.
        robot: a prebuilt RobotModel (default: built from ``cfg["robot"]``).

    Attributes:
        wbc: the WholeBodyController.
        last: the WbcOutput of the last tick (None before the first).
        ticks: ticks solved.
        failures: ticks whose QP failed (the last safe command was sent again).
        rejected: states that did not fit the model (wrong robot or sizes).
    """

    def __init__(
        self, cfg: dict[str, Any], robot: RobotModel | None = None, reference: bool = False
    ) -> None:
        self.cfg = cfg
        # The original per-tick path (controller_reference.step_reference, a second forward
        # kinematics, uncached plan interpolation): the oracle of the tests and the "before"
        # of ``sbip bench wbc``.
        self.reference_path = bool(reference)
        self._cursor = PlanCursor()
        self.robot = robot or build_robot_model(cfg["robot"])
        self.wbc = WholeBodyController(cfg, cfg["wbc"]["kind"], self.robot)
        self.dt = 1.0 / cfg["rates"]["control_hz"]
        self.fade = float(cfg["wbc"]["force_fade_time"])
        self.swing = float(cfg["gait"]["swing_duration"])
        self.source = cfg["wbc"]["terrain_source"]
        self.history_measured = cfg["wbc"]["history_source"] == "measured"
        self.seeds_history = cfg["wbc"]["history_init"] != "zero" or self.history_measured
        self.history_depth = cfg["wbc"]["history_init"] == "measured" or self.history_measured
        # Early touchdowns, judged against the undeformed ground: the plane under the feet at
        # the first tick (a run starts with the feet resting on the ground, unloaded).
        self.early_phase = float(cfg["wbc"]["early_contact_phase"])
        self.early_depth = float(cfg["wbc"]["early_contact_depth"])
        self.foot_radius = float(cfg["robot"]["foot_radius"])
        self.ground: np.ndarray | None = None
        self.early = np.zeros(4, dtype=bool)
        # [s] latency compensation: none in lockstep (commands act at once), the measured
        # state-to-actuation delay in realtime.
        # Realtime: the measured delay (LatencyEstimator), fed by the node; lockstep: the
        # fixed wbc.state_prediction (0: byte-identical runs).
        self.latency: LatencyEstimator | None = None
        if cfg["mode"] == "realtime":
            self.latency = LatencyEstimator.from_config(cfg["wbc"])
            self.predict = self.latency.value
        else:
            self.predict = float(cfg["wbc"]["state_prediction"])
        self.nq, self.nv = self.robot.model.nq, self.robot.model.nv
        self.ticks = 0
        self.failures = 0
        self.rejected = 0
        self.last: WbcOutput | None = None
        self.tau = np.zeros(self.nv - 6)  # last safe command
        self._stand_ref: Reference | None = None
        self._solve_us: collections.deque = collections.deque(maxlen=2000)
        # Stale inputs: the mode of the last tick, the inputs' ages [s] then, the stance
        # held while stale (latched when it goes stale), the damping command.
        self.stale = StaleLimits.from_config(cfg["wbc"])
        self.mode = RUNNING
        self.ages: tuple[float | None, float | None] = (None, None)
        self.age_max: tuple[float | None, float | None] = (None, None)  # the largest seen
        self.mode_changes = 0
        self._hold_ref: Reference | None = None
        self._damping = {
            "tau": np.zeros(self.nv - 6),
            "kd": np.full(self.nv - 6, float(cfg["sim"]["damping_gain"])),
        }
        self._fields: dict = {"tau": self.tau}  # the last command sent

    def _update_mode(self, t_ns: int, plan: dict | None, terrain: dict | None) -> str:
        """The mode for this tick's inputs (:func:`input_mode`); logs each change."""
        pa, ta = input_age(t_ns, plan), input_age(t_ns, terrain)
        self.ages = (pa, ta)
        pm, tm = self.age_max
        if pa is not None and (pm is None or pa > pm):
            self.age_max = (pa, tm)
        if ta is not None and (tm is None or ta > tm):
            self.age_max = (self.age_max[0], ta)
        mode = input_mode(pa, ta, self.stale)
        if mode != self.mode:
            self.mode_changes += 1
            log_fn = log.info if mode == RUNNING else log.warning
            log_fn("wbc: %s at t = %.3f s (%s)", mode, t_ns / 1e9, self.ages_note())
            if self.mode == DAMPING:
                self.wbc.reset()  # the penetration history is stale after damping
            if mode not in (STALE_PLAN, STALE_TERRAIN):
                self._hold_ref = None
            self.mode = mode
        return mode

    def ages_note(self) -> str:
        """The inputs' ages at the last tick, for the status note."""

        def f(a: float | None) -> str:
            return "none" if a is None else f"{a:.3f}"

        return " ".join(
            f"{name}_age_s={f(a)} {name}_age_max_s={f(m)}"
            for name, a, m in zip(("plan", "terrain"), self.ages, self.age_max, strict=True)
        )

    def _held(self, q: np.ndarray) -> Reference:
        if self._hold_ref is None:  # the stance where the feet are now
            self._hold_ref = self.wbc.standing_reference(q)
        return self._hold_ref

    def _standing(self, q: np.ndarray) -> Reference:
        if self._stand_ref is None:  # hold the pose of the first tick
            self._stand_ref = self.wbc.standing_reference(q)
        return self._stand_ref

    def tick(self, t_ns: int, state: dict, plan: dict | None, terrain: dict | None) -> dict:
        """Command fields for the state at ``t_ns`` [ns] with the due plan and terrain."""
        q, v = np.asarray(state["q"]), np.asarray(state["v"])
        name = state.get("robot", self.cfg["robot"]["name"])
        if name != self.cfg["robot"]["name"] or q.shape != (self.nq,) or v.shape != (self.nv,):
            self.rejected += 1
            return {k: a.copy() for k, a in self._fields.items()}
        mode = self._update_mode(t_ns, plan, terrain)
        if mode == DAMPING:
            self._fields = self._damping
            return {k: a.copy() for k, a in self._damping.items()}
        hold = mode != RUNNING
        if self.reference_path:
            return self.tick_reference(t_ns, state, plan, terrain, hold)
        q, v, t = self._predicted(q, v, t_ns / 1e9)
        if self.ground is None:
            self.ground = ground_under_spheres(self.wbc.foot_positions(q), self.foot_radius)
        ref, contact, scale, terms = self._motion(q, v, plan, t, hold)
        kp, kd, normal = self._terrain_inputs(terrain)
        if self.seeds_history:
            terms = self._seed_history(q, v, kp, kd, terms)
        out = self.wbc.step(
            q, v, ref, contact, normal, kp, kd, self.dt, normal_force_scale=scale, terms_ready=terms
        )
        return self._finish(out, t)

    def _seed_history(
        self, q: np.ndarray, v: np.ndarray, kp: Any, kd: Any, terms_ready: bool
    ) -> bool:
        """The history seeds of feet touching down from the model terms of this tick's
        (q, v) (:func:`sbip_wbc.reference.measured_history`; computed here unless
        ``terms_ready``), where the terrain's relaxation time kd / kp is at least a control
        period: on stiffer ground a landing foot stops within a tick, an impact no torque
        shapes, and the zero history stays. Returns True: the terms are ready."""
        w = self.wbc
        if not terms_ready:
            w.model_terms(q, v)
        velocities = (w._J.reshape(12, self.nv) @ v).reshape(4, 3)
        measured_history(
            self.ground, w._p, velocities, self.foot_radius, self.dt, w.history_seed1,
            w.history_seed2, self.history_depth,
        )  # fmt: skip
        impact = np.asarray(kd, dtype=float) < np.asarray(kp, dtype=float) * self.dt
        if self.history_measured:  # every foot's history is its measured one (the step
            # shifts in its solution after the solve; this tick overwrites it again)
            sunk = ~impact if np.ndim(impact) else np.full(4, not impact)
            w.delta_prev1[sunk] = w.history_seed1[sunk]
            w.delta_prev2[sunk] = w.history_seed2[sunk]
        w.history_seed1[impact] = 0.0  # (a scalar kp, kd: all feet or none)
        w.history_seed2[impact] = 0.0
        return True

    def _predicted(self, q: np.ndarray, v: np.ndarray, t: float) -> tuple:
        """Latency compensation: the command acts ``predict`` seconds after the state was
        measured, so plan it for the state predicted that far with the last solved
        accelerations. Returns (q, v, t) then."""
        if self.latency is not None:
            self.predict = self.latency.value
        if self.predict > 0.0 and self.last is not None:
            h, a = self.predict, self.last.v_dot
            q = pin.integrate(self.robot.model, q, v * h + 0.5 * a * h * h)
            v = v + a * h
            t = t + h
        return q, v, t

    def _motion(
        self, q: np.ndarray, v: np.ndarray, plan: dict | None, t: float, hold: bool
    ) -> tuple[Reference, np.ndarray, np.ndarray | None, bool]:
        """The reference, stance feet and force scales at ``t``: the held stance, the
        start-up stand before a plan, or the plan with early touchdowns. Returns them and
        whether the model terms of (q, v) are computed already."""
        if hold:
            return self._held(q), np.ones(4, bool), None, False
        if plan is None or len(plan["t"]) == 0:
            return self._standing(q), np.ones(4, bool), None, False
        cur = self._cursor
        cur.at(plan, t)
        ref = cur.reference()
        contact = cur.contact()
        terms = False
        if self.early_phase < 1.0:
            # The step's own model terms give the foot positions (no second FK).
            feet = self.wbc.model_terms(q, v)
            terms = True
            planned, contact = contact, np.empty(4, dtype=bool)
            plan_kernel.early_contact(
                planned, cur.phase(), self.ground, feet, self.foot_radius, self.early,
                self.early_phase, self.early_depth, contact,
            )  # fmt: skip
        return ref, contact, cur.force_scale(contact, self.fade, self.swing), terms

    def _terrain_inputs(self, terrain: dict | None) -> tuple:
        """(kp, kd, normal): the estimate's with ``wbc.terrain_source = "estimate"``, else
        the configured terrain's (``"config"``) or the WBC's own contact model's
        (``"fixed"``: ``wbc.contact_kp``, ``wbc.contact_kd``) and the estimated (or a flat)
        normal."""
        if terrain is not None and self.source == "estimate":
            return terrain["kp_est"], terrain["kd_est"], terrain["normal"]
        if self.source == "fixed":
            kp, kd = self.cfg["wbc"]["contact_kp"], self.cfg["wbc"]["contact_kd"]
        else:
            kp, kd = self.cfg["terrain"]["kp"], self.cfg["terrain"]["kd"]
        normal = terrain["normal"] if terrain is not None else np.array([0.0, 0.0, 1.0])
        return kp, kd, normal

    def _finish(self, out: WbcOutput, t: float) -> dict:
        self.last = out
        self.ticks += 1
        self._solve_us.append(out.solve_time * 1e6)
        if out.found:
            self.tau = out.tau
        else:
            self.failures += 1
            if self.failures <= 3 or self.failures % 100 == 0:
                log.warning(
                    "wbc: QP failed at t = %.3f s (#%d): last safe command kept", t, self.failures
                )
        self._fields = {"tau": self.tau}
        return {"tau": np.ascontiguousarray(self.tau, dtype=np.float64)}

    def tick_reference(
        self, t_ns: int, state: dict, plan: dict | None, terrain: dict | None, hold: bool = False
    ) -> dict:
        """The original :meth:`tick` (its oracle): same command, bit for bit. Called by
        :meth:`tick` after the state check and the stale-input rule (``hold``: stand)."""
        t = t_ns / 1e9
        q, v = np.asarray(state["q"]), np.asarray(state["v"])
        q, v, t = self._predicted(q, v, t)
        feet = None
        if self.ground is None:
            feet = self.wbc.foot_positions(q)
            self.ground = ground_under_spheres(feet, self.foot_radius)
        if hold:
            ref, contact, scale = self._held(q), np.ones(4, bool), None
        elif plan is None or len(plan["t"]) == 0:
            ref, contact, scale = self._standing(q), np.ones(4, bool), None
        else:
            ref = reference_at(plan, t)
            contact = contact_flags_at(plan, t)
            if self.early_phase < 1.0:
                feet = self.wbc.foot_positions(q) if feet is None else feet
                depth = sphere_depth(self.ground, feet, self.foot_radius)
                contact = with_early_touchdowns(
                    contact,
                    phase_at(plan, t),
                    depth,
                    self.early,
                    self.early_phase,
                    self.early_depth,
                )
            scale = force_scale(plan, t, contact, self.fade, self.swing)
        kp, kd, normal = self._terrain_inputs(terrain)
        if self.seeds_history:
            self._seed_history(q, v, kp, kd, terms_ready=False)
        out = step_reference(
            self.wbc, q, v, ref, contact, normal, kp, kd, self.dt, normal_force_scale=scale
        )
        return self._finish(out, t)

    def warm_up(self) -> float:
        """Compile (or load from numba's cache) every kernel of a tick: the controller's
        (:meth:`WholeBodyController.warm_up`) and the plan interpolation's. Returns [s]."""
        t0 = time.perf_counter()
        plan_kernel.warm_up()
        self.wbc.warm_up()
        return time.perf_counter() - t0

    def note(self) -> str:
        """One-line status: kind, QP solve times, failure counts."""
        s = np.fromiter(self._solve_us, float) if self._solve_us else np.zeros(1)
        return (
            f"kind={self.wbc.kind} qp_p50_us={np.percentile(s, 50):.0f} "
            f"qp_p99_us={np.percentile(s, 99):.0f} solver_failures={self.failures} "
            f"rejected_states={self.rejected} mode={self.mode} {self.ages_note()}"
        )


def warm_up() -> float:
    """Compile (or load) the WBC's numba kernels once (``sbip warmup``, at install): the
    kernels' types do not depend on the robot, so ANYmal C's controller warms them all."""
    from sbip.config.layers import resolve

    return WbcTicker(resolve("anymal_c", None, None, {})).warm_up()


def main(argv: list[str] | None = None) -> int:
    """Run the whole-body controller service until stopped; return the exit code."""
    args = service_args("wbc", argv, "Hierarchical-QP whole-body controller (paper V).")
    setup_logging(args.verbose)
    cfg = config_from_args(args)
    ticker = WbcTicker(cfg)
    # Compile or load the numba HQP now, not inside the first control tick.
    warm = ticker.warm_up()
    log.info("wbc: compiled HQP ready in %.2f s", warm)
    node = ServiceNode.from_args("wbc", cfg, args)
    node.add_manifest_inputs()
    node.note = ticker.note()
    if ticker.latency is not None:
        _follow_emulator_latency(node, ticker.latency)
    log.info(
        "wbc: %s, %s contact, %.0f Hz, sigma %g (%s regularisation), terrain from %s",
        cfg["robot"]["name"],
        ticker.wbc.kind,
        cfg["rates"]["control_hz"],
        ticker.wbc.hqp.sigma,
        ticker.wbc.hqp.regularization,
        ticker.source,
    )

    def tick(t_ns: int, state: dict, inputs: dict) -> dict:
        rejected, failures, changes = ticker.rejected, ticker.failures, ticker.mode_changes
        fields = ticker.tick(t_ns, state, inputs["planner/plan"], inputs["estimator/terrain"])
        if ticker.latency is not None and "_recv_ns" in state:
            ticker.latency.add_own((time.time_ns() - state["_recv_ns"]) / 1e9)
        if ticker.rejected != rejected:
            node.reject("robot/state", f"state of robot {state['robot']!r} does not fit the model")
        if ticker.mode_changes != changes:
            node.state_note = ticker.mode  # stale_plan, stale_terrain, damping or running
        if (
            node.stats.ticks % 100 == 0
            or ticker.failures != failures
            or ticker.mode_changes != changes
        ):
            node.note = ticker.note()
        return {"robot/command": fields}

    node.use_state_source()  # state.source: mocap (robot/state) or state/estimate
    code = node.run_ticks(1.0 / cfg["rates"]["control_hz"], tick)
    log.info("wbc: %s", ticker.note())
    return code


def _follow_emulator_latency(node: ServiceNode, latency: LatencyEstimator) -> None:
    """Feed ``<backend>/status`` latency_p50_us (the backend's measured state->command delay)
    into ``latency`` (realtime). Runs on a bus thread: one float per status message."""

    def _on(rel: str, payload: bytes, t_recv: int) -> None:
        try:
            msg = decode("status", payload)
        except MessageError:
            return
        value = msg.get("latency_p50_us")
        if isinstance(value, int | float):
            latency.add_emulator(float(value) / 1e6)

    backend = str(node.cfg["backend"]["service"])
    node.bus.subscribe(f"{backend}/status", _on)
