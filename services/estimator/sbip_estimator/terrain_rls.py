"""Online kp, kd of the terrain: recursive least squares with forgetting and a prior
(beyond the paper, its future work; :class:`TerrainRLS`)."""

from __future__ import annotations

import numpy as np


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
        self._std: np.ndarray | None = None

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
        self._std = None

    def covariance(self) -> np.ndarray:
        """Covariance of the estimate, inflated when residuals exceed the assumed noise."""
        scale = max(1.0, self.residual_var / self.noise_var)
        (r00, r01), (r10, r11) = self.info
        det = r00 * r11 - r01 * r10
        return np.array([[r11, -r01], [-r10, r00]]) * (scale / det)

    def std(self) -> np.ndarray:
        """Standard deviations of the estimates (kp, kd); computed once per update (the
        estimator asks every tick, the RLS changes only when excited). Read-only."""
        if self._std is None:
            self._std = np.sqrt(np.diag(self.covariance()))
            self._std.flags.writeable = False
        return self._std
