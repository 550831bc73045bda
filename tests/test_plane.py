"""sbip.model.plane: the ground under resting spheres and the depth of spheres below a plane."""

from __future__ import annotations

import numpy as np
import pytest

from sbip.model.plane import ground_under_spheres, plane_height, plane_normal, sphere_depth


@pytest.mark.parametrize("slope", [(0.0, 0.0), (0.09, 0.0), (0.1, -0.2)])
def test_spheres_resting_on_a_plane_give_that_plane_and_zero_depth(slope):
    rng = np.random.default_rng(4)
    plane = np.array([slope[0], slope[1], -0.3])
    n = plane_normal(plane)
    r = 0.02
    xy = rng.uniform(-0.5, 0.5, (4, 2))
    touch = np.column_stack([xy, plane_height(plane, xy[:, 0], xy[:, 1])])
    centres = touch + r * n  # each sphere touches the plane at `touch`
    np.testing.assert_allclose(ground_under_spheres(centres, r), plane, atol=1e-12)
    np.testing.assert_allclose(sphere_depth(plane, centres, r), 0.0, atol=1e-12)
    # Pushed 7 mm into the plane along its normal, or lifted 5 mm off it.
    np.testing.assert_allclose(sphere_depth(plane, centres - 0.007 * n, r), 0.007, atol=1e-12)
    np.testing.assert_allclose(sphere_depth(plane, centres + 0.005 * n, r), -0.005, atol=1e-12)


def test_depth_of_a_sphere_below_a_tilted_plane_matches_the_distance_formula():
    # Independent reference: distance of a point to the plane a x + b y - z + c = 0.
    plane = np.array([0.2, 0.1, 0.05])
    p = np.array([[0.3, -0.4, 0.02]])
    a, b, c = plane
    dist = (p[0, 2] - (a * p[0, 0] + b * p[0, 1] + c)) / np.sqrt(a * a + b * b + 1.0)
    assert sphere_depth(plane, p, 0.01)[0] == pytest.approx(0.01 - dist, abs=1e-14)
