"""Terrain planes ``z = a x + b y + c``: fit, normal, height, depth below.

Pure numpy, shared by the estimator (contact plane (22)), the planner (the rigid planner's
undeformed ground) and the WBC (early-contact detection), so that all three measure a
foot against a plane the same way.
"""

from __future__ import annotations

import math

import numpy as np


def fit_plane(points: np.ndarray) -> np.ndarray:
    """Least-squares plane (22) ``z = a x + b y + c`` through ``points`` [n, 3].

    Solved on coordinates centred at the points' mean, which leaves the least-squares
    solution unchanged and keeps the normal equations well conditioned far from the
    origin. Degenerate (collinear) points give the minimum-norm slope.

    Returns:
        [a, b, c].
    """
    points = np.asarray(points, dtype=float)
    mean = points.mean(axis=0)
    d = points - mean
    # Normal equations of the centred problem, 2 x 2, by Cramer's rule (cheap per tick).
    sxx, syy, sxy = d[:, 0] @ d[:, 0], d[:, 1] @ d[:, 1], d[:, 0] @ d[:, 1]
    sxz, syz = d[:, 0] @ d[:, 2], d[:, 1] @ d[:, 2]
    det = sxx * syy - sxy * sxy
    if det > 1e-12 * max(sxx * syy, 1e-300):
        a = (syy * sxz - sxy * syz) / det
        b = (sxx * syz - sxy * sxz) / det
    else:
        (a, b), *_ = np.linalg.lstsq(d[:, :2], d[:, 2], rcond=None)
    return np.array([a, b, mean[2] - a * mean[0] - b * mean[1]])


def plane_normal(plane: np.ndarray) -> np.ndarray:
    """Unit upward normal of ``z = a x + b y + c``: ``(-a, -b, 1) / |(-a, -b, 1)|``."""
    n = np.array([-plane[0], -plane[1], 1.0])
    return n / np.linalg.norm(n)


def plane_height(
    plane: np.ndarray, x: np.ndarray | float, y: np.ndarray | float
) -> np.ndarray | float:
    """z of the plane ``z = a x + b y + c`` at (x, y)."""
    return plane[0] * x + plane[1] * y + plane[2]


def ground_under_spheres(centres: np.ndarray, radius: float) -> np.ndarray:
    """The plane touched by spheres of ``radius`` at ``centres`` [n, 3].

    The plane through the centres, lowered by ``radius`` along its normal: the ground of
    feet that rest on it without sinking (the start pose of a run).
    """
    plane = fit_plane(centres)
    plane[2] -= radius * math.sqrt(1.0 + plane[0] ** 2 + plane[1] ** 2)
    return plane


def sphere_depth(plane: np.ndarray, centres: np.ndarray, radius: float) -> np.ndarray:
    """How deep spheres of ``radius`` at ``centres`` [n, 3] reach below ``plane`` [m].

    Positive when the sphere penetrates the plane: ``radius`` minus the signed distance
    of the centre above the plane along its normal.
    """
    centres = np.asarray(centres, dtype=float)
    a, b, c = plane
    above = (centres[:, 2] - a * centres[:, 0] - b * centres[:, 1] - c) / math.sqrt(
        1.0 + a * a + b * b
    )
    return radius - above
