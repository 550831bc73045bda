"""The arrays the kernels work on, bundled by owner (numba reads the fields by name).

Each bundle is a NamedTuple of flat C-contiguous arrays (and a few scalars), built once
per emulator by ``fastpath.FastContact`` and passed to the kernels by address
(``table.run_table``). The terrain's and the contact's bundles are views of the
reference objects' own arrays, so both paths share one state.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np


class TerrainConst(NamedTuple):
    """Terrain constants (kernels read them by name)."""

    normal: np.ndarray
    origin: np.ndarray
    radius: float
    mu: float
    dt: float
    implicit: bool
    tangent: np.ndarray
    stiffness: np.ndarray
    damping: np.ndarray
    bmat: np.ndarray
    friction_stiffness: float


class TerrainState(NamedTuple):
    """Views of ``Terrain``'s state arrays (flat)."""

    anchor: np.ndarray
    anchored: np.ndarray
    forces: np.ndarray
    slipping: np.ndarray


class ContactArrays(NamedTuple):
    """Views of ``TerrainContact``'s kinematics and output arrays (flat)."""

    jacobian: np.ndarray
    positions: np.ndarray
    velocities: np.ndarray
    qfrc_terrain: np.ndarray


class MjArrays(NamedTuple):
    """Views of the mjData arrays the kernels read or write."""

    qpos: np.ndarray
    qvel: np.ndarray
    qfrc_applied: np.ndarray
    qfrc_passive: np.ndarray
    qfrc_bias: np.ndarray
    site_xpos: np.ndarray


class Indices(NamedTuple):
    """Joint and foot indices of the plant."""

    qpos_index: np.ndarray
    dof_index: np.ndarray
    sites: np.ndarray


class Drive(NamedTuple):
    """The loaded drive command and the drive workspaces."""

    q_des: np.ndarray
    v_des: np.ndarray
    kp: np.ndarray
    kd: np.ndarray
    tau_ff: np.ndarray
    tau: np.ndarray
    qfrc: np.ndarray
    tau_applied: np.ndarray
    limit: np.ndarray  # [torque limit, max speed]


class Work(NamedTuple):
    """Scratch arrays of the terrain solve (sizes for n feet, nv dofs)."""

    t1: np.ndarray
    t2: np.ndarray
    neg: np.ndarray
    tang: np.ndarray
    e: np.ndarray
    x: np.ndarray
    fn: np.ndarray
    dist: np.ndarray
    active: np.ndarray
    stick: np.ndarray
    slip: np.ndarray
    either: np.ndarray
    slip_dir: np.ndarray
    rows: np.ndarray
    S: np.ndarray
    rhs: np.ndarray
    sub: np.ndarray
    colmajor: np.ndarray
    ipiv: np.ndarray
    ints: np.ndarray
    cols: np.ndarray
    tests: np.ndarray
    wts: np.ndarray
    qsmooth: np.ndarray
    acc: np.ndarray
    free: np.ndarray
    minv_jt: np.ndarray
    delassus: np.ndarray
