"""Pendulum models of one footstep: the LIP / linearised SBIP closed form (9)-(10) and the
time-varying SBIP, whose vertical mass-spring-damper (8) is solved in closed form and
whose horizontal dynamics (6)-(7) are discretised along it.

Both give, for a step of duration ``T`` with the ZMP held at ``u``, the affine map of the
horizontal state ``s = [x, xdot]`` from the start of the step to time ``tau``:

    s(tau) = A(tau) s(0) + B(tau) u

so the MPC built on either stays a QP. Pure functions and small value objects, no I/O.
"""

from __future__ import annotations

import math

import numpy as np

GRAVITY = 9.81  # [m/s^2]


def lip_matrices(omega: float, t: float) -> tuple[np.ndarray, np.ndarray]:
    """Closed-form A(t), B(t) of (10) for the pendulum ``xddot = omega^2 (x - u)``.

    Args:
        omega: natural frequency sqrt(g / h) [1/s]; 0 gives the free-mass limit.
        t: elapsed time [s].

    Returns:
        ``A`` (2, 2) and ``B`` (2,), with ``s(t) = A s(0) + B u``.
    """
    wt = omega * t
    ch = math.cosh(wt)
    sh = math.sinh(wt)
    # sinh(wt) / w -> t as w -> 0 (the mass then coasts and the ZMP has no effect).
    sh_over_w = sh / omega if omega > 1e-12 else t
    a = np.array([[ch, sh_over_w], [omega * sh, ch]])
    b = np.array([1.0 - ch, -omega * sh])
    return a, b


def _pendulum_flow(omega2: float, dt: float) -> np.ndarray:
    """exp([[0, 1], [omega2, 0]] dt) for omega2 >= 0 (relative coordinates x - u)."""
    w = math.sqrt(max(omega2, 0.0))
    ch = math.cosh(w * dt)
    sh = math.sinh(w * dt)
    return np.array([[ch, sh / w if w > 1e-12 else dt], [w * sh, ch]])


def msd_flow(stiffness: float, damping: float, mass: float, t: float) -> np.ndarray:
    """exp(M t) for the mass-spring-damper ``M = [[0, 1], [-k/m, -d/m]]``, in closed form.

    Cayley-Hamilton for 2x2: ``exp(M t) = e^{s t} (cosh(q t) I + sinh(q t)/q (M - s I))``
    with ``s = tr(M)/2`` and ``q = sqrt(s^2 - det M)``; complex ``q`` covers the
    underdamped case and ``sinh(q t)/q -> t`` the critically damped one.
    """
    m = np.array([[0.0, 1.0], [-stiffness / mass, -damping / mass]])
    s = 0.5 * (m[0, 0] + m[1, 1])
    q = np.sqrt(complex(s * s - (m[0, 0] * m[1, 1] - m[0, 1] * m[1, 0])))
    qt = q * t
    ch = np.cosh(qt)
    sh_over_q = np.sinh(qt) / q if abs(q) > 1e-12 else t
    out = math.exp(s * t) * (ch * np.eye(2) + sh_over_q * (m - s * np.eye(2)))
    return np.real(out)


def msd_response(
    stiffness: float, damping: float, mass: float, delta0: float, ddelta0: float, t: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Penetration delta(t) and its rate of the SBIP vertical dynamics (8).

    ``m deltaddot = m g - k delta - d deltadot`` (the contact point sinks under the weight),
    started at ``(delta0, ddelta0)``.

    Args:
        stiffness, damping: effective terrain k [N/m], d [N s/m] of the support feet.
        mass: robot mass [kg].
        delta0, ddelta0: initial penetration [m] and rate [m/s].
        t: times [s] from the start.

    Returns:
        ``delta`` and ``deltadot`` at ``t``.
    """
    t = np.atleast_1d(np.asarray(t, dtype=float))
    delta_eq = mass * GRAVITY / stiffness
    e0 = np.array([delta0 - delta_eq, ddelta0])
    # The flow of msd_flow, vectorised over t: e(t) = e^{st} (cosh(qt) e0 + sinh(qt)/q (M - sI) e0).
    m = np.array([[0.0, 1.0], [-stiffness / mass, -damping / mass]])
    s = 0.5 * m[1, 1]
    q = np.sqrt(complex(s * s - stiffness / mass))
    shifted = (m - s * np.eye(2)) @ e0
    ch = np.cosh(q * t)
    sh_over_q = np.sinh(q * t) / q if abs(q) > 1e-12 else t.astype(complex)
    out = np.exp(s * t)[:, None] * np.real(
        ch[:, None] * e0[None, :] + sh_over_q[:, None] * shifted[None, :]
    )
    return out[:, 0] + delta_eq, out[:, 1]


class StepModel:
    """Horizontal dynamics of one footstep with the ZMP held constant.

    The linearised model (LIP, or SBIP neglecting the vertical motion) has a constant
    ``omega^2 = g / h``. The time-varying SBIP has ``omega^2(t) = (g + zddot(t)) / h`` with
    ``g + zddot = (k delta + d deltadot) / m`` from (8), clipped at 0 because the terrain
    cannot pull (5); it is held piecewise constant on ``substeps`` intervals (midpoint
    value) and each interval's flow is exact.
    """

    def __init__(self, duration: float, omega2: np.ndarray | float) -> None:
        """Args:
        duration: step duration [s] (>= 0).
        omega2: constant omega^2 [1/s^2], or per-interval values (equal intervals).
        """
        self.duration = float(duration)
        w2 = np.atleast_1d(np.asarray(omega2, dtype=float))
        self.omega2 = np.maximum(w2, 0.0)
        self.constant = self.omega2.size == 1
        n = self.omega2.size
        self.dt = self.duration / n
        self._end: tuple[np.ndarray, np.ndarray] | None = None
        self._cum: np.ndarray | None = None
        if not self.constant:  # (a constant model's flow is one closed form)
            # Cumulative flows at the interval boundaries, so that any tau costs one product.
            # (_pendulum_flow of each interval built in one array; the chained products
            # are the same BLAS calls as before, into place.)
            dt = self.dt
            steps = []
            for w2 in self.omega2.tolist():
                w = math.sqrt(max(w2, 0.0))
                ch = math.cosh(w * dt)
                sh = math.sinh(w * dt)
                steps.append(((ch, sh / w if w > 1e-12 else dt), (w * sh, ch)))
            flows = np.array(steps)
            self._cum = np.empty((n + 1, 2, 2))
            self._cum[0] = np.eye(2)
            for i in range(n):
                np.matmul(flows[i], self._cum[i], out=self._cum[i + 1])

    @classmethod
    def linear(cls, duration: float, height: float, gravity: float = GRAVITY) -> StepModel:
        """LIP / linearised SBIP step: omega^2 = g / h."""
        return cls(duration, gravity / height)

    @classmethod
    def time_varying(
        cls,
        duration: float,
        height: float,
        stiffness: float,
        damping: float,
        mass: float,
        delta0: float,
        ddelta0: float,
        substeps: int,
    ) -> StepModel:
        """Time-varying SBIP step from the vertical state ``(delta0, ddelta0)`` at its start."""
        n = max(int(substeps), 1)
        mid = (np.arange(n) + 0.5) * (duration / n)
        delta, ddelta = msd_response(stiffness, damping, mass, delta0, ddelta0, mid)
        omega2 = (stiffness * delta + damping * ddelta) / (mass * height)
        return cls(duration, omega2)

    def flow(self, tau: float) -> np.ndarray:
        """Flow of the relative state ``[x - u, xdot]`` from the step start to ``tau``."""
        tau = min(max(float(tau), 0.0), self.duration)
        if self.constant:
            return _pendulum_flow(self.omega2[0], tau)
        if self.dt <= 0.0:
            return np.eye(2)
        i = min(int(tau / self.dt), self.omega2.size - 1)
        return _pendulum_flow(self.omega2[i], tau - i * self.dt) @ self._cum[i]

    def matrices(self, tau: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """``A(tau)``, ``B(tau)`` with ``s(tau) = A s(0) + B u`` (tau defaults to the end).

        The end-of-step pair is computed once per model and returned read-only (the MPC,
        the orbit ratio and the plan sampling all ask for it every tick).
        """
        if tau is None:
            if self._end is None:
                phi = self.flow(self.duration)
                b = np.array([1.0 - phi[0, 0], -phi[1, 0]])
                phi.flags.writeable = False
                b.flags.writeable = False
                self._end = (phi, b)
            return self._end
        phi = self.flow(tau)
        return phi, np.array([1.0 - phi[0, 0], -phi[1, 0]])

    def flows(self, taus: list[float]) -> tuple[np.ndarray, list[float]]:
        """``A(tau)`` (len, 2, 2) of each ``tau`` and omega^2 at it.

        The same arithmetic as :meth:`matrices` and :meth:`omega2_at` (scalar ``math``, so
        the values are bit-identical), without two small arrays per sample; the
        time-varying products are done in one stacked ``matmul``.
        """
        duration = self.duration
        if self.constant or self.dt <= 0.0:
            w2 = float(self.omega2[0])
            if not self.constant:  # dt <= 0: identity flow
                return np.array([np.eye(2)] * len(taus)).reshape(-1, 2, 2), [w2] * len(taus)
            w = math.sqrt(max(self.omega2[0], 0.0))
            rows = []
            for tau in taus:
                tau = min(max(float(tau), 0.0), duration)
                ch = math.cosh(w * tau)
                sh = math.sinh(w * tau)
                rows.append(((ch, sh / w if w > 1e-12 else tau), (w * sh, ch)))
            return np.array(rows).reshape(-1, 2, 2), [w2] * len(taus)
        n = self.omega2.size
        rows, js, w2s = [], [], []
        for tau in taus:
            w2s.append(float(self.omega2[min(max(int(tau / self.dt), 0), n - 1)]))
            tau = min(max(float(tau), 0.0), duration)
            j = min(int(tau / self.dt), n - 1)
            w = math.sqrt(max(self.omega2[j], 0.0))
            dt = tau - j * self.dt
            ch = math.cosh(w * dt)
            sh = math.sinh(w * dt)
            rows.append(((ch, sh / w if w > 1e-12 else dt), (w * sh, ch)))
            js.append(j)
        return np.matmul(np.array(rows).reshape(-1, 2, 2), self._cum[js]), w2s

    def omega2_at(self, tau: float) -> float:
        """omega^2 at ``tau`` (for the acceleration ``xddot = omega^2 (x - u)``)."""
        if self.constant or self.dt <= 0.0:
            return float(self.omega2[0])
        i = min(max(int(tau / self.dt), 0), self.omega2.size - 1)
        return float(self.omega2[i])
