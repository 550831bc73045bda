"""The terrain of the paper's eq. (5): a plane with a normal spring-damper per foot.

Normal force (per foot, along the plane normal n):
    f_n = kp * delta + kd * d(delta)/dt,  delta = r - n.(p - p0) >= 0, and f_n >= 0,
with p the foot sphere centre and r its radius (no force while the foot is above the
plane, and the terrain never pulls).

Tangential force: Coulomb friction realised as a stick/slip anchor. When a foot starts
touching, an anchor is dropped at its position; while it sticks, a stiff tangential
spring-damper (``friction_stiffness``, ``friction_damping``) ties the foot to the anchor
(eq. (5) has the foot rigid tangentially; the spring keeps that within a fraction of a
millimetre); the tangential force is capped at mu * f_n, and when the cap is reached the
foot slips and the anchor is dragged along so that the spring force equals the cap.

Time integration (the reason for the Delassus matrix below): an explicit spring-damper
on a light foot is unstable unless sqrt(kp/m) dt << 2 and kd dt / m < 2; on the rigid
preset (kp = 1e6) a SOLO12 foot of a few tens of grams would need dt of a few
microseconds. We therefore compute the force an implicit-Euler step of the contact
springs would give: the forces f that satisfy

    f = -K e' - D w',   e' = e + dt w',   w' = w_free + dt A f,

where e is the spring elongation (normal: -delta; tangential: the offset from the
anchor), w the foot velocity, w_free the foot velocity at the end of the step without
terrain forces, A = J M^-1 J^T the feet's Delassus matrix (inverse effective mass, with
the coupling between feet) and K, D the contact stiffness and damping. This is
unconditionally stable for the linear system, exact at static equilibrium (a block sinks
exactly m g / kp) and converges to f_n = kp delta + kd delta-dot as dt -> 0. The
non-negativity of f_n and the friction cap are enforced with a small active-set loop.

This module is pure numpy; ``contact.py`` feeds it from MuJoCo.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

SCHEMES = ("implicit", "explicit")


@dataclass(frozen=True)
class TerrainParams:
    """Terrain and contact-model parameters.

    Attributes:
        kp: normal stiffness [N/m].
        kd: normal damping [N s/m].
        mu: Coulomb friction coefficient.
        incline_deg: plane pitch about y; positive rises along +x [deg].
        friction_stiffness: tangential anchor stiffness while sticking [N/m].
        friction_damping: tangential anchor damping while sticking [N s/m].
        scheme: "implicit" (default) or "explicit" force evaluation.
    """

    kp: float
    kd: float
    mu: float
    incline_deg: float = 0.0
    friction_stiffness: float = 1.0e5
    friction_damping: float = 1.0e3
    scheme: str = "implicit"

    @classmethod
    def from_config(cls, config: dict[str, Any]) -> TerrainParams:
        """Read ``config["terrain"]`` and the contact keys of ``config["sim"]``."""
        terrain, sim = config["terrain"], config["sim"]
        return cls(
            kp=float(terrain["kp"]),
            kd=float(terrain["kd"]),
            mu=float(terrain["mu"]),
            incline_deg=float(terrain["incline_deg"]),
            friction_stiffness=float(sim["friction_stiffness"]),
            friction_damping=float(sim["friction_damping"]),
            scheme=str(sim["terrain_scheme"]),
        )


def plane_normal(incline_deg: float) -> np.ndarray:
    """Unit normal of the plane z = tan(incline) x (rotation of z about y)."""
    a = np.deg2rad(incline_deg)
    return np.array([-np.sin(a), 0.0, np.cos(a)])


class Terrain:
    """Contact forces of ``n`` foot spheres on the terrain plane (stateful: anchors).

    Args:
        params: terrain parameters.
        n_contacts: number of foot spheres.
        radius: foot sphere radius [m].
    """

    def __init__(self, params: TerrainParams, n_contacts: int, radius: float) -> None:
        if params.scheme not in SCHEMES:
            raise ValueError(f"terrain scheme must be one of {SCHEMES}, got {params.scheme!r}")
        self.params = params
        self.n = n_contacts
        self.radius = float(radius)
        self.normal = plane_normal(params.incline_deg)
        self.origin = np.zeros(3)
        nn = np.outer(self.normal, self.normal)
        tangent_projector = np.eye(3) - nn
        self._tangent = tangent_projector
        self._stiffness = params.kp * nn + params.friction_stiffness * tangent_projector
        self._damping = params.kd * nn + params.friction_damping * tangent_projector
        self.anchor = np.zeros((n_contacts, 3))
        self.anchored = np.zeros(n_contacts, dtype=bool)
        self.forces = np.zeros((n_contacts, 3))
        self.slipping = np.zeros(n_contacts, dtype=bool)
        self._dt = None
        self._B = np.zeros((3, 3))
        self._rows: dict[bytes, tuple[np.ndarray, tuple]] = {}

    def reset(self) -> None:
        """Forget all anchors and forces."""
        self.anchored[:] = False
        self.forces[:] = 0.0
        self.slipping[:] = False

    def signed_distance(self, centers: np.ndarray) -> np.ndarray:
        """Distance of each sphere surface above the plane [m] (negative: penetrating)."""
        return (centers - self.origin) @ self.normal - self.radius

    def penetration(self, centers: np.ndarray) -> np.ndarray:
        """Penetration delta >= 0 of each sphere into the plane along the normal [m]."""
        return np.maximum(0.0, -self.signed_distance(centers))

    def normal_forces(self, forces: np.ndarray | None = None) -> np.ndarray:
        """Normal components f_n of ``forces`` (default: the last computed ones) [N]."""
        return (self.forces if forces is None else forces) @ self.normal

    def _elongation(
        self, centers: np.ndarray, distance: np.ndarray, active: np.ndarray
    ) -> np.ndarray:
        """Spring elongation e (n, 3): -delta n plus the tangential offset from the anchor."""
        fresh = active & ~self.anchored
        self.anchor[fresh] = centers[fresh]
        e = (centers - self.anchor) @ self._tangent
        e += np.minimum(distance, 0.0)[:, None] * self.normal
        return e

    def step(
        self,
        centers: np.ndarray,
        velocities: np.ndarray,
        dt: float,
        free_velocities: np.ndarray | None = None,
        delassus: np.ndarray | None = None,
    ) -> np.ndarray:
        """Contact forces for the coming physics step, and update of the anchors.

        Args:
            centers: foot sphere centres (n, 3), world [m].
            velocities: foot centre velocities (n, 3), world [m/s].
            dt: physics step [s].
            free_velocities: foot velocities at the end of the step without terrain force
                (n, 3) (implicit scheme).
            delassus: J M^-1 J^T of the foot centres (3n, 3n) (implicit scheme).

        Returns:
            Forces on the feet (n, 3), world [N], applied at the sphere centres.
        """
        distance = self.signed_distance(centers)
        active = distance < 0.0
        forces = self.forces
        forces[:] = 0.0
        self.slipping[:] = False
        if not active.any():
            self.anchored[:] = False
            return forces
        e = self._elongation(centers, distance, active)
        if self.params.scheme == "explicit" or delassus is None or free_velocities is None:
            forces[active] = -e[active] @ self._stiffness - velocities[active] @ self._damping
            self._project(forces, active)
        else:
            self._solve_implicit(e, free_velocities, delassus, dt, active)
        self._update_anchors(centers, active)
        return forces

    def _solve_implicit(
        self,
        e: np.ndarray,
        free_velocities: np.ndarray,
        delassus: np.ndarray,
        dt: float,
        active: np.ndarray,
    ) -> None:
        n, mu, count = self.normal, self.params.mu, self.n
        if dt != self._dt:
            self._dt = dt
            self._B = self._stiffness * dt + self._damping
        B = self._B
        # S f = rhs with S = I + dt B A (B block-diagonal) and rhs = -K e - B w_free.
        S = np.matmul(B, delassus.reshape(count, 3, 3 * count)).reshape(3 * count, 3 * count)
        S *= dt
        S[np.diag_indices(3 * count)] += 1.0
        rhs = (-e @ self._stiffness - free_velocities @ B).ravel()
        stick = active.copy()
        slip = np.zeros(count, dtype=bool)
        slip_dir = np.zeros((count, 3))
        forces = self.forces
        for _ in range(2 * count + 1):
            forces[:] = 0.0
            if not (stick.any() or slip.any()):
                break
            if not slip.any():
                key = stick.tobytes()
                cached = self._rows.get(key)
                if cached is None:
                    rows = (3 * np.flatnonzero(stick)[:, None] + np.arange(3)).ravel()
                    cached = self._rows[key] = (rows, np.ix_(rows, rows))
                rows, block = cached
                x = np.linalg.solve(S[block], rhs[rows])
                forces.ravel()[rows] = x
            else:
                # Sticking feet: 3 unknowns, all three equations. Slipping feet: f = lam
                # (n + mu d), tested with the normal equation only.
                cols, tests = [], []
                for i in range(count):
                    if stick[i]:
                        for k in range(3):
                            unit = np.zeros(3 * count)
                            unit[3 * i + k] = 1.0
                            cols.append(unit)
                            tests.append(unit)
                    elif slip[i]:
                        col, test = np.zeros(3 * count), np.zeros(3 * count)
                        col[3 * i : 3 * i + 3] = n + mu * slip_dir[i]
                        test[3 * i : 3 * i + 3] = n
                        cols.append(col)
                        tests.append(test)
                P, W = np.array(cols).T, np.array(tests).T
                x = np.linalg.solve(W.T @ S @ P, W.T @ rhs)
                forces[:] = (P @ x).reshape(count, 3)
            fn = forces @ n
            # Feet the terrain would pull are released.
            pulling = (stick | slip) & (fn < 0.0)
            if pulling.any():
                stick &= ~pulling
                slip &= ~pulling
                continue
            # Sticking feet outside the friction cone slip along their tangential force.
            tangential = forces - np.outer(fn, n)
            tnorm = np.sqrt(np.einsum("ij,ij->i", tangential, tangential))
            over = stick & (tnorm > mu * fn * (1.0 + 1e-9))
            if not over.any():
                break
            slip_dir[over] = tangential[over] / tnorm[over, None]
            stick &= ~over
            slip |= over
        else:  # no consistent active set found: fall back to projecting on the cone
            self._project(forces, stick | slip)
        self.slipping |= slip

    def _project(self, forces: np.ndarray, active: np.ndarray) -> None:
        """Enforce f_n >= 0 and |f_t| <= mu f_n; mark the feet at the cap as slipping."""
        n = self.normal
        fn = np.maximum(forces @ n, 0.0)
        tangential = forces @ self._tangent
        tnorm = np.linalg.norm(tangential, axis=1)
        cap = self.params.mu * fn
        over = tnorm > cap * (1.0 + 1e-9)
        scale = np.where(over, cap / np.maximum(tnorm, 1e-300), 1.0)
        forces[:] = np.outer(fn, n) + tangential * scale[:, None]
        forces[~active] = 0.0
        self.slipping |= over & active

    def _update_anchors(self, centers: np.ndarray, active: np.ndarray) -> None:
        """Drag the anchor of slipping feet so that the spring alone gives the cap."""
        fn = self.forces @ self.normal
        loaded = active & (fn > 0.0)
        slipping = self.slipping & loaded
        if slipping.any():
            tangential = self.forces[slipping] @ self._tangent
            offset = tangential / self.params.friction_stiffness
            # e_t = (p - anchor)_t = -f_t / k_t  ->  anchor = p + f_t / k_t (in the plane).
            along = (centers[slipping] - self.anchor[slipping]) @ self._tangent
            self.anchor[slipping] += along + offset
        self.anchored[:] = loaded  # in place: the compiled path shares this array
