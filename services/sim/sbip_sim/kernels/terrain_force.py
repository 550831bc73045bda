"""The terrain force model of eq. (5) on flat arrays (``Terrain.step``).

Per physics step: which feet touch the plane, their spring elongations (normal
penetration and tangential offset from the stick/slip anchor), the forces (explicit
spring-damper here, implicit solve in ``implicit_solve``) and the anchors dragged by
slipping feet. The steps are inlined into ``terrain_step`` (``inline="always"``).
"""

from __future__ import annotations

from sbip_sim.kernels.blas import mm
from sbip_sim.kernels.friction_cone import minimum, project
from sbip_sim.kernels.implicit_solve import solve_implicit
from sbip_sim.kernels.native import njit


@njit(cache=True)
def signed_distance(centers, n_feet, normal, origin, radius, tmp, out):
    """(centers - origin) @ normal - radius."""
    for i in range(n_feet):
        for k in range(3):
            tmp[3 * i + k] = centers[3 * i + k] - origin[k]
    mm(tmp, 0, 3, 1, normal, 0, 1, 1, out, 0, n_feet, 3, 1)
    for i in range(n_feet):
        out[i] = out[i] - radius


@njit(cache=True, inline="always")
def _touching(centers, n_feet, tp, st, ws):
    """ws.active = feet below the plane (distance in ws.dist); clears forces and slipping.

    True if any foot touches.
    """
    forces, slipping, active, dist = st.forces, st.slipping, ws.active, ws.dist
    signed_distance(centers, n_feet, tp.normal, tp.origin, tp.radius, ws.t1, dist)
    any_active = False
    for i in range(n_feet):
        active[i] = dist[i] < 0.0
        any_active |= active[i]
        slipping[i] = False
        for k in range(3):
            forces[3 * i + k] = 0.0
    return any_active


@njit(cache=True, inline="always")
def _elongation(centers, n_feet, tp, st, ws):
    """Terrain._elongation into ws.e: anchors dropped for new contacts, then the offset
    from the anchor in the plane plus the penetration along the normal."""
    active, anchor, e = ws.active, st.anchor, ws.e
    for i in range(n_feet):
        if active[i] and not st.anchored[i]:
            for k in range(3):
                anchor[3 * i + k] = centers[3 * i + k]
    diff = ws.t1
    for i in range(3 * n_feet):
        diff[i] = centers[i] - anchor[i]
    mm(diff, 0, 3, 1, tp.tangent, 0, 3, 1, e, 0, n_feet, 3, 3)
    for i in range(n_feet):
        depth = minimum(ws.dist[i], 0.0)
        for k in range(3):
            e[3 * i + k] += depth * tp.normal[k]


@njit(cache=True, inline="always")
def _explicit_forces(velocities, n_feet, tp, st, ws):
    """forces[active] = -e[active] @ K - velocities[active] @ D, then the cone."""
    forces, active = st.forces, ws.active
    sel, ne, gv, t1 = ws.rows, ws.neg, ws.t2, ws.tang
    k = 0
    for i in range(n_feet):
        if active[i]:
            sel[k] = i
            k += 1
    for r in range(k):
        for c in range(3):
            ne[3 * r + c] = -ws.e[3 * sel[r] + c]
            gv[3 * r + c] = velocities[3 * sel[r] + c]
    mm(ne, 0, 3, 1, tp.stiffness, 0, 3, 1, t1, 0, k, 3, 3)
    mm(gv, 0, 3, 1, tp.damping, 0, 3, 1, ws.x, 0, k, 3, 3)
    for r in range(k):
        for c in range(3):
            forces[3 * sel[r] + c] = t1[3 * r + c] - ws.x[3 * r + c]
    project(forces, active, st.slipping, n_feet, tp.normal, tp.tangent, tp.mu, ws)


@njit(cache=True)
def _update_anchors(centers, n_feet, tp, st, ws):
    """Terrain._update_anchors: drag slipping anchors so the spring gives the cap."""
    active, forces, slipping, anchor = ws.active, st.forces, st.slipping, st.anchor
    fn = ws.fn
    mm(forces, 0, 3, 1, tp.normal, 0, 1, 1, fn, 0, n_feet, 3, 1)
    sel = ws.rows
    k = 0
    for i in range(n_feet):
        loaded = active[i] and fn[i] > 0.0
        if slipping[i] and loaded:
            sel[k] = i
            k += 1
        ws.either[i] = loaded
    if k > 0:
        gathered, along, tang = ws.t1, ws.t2, ws.tang
        for r in range(k):
            for c in range(3):
                gathered[3 * r + c] = forces[3 * sel[r] + c]
        mm(gathered, 0, 3, 1, tp.tangent, 0, 3, 1, tang, 0, k, 3, 3)
        for r in range(k):
            for c in range(3):
                gathered[3 * r + c] = centers[3 * sel[r] + c] - anchor[3 * sel[r] + c]
        mm(gathered, 0, 3, 1, tp.tangent, 0, 3, 1, along, 0, k, 3, 3)
        for r in range(k):
            for c in range(3):
                offset = tang[3 * r + c] / tp.friction_stiffness
                anchor[3 * sel[r] + c] += along[3 * r + c] + offset
    for i in range(n_feet):
        st.anchored[i] = ws.either[i]


@njit(cache=True)
def terrain_step(centers, velocities, free, delassus, implicit, tp, st, ws):
    """Terrain.step on flat arrays (centers, velocities, free: 3n; delassus: 9n^2).

    ``implicit`` False (or the explicit scheme): the explicit spring-damper. Updates the
    state ``st`` (anchor, anchored, forces, slipping) in place; False if singular.
    """
    n_feet = st.anchored.shape[0]
    if not _touching(centers, n_feet, tp, st, ws):
        for i in range(n_feet):
            st.anchored[i] = False
        return True
    _elongation(centers, n_feet, tp, st, ws)
    if implicit:
        if not solve_implicit(
            ws.e, free, delassus, ws.active, st.forces, st.slipping, n_feet, tp, ws
        ):
            return False
    else:
        _explicit_forces(velocities, n_feet, tp, st, ws)
    _update_anchors(centers, n_feet, tp, st, ws)
    return True
