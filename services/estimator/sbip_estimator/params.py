"""The estimator's constants, read once from the resolved config (:class:`EstimatorParams`)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from sbip_estimator.fading_memory import filter_beta_for_gain, terrain_oscillation_frequency

GRAVITY = 9.81  # [m/s^2] world z is up, gravity is -GRAVITY along z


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
            IMU's base acceleration (see :meth:`sbip_estimator.core.TerrainEstimator.total_force`).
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
        est = cfg["estimator"]

        # Ranges are checked once, when the config is resolved (sbip.config.schema).
        def number(key: str) -> float:
            return float(est[key])

        dt = 1.0 / float(cfg["rates"]["control_hz"])
        if est["prior_from_terrain"]:
            kp_prior = float(cfg["terrain"]["kp"])
            kd_prior = float(cfg["terrain"]["kd"])
        else:
            kp_prior = number("kp_prior")
            kd_prior = number("kd_prior")
        std_ratio = number("prior_std_ratio")
        if est["filter_beta_from_terrain"]:
            stance = number("filter_stance_feet")
            omega = terrain_oscillation_frequency(kp_prior, kd_prior, mass / stance)
            gain = number("filter_attenuation")
            beta = filter_beta_for_gain(gain, omega, dt)
        else:
            beta = number("filter_beta")
        offset = cfg["robot"]["foot_center_offset"]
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
            forgetting=number("rls_forgetting"),
            force_noise_std=number("force_noise_ratio") * mass * GRAVITY,
            min_penetration=number("min_penetration"),
            excitation_std_ratio=number("excitation_std_ratio"),
            force_com_correction=bool(est["force_com_correction"]),
            start_settled=bool(est["start_settled"]),
        )
