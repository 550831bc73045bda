"""Pendulum models against numerical integration (scipy solve_ivp) of the paper's ODEs."""

from __future__ import annotations

import numpy as np
import pytest
from sbip_planner.lip import GRAVITY, StepModel, lip_matrices, msd_flow, msd_response
from scipy.integrate import solve_ivp
from scipy.linalg import expm


@pytest.mark.parametrize("height", [0.22, 0.5])
@pytest.mark.parametrize("t", [0.01, 0.13, 0.2])
def test_lip_matrices_match_integration(height: float, t: float) -> None:
    omega = np.sqrt(GRAVITY / height)
    rng = np.random.default_rng(0)
    a, b = lip_matrices(omega, t)
    for _ in range(3):
        s0 = rng.normal(size=2) * [0.1, 0.3]
        u = rng.normal() * 0.1
        sol = solve_ivp(
            lambda _t, s, u=u: [s[1], GRAVITY / height * (s[0] - u)],
            (0.0, t),
            s0,
            rtol=1e-11,
            atol=1e-13,
        )
        np.testing.assert_allclose(a @ s0 + b * u, sol.y[:, -1], atol=1e-9)


def test_lip_matrices_zero_omega_is_a_coasting_mass() -> None:
    a, b = lip_matrices(0.0, 0.3)
    np.testing.assert_allclose(a, [[1.0, 0.3], [0.0, 1.0]])
    np.testing.assert_allclose(b, [0.0, 0.0])


@pytest.mark.parametrize("damping", [15.0, 2 * np.sqrt(4000.0 * 52.0), 3000.0])
def test_msd_flow_matches_expm(damping: float) -> None:
    # under-, critically and over-damped
    k, m = 4000.0, 52.0
    mat = np.array([[0.0, 1.0], [-k / m, -damping / m]])
    for t in (0.0, 0.05, 0.2, 0.7):
        np.testing.assert_allclose(msd_flow(k, damping, m, t), expm(mat * t), rtol=1e-9, atol=1e-12)


def test_msd_response_matches_integration() -> None:
    k, d, m = 2 * 2000.0, 2 * 100.0, 52.1
    ts = np.linspace(0.0, 0.4, 9)
    delta, ddelta = msd_response(k, d, m, 0.01, 0.3, ts)
    sol = solve_ivp(
        lambda _t, s: [s[1], GRAVITY - (k * s[0] + d * s[1]) / m],
        (0.0, 0.4),
        [0.01, 0.3],
        t_eval=ts,
        rtol=1e-11,
        atol=1e-13,
    )
    np.testing.assert_allclose(delta, sol.y[0], atol=1e-9)
    np.testing.assert_allclose(ddelta, sol.y[1], atol=1e-8)


def test_linear_step_model_equals_closed_form() -> None:
    model = StepModel.linear(0.2, 0.5)
    w = np.sqrt(GRAVITY / 0.5)
    for tau in (0.0, 0.07, 0.2):
        a, b = model.matrices(tau)
        a_ref, b_ref = lip_matrices(w, tau)
        np.testing.assert_allclose(a, a_ref, atol=1e-14)
        np.testing.assert_allclose(b, b_ref, atol=1e-14)


def _sbip_reference(h, k, d, m, delta0, ddelta0, s0, u, t_end):
    """(6) and (8) integrated together; the terrain cannot pull (force clipped at 0)."""

    def rhs(_t, s):
        x, xd, dl, dld = s
        force = max(k * dl + d * dld, 0.0)
        return [xd, force / (m * h) * (x - u), dld, GRAVITY - force / m]

    sol = solve_ivp(rhs, (0.0, t_end), [s0[0], s0[1], delta0, ddelta0], rtol=1e-11, atol=1e-13)
    return sol.y[:2, -1]


@pytest.mark.parametrize("delta0,ddelta0", [(0.0, 0.0), (0.03, 0.2), (0.13, 0.0)])
def test_time_varying_step_matches_sbip_integration(delta0: float, ddelta0: float) -> None:
    # ANYmal C on the soft preset: two stance feet of kp 2000, kd 100.
    h, k, d, m = 0.5, 4000.0, 200.0, 52.1
    model = StepModel.time_varying(0.2, h, k, d, m, delta0, ddelta0, substeps=200)
    s0, u = np.array([0.02, 0.2]), -0.01
    a, b = model.matrices()
    ref = _sbip_reference(h, k, d, m, delta0, ddelta0, s0, u, 0.2)
    # midpoint piecewise-constant omega^2: second order in the interval
    np.testing.assert_allclose(a @ s0 + b * u, ref, atol=2e-6)
    # and part-way through the step
    a, b = model.matrices(0.083)
    ref = _sbip_reference(h, k, d, m, delta0, ddelta0, s0, u, 0.083)
    np.testing.assert_allclose(a @ s0 + b * u, ref, atol=2e-6)


def test_time_varying_at_equilibrium_is_the_lip() -> None:
    h, k, d, m = 0.5, 4000.0, 200.0, 52.1
    model = StepModel.time_varying(0.2, h, k, d, m, m * GRAVITY / k, 0.0, substeps=20)
    a, b = model.matrices()
    a_ref, b_ref = lip_matrices(np.sqrt(GRAVITY / h), 0.2)
    np.testing.assert_allclose(a, a_ref, atol=1e-12)
    np.testing.assert_allclose(b, b_ref, atol=1e-12)
