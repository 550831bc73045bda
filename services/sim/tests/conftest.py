"""Shared fixtures: resolved configs, plants and a free block on the terrain."""
# ruff: noqa: E402

from __future__ import annotations

import os

# Headless rendering (test_render.py): MuJoCo picks its GL backend when first imported.
os.environ.setdefault("MUJOCO_GL", "egl")

from collections.abc import Callable
from typing import Any

import mujoco
import numpy as np
import pytest
from sbip_sim.contact import TerrainContact
from sbip_sim.model import build_sim_model
from sbip_sim.terrain import Terrain, TerrainParams

from sbip.config.layers import resolve

ROBOTS = ("anymal_c", "solo12")


@pytest.fixture(scope="session")
def sim_models() -> dict[str, Any]:
    """One plant per robot (rigid terrain, default rates), built once."""
    return {robot: build_sim_model(resolve(robot, "rigid")) for robot in ROBOTS}


class Block:
    """A free rigid block whose foot spheres are pushed by our terrain, nothing else.

    Spheres at ``offsets`` (body frame); with one sphere at the centre of mass the block
    moves as a point mass.
    """

    def __init__(
        self,
        params: TerrainParams,
        mass: float,
        radius: float,
        offsets: np.ndarray,
        dt: float,
    ) -> None:
        spec = mujoco.MjSpec()
        spec.compiler.inertiafromgeom = mujoco.mjtInertiaFromGeom.mjINERTIAFROMGEOM_FALSE
        spec.option.timestep = dt
        spec.option.integrator = mujoco.mjtIntegrator.mjINT_EULER
        body = spec.worldbody.add_body()
        body.add_freejoint()
        body.explicitinertial = True
        body.mass = mass
        body.inertia = np.full(3, 0.02 * mass)
        for k, offset in enumerate(np.atleast_2d(offsets)):
            geom = body.add_geom()
            geom.type = mujoco.mjtGeom.mjGEOM_SPHERE
            geom.size = np.array([radius, 0.0, 0.0])
            geom.pos = np.asarray(offset, dtype=float)
            geom.contype = geom.conaffinity = 0
            site = body.add_site()
            site.name = f"foot{k}"
            site.pos = np.asarray(offset, dtype=float)
        self.model = spec.compile()
        self.data = mujoco.MjData(self.model)
        self.mass = mass
        self.radius = radius
        self.dt = dt
        n = len(np.atleast_2d(offsets))
        self.terrain = Terrain(params, n, radius)
        self.contact = TerrainContact(self.model, np.arange(n), self.terrain)
        self.push = np.zeros(self.model.nv)

    def place(self, position: np.ndarray, velocity: np.ndarray | None = None) -> None:
        self.data.qpos[:3] = position
        self.data.qpos[3:7] = [1.0, 0.0, 0.0, 0.0]
        self.data.qvel[:] = 0.0
        if velocity is not None:
            self.data.qvel[:3] = velocity
        mujoco.mj_forward(self.model, self.data)
        self.terrain.reset()

    def step(self) -> np.ndarray:
        forces = self.contact.apply(self.data, self.push).copy()
        mujoco.mj_step2(self.model, self.data)
        mujoco.mj_step1(self.model, self.data)
        return forces

    @property
    def position(self) -> np.ndarray:
        return self.data.qpos[:3].copy()


@pytest.fixture
def make_block() -> Callable[..., Block]:
    """Factory: ``make_block(kp, kd, mu=1, incline_deg=0, mass=10, ...)``."""

    def factory(
        kp: float,
        kd: float,
        mu: float = 1.0,
        incline_deg: float = 0.0,
        mass: float = 10.0,
        radius: float = 0.05,
        offsets: np.ndarray | None = None,
        dt: float = 5e-4,
        scheme: str = "implicit",
    ) -> Block:
        params = TerrainParams(kp=kp, kd=kd, mu=mu, incline_deg=incline_deg, scheme=scheme)
        offsets = np.zeros((1, 3)) if offsets is None else offsets
        return Block(params, mass, radius, offsets, dt)

    return factory
