"""The lean estimator tick against the frozen reference (``estimator_reference``, the core
as it was before the fast path): the same states and schedules must give bit-identical
estimates, tick after tick, with and without the RLS excited.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest
from sbip_estimator.core import GRAVITY, EstimatorParams, TerrainEstimator

from sbip.config.layers import resolve
from sbip.model.robot_model import build_robot_model

sys.path.insert(0, str(Path(__file__).parent))
from estimator_reference.core import EstimatorParams as RefParams  # noqa: E402
from estimator_reference.core import TerrainEstimator as RefEstimator  # noqa: E402

_ROBOTS: dict[str, object] = {}


def _robot(name: str):
    if name not in _ROBOTS:
        _ROBOTS[name] = build_robot_model(resolve(name)["robot"])
    return _ROBOTS[name]


def _same(a, b) -> bool:
    a, b = np.asarray(a), np.asarray(b)
    return a.shape == b.shape and a.dtype == b.dtype and a.tobytes() == b.tobytes()


CASES = {
    "anymal_soft": ("anymal_c", {}),
    "anymal_no_com_term": ("anymal_c", {"estimator": {"force_com_correction": False}}),
    "anymal_settled_fixed_beta": (
        "anymal_c",
        {"estimator": {"start_settled": True, "filter_beta_from_terrain": False}},
    ),
    "anymal_sphere_offset": ("anymal_c", {"robot": {"foot_center_offset": [0.0, 0.0, -0.01]}}),
    "solo12_soft": ("solo12", {"terrain": {"kp": 400.0, "kd": 15.0}}),
}


@pytest.mark.parametrize("name", sorted(CASES))
def test_fast_estimator_step_is_bit_identical_to_the_reference(name: str) -> None:
    robot_name, over = CASES[name]
    cfg = resolve(robot_name, overrides=over)
    rm = _robot(robot_name)
    new = TerrainEstimator(EstimatorParams.from_config(cfg, rm.mass), rm)
    ref = RefEstimator(RefParams.from_config(cfg, rm.mass), rm)
    rng = np.random.default_rng(len(name))
    q0 = rm.q_standing.copy()
    pairs = [np.array([True, False, False, True]), np.array([False, True, True, False])]
    updates = 0
    for k in range(600):
        t = k * 0.005
        q = q0.copy()
        # Sinking and bobbing base, a little roll and yaw, legs moving: the plane tilts,
        # penetrations grow, the force varies (RLS excited).
        q[2] -= 0.03 * min(t, 1.0) + 0.01 * math.sin(9.0 * t)
        roll, yaw = 0.03 * math.sin(2.0 * t), 0.2 * t
        q[3:7] = [
            math.sin(roll / 2) * math.cos(yaw / 2),
            -math.sin(roll / 2) * math.sin(yaw / 2),
            math.cos(roll / 2) * math.sin(yaw / 2),
            math.cos(roll / 2) * math.cos(yaw / 2),
        ]
        q[3:7] *= 1.0 + 1e-4 * rng.normal()  # not quite unit
        q[7:] += 0.05 * np.sin(7.0 * t + np.arange(q.size - 7))
        v = 0.1 * rng.normal(size=rm.model.nv)
        imu = np.array([0.3 * rng.normal(), 0.3 * rng.normal(), GRAVITY + 3.0 * math.sin(9.0 * t)])
        contact = np.ones(4, bool) if t < 0.3 or 1.5 < t < 1.7 else pairs[int(t / 0.2) % 2]
        out_new = new.step(q, v, imu, contact)
        out_ref = ref.step(q, v, imu, contact)
        assert out_new.keys() == out_ref.keys()
        for key in out_ref:
            assert _same(out_new[key], out_ref[key]), f"tick {k}: {key}"
        updates = ref.rls.n_updates
    assert new.rls.n_updates == updates > 100


def test_plane_helpers_match_sbip_plane() -> None:
    from sbip_estimator.core import _fit_plane, _plane_normal

    from sbip.model.plane import fit_plane, plane_normal

    rng = np.random.default_rng(7)
    sets = [rng.normal(size=(4, 3)) * rng.uniform(0.01, 10.0) + rng.normal(size=3) * 100.0]
    sets += [rng.normal(size=(4, 3)) for _ in range(2000)]
    sets += [np.array([[0.0, 0.0, 1.0], [1.0, 1.0, 2.0], [2.0, 2.0, 3.0], [3.0, 3.0, 4.0]])]
    sets += [np.zeros((4, 3)), np.ones((4, 3)), np.array([[0.3, 0.2, -0.01]] * 4)]
    for pts in sets:
        assert _fit_plane(pts).tobytes() == fit_plane(pts).tobytes()
        plane = fit_plane(pts)
        assert _plane_normal(plane).tobytes() == plane_normal(plane).tobytes()


def test_node_finite_check_matches_the_per_field_one() -> None:
    from sbip.runtime.node import all_finite

    base = {
        "plane": np.zeros(3),
        "filtered_points": np.ones((4, 3)),
        "delta_avg": 0.01,
        "kp_est": 2000.0,
        "contact": np.ones(4, dtype=bool),
    }
    for key in ("plane", "filtered_points", "delta_avg", "kp_est", None):
        for bad in (np.nan, np.inf):
            fields = {k: (v.copy() if isinstance(v, np.ndarray) else v) for k, v in base.items()}
            if isinstance(fields.get(key), np.ndarray):
                fields[key].flat[-1] = bad
            elif key is not None:
                fields[key] = bad
            old = all(np.all(np.isfinite(v)) for k, v in fields.items() if k != "contact")
            assert all_finite(fields, skip=("contact",)) == old == (key is None)
