"""Footstep MPC (IV-B) against independent solutions and the LIP's periodic gait."""

from __future__ import annotations

import numpy as np
import pytest
from sbip_planner.lip import GRAVITY, StepModel, lip_matrices
from sbip_planner.mpc import AxisMpc, FootstepMpc, MpcSettings
from scipy.optimize import minimize

TS, H = 0.2, 0.5
W = np.sqrt(GRAVITY / H)


def settings(**kw) -> MpcSettings:
    base = dict(horizon=3, step_duration=TS, q_dyn=1e6, q_des=1e3, q_min=1.0, max_step_length=0.2)
    base.update(kw)
    return MpcSettings(**base)


def condensed_cost(u: np.ndarray, s_now, u0, t_rem, v_des, q_des, q_min, kappa=1.0) -> float:
    """Single shooting: states from the ZMPs by (12), cost (16) without the dynamics term."""
    a0, b0 = lip_matrices(W, t_rem)
    a, b = lip_matrices(W, TS)
    s = a0 @ s_now + b0 * u0
    cost, prev = 0.0, u0
    for i, ui in enumerate(u):
        s = a @ s + b * ui
        cost += 0.5 * q_min * (ui - prev) ** 2 + 0.5 * q_des * (s[1] - kappa * v_des[i]) ** 2
        prev = ui
    return cost


def condensed_lstsq(s_now, u0, t_rem, v_des, q_des, q_min, kappa=1.0) -> np.ndarray:
    """Minimiser of the condensed cost as a linear least-squares problem in u."""
    n = len(v_des)
    a0, b0 = lip_matrices(W, t_rem)
    a, b = lip_matrices(W, TS)
    s0 = a0 @ s_now + b0 * u0
    # velocity after i steps = a^i s0 (row 1) + sum_j (a^(i-j) b)[1] u_j
    rows, rhs = [], []
    for i in range(1, n + 1):
        row = np.zeros(n)
        for j in range(1, i + 1):
            row[j - 1] = (np.linalg.matrix_power(a, i - j) @ b)[1]
        rows.append(np.sqrt(q_des) * row)
        rhs.append(np.sqrt(q_des) * (kappa * v_des[i - 1] - (np.linalg.matrix_power(a, i) @ s0)[1]))
    for i in range(n):
        row = np.zeros(n)
        row[i] = 1.0
        if i > 0:
            row[i - 1] = -1.0
        rows.append(np.sqrt(q_min) * row)
        rhs.append(np.sqrt(q_min) * (u0 if i == 0 else 0.0))
    return np.linalg.lstsq(np.array(rows), np.array(rhs), rcond=None)[0]


def test_hard_dynamics_equals_condensed_least_squares() -> None:
    mpc = AxisMpc(settings(dynamics="hard", velocity_tracking="end_of_step"))
    s_now, u0, t_rem = np.array([0.01, 0.12]), 0.005, 0.13
    v_des = np.array([0.15, 0.2, 0.25])
    sol = mpc.solve(s_now, u0, StepModel.linear(t_rem, H), [StepModel.linear(TS, H)] * 3, v_des)
    ref = condensed_lstsq(s_now, u0, t_rem, v_des, 1e3, 1.0)
    assert sol.found
    assert np.all(np.abs(np.diff(np.r_[u0, ref])) < 0.2)  # the limit is inactive
    np.testing.assert_allclose(sol.zmp[1:], ref, atol=1e-7)
    # the states satisfy (12) exactly
    a, b = lip_matrices(W, TS)
    for i in range(1, 4):
        np.testing.assert_allclose(sol.states[i], a @ sol.states[i - 1] + b * sol.zmp[i], atol=1e-8)


def test_soft_dynamics_equals_full_least_squares() -> None:
    """Multiple shooting with weighted dynamics (16): stacked residuals solved by lstsq."""
    q_dyn, q_des, q_min = 1e4, 1e2, 1.0  # moderate q_dyn so that the dynamics residual shows
    mpc = AxisMpc(
        settings(
            dynamics="soft", q_dyn=q_dyn, q_des=q_des, q_min=q_min, velocity_tracking="end_of_step"
        )
    )
    s_now, u0, t_rem = np.array([-0.02, 0.3]), 0.01, 0.05
    v_des = np.array([0.1, 0.1, 0.1])
    sol = mpc.solve(s_now, u0, StepModel.linear(t_rem, H), [StepModel.linear(TS, H)] * 3, v_des)
    a0, b0 = lip_matrices(W, t_rem)
    a, b = lip_matrices(W, TS)
    s0 = a0 @ s_now + b0 * u0
    # z = [u1, x1, v1, u2, x2, v2, u3, x3, v3]
    rows, rhs = [], []
    for i in range(3):
        iu, ix, iv = 3 * i, 3 * i + 1, 3 * i + 2
        r = np.zeros(9)
        r[iu] = 1
        if i:
            r[iu - 3] = -1
        rows.append(np.sqrt(q_min) * r)
        rhs.append(np.sqrt(q_min) * (u0 if i == 0 else 0))
        r = np.zeros(9)
        r[iv] = 1
        rows.append(np.sqrt(q_des) * r)
        rhs.append(np.sqrt(q_des) * v_des[i])
        for c in range(2):
            r = np.zeros(9)
            r[[ix, iv][c]] = 1
            r[iu] = -b[c]
            known = 0.0
            if i:
                r[ix - 3] = -a[c, 0]
                r[iv - 3] = -a[c, 1]
            else:
                known = a[c] @ s0
            rows.append(np.sqrt(q_dyn) * r)
            rhs.append(np.sqrt(q_dyn) * known)
    z = np.linalg.lstsq(np.array(rows), np.array(rhs), rcond=None)[0]
    assert sol.found
    np.testing.assert_allclose(sol.zmp[1:], z[0::3], atol=1e-6)
    np.testing.assert_allclose(sol.states[1:, 0], z[1::3], atol=1e-6)
    np.testing.assert_allclose(sol.states[1:, 1], z[2::3], atol=1e-6)


@pytest.mark.parametrize("dynamics", ["hard", "soft"])
def test_step_limit_holds_when_command_asks_for_more(dynamics: str) -> None:
    d = 0.2
    mpc = AxisMpc(settings(dynamics=dynamics, max_step_length=d, velocity_tracking="end_of_step"))
    s_now, u0, t_rem = np.array([0.0, 0.8]), 0.0, 0.2
    v_des = np.full(3, 2.5)  # 0.5 m per step at the mean: far beyond d
    sol = mpc.solve(s_now, u0, StepModel.linear(t_rem, H), [StepModel.linear(TS, H)] * 3, v_des)
    steps = np.diff(sol.zmp)
    assert sol.found
    assert np.all(steps <= d + 1e-6)
    assert steps.max() > d - 1e-4  # the limit is active
    # and it is the constrained optimum: SLSQP on the condensed problem agrees
    cons = [
        {"type": "ineq", "fun": lambda u, i=i: d - (u[i] - (u[i - 1] if i else u0))}
        for i in range(3)
    ]
    cons += [
        {"type": "ineq", "fun": lambda u, i=i: d + (u[i] - (u[i - 1] if i else u0))}
        for i in range(3)
    ]
    res = minimize(
        condensed_cost,
        np.zeros(3),
        args=(s_now, u0, t_rem, v_des, 1e3, 1.0),
        constraints=cons,
        method="SLSQP",
        options={"ftol": 1e-14, "maxiter": 500},
    )
    if dynamics == "hard":
        np.testing.assert_allclose(sol.zmp[1:], res.x, atol=1e-5)


def _walk(mpc: FootstepMpc, v_cmd: np.ndarray, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """Walk the LIP with the planned ZMPs, one footstep at a time; return ZMPs and states."""
    s = np.zeros((2, 2))
    u = np.zeros(2)
    zmps, states = [u.copy()], []
    model = StepModel.linear(TS, H)
    for _ in range(steps):
        sol = mpc.solve(s, u, model, [model] * 3, np.tile(v_cmd, (3, 1)))
        s = np.array([sol.x.states[0], sol.y.states[0]])  # end of this footstep
        u = sol.zmp[1]
        zmps.append(u.copy())
        states.append(s.copy())
    return np.array(zmps), np.array(states)


def test_constant_command_end_of_step_tracking_converges_to_the_lip_orbit() -> None:
    v = np.array([0.3, -0.1])
    zmps, states = _walk(FootstepMpc(settings(velocity_tracking="end_of_step")), v, 30)
    np.testing.assert_allclose(states[-1][:, 1], v, atol=1e-4)
    # periodic LIP gait with end-of-step velocity v: step = 2 tanh(w T / 2) / w * v
    np.testing.assert_allclose(
        np.diff(zmps, axis=0)[-5:], np.tile(2 * np.tanh(W * TS / 2) / W * v, (5, 1)), atol=2e-5
    )


def test_constant_command_orbit_mean_gives_v_times_ts_per_step() -> None:
    v = np.array([0.3, 0.1])
    zmps, states = _walk(FootstepMpc(settings(velocity_tracking="orbit_mean")), v, 30)
    np.testing.assert_allclose(np.diff(zmps, axis=0)[-5:], np.tile(v * TS, (5, 1)), atol=2e-5)
    # mean velocity over the last footsteps (CoM displacement / time)
    mean_v = (states[-1][:, 0] - states[-6][:, 0]) / (5 * TS)
    np.testing.assert_allclose(mean_v, v, atol=1e-4)
    kappa = (W * TS / 2) / np.tanh(W * TS / 2)
    np.testing.assert_allclose(states[-1][:, 1], kappa * v, atol=1e-4)


def test_weights_must_be_ordered() -> None:
    with pytest.raises(ValueError, match="ordered"):
        settings(q_dyn=10.0, q_des=100.0)
    with pytest.raises(ValueError, match="mpc_dynamics"):
        settings(dynamics="medium")


def test_orbit_velocity_ratio_gives_a_periodic_gait_on_a_time_varying_step() -> None:
    from sbip_planner.mpc import orbit_velocity_ratio

    step = StepModel.time_varying(TS, H, 4000.0, 200.0, 52.1, 0.02, 0.1, 40)
    kappa = orbit_velocity_ratio(step)
    v = 0.25
    length = v * TS
    # start state of the periodic gait with end-of-step velocity kappa v: find x0 - u by
    # the first row of the flow (velocity row must then repeat by itself)
    phi = step.flow(TS)
    x0 = (length - phi[0, 1] * kappa * v) / (phi[0, 0] - 1.0)
    e_end = phi @ np.array([x0, kappa * v])
    np.testing.assert_allclose(e_end, [x0 + length, kappa * v], atol=1e-12)
    lin = StepModel.linear(TS, H)
    assert orbit_velocity_ratio(lin) == pytest.approx((W * TS / 2) / np.tanh(W * TS / 2))
