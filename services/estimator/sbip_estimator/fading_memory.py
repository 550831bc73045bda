"""The fading-memory filter (23) and the choice of its gain from the terrain's response.

The gain beta is chosen from the terrain's second-order response: beta gives the
first-order filter (23) a stated amplitude gain (``filter_attenuation``) at the damped
natural frequency of the robot standing on ``filter_stance_feet`` feet of the prior
terrain (:func:`filter_beta_for_gain`, :func:`terrain_oscillation_frequency`).
"""

from __future__ import annotations

import math

import numpy as np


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
        self._all_initialised = False

    @property
    def all_initialised(self) -> bool:
        """Every point has had its first measurement."""
        return self._all_initialised

    def update_scalar(self, x: float) -> float:
        """:meth:`update` of a 1 x 1 filter with the mask set, on a scalar (same arithmetic)."""
        if self.initialised[0]:
            value = self.beta * self.state[0, 0] + (1.0 - self.beta) * x
        else:
            value = x
            self.initialised[0] = True
            self._all_initialised = True
        self.state[0, 0] = value
        return float(self.state[0, 0])

    def update(self, x: np.ndarray, mask: np.ndarray) -> np.ndarray:
        """Filter the rows of ``x`` where ``mask``; return the state (a view, not a copy)."""
        if self._all_initialised:  # every tick after the first: no first measurements
            blend = self.beta * self.state + (1.0 - self.beta) * x
            np.copyto(self.state, blend, where=mask[:, None])
            return self.state
        new = mask & ~self.initialised
        self.state[new] = x[new]
        self.initialised |= new
        old = mask & ~new
        self.state[old] = self.beta * self.state[old] + (1.0 - self.beta) * x[old]
        self._all_initialised = bool(self.initialised.all())
        return self.state
