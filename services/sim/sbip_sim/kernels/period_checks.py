"""The checks that run once per control period: body contacts and command validation.

``body_contacts`` is ``Emulator._body_contacts`` (base box and leg capsule points
against the undeformed plane); ``command_finite`` is the numeric part of
``validate_command`` on one preallocated 5 x nj buffer.
"""

from __future__ import annotations

import numpy as np

from sbip_sim.kernels.blas import mm
from sbip_sim.kernels.native import njit


@njit(cache=True)
def body_contacts(geom_xpos, geom_xmat, geoms, points, radii, is_base, normal, world, dist):
    """Emulator._body_contacts: (base touches, a leg touches) the undeformed plane.

    world = geom_xpos + einsum("kij,kj->ki", R, p): numpy's SIMD einsum sums the three
    products as (0 + 2) + 1; then world @ normal through numpy's gemv.
    """
    count = geoms.shape[0]
    for k in range(count):
        g = geoms[k]
        for i in range(3):
            r0 = geom_xmat[g, 3 * i] * points[3 * k]
            r1 = geom_xmat[g, 3 * i + 1] * points[3 * k + 1]
            r2 = geom_xmat[g, 3 * i + 2] * points[3 * k + 2]
            world[3 * k + i] = geom_xpos[g, i] + ((r0 + r2) + r1)
    mm(world, 0, 3, 1, normal, 0, 1, 1, dist, 0, count, 3, 1)
    base = False
    leg = False
    for k in range(count):
        if dist[k] - radii[k] <= 0.0:
            if is_base[k]:
                base = True
            else:
                leg = True
    return base, leg


@njit(cache=True)
def command_finite(fields):
    """validate_command's numeric checks on the rows tau, q_des, v_des, kp, kd (5 x nj):
    all finite, gains (rows 3, 4) >= 0."""
    for r in range(fields.shape[0]):
        for j in range(fields.shape[1]):
            x = fields[r, j]
            if not np.isfinite(x) or (r >= 3 and x < 0.0):
                return False
    return True
