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
the plan. The rule (:func:`input_mode`) is the same in lockstep and realtime.

Run: ``sbip service wbc --robot anymal_c --wbc soft`` (``--help`` for flags).
"""

from __future__ import annotations

import collections
import logging
import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import pinocchio as pin

from sbip.cli.args import config_from_args, service_args
from sbip.model.plane import ground_under_spheres, sphere_depth
from sbip.model.robot_model import RobotModel, build_robot_model
from sbip.runtime.messages import MessageError, decode
from sbip.runtime.node import ServiceNode, setup_logging
from sbip_wbc import plan_kernel
from sbip_wbc.controller import Reference, WbcOutput, WholeBodyController
from sbip_wbc.controller_reference import step_reference
from sbip_wbc.reference import (
    PlanCursor,
    contact_flags_at,
    force_scale,
    phase_at,
    reference_at,
    with_early_touchdowns,
)

log = logging.getLogger("sbip")

# Input modes of the WBC (the node's status state; "running" is the normal one).
RUNNING, STALE_PLAN, STALE_TERRAIN, DAMPING = "running", "stale_plan", "stale_terrain", "damping"


@dataclass(frozen=True)
class StaleLimits:
    """Ages [s] past which an input is stale (``wbc.plan_max_age``, ``terrain_max_age``)
    and past which the WBC damps the joints (``wbc.damp_after``)."""

    plan_max_age: float
    terrain_max_age: float
    damp_after: float

    def __post_init__(self) -> None:
        if not (0.0 < self.plan_max_age <= self.damp_after):
            raise ValueError("need 0 < wbc.plan_max_age <= wbc.damp_after")
        if not (0.0 < self.terrain_max_age <= self.damp_after):
            raise ValueError("need 0 < wbc.terrain_max_age <= wbc.damp_after")

    @classmethod
    def from_config(cls, wcfg: dict[str, Any]) -> StaleLimits:
        """The limits of the ``wbc`` config section (config/stack.toml)."""
        return cls(
            float(wcfg["plan_max_age"]), float(wcfg["terrain_max_age"]), float(wcfg["damp_after"])
        )


def input_mode(plan_age: float | None, terrain_age: float | None, limits: StaleLimits) -> str:
    """The WBC's mode for the ages [s] of its plan and terrain estimate (None: none
    received yet, the start-up stand; not stale). A negative age (the state older than
    the input: a late state on a loaded host) is fresh, unless the input is stamped more
    than ``damp_after`` ahead: a wrong clock, which never gets old, so damping. Damping
    wins over the holds, a stale plan over a stale terrain."""

    ahead = -limits.damp_after
    if _over(plan_age, ahead, limits.damp_after) or _over(terrain_age, ahead, limits.damp_after):
        return DAMPING
    if _over(plan_age, ahead, limits.plan_max_age):
        return STALE_PLAN
    if _over(terrain_age, ahead, limits.terrain_max_age):
        return STALE_TERRAIN
    return RUNNING


def _over(age: float | None, ahead: float, limit: float) -> bool:
    return age is not None and not (ahead <= age <= limit)  # NaN: stale


def _age(t_ns: int, msg: dict | None) -> float | None:
    """Robot-time age [s] of a decoded input at the state stamp ``t_ns`` (None: no input or
    no header, e.g. a plan built in process)."""
    header = None if msg is None else msg.get("header")
    return None if header is None else (t_ns - header["stamp"]) / 1e9


class LatencyEstimator:
    """State-to-actuation delay for the realtime state prediction.

    Filtered (exponentially, weight ``weight`` per sample, the first sample taken as is)
    and clamped to [0, ``max_s``]; ``fallback`` until a sample arrives. Samples are the
    emulator's measured state->command latency (``sim/status`` latency_p50_us, which
    includes both transports) or, for ``source="own"``, the WBC's own state-receive to
    command-publish time plus ``transport`` [s]. Non-positive and non-finite samples are
    ignored (an emulator that does not measure reports 0).
    """

    def __init__(
        self,
        fallback: float,
        max_s: float,
        weight: float,
        source: str,
        transport: float = 0.0,
    ) -> None:
        if source not in ("emulator", "own", "fixed"):
            raise ValueError(f"wbc.latency_source must be emulator, own or fixed, got {source!r}")
        if not (max_s >= 0.0 and 0.0 < weight <= 1.0 and transport >= 0.0):
            raise ValueError("need wbc.latency_max >= 0, 0 < latency_filter <= 1, transport >= 0")
        self.fallback = min(max(float(fallback), 0.0), max_s)
        self.max_s = float(max_s)
        self.weight = float(weight)
        self.source = source
        self.transport = float(transport)
        self.filtered: float | None = None
        self.samples = 0

    @classmethod
    def from_config(cls, wcfg: dict[str, Any]) -> LatencyEstimator:
        """The estimator of the ``wbc`` config section (realtime; the defaults are in
        config/stack.toml)."""
        return cls(
            float(wcfg["state_prediction_realtime"]),
            float(wcfg["latency_max"]),
            float(wcfg["latency_filter"]),
            str(wcfg["latency_source"]),
            float(wcfg["latency_transport"]),
        )

    def _add(self, sample: float) -> None:
        if not (math.isfinite(sample) and sample > 0.0):
            return
        self.samples += 1
        f = self.filtered
        self.filtered = sample if f is None else f + self.weight * (sample - f)

    def add_emulator(self, latency_s: float) -> None:
        """A measured state->command latency of the emulator [s]."""
        if self.source == "emulator":
            self._add(latency_s)

    def add_own(self, receive_to_publish_s: float) -> None:
        """The WBC's own time from state receive to command publish [s]."""
        if self.source == "own":
            self._add(receive_to_publish_s + self.transport)

    @property
    def value(self) -> float:
        """The prediction horizon [s]."""
        if self.filtered is None:
            return self.fallback
        return min(max(self.filtered, 0.0), self.max_s)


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
        pa, ta = _age(t_ns, plan), _age(t_ns, terrain)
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
        t = t_ns / 1e9
        if self.latency is not None:
            self.predict = self.latency.value
        if self.predict > 0.0 and self.last is not None:
            # Latency compensation: the command acts `predict` seconds after the state was
            # measured, so plan it for the state predicted that far with the last solved
            # accelerations.
            h, a = self.predict, self.last.v_dot
            q = pin.integrate(self.robot.model, q, v * h + 0.5 * a * h * h)
            v = v + a * h
            t = t + h
        terms = False
        if self.ground is None:
            self.ground = ground_under_spheres(self.wbc.foot_positions(q), self.foot_radius)
        if hold:
            ref, contact, scale = self._held(q), np.ones(4, bool), None
        elif plan is None or len(plan["t"]) == 0:
            if self._stand_ref is None:  # hold the pose of the first tick
                self._stand_ref = self.wbc.standing_reference(q)
            ref, contact, scale = self._stand_ref, np.ones(4, bool), None
        else:
            cur = self._cursor
            cur.at(plan, t)
            ref = cur.reference()
            contact = cur.contact()
            if self.early_phase < 1.0:
                # The step's own model terms give the foot positions (no second FK).
                feet = self.wbc.model_terms(q, v)
                terms = True
                planned, contact = contact, np.empty(4, dtype=bool)
                plan_kernel.early_contact(
                    planned, cur.phase(), self.ground, feet, self.foot_radius, self.early,
                    self.early_phase, self.early_depth, contact,
                )  # fmt: skip
            scale = cur.force_scale(contact, self.fade, self.swing)
        if terrain is not None and self.source == "estimate":
            kp, kd, normal = terrain["kp_est"], terrain["kd_est"], terrain["normal"]
        else:
            kp, kd = self.cfg["terrain"]["kp"], self.cfg["terrain"]["kd"]
            normal = terrain["normal"] if terrain is not None else np.array([0.0, 0.0, 1.0])
        out = self.wbc.step(
            q, v, ref, contact, normal, kp, kd, self.dt, normal_force_scale=scale, terms_ready=terms
        )
        return self._finish(out, t)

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
        if self.latency is not None:
            self.predict = self.latency.value
        if self.predict > 0.0 and self.last is not None:
            # Latency compensation: the command acts `predict` seconds after the state was
            # measured, so plan it for the state predicted that far with the last solved
            # accelerations.
            h, a = self.predict, self.last.v_dot
            q = pin.integrate(self.robot.model, q, v * h + 0.5 * a * h * h)
            v = v + a * h
            t = t + h
        feet = None
        if self.ground is None:
            feet = self.wbc.foot_positions(q)
            self.ground = ground_under_spheres(feet, self.foot_radius)
        if hold:
            ref, contact, scale = self._held(q), np.ones(4, bool), None
        elif plan is None or len(plan["t"]) == 0:
            if self._stand_ref is None:  # hold the pose of the first tick
                self._stand_ref = self.wbc.standing_reference(q)
            ref, contact, scale = self._stand_ref, np.ones(4, bool), None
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
        if terrain is not None and self.source == "estimate":
            kp, kd, normal = terrain["kp_est"], terrain["kd_est"], terrain["normal"]
        else:
            kp, kd = self.cfg["terrain"]["kp"], self.cfg["terrain"]["kd"]
            normal = terrain["normal"] if terrain is not None else np.array([0.0, 0.0, 1.0])
        out = step_reference(
            self.wbc, q, v, ref, contact, normal, kp, kd, self.dt, normal_force_scale=scale
        )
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
