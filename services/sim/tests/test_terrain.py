"""The terrain of eq. (5) on free blocks, against closed-form mechanics."""

from __future__ import annotations

import numpy as np
import pytest
from sbip_sim.terrain import Terrain, TerrainParams, plane_normal

G = 9.81


def spring_damper_response(t, mass, kp, kd, v0, g=G):
    """Penetration x(t) of m x'' = m g - kp x - kd x', x(0) = 0, x'(0) = v0 (closed form)."""
    xs = mass * g / kp
    wn = np.sqrt(kp / mass)
    zeta = kd / (2.0 * np.sqrt(kp * mass))
    y0 = -xs
    if zeta < 1.0:
        sigma, wd = zeta * wn, wn * np.sqrt(1.0 - zeta**2)
        y = np.exp(-sigma * t) * (y0 * np.cos(wd * t) + (v0 + sigma * y0) / wd * np.sin(wd * t))
    elif zeta == 1.0:
        y = np.exp(-wn * t) * (y0 + (v0 + wn * y0) * t)
    else:
        root = np.sqrt(zeta**2 - 1.0)
        r1, r2 = -wn * (zeta - root), -wn * (zeta + root)
        c1 = (v0 - r2 * y0) / (r1 - r2)
        y = c1 * np.exp(r1 * t) + (y0 - c1) * np.exp(r2 * t)
    return xs + y


def settle(block, seconds):
    for _ in range(round(seconds / block.dt)):
        forces = block.step()
    return forces


def test_block_rests_at_mg_over_kp(make_block):
    """Four feet share the weight: each sinks m g / (4 kp), the block sinks m g / kp_total."""
    mass, kp, radius = 10.0, 1000.0, 0.02
    corners = np.array([[x, y, -0.05] for x in (0.2, -0.2) for y in (0.1, -0.1)])
    block = make_block(kp=kp, kd=150.0, mass=mass, radius=radius, offsets=corners)
    block.place([0.0, 0.0, 0.05 + radius])
    forces = settle(block, 3.0)
    sink = (0.05 + radius) - block.position[2]
    # Exact at static equilibrium (services/sim/README.md); after 3 s the transient is
    # below 1e-9 (measured 1.4e-10 of the sink).
    assert sink == pytest.approx(mass * G / (4 * kp), rel=1e-6)
    assert forces[:, 2].sum() == pytest.approx(mass * G, rel=1e-6)
    np.testing.assert_allclose(forces[:, :2], 0.0, atol=1e-6)


@pytest.mark.parametrize("kp", [400.0, 2000.0, 1.0e6])
def test_single_foot_sink_equals_mg_over_kp(make_block, kp):
    mass = 2.5
    block = make_block(kp=kp, kd=2.0 * np.sqrt(kp * mass), mass=mass, radius=0.016)
    block.place([0.0, 0.0, 0.016])
    # Critically damped: the residual after T is (1 + wn T) exp(-wn T) of the sink, 4.5e-5
    # for kp 400 after 1 s (wn = 12.6 rad/s), 4e-10 after 2 s.
    settle(block, 2.0)
    assert 0.016 - block.position[2] == pytest.approx(mass * G / kp, rel=1e-6)


@pytest.mark.parametrize(("kd", "regime"), [(40.0, "under"), (200.0, "critical"), (600.0, "over")])
def test_dropped_block_follows_mass_spring_damper(make_block, kd, regime):
    """Fig. 3 (kp = 1000 N/m): the penetration of a dropped block is the analytic one."""
    mass, kp, v0 = 10.0, 1000.0, 1.0
    zeta = kd / (2 * np.sqrt(kp * mass))
    assert {"under": zeta < 1, "critical": zeta == 1, "over": zeta > 1}[regime]
    block = make_block(kp=kp, kd=kd, mass=mass)
    block.place([0.0, 0.0, block.radius], velocity=[0.0, 0.0, -v0])
    steps = round(1.5 / block.dt)
    t = block.dt * np.arange(1, steps + 1)
    depth = np.empty(steps)
    normal = np.empty(steps)
    for k in range(steps):
        normal[k] = block.step()[0, 2]
        depth[k] = block.radius - block.position[2]
    expected = spring_damper_response(t, mass, kp, kd, v0)
    # The closed form holds while the terrain pushes (no pulling, eq. (5)).
    dxdt = np.gradient(expected, t)
    assert np.all(kp * expected + kd * dxdt > 0.0)
    assert np.all(normal >= 0.0)
    np.testing.assert_allclose(depth, expected, atol=0.01 * expected.max())
    peak = np.argmax(expected)
    assert depth.max() == pytest.approx(expected[peak], rel=0.01)


def test_terrain_never_pulls_on_lift_off(make_block):
    """A foot leaving faster than the damper relaxes gets no force (f_n >= 0)."""
    block = make_block(kp=1000.0, kd=400.0, mass=1.0)
    block.place([0.0, 0.0, block.radius - 0.01], velocity=[0.0, 0.0, 2.0])
    forces = block.step()
    assert forces[0, 2] == 0.0
    # Explicit eq. (5) would have asked for kp delta + kd d(delta)/dt < 0 here.
    assert 1000.0 * 0.01 - 400.0 * 2.0 < 0.0


def test_slip_starts_at_mu_fn(make_block):
    mass, mu, rate = 2.0, 0.5, 5.0  # push ramp [N/s]
    block = make_block(kp=1000.0, kd=200.0, mu=mu, mass=mass)
    block.place([0.0, 0.0, block.radius - mass * G / 1000.0])
    settle(block, 1.0)
    x0 = block.position[0]
    onset = None
    steps = round(1.3 * mu * mass * G / rate / block.dt)
    tangential = []
    for k in range(steps):
        push = rate * k * block.dt
        block.push[0] = push
        forces = block.step()
        tangential.append((push, forces[0, 0], forces[0, 2]))
        stretch = push / block.terrain.params.friction_stiffness
        # Sticking, the block only stretches the anchor spring (plus a damper lag of
        # c rate / k^2 = 5e-7 m); it slips when it moves beyond that.
        if onset is None and block.position[0] - x0 > stretch + 2e-6:
            onset = push
    # The onset is seen once the block moved 2 um beyond the anchor's stretch: the push
    # grows meanwhile (measured 9.90 N for mu m g = 9.81 N, +0.9 %).
    assert onset == pytest.approx(mu * mass * G, rel=0.015)
    # Sticking below the cap: the friction balances the push; sliding: it is mu f_n.
    push, ft, fn = np.array(tangential).T
    below = push < 0.9 * mu * mass * G
    np.testing.assert_allclose(ft[below], -push[below], atol=0.02 * mu * mass * G)
    sliding = push > 1.1 * mu * mass * G
    np.testing.assert_allclose(-ft[sliding], mu * fn[sliding], rtol=1e-6)


@pytest.mark.parametrize("incline_deg", [5.0, -10.0])
def test_inclined_plane_normal_and_static_friction(make_block, incline_deg):
    mass, kp = 10.0, 1000.0
    n = plane_normal(incline_deg)
    # Independent check of the plane: z = tan(incline) x has zero signed distance.
    terrain = Terrain(TerrainParams(kp=kp, kd=1.0, mu=1.0, incline_deg=incline_deg), 3, 0.0)
    xs = np.array([-1.0, 0.3, 2.0])
    points = np.stack([xs, [0.5, -2.0, 1.0], np.tan(np.deg2rad(incline_deg)) * xs], axis=1)
    np.testing.assert_allclose(terrain.signed_distance(points), 0.0, atol=1e-12)
    assert n[2] > 0 and np.linalg.norm(n) == pytest.approx(1.0)

    block = make_block(kp=kp, kd=200.0, mu=1.0, incline_deg=incline_deg, mass=mass)
    start = block.radius * n
    block.place(start)
    forces = settle(block, 3.0)
    # Resting: the terrain carries the weight; its normal part is m g cos(incline).
    np.testing.assert_allclose(forces[0], [0.0, 0.0, mass * G], atol=1e-3 * mass * G)
    fn = forces[0] @ n
    assert fn == pytest.approx(mass * G * np.cos(np.deg2rad(incline_deg)), rel=1e-3)
    depth = block.radius - (block.position @ n)
    assert depth == pytest.approx(fn / kp, rel=1e-6)  # exact at rest (measured < 1e-11)
    along = block.position - start - (block.position - start) @ n * n
    assert np.linalg.norm(along) < 1e-3


def test_block_slides_down_a_slope_at_coulomb_rate(make_block):
    incline, mu, mass = 10.0, 0.1, 10.0
    a = np.deg2rad(incline)
    n = plane_normal(incline)
    downhill = -np.array([np.cos(a), 0.0, np.sin(a)])
    block = make_block(kp=1.0e5, kd=2000.0, mu=mu, incline_deg=incline, mass=mass)
    depth = mass * G * np.cos(a) / 1.0e5
    block.place((block.radius - depth) * n)
    settle(block, 0.3)
    s0, v0 = block.position @ downhill, block.data.qvel[:3] @ downhill
    duration = 1.0
    settle(block, duration)
    s1 = block.position @ downhill
    acc = 2.0 * (s1 - s0 - v0 * duration) / duration**2
    # From positions over 1 s (measured +5e-4: the anchor spring's stretch and the
    # explicit Euler steps of the free block).
    assert acc == pytest.approx(G * (np.sin(a) - mu * np.cos(a)), rel=2e-3)


def test_implicit_force_is_the_implicit_euler_step():
    """One contact: the force equals the implicit-Euler spring-damper force in closed form."""
    kp, kd, dt, mass = 1.0e6, 100.0, 5e-4, 0.03
    terrain = Terrain(TerrainParams(kp=kp, kd=kd, mu=1.0), 1, 0.0)
    delta, u_free = 1e-4, 0.2  # penetration [m], penetration rate without terrain [m/s]
    centers = np.array([[0.0, 0.0, -delta]])
    free = np.array([[0.0, 0.0, -u_free]])
    forces = terrain.step(centers, free, dt, free, np.eye(3) / mass)
    expected = (kp * delta + (kp * dt + kd) * u_free) / (1.0 + (kp * dt**2 + kd * dt) / mass)
    assert forces[0, 2] == pytest.approx(expected, rel=1e-12)
    np.testing.assert_allclose(forces[0, :2], 0.0, atol=1e-12)
    # Explicit scheme: eq. (5) evaluated at the current state.
    explicit = Terrain(TerrainParams(kp=kp, kd=kd, mu=1.0, scheme="explicit"), 1, 0.0)
    velocity = np.array([[0.0, 0.0, -0.3]])
    f = explicit.step(centers, velocity, dt)
    assert f[0, 2] == pytest.approx(kp * delta + kd * 0.3, rel=1e-12)


def test_explicit_is_unstable_where_implicit_is_not(make_block):
    """Rigid preset on a SOLO12-like 30 g foot at 2 kHz: sqrt(kp/m) dt = 2.9 > 2."""
    results = {}
    for scheme in ("explicit", "implicit"):
        block = make_block(kp=1.0e6, kd=100.0, mass=0.03, radius=0.016, scheme=scheme)
        block.place([0.0, 0.0, 0.016])
        peak = 0.0
        for _ in range(400):
            block.step()
            peak = max(peak, abs(block.position[2] - 0.016))
        results[scheme] = peak
    assert results["explicit"] > 0.01  # bounced off / blew up
    assert results["implicit"] < 1e-5  # m g / kp = 0.3 um


def test_implicit_solution_is_in_the_cone_and_solves_the_sticking_equations():
    """Random coupled 4-foot states: f_n >= 0, |f_t| <= mu f_n, implicit equations hold."""
    rng = np.random.default_rng(7)
    dt, mu = 5e-4, 0.6
    params = TerrainParams(kp=2000.0, kd=100.0, mu=mu, incline_deg=7.0)
    n = plane_normal(params.incline_deg)
    seen = {"air": 0, "released": 0, "stick": 0, "slip": 0}
    for _ in range(200):
        terrain = Terrain(params, 4, 0.02)
        root = rng.normal(size=(12, 12))
        delassus = root @ root.T / 12 + 0.05 * np.eye(12)  # SPD, like J M^-1 J^T
        centers = rng.normal(0.0, 0.2, (4, 3))
        centers -= np.outer(centers @ n - rng.uniform(-0.01, 0.04, 4), n)  # near the plane
        free = rng.normal(0.0, 0.5, (4, 3)) * 10.0 ** rng.uniform(-5.0, 0.0, (4, 1))
        forces = terrain.step(centers, free, dt, free, delassus).copy()
        fn = forces @ n
        ft = np.linalg.norm(forces - np.outer(fn, n), axis=1)
        assert np.all(fn >= -1e-9)
        assert np.all(ft <= mu * fn + 1e-9)
        penetrating = terrain.signed_distance(centers) < 0
        assert np.all(forces[~penetrating] == 0.0)
        # Sticking feet satisfy f = -K e' - D w' with w' = w_free + dt A f exactly.
        w_next = free + dt * (delassus @ forces.ravel()).reshape(4, 3)
        stick = penetrating & (fn > 1e-9) & ~terrain.slipping
        delta = -np.minimum(terrain.signed_distance(centers), 0.0)
        for i in np.flatnonzero(stick):
            e_next = -delta[i] * n + dt * w_next[i]  # fresh anchor: no tangential offset
            expected = -terrain._stiffness @ e_next - terrain._damping @ w_next[i]
            np.testing.assert_allclose(forces[i], expected, rtol=1e-8, atol=1e-8)
        # Slipping feet sit on the cone.
        slip = penetrating & terrain.slipping
        np.testing.assert_allclose(ft[slip], mu * fn[slip], rtol=1e-8, atol=1e-9)
        seen["air"] += int((~penetrating).sum())
        seen["released"] += int((penetrating & (fn <= 1e-9)).sum())
        seen["stick"] += int(stick.sum())
        seen["slip"] += int((slip & (fn > 1e-9)).sum())
    assert min(seen.values()) >= 10, seen  # every branch of the active set was exercised
