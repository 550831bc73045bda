"""The compiled physics step bound to one emulator (or test block): workspaces and calls.

``FastContact`` owns the preallocated workspaces of ``kernels`` for one MuJoCo model and
one ``TerrainContact``; it shares the terrain's and the contact's arrays (anchors,
forces, Jacobian, foot positions) so that the reference path and the compiled path read
and write the same state, and either can take over between steps. ``ncon_view`` gives
the kernels ``mjData.ncon``, of which the bindings expose no view.
"""

from __future__ import annotations

import ctypes

import mujoco
import numpy as np

from sbip_sim.contact import TerrainContact
from sbip_sim.kernels.bundles import (
    ContactArrays,
    Drive,
    Indices,
    MjArrays,
    TerrainConst,
    TerrainState,
    Work,
)
from sbip_sim.kernels.contact import contact_apply
from sbip_sim.kernels.contact import kinematics as kinematics_kernel
from sbip_sim.kernels.native import load_error
from sbip_sim.kernels.table import HEAD, TABLE_SIZE, run_table
from sbip_sim.kernels.terrain_force import terrain_step


def _work(n: int, nv: int) -> Work:
    m3 = 3 * n
    f = np.zeros
    return Work(
        t1=f(m3),
        t2=f(m3),
        neg=f(m3),
        tang=f(m3),
        e=f(m3),
        x=f(m3),
        fn=f(n),
        dist=f(n),
        active=np.zeros(n, dtype=bool),
        stick=np.zeros(n, dtype=bool),
        slip=np.zeros(n, dtype=bool),
        either=np.zeros(n, dtype=bool),
        slip_dir=f(m3),
        rows=np.zeros(m3, dtype=np.int64),
        S=f(m3 * m3),
        rhs=f(m3),
        sub=f(m3 * m3),
        colmajor=f(m3 * m3),
        ipiv=np.zeros(m3, dtype=np.int64),
        ints=np.zeros(4, dtype=np.int64),
        cols=f(m3 * m3),
        tests=f(m3 * m3),
        wts=f(m3 * m3),
        qsmooth=f(nv),
        acc=f(nv),
        free=f(m3),
        minv_jt=f(m3 * nv),
        delassus=f(m3 * m3),
    )


def terrain_const(contact: TerrainContact) -> TerrainConst:
    """The constants of ``contact.terrain`` at the contact's time step."""
    terrain = contact.terrain
    p = terrain.params
    dt = contact.dt
    return TerrainConst(
        normal=np.ascontiguousarray(terrain.normal, dtype=float),
        origin=np.ascontiguousarray(terrain.origin, dtype=float),
        radius=float(terrain.radius),
        mu=float(p.mu),
        dt=float(dt),
        implicit=p.scheme == "implicit",
        tangent=np.ascontiguousarray(terrain._tangent).reshape(-1),
        stiffness=np.ascontiguousarray(terrain._stiffness).reshape(-1),
        damping=np.ascontiguousarray(terrain._damping).reshape(-1),
        # Terrain._solve_implicit's B, same expression (3 x 3, flat)
        bmat=np.ascontiguousarray(terrain._stiffness * dt + terrain._damping).reshape(-1),
        friction_stiffness=float(p.friction_stiffness),
    )


class FastContact:
    """Compiled ``TerrainContact.apply`` and physics steps for one model and data.

    Args:
        model, data: the MuJoCo plant (Euler integrator, as ``TerrainContact`` expects).
        contact: the reference contact (its terrain's and its own arrays are shared).
        qpos_index, dof_index: joint coordinates driven by ``Drive`` (may be empty).
        torque_limit: drive clamp [N m].
        max_speed: [rad/s] no drive torque in a joint's direction of motion above it.
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        data: mujoco.MjData,
        contact: TerrainContact,
        qpos_index: np.ndarray,
        dof_index: np.ndarray,
        torque_limit: float,
        max_speed: float,
    ) -> None:
        reason = load_error()
        if reason is not None:
            raise RuntimeError(f"compiled physics step unavailable: {reason}")
        self.model, self.data, self.contact = model, data, contact
        terrain = contact.terrain
        n, nv, nj = len(contact.sites), model.nv, len(qpos_index)
        self._mp, self._dp = int(model._address), int(data._address)
        self.tp = terrain_const(contact)
        self.st = TerrainState(
            terrain.anchor.reshape(-1),
            terrain.anchored,
            terrain.forces.reshape(-1),
            terrain.slipping,
        )
        self.ct = ContactArrays(
            contact.jacobian.reshape(-1),
            contact.positions.reshape(-1),
            contact.velocities.reshape(-1),
            contact.qfrc_terrain,
        )
        sources = (terrain.anchor, terrain.forces, contact.jacobian, contact.positions,
                   contact.velocities)  # fmt: skip
        views = (self.st.anchor, self.st.forces, *self.ct[:3])
        for view, source in zip(views, sources, strict=True):
            if not np.shares_memory(view, source):  # reshape copied: not C-contiguous
                raise RuntimeError("terrain/contact arrays are not C-contiguous")
        self.mjd = MjArrays(
            data.qpos, data.qvel, data.qfrc_applied, data.qfrc_passive, data.qfrc_bias,
            data.site_xpos,
        )  # fmt: skip
        self.ncon = ncon_view(data)
        self.idx = Indices(
            np.asarray(qpos_index, dtype=np.int64),
            np.asarray(dof_index, dtype=np.int64),
            np.asarray(contact.sites, dtype=np.int64),
        )
        z = np.zeros
        limits = np.array([torque_limit, max_speed])
        self.drive = Drive(z(nj), z(nj), z(nj), z(nj), z(nj), z(nj), z(nv), z(nj), limits)
        self.ws = _work(n, nv)
        self.flags = np.zeros(4, dtype=np.int64)
        self.qfrc_other = np.zeros(nv)
        self.table, self.scalars = self._table(n, nv, model.nq, nj, model.nsite)

    def _table(self, n: int, nv: int, nq: int, nj: int, nsite: int) -> tuple[np.ndarray, ...]:
        """Sizes and array addresses in ``kernels.table``'s layout."""
        tp = self.tp
        arrays = [
            *self.mjd, self.ncon, *self.idx, *self.drive,
            tp.normal, tp.origin, tp.tangent, tp.stiffness, tp.damping, tp.bmat,
            *self.st, *self.ct, *self.ws,
        ]  # fmt: skip
        head = [n, nv, nq, nj, nsite, self._mp, self._dp]
        if len(head) != HEAD or len(head) + len(arrays) != TABLE_SIZE:
            raise RuntimeError("kernel table layout mismatch")
        for array in arrays:
            if not array.flags.c_contiguous or array.dtype not in (
                np.float64, np.int64, np.int32, np.bool_
            ):  # fmt: skip
                raise RuntimeError("kernel arrays must be C-contiguous float64/int/bool")
        self._keep = arrays  # the table holds raw addresses: keep the arrays alive
        table = np.array(head + [a.ctypes.data for a in arrays], dtype=np.int64)
        scalars = np.array([tp.radius, tp.mu, tp.dt, float(tp.implicit), tp.friction_stiffness])
        return table, scalars

    def check_terrain(self) -> None:
        """The terrain state arrays must still be the ones the kernels write."""
        t = self.contact.terrain
        if t.anchored is not self.st.anchored or t.slipping is not self.st.slipping:
            raise RuntimeError("terrain state arrays were replaced")

    def steps(self, count: int) -> np.ndarray:
        """``count`` emulator physics steps with ``drive``; returns the flags array.

        flags: [steps done, status, tau clamped, ncon > 0 seen] (see ``kernels.step``).
        """
        flags = self.flags
        flags[:] = 0
        run_table(self.table, self.scalars, count, flags)
        return flags

    def apply(self, qfrc_other: np.ndarray) -> np.ndarray:
        """Compiled ``TerrainContact.apply(data, qfrc_other)``; returns the forces (n, 3)."""
        self.qfrc_other[:] = qfrc_other
        ok = contact_apply(
            self._mp, self._dp, self.mjd, self.idx.sites, self.qfrc_other,
            self.tp, self.st, self.ct, self.ws,
        )  # fmt: skip
        if not ok:
            raise np.linalg.LinAlgError("Singular matrix")
        return self.contact.terrain.forces

    def kinematics(self) -> None:
        """Compiled ``TerrainContact.update_kinematics`` at the current state."""
        kinematics_kernel(
            self._mp, self._dp, self.idx.sites, self.data.qvel, self.data.site_xpos, self.ct
        )


def ncon_view(data: mujoco.MjData) -> np.ndarray:
    """A one-element int32 array aliasing ``data.ncon`` (the bindings expose no view).

    The field's offset in mjData is found by writing two sentinels through the bindings
    on a scratch copy of the struct layout and searching for them between ``solver_niter``
    and ``energy`` (ncon lies between the statistics arrays and the global properties).
    The search stays inside the struct: reading past it (a fixed 16 kB window before)
    could touch unmapped memory (a segfault in memcpy) or a freed scratch struct that
    still holds a sentinel (two hits: "cannot locate").
    """
    scratch = mujoco.MjData(data.model) if hasattr(data, "model") else None
    probe = scratch if scratch is not None else data
    start = probe.solver_niter.ctypes.data
    window = probe.energy.ctypes.data - start
    if not 0 < window <= 4096:
        raise RuntimeError("cannot locate mjData.ncon (unexpected mjData layout)")
    found = None
    for sentinel in (0x5B1D_0C0A, 0x1234_5678):
        saved = probe.ncon
        probe.ncon = sentinel
        raw = np.frombuffer(ctypes.string_at(start, window), dtype=np.int32)
        probe.ncon = saved
        hits = np.flatnonzero(raw == sentinel)
        if len(hits) != 1:
            raise RuntimeError("cannot locate mjData.ncon")
        offset = start - probe._address + 4 * int(hits[0])
        if found is not None and found != offset:
            raise RuntimeError("cannot locate mjData.ncon")
        found = offset
    view = np.ctypeslib.as_array((ctypes.c_int32 * 1).from_address(data._address + found))
    if int(view[0]) != data.ncon:
        raise RuntimeError("mjData.ncon view does not match")
    return view


def warm_up_block() -> None:
    """Compile or load every kernel once, on a one-foot block standing on soft ground."""
    from sbip_sim.terrain import Terrain, TerrainParams

    spec = mujoco.MjSpec()
    spec.option.timestep = 5e-4
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_EULER
    body = spec.worldbody.add_body()
    body.add_freejoint()
    geom = body.add_geom()
    geom.type = mujoco.mjtGeom.mjGEOM_SPHERE
    geom.size = np.array([0.05, 0.0, 0.0])
    geom.contype = geom.conaffinity = 0
    body.add_site()
    model = spec.compile()
    data = mujoco.MjData(model)
    data.qpos[2] = 0.049
    mujoco.mj_forward(model, data)
    terrain = Terrain(TerrainParams(kp=1000.0, kd=10.0, mu=1.0), 1, 0.05)
    contact = TerrainContact(model, np.arange(1), terrain)
    fast = FastContact(model, data, contact, np.zeros(0, int), np.zeros(0, int), 1.0, 1.0)
    fast.steps(2)
    fast.apply(np.zeros(model.nv))
    fast.kinematics()
    terrain_step(
        fast.ct.positions, fast.ct.velocities, fast.ws.free, fast.ws.delassus, True,
        fast.tp, fast.st, fast.ws,
    )  # fmt: skip
