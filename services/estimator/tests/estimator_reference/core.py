"""Terrain estimator core (paper Section IV-D, eqs. (22)-(23)), pure: arrays in, arrays out.

Per control tick:

1. Foot sphere centres and velocities from the state by Pinocchio forward kinematics.
   The point used for the terrain is the sphere's lowest point along the current terrain
   normal, ``p = centre - r * n`` (``n`` from the previous tick's plane, world z at
   start): on a plane this is the point that touches the ground, and a rolling sphere
   keeps it on the ground while the centre moves.
2. Touchdown detection from the contact schedule: the contact point at the tick the flag
   turns on is that foot's touchdown point.
3. The fading-memory filter (23) on the contact points of the stance feet (all three
   coordinates: a convex combination of points on a plane stays on that plane, so
   filtering x and y with z keeps a moving foothold on an incline consistent); swing feet
   keep their last filtered point.
4. The least-squares plane (22) through the four filtered points, and its unit normal.
5. Each stance foot's penetration ``n . (p_touchdown - p)`` (>= 0; 0 in swing; computed on
   the sphere centres, which gives the same number for a translating foot and does not
   jump when the estimated normal turns) and their
   average over the stance feet, ``delta_avg``, smoothed by the same filter (23) so that
   the commanded step height does not follow the terrain's oscillation.
6. Beyond the paper (its future work): an online estimate of the terrain's kp and kd by
   recursive least squares with exponential forgetting and a prior, from the total
   normal force ``m n . (a_com - g)`` against ``sum(delta)`` and ``sum(delta_dot)`` over
   the stance feet. ``a_com`` is the IMU's base acceleration ``R f_imu + g`` plus the
   legs' share, the backward difference of ``v_com - v_base`` from the kinematics (the
   stack's command carries only torques, so no commanded contact forces are at hand).

The filter gain beta is chosen from the terrain's second-order response: beta gives the
first-order filter (23) a stated amplitude gain (``filter_attenuation``) at the damped
natural frequency of the robot standing on ``filter_stance_feet`` feet of the prior
terrain, ``omega_d = sqrt(kp / m_share) * sqrt(1 - zeta^2)`` with
``m_share = m / filter_stance_feet`` and ``zeta = kd / (2 sqrt(kp m_share))``
(see :func:`filter_beta_for_gain`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from sbip.model.plane import fit_plane, plane_normal  # the contact plane (22)

GRAVITY = 9.81  # [m/s^2] world z is up, gravity is -GRAVITY along z


class EstimatorConfigError(ValueError):
    """A value in the ``[estimator]`` section is missing or out of range."""


# --------------------------------------------------------------------------------------
# Filter (23) and its gain
# --------------------------------------------------------------------------------------


def first_order_filter_gain(beta: float, omega: float, dt: float) -> float:
    """Amplitude gain of the fading-memory filter (23) at angular frequency ``omega``.

    ``x_hat_k = beta x_hat_{k-1} + (1 - beta) x_k`` has the transfer function
    ``H(z) = (1 - beta) / (1 - beta z^-1)``, so ``|H| = (1 - beta) / |1 - beta e^{-j w dt}|``.
    """
    return (1.0 - beta) / abs(1.0 - beta * np.exp(-1j * omega * dt))


def filter_beta_for_gain(gain: float, omega: float, dt: float) -> float:
    """Return the beta in [0, 1) whose filter (23) has amplitude ``gain`` at ``omega``.

    Squaring ``|H| = G`` gives ``(1 - G^2) b^2 - 2 (1 - G^2 cos(w dt)) b + (1 - G^2) = 0``;
    its two roots multiply to 1, and the smaller one is the stable filter.

    Args:
        gain: wanted amplitude ratio, in (0, 1).
        omega: angular frequency [rad/s] at which to reach it.
        dt: filter sample period [s].
    """
    if not 0.0 < gain < 1.0:
        raise ValueError(f"filter gain must be in (0, 1), got {gain}")
    c = math.cos(omega * dt)
    g2 = gain * gain
    a = 1.0 - g2
    b = 1.0 - g2 * c
    # b^2 - a^2 = g2 (1 - c) (2 - g2 (1 + c)) >= 0: every gain in (0, 1) is reachable.
    disc = max(b * b - a * a, 0.0)
    beta = (b - math.sqrt(disc)) / a
    return float(min(max(beta, 0.0), 1.0 - 1e-12))


def terrain_oscillation_frequency(kp: float, kd: float, mass: float) -> float:
    """Angular frequency [rad/s] of a mass on the spring-damper terrain (5).

    The damped frequency ``w_n sqrt(1 - zeta^2)`` when under-damped; the natural frequency
    ``w_n = sqrt(kp / m)`` otherwise (there is no oscillation then, and ``w_n`` sets the
    response time).
    """
    wn = math.sqrt(kp / mass)
    zeta = kd / (2.0 * math.sqrt(kp * mass))
    return wn * math.sqrt(1.0 - zeta * zeta) if zeta < 1.0 else wn


class FadingMemoryFilter:
    """Filter (23) on ``n`` points of dimension ``d``, updated only where ``mask`` is true.

    A point is initialised with its first measurement (not with zero), so the filter has
    no start-up transient.
    """

    def __init__(self, beta: float, n: int, d: int = 3) -> None:
        if not 0.0 <= beta < 1.0:
            raise ValueError(f"filter beta must be in [0, 1), got {beta}")
        self.beta = float(beta)
        self.state = np.zeros((n, d))
        self.initialised = np.zeros(n, dtype=bool)

    def update(self, x: np.ndarray, mask: np.ndarray) -> np.ndarray:
        """Filter the rows of ``x`` where ``mask``; return the state (a view, not a copy)."""
        new = mask & ~self.initialised
        self.state[new] = x[new]
        self.initialised |= new
        old = mask & ~new
        self.state[old] = self.beta * self.state[old] + (1.0 - self.beta) * x[old]
        return self.state


# --------------------------------------------------------------------------------------
# Online kp, kd: recursive least squares with forgetting and a prior
# --------------------------------------------------------------------------------------


def _solve2(m: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Solve a 2 x 2 positive definite system (the RLS information matrix)."""
    det = m[0, 0] * m[1, 1] - m[0, 1] * m[1, 0]
    return np.array([m[1, 1] * r[0] - m[0, 1] * r[1], m[0, 0] * r[1] - m[1, 0] * r[0]]) / det


class TerrainRLS:
    """Recursive least squares for ``y = kp * phi_0 + kd * phi_1`` with forgetting.

    Information form with stabilised forgetting: after ``k`` updates the estimate
    minimises ``sum_i lambda^(k-i) (y_i - phi_i . theta)^2 / sigma^2 +
    (theta - theta_0)' S_0^-1 (theta - theta_0)``, i.e.

        R_k = lambda R_{k-1} + phi phi' / sigma^2 + (1 - lambda) S_0^-1
        r_k = lambda r_{k-1} + phi y / sigma^2 + (1 - lambda) S_0^-1 theta_0
        theta_k = R_k^-1 r_k,  cov_k = R_k^-1.

    The prior term keeps a direction without excitation at the prior value and prior
    covariance instead of winding the covariance up (the classic failure of plain RLS
    with forgetting). The reported covariance is scaled by the ratio of the measured
    residual variance to ``sigma^2`` when the residuals are larger than assumed.
    """

    def __init__(
        self,
        prior: np.ndarray,
        prior_std: np.ndarray,
        forgetting: float,
        noise_std: float,
    ) -> None:
        if not 0.0 < forgetting <= 1.0:
            raise ValueError(f"forgetting factor must be in (0, 1], got {forgetting}")
        if noise_std <= 0.0 or np.any(np.asarray(prior_std) <= 0.0):
            raise ValueError("noise and prior standard deviations must be > 0")
        self.prior = np.asarray(prior, dtype=float).copy()
        self.prior_std = np.asarray(prior_std, dtype=float).copy()
        self.forgetting = float(forgetting)
        self.noise_var = float(noise_std) ** 2
        self._r0 = np.diag(1.0 / self.prior_std**2)
        self._r0_theta0 = self._r0 @ self.prior
        self.info = self._r0.copy()
        self.info_vec = self._r0_theta0.copy()
        self.theta = self.prior.copy()
        self.residual_var = self.noise_var
        self.n_updates = 0

    def update(self, phi: np.ndarray, y: float) -> None:
        """Add one measurement ``y = phi . theta + noise``."""
        lam = self.forgetting
        residual = y - float(phi @ self.theta)  # a priori, before this sample is used
        self.info *= lam
        self.info += np.outer(phi, phi) / self.noise_var + (1.0 - lam) * self._r0
        self.info_vec *= lam
        self.info_vec += phi * (y / self.noise_var) + (1.0 - lam) * self._r0_theta0
        self.theta = _solve2(self.info, self.info_vec)
        # Exponentially weighted residual variance, over the same memory as the estimate.
        w = max(1.0 - lam, 1e-3)
        self.residual_var = (1.0 - w) * self.residual_var + w * residual * residual
        self.n_updates += 1

    def covariance(self) -> np.ndarray:
        """Covariance of the estimate, inflated when residuals exceed the assumed noise."""
        scale = max(1.0, self.residual_var / self.noise_var)
        (r00, r01), (r10, r11) = self.info
        det = r00 * r11 - r01 * r10
        return np.array([[r11, -r01], [-r10, r00]]) * (scale / det)

    def std(self) -> np.ndarray:
        """Standard deviations of the estimates (kp, kd)."""
        return np.sqrt(np.diag(self.covariance()))


# --------------------------------------------------------------------------------------
# Parameters
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class EstimatorParams:
    """Constants of the estimator, from the config.

    Attributes:
        dt: control period [s].
        beta: filter gain of (23).
        foot_radius: foot sphere radius [m].
        foot_center_offset: sphere centre in the foot frame [m] (zero: at the frame).
        mass: robot mass [kg].
        kp_prior, kd_prior: prior terrain stiffness [N/m] and damping [N s/m].
        kp_prior_std, kd_prior_std: their prior standard deviations.
        forgetting: RLS forgetting factor per update.
        force_noise_std: std of the total normal force measurement [N].
        min_penetration: no RLS update while the stance penetrations sum to less [m].
        excitation_std_ratio: report an estimate once its std is below this fraction of
            the prior std; until then report the prior and the prior std.
        force_com_correction: add the legs' part of the centre-of-mass acceleration to the
            IMU's base acceleration (see :meth:`TerrainEstimator.total_force`).
        start_settled: the first state is a robot already resting on the prior terrain
            (e.g. after the emulator's settle phase): the first touchdown points are put
            the static sink ``m g / (n_stance kp_prior)`` above the feet, instead of at them.
    """

    dt: float
    beta: float
    foot_radius: float
    foot_center_offset: tuple[float, float, float]
    mass: float
    kp_prior: float
    kd_prior: float
    kp_prior_std: float
    kd_prior_std: float
    forgetting: float
    force_noise_std: float
    min_penetration: float
    excitation_std_ratio: float
    force_com_correction: bool = True
    start_settled: bool = False

    @classmethod
    def from_config(cls, cfg: dict[str, Any], mass: float) -> EstimatorParams:
        """Build from the resolved config (sections estimator, terrain, robot, rates)."""
        est = cfg.get("estimator", {})

        def number(key: str, default: float, low: float = 0.0, high: float = math.inf) -> float:
            value = est.get(key, default)
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise EstimatorConfigError(f"estimator.{key} must be a number, got {value!r}")
            if not (low <= value <= high) or not math.isfinite(value):
                raise EstimatorConfigError(
                    f"estimator.{key} must be within [{low}, {high}], got {value}"
                )
            return float(value)

        dt = 1.0 / float(cfg["rates"]["control_hz"])
        if est.get("prior_from_terrain", True):
            kp_prior = float(cfg["terrain"]["kp"])
            kd_prior = float(cfg["terrain"]["kd"])
        else:
            kp_prior = number("kp_prior", 2000.0, 1e-9)
            kd_prior = number("kd_prior", 100.0)
        std_ratio = number("prior_std_ratio", 1.0, 1e-6)
        if est.get("filter_beta_from_terrain", True):
            stance = number("filter_stance_feet", 2.0, 1.0, 4.0)
            omega = terrain_oscillation_frequency(kp_prior, kd_prior, mass / stance)
            gain = number("filter_attenuation", 0.25, 1e-6, 1.0 - 1e-6)
            beta = filter_beta_for_gain(gain, omega, dt)
        else:
            beta = number("filter_beta", 0.95, 0.0, 1.0 - 1e-12)
        offset = cfg["robot"].get("foot_center_offset", [0.0, 0.0, 0.0])
        if len(offset) != 3:
            raise EstimatorConfigError(f"robot.foot_center_offset must be 3 numbers: {offset}")
        return cls(
            dt=dt,
            beta=beta,
            foot_radius=float(cfg["robot"]["foot_radius"]),
            foot_center_offset=tuple(float(x) for x in offset),
            mass=float(mass),
            kp_prior=kp_prior,
            kd_prior=kd_prior,
            kp_prior_std=max(std_ratio * kp_prior, 1e-6),
            # A zero-damping prior still needs a spread: that of a damping ratio of 0.1
            # for a quarter of the mass.
            kd_prior_std=std_ratio * max(kd_prior, 0.1 * math.sqrt(kp_prior * mass)),
            forgetting=number("rls_forgetting", 0.998, 1e-6, 1.0),
            force_noise_std=number("force_noise_ratio", 0.05, 1e-9) * mass * GRAVITY,
            min_penetration=number("min_penetration", 0.002),
            excitation_std_ratio=number("excitation_std_ratio", 0.5, 1e-9, 1.0),
            force_com_correction=bool(est.get("force_com_correction", True)),
            start_settled=bool(est.get("start_settled", False)),
        )


# --------------------------------------------------------------------------------------
# Contact schedule from the plan
# --------------------------------------------------------------------------------------


def contact_at(plan_t: np.ndarray, plan_contact: np.ndarray, t: float) -> np.ndarray:
    """Contact flags [4] of the plan's sample at time ``t`` (zero-order hold).

    The latest sample with ``plan_t <= t``; before the first sample the first one, after
    the last the last one.
    """
    k = int(np.searchsorted(plan_t, t, side="right")) - 1
    k = min(max(k, 0), len(plan_t) - 1)
    return np.asarray(plan_contact[k], dtype=bool).copy()


# --------------------------------------------------------------------------------------
# Kinematics
# --------------------------------------------------------------------------------------


class FootKinematics:
    """Foot sphere centres and velocities in the world frame, by Pinocchio.

    Args:
        robot_model: ``sbip.model.robot_model.RobotModel``.
        center_offset: sphere centre in the foot frame [m]; a frame is added at it.
    """

    def __init__(self, robot_model: Any, center_offset: tuple[float, float, float]) -> None:
        import pinocchio as pin

        self._pin = pin
        self.model = pin.Model(robot_model.model)  # own copy: frames may be added
        self.frame_ids: list[int] = []
        for fid in robot_model.foot_frame_ids:
            if np.allclose(center_offset, 0.0):
                self.frame_ids.append(fid)
                continue
            frame = self.model.frames[fid]
            placement = frame.placement * pin.SE3(np.eye(3), np.asarray(center_offset))
            new = pin.Frame(
                frame.name + "_sphere", frame.parentJoint, fid, placement, pin.FrameType.OP_FRAME
            )
            self.frame_ids.append(self.model.addFrame(new))
        self.data = self.model.createData()
        self.n_feet = len(self.frame_ids)
        self._q = np.zeros(self.model.nq)
        self.positions = np.zeros((self.n_feet, 3))
        self.velocities = np.zeros((self.n_feet, 3))
        self.com_velocity = np.zeros(3)

    def compute(
        self, q: np.ndarray, v: np.ndarray, with_com: bool = False
    ) -> tuple[np.ndarray, np.ndarray]:
        """Return (centres [4,3], velocities [4,3]) in the world frame (views, reused);
        with ``with_com`` also update ``com_velocity`` (world).

        Raises:
            ValueError: ``q`` or ``v`` has the wrong size, or a zero quaternion.
        """
        pin = self._pin
        if np.shape(q) != (self.model.nq,) or np.shape(v) != (self.model.nv,):
            raise ValueError(
                f"state sizes q {np.shape(q)}, v {np.shape(v)}; the model needs "
                f"q ({self.model.nq},), v ({self.model.nv},)"
            )
        if not np.linalg.norm(q[3:7]) > 0.0:
            raise ValueError("base quaternion is zero")
        self._q[:] = q
        quat = self._q[3:7]
        quat /= np.linalg.norm(quat)  # tolerate slightly non-unit quaternions
        pin.forwardKinematics(self.model, self.data, self._q, v)
        for i, fid in enumerate(self.frame_ids):
            self.positions[i] = pin.updateFramePlacement(self.model, self.data, fid).translation
            self.velocities[i] = pin.getFrameVelocity(
                self.model, self.data, fid, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
            ).linear
        if with_com:
            pin.centerOfMass(self.model, self.data, self._q, v)
            self.com_velocity[:] = self.data.vcom[0]
        return self.positions, self.velocities


def quaternion_to_matrix(quat_xyzw: np.ndarray) -> np.ndarray:
    """Rotation matrix of a unit quaternion in x y z w order."""
    x, y, z, w = np.asarray(quat_xyzw, dtype=float) / np.linalg.norm(quat_xyzw)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


# --------------------------------------------------------------------------------------
# The estimator
# --------------------------------------------------------------------------------------


class TerrainEstimator:
    """Terrain plane, penetrations and kp, kd from the robot state and contact schedule.

    Args:
        params: :class:`EstimatorParams`.
        robot_model: ``sbip.model.robot_model.RobotModel`` (feet in config order).
    """

    def __init__(self, params: EstimatorParams, robot_model: Any) -> None:
        self.params = params
        self.kin = FootKinematics(robot_model, params.foot_center_offset)
        n = self.kin.n_feet
        self.filter = FadingMemoryFilter(params.beta, n)
        self._delta_filter = FadingMemoryFilter(params.beta, 1, 1)
        self.rls = TerrainRLS(
            prior=np.array([params.kp_prior, params.kd_prior]),
            prior_std=np.array([params.kp_prior_std, params.kd_prior_std]),
            forgetting=params.forgetting,
            noise_std=params.force_noise_std,
        )
        self.normal = np.array([0.0, 0.0, 1.0])
        self.plane = np.zeros(3)
        self.prev_contact = np.zeros(n, dtype=bool)
        self.touchdown = np.zeros((n, 3))
        self.contact_points = np.zeros((n, 3))
        self.penetration = np.zeros(n)
        self.penetration_rate = np.zeros(n)
        self.normal_force = 0.0
        self._com_offset_velocity: np.ndarray | None = None
        self._phi = np.zeros(2)
        self._all = np.ones(n, dtype=bool)

    def step(
        self,
        q: np.ndarray,
        v: np.ndarray,
        imu_linear_acceleration: np.ndarray,
        contact: np.ndarray,
    ) -> dict[str, Any]:
        """Advance one control tick.

        Args:
            q: configuration [19] (Pinocchio order, base position world, quaternion xyzw).
            v: velocity [18] (base twist in the base frame, joint velocities).
            imu_linear_acceleration: specific force [3] in the base frame (incl. gravity).
            contact: scheduled contact flags [4] in config foot order.

        Returns:
            The fields of a ``terrain_estimate`` message (no header): plane, normal,
            filtered_points, penetration, delta_avg, contact, kp_est, kd_est, kp_std,
            kd_std.
        """
        p = self.params
        contact = np.asarray(contact, dtype=bool)
        centres, velocities = self.kin.compute(q, v, with_com=p.force_com_correction)
        # Lowest point of each sphere along the last known normal.
        np.subtract(centres, p.foot_radius * self.normal, out=self.contact_points)

        # Touchdown stores the sphere centre: the sink along the current normal is the
        # same for the centre as for the lowest point (both shift by r n), and it does not
        # jump when the estimated normal turns.
        touched = contact & ~self.prev_contact
        self.touchdown[touched] = centres[touched]
        if p.start_settled and not self.filter.initialised.any() and contact.any():
            sink = p.mass * GRAVITY / (contact.sum() * p.kp_prior)
            self.touchdown[touched] += sink * self.normal
        self.prev_contact[:] = contact

        # Every foot gets a first point, so the plane exists from the first tick.
        mask = contact | ~self.filter.initialised
        filtered = self.filter.update(self.contact_points, mask)
        self.plane = fit_plane(filtered)
        self.normal = plane_normal(self.plane)

        sink = (self.touchdown - centres) @ self.normal
        self.penetration[:] = np.where(contact, np.maximum(sink, 0.0), 0.0)
        rate = -(velocities @ self.normal)
        self.penetration_rate[:] = np.where(self.penetration > 0.0, rate, 0.0)
        if contact.any():
            mean_sink = np.array([[self.penetration[contact].mean()]])
            self._delta_filter.update(mean_sink, np.ones(1, dtype=bool))
        delta_avg = float(self._delta_filter.state[0, 0])

        self.normal_force = float(self.normal @ self.total_force(q, v, imu_linear_acceleration))
        self._phi[0] = self.penetration.sum()
        self._phi[1] = self.penetration_rate.sum()
        if self._phi[0] >= p.min_penetration:
            self.rls.update(self._phi, self.normal_force)
        kp_est, kd_est, kp_std, kd_std = self.terrain_parameters()

        return {
            "plane": self.plane.copy(),
            "normal": self.normal.copy(),
            "filtered_points": filtered.copy(),
            "penetration": self.penetration.copy(),
            "delta_avg": delta_avg,
            "contact": contact.copy(),
            "kp_est": kp_est,
            "kd_est": kd_est,
            "kp_std": kp_std,
            "kd_std": kd_std,
        }

    def total_force(self, q: np.ndarray, v: np.ndarray, imu: np.ndarray) -> np.ndarray:
        """Sum of the contact forces [3] (world): ``m (a_com - g)``.

        The IMU (at the base origin) gives ``a_base - g = R f_imu``. With
        ``force_com_correction`` the legs' share is added: ``a_com = a_base +
        d/dt (v_com - v_base)``, the derivative by a backward difference of the
        kinematic velocities (zero on the first tick). Call after ``kin.compute``.
        """
        p = self.params
        rot = quaternion_to_matrix(q[3:7])
        accel = rot @ imu
        if p.force_com_correction:
            offset = self.kin.com_velocity - rot @ v[:3]
            if self._com_offset_velocity is not None:
                accel = accel + (offset - self._com_offset_velocity) / p.dt
            self._com_offset_velocity = offset
        return p.mass * accel

    def terrain_parameters(self) -> tuple[float, float, float, float]:
        """(kp, kd, kp_std, kd_std): the RLS estimate where it is excited, else the prior."""
        p = self.params
        theta = self.rls.theta
        std = self.rls.std()
        prior = (p.kp_prior, p.kd_prior)
        prior_std = (p.kp_prior_std, p.kd_prior_std)
        out = []
        for i in range(2):
            if std[i] < p.excitation_std_ratio * prior_std[i]:
                out.append((float(theta[i]), float(std[i])))
            else:
                out.append((prior[i], prior_std[i]))
        return out[0][0], out[1][0], out[0][1], out[1][1]
