"""The filter on a synthetic trot with known truth (no emulator, no Pinocchio).

The base moves forward at 0.3 m/s with a sway, a bob and small roll, pitch and yaw
oscillations; the feet alternate in diagonal pairs every 0.2 s and a stance foot sinks
into a kp, kd ground under a known force, integrated finely (0.1 ms Euler steps, not the
filter's exact step). The measurements are that truth plus the emulator's noise levels:
gyro 0.01 rad/s, accelerometer 0.05 m/s^2, foot positions 1 mm, foot velocities 1 cm/s,
forces 5 N. Checked: the velocity error, the height and yaw after 4 s, the normalised
estimation error against its chi-square interval, and that the soft contact model beats
the rigid one where the feet sink (and matches it where they do not).
"""

from __future__ import annotations

import numpy as np
import pytest
from sbip_state.core import GRAVITY, ContactEKF, FootMeasurements, StateParams
from sbip_state.lie import so3_exp, so3_log, yaw_of

from sbip.analysis.state_kpi import chi2_mean_bounds
from sbip.config.layers import resolve

DT = 0.005
T_END = 4.0
STEP = 0.2
FOOT_RADIUS = 0.03
OFFSETS = np.array([[0.3, 0.2, -0.45], [-0.3, 0.2, -0.45], [0.3, -0.2, -0.45], [-0.3, -0.2, -0.45]])
PAIRS = ([0, 3], [1, 2])  # LF+RH, LH+RF
MASS = 50.0


def base_pose(t: float) -> tuple[np.ndarray, np.ndarray]:
    """Truth base position [m] and rotation at ``t``."""
    p = np.array(
        [0.3 * t, 0.02 * np.sin(2 * np.pi * 2.5 * t), 0.45 + 0.01 * np.sin(2 * np.pi * 5 * t)]
    )
    angles = np.array(
        [
            0.03 * np.sin(2 * np.pi * 2.5 * t),
            0.02 * np.sin(2 * np.pi * 5 * t),
            0.1 * np.sin(0.5 * t),
        ]
    )
    e = np.eye(3)
    r = so3_exp(e[2] * angles[2]) @ so3_exp(e[1] * angles[1]) @ so3_exp(e[0] * angles[0])
    return p, r


def derivatives(t: float, h: float = 1e-5) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Truth world velocity, world acceleration and body angular velocity (central
    differences of the analytic pose)."""
    p0, r0 = base_pose(t - h)
    p1, r1 = base_pose(t)
    p2, r2 = base_pose(t + h)
    v = (p2 - p0) / (2 * h)
    a = (p2 - 2 * p1 + p0) / h**2
    w = so3_log(r0.T @ r2) / (2 * h)
    return v, a, w


def stance_of(t: float) -> np.ndarray:
    """All four feet for the first step, then the diagonal pairs alternate."""
    stance = np.zeros(4, dtype=bool)
    k = int(t / STEP + 1e-9)
    if k == 0:
        stance[:] = True
    else:
        stance[PAIRS[k % 2]] = True
    return stance


def force_of(t: float, stance: np.ndarray) -> np.ndarray:
    """Normal force per foot [N]: the weight shared by the stance feet, with a bump."""
    phase = (t % STEP) / STEP
    share = MASS * GRAVITY / max(int(stance.sum()), 1)
    return np.where(stance, share * (1.0 + 0.3 * np.sin(np.pi * phase)), 0.0)


def simulate(kp: float, kd: float, seed: int):
    """Truth and noisy measurements at each control tick."""
    rng = np.random.default_rng(seed)
    n_ticks = int(round(T_END / DT))
    sub = 50
    delta = np.zeros(4)
    anchors = np.zeros((4, 3))
    p0, r0 = base_pose(0.0)
    anchors[:] = p0 + OFFSETS @ r0.T
    anchors[:, 2] = FOOT_RADIUS
    prev_stance = np.ones(4, dtype=bool)
    ticks = []
    for k in range(n_ticks + 1):
        t = k * DT
        stance = stance_of(t)
        p, r = base_pose(t)
        v, a, w = derivatives(t)
        for i in np.flatnonzero(stance & ~prev_stance):  # touchdown under the hip
            anchors[i] = p + r @ OFFSETS[i]
            anchors[i, 2] = FOOT_RADIUS
            delta[i] = 0.0
        prev_stance = stance
        force = force_of(t, stance)
        rate = np.zeros(4)
        if k > 0:  # the sink over the last tick, finely integrated (kd > 0 here)
            before = delta.copy()
            for j in range(sub):
                f = force_of(t - DT + j * DT / sub, stance)
                delta = np.where(stance, delta + DT / sub * (f - kp * delta) / kd, 0.0)
            rate = (delta - before) / DT
        feet = np.where(stance[:, None], anchors - delta[:, None] * [0, 0, 1], p + OFFSETS @ r.T)
        feet_vel = np.where(stance[:, None], -rate[:, None] * [0, 0, 1], v)
        y = (feet - p) @ r  # base frame
        y_v = (feet_vel - v) @ r
        ticks.append(
            {
                "t": t,
                "p": p,
                "r": r,
                "v": v,
                "stance": stance,
                "gyro": w + rng.normal(0, 0.01, 3),
                "accel": r.T @ (a - [0, 0, -GRAVITY]) + rng.normal(0, 0.05, 3),
                "imu_rotation": r @ so3_exp(rng.normal(0, 0.002, 3)),
                "feet": FootMeasurements(
                    y + rng.normal(0, 0.001, (4, 3)),
                    np.tile(np.eye(3) * 0.001**2, (4, 1, 1)),
                    y_v + rng.normal(0, 0.01, (4, 3)),
                    np.tile(np.eye(3) * 0.01**2, (4, 1, 1)),
                    (force + rng.normal(0, 5.0, 4))[:, None] * [0, 0, 1],
                ),
            }
        )
    return ticks


def run_filter(ticks, model: str, kp: float, kd: float):
    cfg = resolve("anymal_c")
    cfg["state"]["contact_model"] = model
    ekf = ContactEKF(StateParams.from_config(cfg, MASS), 4)
    first = ticks[0]
    ekf.initialise(first["imu_rotation"], first["feet"], first["p"][:2], FOOT_RADIUS)
    errors, covs = [], []
    normal = np.array([0.0, 0.0, 1.0])
    for tk in ticks[1:]:
        est = ekf.step(
            DT,
            tk["gyro"],
            tk["accel"],
            tk["imu_rotation"],
            tk["feet"],
            tk["stance"],
            normal,
            kp,
            kd,
        )
        errors.append(est.velocity - tk["v"])
        covs.append(est.covariance[6:9, 6:9])
    last = ticks[-1]
    return np.array(errors), np.array(covs), est, last


@pytest.fixture(scope="module")
def soft_ticks():
    return simulate(2000.0, 100.0, seed=0)


def test_soft_model_tracks_a_sinking_trot(soft_ticks) -> None:
    errors, covs, est, last = run_filter(soft_ticks, "soft", 2000.0, 100.0)
    rmse = float(np.sqrt(np.mean(np.sum(errors**2, axis=1))))
    assert rmse < 0.02, rmse
    assert abs(est.position[2] - last["p"][2]) < 0.01
    assert abs(np.degrees(yaw_of(est.rotation) - yaw_of(last["r"]))) < 1.0
    # the feet did sink: centimetres, the scale where a rigid estimator is biased
    assert est.penetration.max() > 0.05
    nees = np.array([e @ np.linalg.solve(c, e) for e, c in zip(errors, covs, strict=True)])
    lo, hi = chi2_mean_bounds(3, int(T_END / STEP))  # errors decorrelate over a step
    assert nees.mean() < hi, (nees.mean(), lo, hi)  # not overconfident


def test_soft_beats_rigid_where_feet_sink(soft_ticks) -> None:
    soft, *_ = run_filter(soft_ticks, "soft", 2000.0, 100.0)
    rigid, *_ = run_filter(soft_ticks, "rigid", 2000.0, 100.0)
    rmse_soft = np.sqrt(np.mean(np.sum(soft**2, axis=1)))
    rmse_rigid = np.sqrt(np.mean(np.sum(rigid**2, axis=1)))
    assert rmse_soft < 0.7 * rmse_rigid, (rmse_soft, rmse_rigid)


def test_models_agree_on_stiff_ground() -> None:
    ticks = simulate(1e6, 100.0, seed=1)  # the rigid preset: sinks a quarter millimetre
    soft, *_ = run_filter(ticks, "soft", 1e6, 100.0)
    rigid, *_ = run_filter(ticks, "rigid", 1e6, 100.0)
    rmse_soft = np.sqrt(np.mean(np.sum(soft**2, axis=1)))
    rmse_rigid = np.sqrt(np.mean(np.sum(rigid**2, axis=1)))
    assert rmse_soft < 0.02 and abs(rmse_soft - rmse_rigid) < 0.3 * rmse_rigid
