"""Terrain estimator core against closed-form answers (paper (22)-(23), LS statistics,
the analytic response of a mass-spring-damper, the first-order filter's transfer function).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from sbip_estimator.core import (
    GRAVITY,
    EstimatorParams,
    FadingMemoryFilter,
    TerrainEstimator,
    TerrainRLS,
    contact_at,
    filter_beta_for_gain,
    first_order_filter_gain,
    terrain_oscillation_frequency,
)

from sbip.analysis.rotations import quaternion_to_matrix
from sbip.config.layers import resolve
from sbip.model.plane import fit_plane, plane_normal
from sbip.model.robot_model import build_robot_model

DT = 1.0 / 200.0


@pytest.fixture(scope="module")
def anymal():
    cfg = resolve("anymal_c")
    return cfg, build_robot_model(cfg["robot"])


# ----------------------------------------------------------------------------- plane (22)


def test_plane_recovered_exactly_from_noiseless_points():
    rng = np.random.default_rng(1)
    for _ in range(20):
        a, b, c = rng.uniform(-0.5, 0.5, 3)
        xy = rng.uniform(-0.5, 0.5, (4, 2)) + rng.uniform(-100, 100, 2)  # far from origin
        z = a * xy[:, 0] + b * xy[:, 1] + c
        plane = fit_plane(np.column_stack([xy, z]))
        np.testing.assert_allclose(plane, [a, b, c], rtol=0, atol=1e-9)
        n = plane_normal(plane)
        # The normal is orthogonal to every in-plane direction and unit, pointing up.
        assert abs(np.linalg.norm(n) - 1.0) < 1e-12 and n[2] > 0
        np.testing.assert_allclose(n @ np.array([1.0, 0.0, a]), 0.0, atol=1e-12)
        np.testing.assert_allclose(n @ np.array([0.0, 1.0, b]), 0.0, atol=1e-12)


def test_plane_noise_matches_least_squares_covariance_and_shrinks_with_n():
    """Height noise sigma: the estimate's covariance is sigma^2 (A'A)^-1 (A the matrix of
    (22)); on k stacked copies of the feet it falls as sigma / sqrt(k)."""
    rng = np.random.default_rng(2)
    feet = np.array([[0.36, 0.25], [-0.36, 0.25], [0.36, -0.25], [-0.36, -0.25]])
    truth = np.array([0.1, -0.05, 0.3])
    trials = 4000
    std_by_k = {}
    for sigma in (0.002, 0.01):
        for k in (1, 4, 16):
            xy = np.tile(feet, (k, 1))  # k repeated samples of the four feet
            A = np.column_stack([xy, np.ones(4 * k)])
            expected = sigma * np.sqrt(np.diag(np.linalg.inv(A.T @ A)))
            z0 = A @ truth
            est = np.array(
                [
                    fit_plane(np.column_stack([xy, z0 + rng.normal(0, sigma, 4 * k)]))
                    for _ in range(trials)
                ]
            )
            np.testing.assert_allclose(est.mean(axis=0), truth, atol=4 * expected.max() / 50)
            # Sampling error of a std from 4000 trials is about 1.1 %.
            np.testing.assert_allclose(est.std(axis=0), expected, rtol=0.05)
            std_by_k[(sigma, k)] = est.std(axis=0)
    for sigma in (0.002, 0.01):
        ratio = std_by_k[(sigma, 1)] / std_by_k[(sigma, 16)]
        np.testing.assert_allclose(ratio, 4.0, rtol=0.1)  # sqrt(16)
    np.testing.assert_allclose(std_by_k[(0.01, 4)] / std_by_k[(0.002, 4)], 5.0, rtol=0.08)


# ----------------------------------------------------------------------------- filter (23)


def test_filter_gain_formula_matches_a_simulated_sinusoid():
    beta, omega = 0.97, 2 * math.pi * 3.0
    t = np.arange(4000) * DT
    x = np.sin(omega * t)
    f = FadingMemoryFilter(beta, 1, 1)
    y = np.array([f.update(np.array([[xi]]), np.ones(1, bool))[0, 0] for xi in x])
    amp = np.abs(y[2000:]).max()
    assert amp == pytest.approx(first_order_filter_gain(beta, omega, DT), rel=2e-3)
    # And beta for a wanted gain inverts the formula.
    for gain in (0.1, 0.25, 0.5, 0.9):
        b = filter_beta_for_gain(gain, omega, DT)
        assert 0.0 <= b < 1.0
        assert first_order_filter_gain(b, omega, DT) == pytest.approx(gain, rel=1e-9)


def _msd_free_response(kp, kd, m, v0, t, g=GRAVITY):
    """Analytic penetration of a mass m landing with speed v0 on kp, kd under gravity."""
    wn = math.sqrt(kp / m)
    zeta = kd / (2 * math.sqrt(kp * m))
    wd = wn * math.sqrt(1 - zeta * zeta)
    sigma = zeta * wn
    d_ss = m * g / kp
    # delta = d_ss + e^{-sigma t} (A cos wd t + B sin wd t), delta(0) = 0, delta'(0) = v0.
    A = -d_ss
    B = (v0 + sigma * A) / wd
    e = np.exp(-sigma * t)
    c, s = np.cos(wd * t), np.sin(wd * t)
    delta = d_ss + e * (A * c + B * s)
    rate = e * ((-sigma * A + wd * B) * c + (-sigma * B - wd * A) * s)
    acc = (m * g - kp * delta - kd * rate) / m
    return delta, rate, acc, sigma, wd, d_ss


def test_fig3_underdamped_oscillation_attenuated_to_the_analytic_gain():
    """Fig. 3: kp = 1000 N/m, low damping, a leg's share of ANYmal C's mass. The filter's
    output oscillation over its input's is |H(e^{s dt})| with s = -sigma + j w_d (the
    input is a decaying sinusoid, an eigenfunction of the filter), which is close to the
    design gain |H(e^{j w_d dt})|."""
    kp, kd, m = 1000.0, 10.0, 52.13 / 4
    t = np.arange(int(8.0 / DT)) * DT
    delta, _, _, sigma, wd, d_ss = _msd_free_response(kp, kd, m, 0.0, t)
    assert wd == pytest.approx(terrain_oscillation_frequency(kp, kd, m), rel=1e-12)
    design = 0.25
    beta = filter_beta_for_gain(design, wd, DT)
    f = FadingMemoryFilter(beta, 1, 1)
    y = np.array([f.update(np.array([[d]]), np.ones(1, bool))[0, 0] for d in delta])
    late = t > 5.0  # the filter's own mode beta^k has gone (tau = 0.44 s)
    grow = np.exp(sigma * t[late])  # undo the common decay
    ratio = np.abs((y[late] - d_ss) * grow).max() / np.abs((delta[late] - d_ss) * grow).max()
    analytic = abs((1 - beta) / (1 - beta * np.exp(-(-sigma + 1j * wd) * DT)))
    assert ratio == pytest.approx(analytic, rel=0.01)
    assert ratio == pytest.approx(design, rel=0.05)
    # The raw signal overshoots by exp(-pi zeta / sqrt(1 - zeta^2)) = 87 %, the filtered
    # one, from the same start, by about a quarter of that.
    raw_overshoot = delta.max() / d_ss - 1
    filtered_overshoot = y.max() / d_ss - 1
    assert raw_overshoot == pytest.approx(0.871, abs=0.01)
    assert filtered_overshoot < 0.3 * raw_overshoot


def test_configured_beta_meets_the_attenuation_for_both_robots():
    for robot in ("anymal_c", "solo12"):
        cfg = resolve(robot)
        rm = build_robot_model(cfg["robot"])
        p = EstimatorParams.from_config(cfg, rm.mass)
        est = cfg["estimator"]
        m_share = rm.mass / est["filter_stance_feet"]
        wd = terrain_oscillation_frequency(cfg["terrain"]["kp"], cfg["terrain"]["kd"], m_share)
        gain = first_order_filter_gain(p.beta, wd, p.dt)
        assert gain == pytest.approx(est["filter_attenuation"], rel=1e-9)
        # Four feet carry the weight while standing: a higher frequency, more attenuated.
        wd4 = terrain_oscillation_frequency(cfg["terrain"]["kp"], cfg["terrain"]["kd"], rm.mass / 4)
        assert first_order_filter_gain(p.beta, wd4, p.dt) < gain
    fixed = resolve("anymal_c", overrides={"estimator": {"filter_beta_from_terrain": False}})
    assert EstimatorParams.from_config(fixed, 50.0).beta == fixed["estimator"]["filter_beta"]


def test_filter_holds_masked_rows_and_starts_at_first_measurement():
    f = FadingMemoryFilter(0.5, 2)
    f.update(np.array([[1.0, 1, 1], [5, 5, 5]]), np.array([True, False]))
    assert f.initialised.tolist() == [True, False]
    np.testing.assert_allclose(f.state[0], 1.0)
    f.update(np.array([[3.0, 3, 3], [7, 7, 7]]), np.array([True, True]))
    np.testing.assert_allclose(f.state, [[2.0, 2, 2], [7, 7, 7]])
    f.update(np.array([[9.0, 9, 9], [9, 9, 9]]), np.array([False, True]))
    np.testing.assert_allclose(f.state, [[2.0, 2, 2], [8, 8, 8]])


# ----------------------------------------------------------------------------- RLS


def _simulate_forced_msd(kp, kd, m, seconds, rng):
    """A leg's mass pressed into the terrain by gravity and a multi-sine leg force; RK4 at
    1 kHz, sampled at 200 Hz. Returns delta, rate, contact force."""
    h = 1e-3
    freqs = np.array([0.7, 1.9, 3.1, 5.3])
    phases = rng.uniform(0, 2 * np.pi, 4)

    def force(t):
        return 0.3 * m * GRAVITY * np.sin(2 * np.pi * freqs * t + phases).sum() / 2

    def rhs(t, x):
        d, r = x
        return np.array([r, (m * GRAVITY + force(t) - kp * d - kd * r) / m])

    x = np.array([m * GRAVITY / kp, 0.0])
    out = []
    n = int(seconds / h)
    for k in range(n):
        t = k * h
        if k % 5 == 0:
            out.append((x[0], x[1], kp * x[0] + kd * x[1]))
        k1 = rhs(t, x)
        k2 = rhs(t + h / 2, x + h / 2 * k1)
        k3 = rhs(t + h / 2, x + h / 2 * k2)
        k4 = rhs(t + h, x + h * k3)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return np.array(out).T


@pytest.mark.parametrize(("kp", "kd", "m"), [(2000.0, 100.0, 13.0), (400.0, 15.0, 0.625)])
def test_rls_recovers_kp_kd_of_a_mass_spring_damper(kp, kd, m):
    rng = np.random.default_rng(3)
    delta, rate, force = _simulate_forced_msd(kp, kd, m, 8.0, rng)
    noise_f = 0.03 * m * GRAVITY
    rls = TerrainRLS(
        prior=np.array([0.5 * kp, 3.0 * kd]),  # a wrong prior
        prior_std=np.array([kp, kd]),
        forgetting=0.998,
        noise_std=noise_f,
    )
    for d, r, f in zip(delta, rate, force, strict=True):
        phi = np.array([d + rng.normal(0, 2e-4), r + rng.normal(0, 2e-3)])
        rls.update(phi, f + rng.normal(0, noise_f))
    kp_est, kd_est = rls.theta
    assert kp_est == pytest.approx(kp, rel=0.03)
    assert kd_est == pytest.approx(kd, rel=0.05)
    std = rls.std()
    # The reported std is consistent with the error actually made.
    assert abs(kp_est - kp) < 4 * std[0] + 0.01 * kp
    assert std[0] < 0.05 * kp


def test_rls_without_excitation_stays_at_the_prior():
    rls = TerrainRLS(np.array([2000.0, 100.0]), np.array([2000.0, 100.0]), 0.998, 25.0)
    # Static load only: delta constant, rate zero; kp learnt, kd not.
    for _ in range(2000):
        rls.update(np.array([0.1, 0.0]), 3000.0 * 0.1)
    assert rls.theta[0] == pytest.approx(3000.0, rel=1e-3)
    assert rls.theta[1] == pytest.approx(100.0, rel=1e-9)
    np.testing.assert_allclose(rls.std()[1], 100.0, rtol=1e-6)  # no wind-up


# ----------------------------------------------------------------------------- schedule


def test_contact_at_holds_the_latest_sample():
    t = np.array([1.0, 1.1, 1.2])
    c = np.array([[1, 1, 1, 1], [1, 0, 0, 1], [0, 1, 1, 0]], dtype=bool)
    assert contact_at(t, c, 0.5).tolist() == [True] * 4
    assert contact_at(t, c, 1.1).tolist() == [True, False, False, True]
    assert contact_at(t, c, 1.15).tolist() == [True, False, False, True]
    assert contact_at(t, c, 9.0).tolist() == [False, True, True, False]


# ----------------------------------------------------------------------------- estimator


def _state(rm, base_pos, quat=(0, 0, 0, 1), base_vel_base=(0, 0, 0)):
    q = rm.q_standing.copy()
    q[:3] = base_pos
    q[3:7] = quat
    v = np.zeros(rm.model.nv)
    v[:3] = base_vel_base
    return q, v


def test_estimator_on_a_tilted_robot_finds_the_tilted_plane(anymal):
    """Standing pose rotated by roll and pitch: the feet's lowest points lie on a plane
    whose normal is the base z axis, at a foot radius below the sphere centres."""
    import pinocchio as pin

    _, rm = anymal
    # No filtering (beta = 0): this test is about geometry.
    cfg = resolve(
        "anymal_c", overrides={"estimator": {"filter_beta_from_terrain": False, "filter_beta": 0}}
    )
    p = EstimatorParams.from_config(cfg, rm.mass)
    est = TerrainEstimator(p, rm)
    roll, pitch = 0.08, -0.15
    quat = pin.Quaternion(pin.rpy.rpyToMatrix(roll, pitch, 0.3)).coeffs()  # x y z w
    q, v = _state(rm, [0.4, -0.2, 0.6], quat)
    imu = quaternion_to_matrix(quat).T @ np.array([0, 0, GRAVITY])
    for _ in range(5):
        out = est.step(q, v, imu, np.ones(4, bool))
    base_z = quaternion_to_matrix(quat)[:, 2]
    np.testing.assert_allclose(out["normal"], base_z, atol=1e-9)
    data = rm.model.createData()
    pin.framesForwardKinematics(rm.model, data, q)
    centre = data.oMf[rm.foot_frame_ids[0]].translation
    lowest = centre - cfg["robot"]["foot_radius"] * base_z
    a, b, c = out["plane"]
    assert lowest[2] == pytest.approx(a * lowest[0] + b * lowest[1] + c, abs=1e-9)
    np.testing.assert_allclose(out["penetration"], 0.0, atol=1e-12)
    assert out["delta_avg"] == pytest.approx(0.0, abs=1e-12)


def test_estimator_follows_a_robot_sinking_into_soft_ground(anymal):
    """The whole robot lands on four feet with 0.3 m/s and bounces on kp, kd (joints
    fixed, so every foot sinks like the base). Checks penetration, delta_avg, the plane's
    attenuated oscillation and the online kp, kd against the simulated truth."""
    cfg, rm = anymal
    kp, kd = 2000.0, 60.0
    cfg = resolve("anymal_c", overrides={"terrain": {"kp": 1500.0, "kd": 150.0}})  # prior off
    p = EstimatorParams.from_config(cfg, rm.mass)
    est = TerrainEstimator(p, rm)
    m = rm.mass
    t = np.arange(int(4.0 / DT)) * DT
    # Four feet in parallel: the mass sees 4 kp and 4 kd.
    delta, rate, acc, sigma, wd, d_ss = _msd_free_response(4 * kp, 4 * kd, m, 0.3, t)
    assert d_ss == pytest.approx(m * GRAVITY / (4 * kp))
    z0 = 0.6
    outs = []
    for d, r, a in zip(delta, rate, acc, strict=True):
        q, v = _state(rm, [0.0, 0.0, z0 - d], base_vel_base=(0.0, 0.0, -r))
        imu = np.array([0.0, 0.0, GRAVITY - a])  # specific force, base frame (no rotation)
        outs.append(est.step(q, v, imu, np.ones(4, bool)))
    pen = np.array([o["penetration"] for o in outs])
    np.testing.assert_allclose(pen, np.repeat(np.maximum(delta, 0)[:, None], 4, 1), atol=1e-9)
    assert outs[-1]["delta_avg"] == pytest.approx(d_ss, rel=0.02)
    # The plane's height is (23) applied to the lowest points' height z0_low - delta.
    z_low = outs[0]["filtered_points"][:, 2].mean()
    y = np.empty_like(delta)
    y[0] = delta[0]
    for k in range(1, len(delta)):
        y[k] = p.beta * y[k - 1] + (1 - p.beta) * delta[k]
    c = np.array([o["plane"][2] for o in outs])
    np.testing.assert_allclose(c, z_low - y, atol=1e-9)
    np.testing.assert_allclose(
        [o["delta_avg"] for o in outs], y, atol=1e-9
    )  # delta_avg: the same filter on the stance feet's mean penetration
    last = outs[-1]
    kp_e, kd_e, kp_s, kd_s = (last[k] for k in ("kp_est", "kd_est", "kp_std", "kd_std"))
    print(f"bounce: kp {kp_e:.1f} +- {kp_s:.1f}, kd {kd_e:.2f} +- {kd_s:.2f}")
    assert last["kp_est"] == pytest.approx(kp, rel=0.02)
    assert last["kd_est"] == pytest.approx(kd, rel=0.05)
    assert last["kp_std"] < 0.1 * kp


def test_estimator_reports_the_prior_before_excitation_and_tracks_touchdown(anymal):
    cfg, rm = anymal
    p = EstimatorParams.from_config(cfg, rm.mass)
    est = TerrainEstimator(p, rm)
    q, v = _state(rm, [0.0, 0.0, 0.6])
    imu = np.array([0.0, 0.0, GRAVITY])
    out = est.step(q, v, imu, np.ones(4, bool))
    assert (out["kp_est"], out["kd_est"]) == (p.kp_prior, p.kd_prior)
    assert (out["kp_std"], out["kd_std"]) == (p.kp_prior_std, p.kd_prior_std)
    # A foot lifts (schedule), the base then drops 2 cm while it is in the air, and it
    # touches down again: its penetration counts from its new touchdown point.
    swing = np.array([True, False, True, True])
    est.step(q, v, imu, swing)
    q2, _ = _state(rm, [0.0, 0.0, 0.58])
    out = est.step(q2, v, imu, swing)
    np.testing.assert_allclose(out["penetration"], [0.02, 0.0, 0.02, 0.02], atol=1e-9)
    held = out["filtered_points"][1].copy()
    out = est.step(q2, v, imu, swing)
    np.testing.assert_allclose(out["filtered_points"][1], held)  # swing foot held
    out = est.step(q2, v, imu, np.ones(4, bool))
    np.testing.assert_allclose(out["penetration"], [0.02, 0.0, 0.02, 0.02], atol=1e-9)
    assert out["contact"].tolist() == [True] * 4


def test_total_force_includes_the_legs_share_of_the_com_acceleration(anymal):
    """Legs swinging at trot-like amplitude and the base bobbing: the force from the IMU
    plus the CoM correction matches Pinocchio's m (a_com - g) (from the analytic joint
    accelerations), far better than the IMU alone."""
    import pinocchio as pin

    _, rm = anymal
    cfg = resolve("anymal_c")
    rot = pin.rpy.rpyToMatrix(0.05, -0.1, 0.7)
    quat = pin.Quaternion(rot).coeffs()
    rng = np.random.default_rng(4)
    amp, w, phase = (
        rng.uniform(0.1, 0.3, 12),
        2 * np.pi * rng.uniform(1.5, 3.0, 12),
        rng.uniform(0, 2 * np.pi, 12),
    )
    wb = 2 * np.pi * 1.3
    base_amp = np.array([0.01, 0.02, 0.03])
    data = rm.model.createData()
    errors = {}
    for correction in (True, False):
        over = {"estimator": {"force_com_correction": correction}}
        p = EstimatorParams.from_config(resolve("anymal_c", overrides=over), rm.mass)
        est = TerrainEstimator(p, rm)
        err = []
        for k in range(400):
            t = k * p.dt
            q = rm.q_standing.copy()
            q[:3] = [0.0, 0.0, 0.55] + base_amp * np.sin(wb * t)
            q[3:7] = quat
            q[7:] += amp * np.sin(w * t + phase)
            v = np.zeros(18)
            a = np.zeros(18)
            v[:3] = rot.T @ (base_amp * wb * np.cos(wb * t))
            a[:3] = rot.T @ (-base_amp * wb**2 * np.sin(wb * t))
            v[6:] = amp * w * np.cos(w * t + phase)
            a[6:] = -amp * w**2 * np.sin(w * t + phase)
            imu = rot.T @ (rot @ a[:3] + np.array([0.0, 0.0, GRAVITY]))
            est.kin.compute(q, v, with_com=correction)
            force = est.total_force(q, v, imu)
            pin.centerOfMass(rm.model, data, q, v, a)
            truth = rm.mass * (data.acom[0] + np.array([0.0, 0.0, GRAVITY]))
            if k > 0:
                err.append(force - truth)
        errors[correction] = np.sqrt(np.mean(np.square(err)))
    # Legs' share: tens of newtons; the backward difference leaves about dt/2 of jerk.
    assert errors[False] > 20.0
    print(f"RMS force error: IMU only {errors[False]:.1f} N, with CoM term {errors[True]:.2f} N")
    assert errors[True] < 0.1 * errors[False]
    assert cfg["estimator"]["force_com_correction"] is True


def test_plane_through_collinear_points_takes_the_minimum_norm_slope():
    pts = np.array([[0.0, 0.0, 0.5], [1.0, 0.0, 1.5], [2.0, 0.0, 2.5], [3.0, 0.0, 3.5]])
    np.testing.assert_allclose(fit_plane(pts), [1.0, 0.0, 0.5], atol=1e-12)


def test_start_settled_begins_at_the_static_sink(anymal):
    _, rm = anymal
    cfg = resolve("anymal_c", overrides={"estimator": {"start_settled": True}})
    est = TerrainEstimator(EstimatorParams.from_config(cfg, rm.mass), rm)
    q, v = _state(rm, [0.0, 0.0, 0.5])
    out = est.step(q, v, np.array([0.0, 0.0, GRAVITY]), np.ones(4, bool))
    sink = rm.mass * GRAVITY / (4 * cfg["terrain"]["kp"])  # 6.4 cm on soft_anymal
    np.testing.assert_allclose(out["penetration"], sink, rtol=1e-12)
    assert out["delta_avg"] == pytest.approx(sink, rel=1e-12)
    # A later touchdown counts from zero again.
    est.step(q, v, np.array([0.0, 0.0, GRAVITY]), np.array([False, True, True, True]))
    out = est.step(q, v, np.array([0.0, 0.0, GRAVITY]), np.ones(4, bool))
    np.testing.assert_allclose(out["penetration"], [0.0, sink, sink, sink], rtol=1e-12)
