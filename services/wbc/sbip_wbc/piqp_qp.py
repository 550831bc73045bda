"""The piqp QPs of the hierarchical solve's piqp path (and of its reference,
:func:`sbip_wbc.hqp_reference.solve_reference`): one level's QP and its slack form (31)-(35).

One ``piqp.DenseSolver`` is set up per QP shape (variables, rows) and then only updated,
so the steady state of a controller whose contact set repeats allocates no solvers (a
solver rounds differently after ``update`` than after a fresh ``setup``: the cache is part
of the arithmetic).
"""

from __future__ import annotations

import numpy as np
import piqp

_SOLVED = piqp.PIQP_SOLVED
_INFEASIBLE = piqp.PIQP_PRIMAL_INFEASIBLE


class PiqpQPs:
    """The QPs of :class:`sbip_wbc.hqp.HierarchicalQP` on piqp (a base class: it reads the
    solver's settings ``eps_abs``, ``eps_rel``, ``eps_gap_abs``, ``eps_gap_rel`` and
    ``max_iter`` when a piqp solver is set up, ``accept_tol`` at each solve, and keeps its
    caches in ``_solvers`` and ``_eye``)."""

    _solvers: dict[tuple[int, int], piqp.DenseSolver]
    _eye: dict[int, np.ndarray]

    def _identity(self, n: int) -> np.ndarray:
        eye = self._eye.get(n)
        if eye is None:
            eye = self._eye[n] = np.eye(n)
        return eye

    def _qp(
        self, P: np.ndarray, c: np.ndarray, G: np.ndarray, lo: np.ndarray, hi: np.ndarray
    ) -> tuple[np.ndarray | None, bool, int]:
        """Solve min 1/2 x'Px + c'x s.t. lo <= Gx <= hi.

        Returns:
            (x or None, exact, iterations). When piqp stops without converging (typically
            a free direction pinned by higher-level rows to an interval of width ~1e-9,
            where the interior point crawls), its last iterate is accepted as inexact if
            it is finite and satisfies every row within ``accept_tol``: it then keeps the
            higher levels intact, which is what the hierarchy needs.
        """
        key = (P.shape[0], G.shape[0])
        solver = self._solvers.get(key)
        P = np.asfortranarray(P)
        G = np.asfortranarray(G)
        if solver is None:
            solver = piqp.DenseSolver()
            s = solver.settings
            s.verbose = False
            s.compute_timings = False
            s.eps_abs = self.eps_abs
            s.eps_rel = self.eps_rel
            s.eps_duality_gap_abs = self.eps_gap_abs
            s.eps_duality_gap_rel = self.eps_gap_rel
            s.max_iter = self.max_iter
            solver.setup(P, c, None, None, G, lo, hi)
            self._solvers[key] = solver
        else:
            solver.update(P=P, c=c, G=G, h_l=lo, h_u=hi)
        status = solver.solve()
        res = solver.result
        iters = int(res.info.iter)
        if status == _INFEASIBLE:
            return None, False, iters
        x = np.array(res.x)
        if not np.all(np.isfinite(x)):
            return None, False, iters
        if status == _SOLVED:
            return x, True, iters
        g = G @ x
        tol = self.accept_tol
        if np.all(g <= hi + tol) and np.all(g >= lo - tol):
            return x, False, iters
        return None, False, iters

    def _slack_qp(
        self,
        H: np.ndarray,
        cz: np.ndarray,
        CB: np.ndarray,
        own_lo: np.ndarray,
        own_hi: np.ndarray,
        CcB: np.ndarray | None,
        car_lo: np.ndarray | None,
        car_hi: np.ndarray | None,
    ) -> tuple[np.ndarray | None, bool, int]:
        """The slack QP (31)-(35): variables [z, s], one slack per own inequality row."""
        r = H.shape[0]
        mi = CB.shape[0]
        nv = r + mi
        P = np.zeros((nv, nv))
        P[:r, :r] = H
        P[r:, r:] = self._identity(mi)
        c = np.zeros(nv)
        c[:r] = cz
        # Own rows scaled to unit norm in z (rows z cannot move keep scale 1: their slack
        # column keeps them well posed).
        nrm = np.linalg.norm(CB, axis=1)
        scale = 1.0 / np.where(nrm > 1e-12, nrm, 1.0)
        CBs, lo_s, hi_s = CB * scale[:, None], own_lo * scale, own_hi * scale
        up = np.flatnonzero(np.isfinite(own_hi))
        dn = np.flatnonzero(np.isfinite(own_lo))
        ncar = 0 if CcB is None else CcB.shape[0]
        G = np.zeros((up.size + dn.size + ncar, nv))
        lo = np.empty(G.shape[0])
        hi = np.empty(G.shape[0])
        # C z - s <= u  and  C z + s >= l
        G[: up.size, :r] = CBs[up]
        G[np.arange(up.size), r + up] = -scale[up]
        lo[: up.size] = -np.inf
        hi[: up.size] = hi_s[up]
        j = up.size
        G[j : j + dn.size, :r] = CBs[dn]
        G[j + np.arange(dn.size), r + dn] = scale[dn]
        lo[j : j + dn.size] = lo_s[dn]
        hi[j : j + dn.size] = np.inf
        j += dn.size
        if ncar:
            G[j:, :r] = CcB
            lo[j:] = car_lo
            hi[j:] = car_hi
        return self._qp(P, c, G, lo, hi)
