"""The preallocated level matrices of the whole-body controller, one workspace per
number of stance feet (Table II's five levels, packed for the compiled HQP)."""

from __future__ import annotations

import numpy as np

from sbip_wbc.hqp_types import PackedLevels

LEVEL_NAMES = ("consistency", "limits", "contact", "tracking", "minimisation")


class Workspace:
    """Preallocated level matrices for one number of stance feet nc.

    The block layout depends on nc only (the k-th stance foot owns columns nv + 3k ... of
    f_c and row block k of every contact task), so the zero blocks are written once and
    each tick only overwrites the non-zero blocks.
    """

    def __init__(self, nv: int, nj: int, nc: int, sides: int, soft: bool) -> None:
        self.nc = nc
        nd = nc if soft else 0
        n = nv + 3 * nc + nd
        self.n = n
        self.f0 = nv  # first force column
        self.d0 = nv + 3 * nc  # first delta column
        nsw = 4 - nc
        m2 = nj + sides * nc + nc  # 2: torque limits (43), friction (45), modulation (50)
        m3 = 4 * nc if soft else 3 * nc  # 3: soft contact (55) or rigid contact (3)
        m4 = 6 + 3 * nsw  # 4: base linear (51), base angular (52), swing feet (53)
        m5 = nj + 3 * nc  # 5: energy (58), contact forces (59)
        # The level matrices are views into one packed copy (the compiled HQP's input).
        self.packed = PackedLevels(n, (6, 0, m3, m4, m5), (0, m2, nd, 0, 0), LEVEL_NAMES)
        self.levels = self.packed.levels
        L1, L2, L3, L4, L5 = self.levels
        self.A1, self.b1 = L1.A, L1.b
        self.C2, self.lo2, self.hi2 = L2.C, L2.lower, L2.upper
        self.hi2[:] = 0.0  # friction rows: -inf <= . <= 0 (the others are set each tick)
        self.A3, self.b3 = L3.A, L3.b
        self.C3, self.lo3, self.hi3 = L3.C, L3.lower, L3.upper
        self.lo3[:] = 0.0
        if soft:
            self.C3[:, self.d0 :] = np.eye(nd)  # delta_d >= 0
        self.A4, self.b4 = L4.A, L4.b
        self.A5, self.b5 = L5.A, L5.b
        self.force_weight = None  # weight written into A5's force block
        self.Jc = np.zeros((3 * nc, nv))  # stacked stance-foot Jacobians
        self.Jcdv = np.zeros(3 * nc)  # stacked J_c_dot v
        # Index patterns of the per-foot blocks, for one fancy-indexed write per block.
        k = np.arange(nc)
        c3 = np.arange(3)
        self.force_cols = (self.f0 + 3 * k[:, None] + c3).ravel()  # (3 nc,) foot k, axis c
        # friction rows (45): row nj + sides k + j, column f0 + 3 k + c
        j = np.arange(sides)
        self.fr_rows = np.broadcast_to(
            (nj + sides * k[:, None] + j)[:, :, None], (nc, sides, 3)
        ).ravel()
        self.fr_cols = np.broadcast_to(
            (self.f0 + 3 * k[:, None] + c3)[:, None, :], (nc, sides, 3)
        ).ravel()
        # force modulation rows (50): row nj + sides nc + k, columns of foot k
        self.fm_rows = np.repeat(nj + sides * nc + k, 3)
        # soft contact (55): force rows k, kinematic rows nc + k, delta columns d0 + k
        self.row_k = np.repeat(k, 3)
        self.delta_cols = self.d0 + k
