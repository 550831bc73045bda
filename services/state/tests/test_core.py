"""The filter's algebra against independent answers: every Jacobian against central
finite differences on the group, the error propagation against two propagated
trajectories, the sink model against the closed-form spring-damper response."""

from __future__ import annotations

import numpy as np
import pytest
from sbip_state import core
from sbip_state.core import GroupState, local, retract
from sbip_state.lie import matrix_to_quat, quat_to_matrix, so3_exp, so3_log

N = 4
EPS = 1e-6


def random_state(rng: np.random.Generator) -> GroupState:
    return GroupState(
        so3_exp(rng.normal(0.0, 0.5, 3)),
        rng.normal(0.0, 0.5, 3),
        rng.normal(0.0, 1.0, 3),
        rng.normal(0.0, 1.0, (N, 3)),
    )


def fd_jacobian(residual, x: GroupState) -> np.ndarray:
    """d residual(exp(-xi) X_true) / d xi at 0: the H of r(X_hat) = H xi, X = exp(xi) X_hat."""
    cols = []
    for j in range(core.dim(N)):
        e = np.zeros(core.dim(N))
        e[j] = EPS
        cols.append((residual(retract(x, -e)) - residual(retract(x, e))) / (2 * EPS))
    return np.column_stack(cols)


@pytest.mark.parametrize("seed", range(3))
def test_retract_and_local_are_inverse(seed: int) -> None:
    rng = np.random.default_rng(seed)
    x = random_state(rng)
    xi = rng.normal(0.0, 0.3, core.dim(N))
    np.testing.assert_allclose(local(retract(x, xi), x), xi, atol=1e-10)


@pytest.mark.parametrize("seed", range(3))
def test_measurement_jacobians_match_finite_differences(seed: int) -> None:
    rng = np.random.default_rng(seed)
    x = random_state(rng)
    i = int(rng.integers(N))
    # Measurements that are exact at x (residual zero at the truth).
    foot_in_base = x.rotation.T @ (x.contacts[i] - x.position)
    u = rng.normal(0.0, 0.5, 3)
    foot_velocity = x.rotation.T @ (u - x.velocity)
    normal = np.array([0.1, -0.2, 1.0]) / np.linalg.norm([0.1, -0.2, 1.0])
    depth = 0.03
    offset = float(normal @ x.contacts[i]) + depth
    cases = [
        (lambda s: core.kinematic_residual(s, i, foot_in_base), core.kinematic_jacobian(N, i)),
        (lambda s: core.velocity_residual(s, foot_velocity, u), core.velocity_jacobian(N, u)),
        (lambda s: core.orientation_residual(s, x.rotation), core.orientation_jacobian(N)),
        (
            lambda s: np.atleast_1d(core.ground_residual(s, i, normal, offset, depth)),
            core.ground_jacobian(x, i, normal),
        ),
    ]
    for residual, h in cases:
        assert np.allclose(residual(x), 0.0, atol=1e-12)
        np.testing.assert_allclose(fd_jacobian(residual, x), h, atol=1e-6)


@pytest.mark.parametrize("seed", range(3))
def test_transition_matrix_propagates_the_error(seed: int) -> None:
    """Propagating exp(xi) X and X with the same inputs: the error after is Phi xi."""
    rng = np.random.default_rng(seed)
    x = random_state(rng)
    gyro, acc = rng.normal(0.0, 1.0, 3), rng.normal(0.0, 3.0, 3) + [0, 0, 9.81]
    u = rng.normal(0.0, 0.5, (N, 3))
    dt = 0.005
    phi = core.transition_matrix(N, u, dt)
    for j in range(core.dim(N)):
        xi = np.zeros(core.dim(N))
        xi[j] = 1e-6
        # The perturbed state sees the same body-frame IMU reading: R' a in the world.
        xp = retract(x, xi)
        after = core.propagate_mean(xp, gyro, xp.rotation @ acc, u, dt)
        ref = core.propagate_mean(x, gyro, x.rotation @ acc, u, dt)
        np.testing.assert_allclose(local(after, ref) / 1e-6, phi[:, j], atol=1e-5)


def test_sink_step_is_the_spring_damper_solution() -> None:
    """Constant force F on kp, kd from delta = 0: delta(t) = F/kp (1 - exp(-kp t / kd))."""
    kp, kd, force, dt = 2000.0, 100.0, 250.0, 0.005
    delta, t = 0.0, 0.0
    for _ in range(40):
        new, rate = core.sink_step(delta, force, kp, kd, dt)
        t += dt
        assert new == pytest.approx(force / kp * (1 - np.exp(-kp * t / kd)), rel=1e-12)
        # the rate is the mean of f - kp delta over kd across the step
        assert rate == pytest.approx((new - delta) / dt)
        assert force - kp * new == pytest.approx(kd * (force / kp - new) * kp / kd)
        delta = new
    # rigid ground (kd / kp = 1e-4 s << dt): the static sink at once, no rate blow-up
    new, rate = core.sink_step(0.0, force, 1e6, 100.0, dt)
    assert new == pytest.approx(force / 1e6) and abs(rate) < 0.06
    # no pulling: a negative force estimate sinks nothing
    assert core.sink_step(0.0, -50.0, kp, kd, dt) == (0.0, 0.0)


@pytest.mark.parametrize("seed", range(3))
def test_quaternion_and_log_round_trip(seed: int) -> None:
    rng = np.random.default_rng(seed)
    r = so3_exp(rng.normal(0.0, 1.0, 3))
    np.testing.assert_allclose(quat_to_matrix(matrix_to_quat(r)), r, atol=1e-12)
    np.testing.assert_allclose(so3_exp(so3_log(r)), r, atol=1e-12)
