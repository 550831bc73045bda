"""The hierarchical QP's data: a priority level (28), the levels packed for the compiled
solve, and the per-level and whole solutions (:mod:`sbip_wbc.hqp`)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np


@dataclass
class Level:
    """One priority level (28): equalities ``A x = b`` and inequalities ``lower <= C x <=
    upper`` (``lower`` defaults to -inf, as in the paper's ``C x <= d``).

    Attributes:
        A: (me, n) equality matrix (me may be 0).
        b: (me,) equality target.
        C: (mi, n) inequality matrix (mi may be 0).
        upper: (mi,) upper bounds d (+inf for none).
        lower: (mi,) lower bounds (-inf for none).
        name: label for diagnostics.

    Every inequality row needs lower <= upper and at least one finite bound; a level that
    breaks this (or holds NaN) is reported as invalid, not solved.
    """

    A: np.ndarray
    b: np.ndarray
    C: np.ndarray
    upper: np.ndarray
    lower: np.ndarray
    name: str = ""

    @classmethod
    def make(
        cls,
        n: int,
        A: np.ndarray | None = None,
        b: np.ndarray | None = None,
        C: np.ndarray | None = None,
        d: np.ndarray | None = None,
        d_lower: np.ndarray | None = None,
        name: str = "",
    ) -> Level:
        """Build a level from the paper's form; missing parts become empty arrays.

        Args:
            n: number of variables.
            A, b: equality task (or None).
            C, d: inequality task ``C x <= d`` (or None).
            d_lower: optional lower bounds, making the rows ``d_lower <= C x <= d``.
            name: label.
        """
        if A is None:
            A, b = np.zeros((0, n)), np.zeros(0)
        if C is None:
            C, d = np.zeros((0, n)), np.zeros(0)
        if d is None:
            d = np.full(C.shape[0], np.inf)
        if d_lower is None:
            d_lower = np.full(C.shape[0], -np.inf)
        return cls(A=A, b=b, C=C, upper=d, lower=d_lower, name=name)


@dataclass
class LevelSolution:
    """Outcome of one level.

    Attributes:
        found: the level was solved (always True for closed-form solves).
        mode: "unconstrained", "hard_qp", "slack_qp" (suffix "_inexact": piqp's last
            iterate, verified feasible), "no_freedom", "failed" or "invalid".
        eq_residual: ||A x - b|| right after this level.
        ineq_violation: ||max(C x - u, 0) + max(l - C x, 0)|| right after this level
            (the optimal slack norm).
        null_dim: dimension of the free space this level solved in.
        solve_time: wall time of the level [s].
        iterations: piqp iterations (0 for closed-form solves).
    """

    found: bool
    mode: str
    eq_residual: float = 0.0
    ineq_violation: float = 0.0
    null_dim: int = 0
    solve_time: float = 0.0
    iterations: int = 0


@dataclass
class Solution:
    """Outcome of a hierarchical solve.

    Attributes:
        x: the solution (always finite; on failure, the solution of the levels above the
            failed one).
        found: every level was solved.
        levels: one LevelSolution per level solved or attempted.
        solve_time: total wall time [s].
    """

    x: np.ndarray
    found: bool
    levels: list[LevelSolution] = field(default_factory=list)
    solve_time: float = 0.0

    @property
    def residuals(self) -> np.ndarray:
        """(levels, 2) array of [eq_residual, ineq_violation] at each level's solve."""
        return np.array([[lv.eq_residual, lv.ineq_violation] for lv in self.levels])


def level_residuals(level: Level, x: np.ndarray) -> tuple[float, float]:
    """Return (||A x - b||, ||inequality violation||) of ``level`` at ``x``."""
    eq = float(np.linalg.norm(level.A @ x - level.b)) if level.A.shape[0] else 0.0
    if level.C.shape[0] == 0:
        return eq, 0.0
    cx = level.C @ x
    viol = np.maximum(cx - level.upper, 0.0) + np.maximum(level.lower - cx, 0.0)
    return eq, float(np.linalg.norm(viol))


def finite_level(lv: Level, n: int) -> bool:
    """Shapes agree and nothing is NaN (infinite bounds are allowed)."""
    if lv.A.ndim != 2 or lv.C.ndim != 2 or lv.A.shape[1] != n or lv.C.shape[1] != n:
        return False
    if lv.b.shape != (lv.A.shape[0],) or lv.upper.shape != (lv.C.shape[0],):
        return False
    if lv.lower.shape != (lv.C.shape[0],):
        return False
    if not (np.all(np.isfinite(lv.A)) and np.all(np.isfinite(lv.b)) and np.all(np.isfinite(lv.C))):
        return False
    if np.any(np.isnan(lv.upper)) or np.any(np.isnan(lv.lower)):
        return False
    if np.any(lv.lower > lv.upper):
        return False
    return not np.any(np.isinf(lv.lower) & np.isinf(lv.upper))


class PackedLevels:
    """Levels stored in four stacked arrays, the input of the compiled solve.

    ``levels`` are views into the stacked arrays (row blocks), so a caller that writes
    its level matrices in place (the WBC's workspaces) fills the packed form at the same
    time. Build with :meth:`from_levels` (copies) or :meth:`allocate` (zeros).

    Attributes:
        A, b: stacked equalities; level i owns rows ea[i]:ea[i + 1].
        C, lower, upper: stacked inequalities; level i owns rows ca[i]:ca[i + 1].
        levels: the Level views.
    """

    def __init__(self, n: int, me: Sequence[int], mi: Sequence[int], names: Sequence[str]) -> None:
        self.n = int(n)
        self.ea = np.concatenate([[0], np.cumsum(me)]).astype(np.int64)
        self.ca = np.concatenate([[0], np.cumsum(mi)]).astype(np.int64)
        self.A = np.zeros((int(self.ea[-1]), self.n))
        self.b = np.zeros(int(self.ea[-1]))
        self.C = np.zeros((int(self.ca[-1]), self.n))
        self.lower = np.full(int(self.ca[-1]), -np.inf)
        self.upper = np.full(int(self.ca[-1]), np.inf)
        self.levels = []
        for i, name in enumerate(names):
            ea, eb, ca, cb = self.ea[i], self.ea[i + 1], self.ca[i], self.ca[i + 1]
            self.levels.append(
                Level(
                    self.A[ea:eb],
                    self.b[ea:eb],
                    self.C[ca:cb],
                    self.upper[ca:cb],
                    self.lower[ca:cb],
                    name,
                )
            )
        k = len(names)
        self.out = (np.zeros(self.n), np.zeros(k, np.int64), np.zeros(k), np.zeros(k))
        self.out_int = (np.zeros(k, np.int64), np.zeros(k, np.int64))

    @classmethod
    def from_levels(cls, levels: Sequence[Level], n: int) -> PackedLevels:
        """A packed copy of ``levels``."""
        pk = cls(
            n,
            [lv.A.shape[0] for lv in levels],
            [lv.C.shape[0] for lv in levels],
            [lv.name for lv in levels],
        )
        for dst, src in zip(pk.levels, levels, strict=True):
            dst.A[:] = src.A
            dst.b[:] = src.b
            dst.C[:] = src.C
            dst.lower[:] = src.lower
            dst.upper[:] = src.upper
        return pk

    def holds(self, levels: Sequence[Level]) -> bool:
        """``levels`` are this pack's own views."""
        return len(levels) == len(self.levels) and all(
            a is b for a, b in zip(levels, self.levels, strict=False)
        )
