"""The compiled per-tick glue (``sbip_wbc.tick_kernel``) against the numpy path it replaces
(its oracle): terrain frames, orientation error, history reset, torques (39)."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest
from sbip_wbc import tick_kernel as tk
from sbip_wbc.controller import WholeBodyController

from sbip.config.layers import resolve


@pytest.fixture(scope="module")
def wbc() -> WholeBodyController:
    w = WholeBodyController(resolve("anymal_c"))
    w.warm_up()
    return w


def _prepare(w, q, v, normals, contact, prev, d1, d2, quat, kp=1e4, kd=1e2, seeds=None):
    N, H, L, E = np.zeros((4, 3)), np.zeros((4, 3)), np.zeros((4, 3)), np.zeros((3, 3))
    R = pin.Quaternion(q[3:7]).toRotationMatrix()
    kp4, kd4 = np.full(4, kp), np.full(4, kd)
    s1, s2 = seeds if seeds is not None else (np.zeros(4), np.zeros(4))
    ok = tk.prepare(q, v, kp4, kd4, normals, contact, prev, d1, d2, s1, s2, R, quat, N, H, L, E)
    return ok, R, N, H, L, E


def test_prepare_equals_the_numpy_frames_reset_and_orientation_error(wbc):
    rng = np.random.default_rng(3)
    for trial in range(200):
        q = wbc.robot.q_standing.copy()
        q[3:7] = rng.normal(size=4)
        q[3:7] /= np.linalg.norm(q[3:7])
        v = rng.normal(size=18)
        single = trial % 2 == 0
        normal = rng.normal(size=3) + [0, 0, 3] if single else rng.normal(size=(4, 3)) + [0, 0, 3]
        if trial % 7 == 0:  # the base x axis along the normal: any tangent
            R = pin.Quaternion(q[3:7]).toRotationMatrix()
            normal = R[:, 0].copy() if single else np.tile(R[:, 0], (4, 1))
        contact, prev = rng.random(4) < 0.5, rng.random(4) < 0.5
        d1, d2 = rng.random(4), rng.random(4)
        # the reset's seeds: zero (the paper) or measured (wbc.history_init)
        s1, s2 = (np.zeros(4), np.zeros(4)) if trial % 3 else (rng.random(4), -rng.random(4))
        quat = rng.normal(size=4)
        quat /= np.linalg.norm(quat)
        normals = np.zeros((4, 3))
        normals[:] = normal
        ok, R, N, H, L, E = _prepare(
            wbc, q, v, normals, contact, prev.copy(), d1c := d1.copy(), d2c := d2.copy(), quat,
            seeds=(s1, s2),
        )  # fmt: skip
        assert ok
        No, Ho, Lo = (a.copy() for a in wbc._terrain_frames(normal, R[:, 0], single))
        np.testing.assert_allclose(N, No, rtol=0, atol=1e-15)
        np.testing.assert_allclose(H, Ho, rtol=0, atol=1e-12)  # 1 / hn near the fallback
        np.testing.assert_allclose(L, Lo, rtol=0, atol=1e-12)
        Rd = pin.Quaternion(quat).toRotationMatrix()
        np.testing.assert_allclose(E, Rd @ R.T, rtol=0, atol=1e-14)  # a few ulp
        reset = ~contact | (contact & ~prev)
        np.testing.assert_array_equal(d1c, np.where(reset, s1, d1))
        np.testing.assert_array_equal(d2c, np.where(reset, s2, d2))


def test_prepare_rejects_non_finite_inputs_and_changes_nothing(wbc):
    q, v = wbc.robot.q_standing.copy(), np.zeros(18)
    normals = np.tile([0.0, 0.0, 1.0], (4, 1))
    quat = np.array([0.0, 0.0, 0.0, 1.0])
    for field in ("q", "v", "normals", "kp", "kd"):
        args = {"q": q.copy(), "v": v.copy(), "normals": normals.copy(), "kp": 1e4, "kd": 1e2}
        if field in ("kp", "kd"):
            args[field] = np.inf
        else:
            args[field].flat[1] = np.nan
        prev = np.zeros(4, bool)
        d1 = np.ones(4)
        ok, *_ = _prepare(
            wbc, args["q"], args["v"], args["normals"], np.ones(4, bool), prev, d1, d1.copy(),
            quat, args["kp"], args["kd"],
        )  # fmt: skip
        assert not ok and not prev.any() and (d1 == 1.0).all(), field


def test_finish_equals_the_numpy_torques(wbc):
    rng = np.random.default_rng(5)
    q, nv, nj = wbc.robot.q_standing.copy(), 18, 12
    for trial in range(100):
        v = rng.normal(size=nv)
        wbc.model_terms(q, v)
        M, h = wbc.data.M, wbc.data.nle
        stance = np.flatnonzero(rng.random(4) < 0.6)
        nc = stance.size
        Jc = wbc._J[stance].reshape(3 * nc, nv)
        soft = trial % 2 == 0
        x = rng.normal(size=nv + 3 * nc + (nc if soft else 0))
        x[nv:] *= 100.0
        tau_max = np.full(nj, 40.0 if trial % 3 else 1e4)
        d1, d2 = rng.random(4), rng.random(4)
        d1c, d2c = d1.copy(), d2.copy()
        tau, v_dot, f_c, delta = np.empty(nj), np.empty(nv), np.empty((4, 3)), np.empty(4)
        sat = tk.finish(
            M, h, Jc, x, stance, soft and nc > 0, tau_max, tau_max + 1e-6, d1c, d2c, tau,
            v_dot, f_c, delta,
        )  # fmt: skip
        raw = M[6:] @ x[:nv] + h[6:] - Jc[:, 6:].T @ x[nv : nv + 3 * nc]
        assert sat == bool((np.abs(raw) > tau_max + 1e-6).any())
        np.testing.assert_allclose(tau, np.clip(raw, -tau_max, tau_max), rtol=1e-12, atol=1e-9)
        np.testing.assert_array_equal(v_dot, x[:nv])
        f_ref = np.zeros((4, 3))
        f_ref[stance] = x[nv : nv + 3 * nc].reshape(nc, 3)
        np.testing.assert_array_equal(f_c, f_ref)
        d_ref = np.zeros(4)
        if soft and nc:
            d_ref[stance] = x[nv + 3 * nc :]
            np.testing.assert_array_equal(d1c, d_ref)
            np.testing.assert_array_equal(d2c, d1)
        else:
            np.testing.assert_array_equal(d1c, d1)
        np.testing.assert_array_equal(delta, d_ref)
