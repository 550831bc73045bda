"""The plan's samples: the generalized trajectory of one step at ``1 / control_hz`` (base by
the footsteps' pendulum flows (17), feet by :class:`sbip_planner.foot_motion.FootMotion`)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from sbip_planner import kernels
from sbip_planner.foot_motion import FootMotion
from sbip_planner.gait import TrotGait
from sbip_planner.lip import StepModel
from sbip_planner.params import PlannerParams
from sbip_planner.terrain_belief import TerrainBelief
from sbip_planner.trajectory import base_rotation, quaternion_from_matrix


@dataclass(slots=True)
class SampleInputs:
    """What the trajectory sampling of one step reads (besides the planner's state).

    Attributes:
        t: time of the state [s].
        base_pos, base_vel: measured base position and velocity (world) [3].
        zmp: the MPC's ZMPs of the current and the next footsteps [horizon + 1, 2].
        current, future: the pendulum models of the current and the later footsteps.
        t0, t_end: start and end of the current footstep [s].
        footholds: [n_feet, 3] touchdown targets.
        terrain: the step's terrain belief.
        yaw_cmd: the yaw command at ``t`` [rad].
        yaw_rate: the heading's rate while stepping [rad/s].
    """

    t: float
    base_pos: np.ndarray
    base_vel: np.ndarray
    zmp: np.ndarray
    current: StepModel
    future: StepModel
    t0: float
    t_end: float
    footholds: np.ndarray
    terrain: TerrainBelief
    yaw_cmd: float
    yaw_rate: float


class TrajectorySampler:
    """Samples a step's plan at the ``n_samples`` times ``t + k / control_hz``.

    Args:
        p: the planner's settings.
        gait: the planner's gait (its schedule is read, never changed).
        feet: the planner's feet (their swings are sampled).
    """

    def __init__(self, p: PlannerParams, gait: TrotGait, feet: FootMotion) -> None:
        self.p = p
        self.gait = gait
        self.feet = feet
        self._sample_steps = np.arange(p.n_samples)
        self._z_axis = np.array([0.0, 0.0, 1.0])
        self._no_states = np.zeros((0, 2, 2))
        self._no_zmp = np.zeros((0, 2))
        self._no_rates = np.zeros(0)

    def sample(self, inp: SampleInputs) -> dict[str, Any]:
        """Sample the generalized trajectory at 1/control_hz from ``inp.t``.

        Vectorised over the samples (feet by the compiled kernel, base by stacked numpy);
        element by element the same operations as the per-sample loop it replaces.
        """
        p, t, belief = self.p, inp.t, inp.terrain
        n = p.n_samples
        ts = t + p.control_dt * self._sample_steps
        k_idx, stepping, contact, phase = self.gait.schedule(ts)
        j = k_idx - self.gait.grid_index(t)
        fp, fv, fa = self.feet.sample(ts, j, contact, inp.t0, inp.footholds, belief)
        s, u, w2 = self._pendulum_states(inp, ts, j, stepping)
        bp = np.empty((n, 3))
        bv = np.empty((n, 3))
        ba = np.empty((n, 3))
        quat = np.empty((n, 4))
        omega = np.empty((n, 3))
        yaw = np.empty(n)
        orient = p.kind == "soft" and p.orient_to_terrain
        normal = belief.normal
        # (a copy: a decoded terrain's array is read-only, and a read-only argument would
        # compile a second kernel signature at the first tick that passes one)
        ground = np.array(belief.ground, dtype=float)
        kernels.fill_base(
            ts, stepping, s, u, w2, fp, float(t), float(inp.t_end), float(inp.yaw_cmd),
            float(inp.yaw_rate), ground, float(belief.h_com),
            normal if orient else self._z_axis, not orient, bp, bv, ba, quat, omega, yaw,
        )  # fmt: skip
        if orient:
            for k, yk in enumerate(yaw):
                quat[k] = quaternion_from_matrix(base_rotation(yk, normal))
        return {
            "t": ts,
            "base_position": bp,
            "base_velocity": bv,
            "base_acceleration": ba,
            "base_orientation": quat,
            "base_angular_velocity": omega,
            "foot_positions": fp,
            "foot_velocities": fv,
            "foot_accelerations": fa,
            "contact": contact,
            "phase": phase,
        }

    def _pendulum_states(
        self, inp: SampleInputs, ts: np.ndarray, j: np.ndarray, stepping: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """CoM states [m, 2 axes, (position, velocity)], ZMPs [m, 2] and pendulum rates
        omega^2 [m] of the m stepping samples, by stacked numpy (BLAS products as in the
        per-sample code; the closed-form flows by the compiled kernel)."""
        p, t, zmp, current, future = self.p, inp.t, inp.zmp, inp.current, inp.future
        st = np.flatnonzero(stepping)
        m = st.size
        if not m:
            return self._no_states, self._no_zmp, self._no_rates
        s_now = np.array([[inp.base_pos[0], inp.base_vel[0]], [inp.base_pos[1], inp.base_vel[1]]])
        jj = np.minimum(j[st], p.horizon)
        jj_list = jj.tolist()
        # CoM state at the end of the current footstep and after each later one (as far as
        # the samples reach).
        ends: list[np.ndarray] = []
        if jj_list[-1] > 0:
            a0, b0 = current.matrices()
            ends.append(s_now @ a0.T + np.outer(zmp[0], b0))
            af, bf = future.matrices()
            for jx in range(1, jj_list[-1]):
                ends.append(ends[jx - 1] @ af.T + np.outer(zmp[jx], bf))
        tk = ts[st]
        # The samples in the current footstep come first (jj is non-decreasing).
        n_cur = jj_list.count(0)
        flows = np.empty((m, 2, 2))
        b = np.empty((m, 2))
        w2 = np.empty(m)
        for model, lo, hi, taus in (
            (current, 0, n_cur, tk[:n_cur] - t),
            (future, n_cur, m, tk[n_cur:] - (inp.t0 + jj[n_cur:] * p.swing_duration)),
        ):
            if hi == lo:
                continue
            if model.constant:  # closed form, compiled (StepModel.flows' arithmetic)
                w = math.sqrt(max(model.omega2[0], 0.0))
                kernels.pendulum_flows(taus, w, model.duration, flows[lo:hi], b[lo:hi])
                w2[lo:hi] = float(model.omega2[0])
            else:
                f, w2_f = model.flows(taus.tolist())
                flows[lo:hi] = f
                w2[lo:hi] = w2_f
                b[lo:hi, 0] = 1.0 - f[:, 0, 0]
                b[lo:hi, 1] = -f[:, 1, 0]
        s_start = np.array([s_now if jx == 0 else ends[jx - 1] for jx in jj_list])
        u = zmp[jj]
        s = np.matmul(s_start, flows.transpose(0, 2, 1)) + u[:, :, None] * b[:, None, :]
        return s, u, w2
