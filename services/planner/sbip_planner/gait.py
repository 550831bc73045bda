"""Trot scheduler: fixed swing duration T_s, instant contact switching, diagonal pairs.

Footstep boundaries lie on the global grid ``t = k T_s`` so that the schedule is a
deterministic function of time and of when the command started and stopped:

- standing (all feet in contact) until the command becomes non-zero, then stepping from
  the next boundary (or at once if the command starts exactly on one);
- when the command returns to zero, the current footstep is finished and the robot
  stands from the next boundary (a footstep that would begin at that very instant is not
  taken); a command that comes back before then cancels the stop;
- the first footstep swings the first diagonal pair of ``robot.diagonal_pairs``.

Pure: no I/O, no clock of its own.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

# Tolerance on the grid index so that times computed from integer ns stamps land on the
# boundary they mean.
_GRID_EPS = 1e-9


def pair_indices(
    foot_names: Sequence[str], diagonal_pairs: Sequence[Sequence[str]]
) -> list[tuple[int, int]]:
    """Map the config's diagonal pairs (by foot name) to foot indices.

    Raises:
        ValueError: a name is unknown or the pairs do not cover every foot once.
    """
    names = list(foot_names)
    pairs = []
    for pair in diagonal_pairs:
        idx = []
        for name in pair:
            if name not in names:
                raise ValueError(f"robot.diagonal_pairs names {name!r}; feet are {names}")
            idx.append(names.index(name))
        pairs.append(tuple(idx))
    flat = sorted(i for p in pairs for i in p)
    if len(pairs) != 2 or flat != list(range(len(names))):
        raise ValueError(
            f"robot.diagonal_pairs must split the feet {names} into two pairs, got {diagonal_pairs}"
        )
    return pairs


class TrotGait:
    """Trot schedule with a clean start from standing and a clean stop.

    Call :meth:`update` once per tick with the current time and whether the command asks
    for motion; then query the schedule at the current or future times.
    """

    def __init__(
        self, swing_duration: float, pairs: Sequence[tuple[int, int]], n_feet: int = 4
    ) -> None:
        """Args:
        swing_duration: T_s [s].
        pairs: the two diagonal pairs as foot indices; pairs[0] swings first.
        n_feet: number of feet.
        """
        if swing_duration <= 0:
            raise ValueError(f"gait.swing_duration must be > 0, got {swing_duration}")
        self.swing_duration = float(swing_duration)
        self.pairs = [tuple(p) for p in pairs]
        self.n_feet = n_feet
        self.start_index: int | None = None  # grid index of the first footstep
        self.stop_index: int | None = None  # grid index of the first standing interval
        self._contact_rows: np.ndarray | None = None
        # Optional compiled schedule (sbip_planner.kernels.schedule); None: numpy.
        self.compiled = None

    def grid_index(self, t: float) -> int:
        """Index k of the grid interval [k T_s, (k+1) T_s) holding ``t``."""
        return math.floor(t / self.swing_duration + _GRID_EPS)

    def phase(self, t: float) -> float:
        """Phase in [0, 1) of the footstep (grid interval) holding ``t``."""
        x = t / self.swing_duration
        return min(max(x - math.floor(x + _GRID_EPS), 0.0), 1.0 - 1e-12)

    def remaining(self, t: float) -> float:
        """t_rem = T_s (1 - phase): time to the end of the current footstep [s]."""
        return self.swing_duration * (1.0 - self.phase(t))

    def step_start(self, t: float) -> float:
        """Start time of the grid interval holding ``t``."""
        return self.grid_index(t) * self.swing_duration

    def update(self, t: float, moving: bool) -> None:
        """Advance the start/stop state machine to time ``t``.

        Args:
            t: current time [s].
            moving: the velocity command is non-zero.
        """
        k = self.grid_index(t)
        at_boundary = abs(t / self.swing_duration - round(t / self.swing_duration)) < 1e-6
        if self.stop_index is not None and k >= self.stop_index:
            self.start_index = None
            self.stop_index = None
        if moving:
            if self.start_index is None:
                self.start_index = k if at_boundary else k + 1
            self.stop_index = None
        elif self.start_index is not None and self.stop_index is None:
            if k < self.start_index:
                self.start_index = None  # the command went away before the first step
            else:
                # Finish the footstep under way; one that begins right now is not taken.
                self.stop_index = k if at_boundary else k + 1

    def stepping_at(self, t: float) -> bool:
        """A footstep (two feet in swing) is scheduled at ``t``."""
        if self.start_index is None:
            return False
        k = self.grid_index(t)
        return k >= self.start_index and (self.stop_index is None or k < self.stop_index)

    def swing_pair_at(self, t: float) -> tuple[int, int] | None:
        """Feet in swing at ``t`` (None when standing)."""
        if not self.stepping_at(t):
            return None
        return self.pairs[(self.grid_index(t) - self.start_index) % 2]

    def contact_at(self, t: float) -> np.ndarray:
        """Planned contact flags (n_feet,) at ``t``."""
        c = np.ones(self.n_feet, dtype=bool)
        pair = self.swing_pair_at(t)
        if pair is not None:
            c[list(pair)] = False
        return c

    def schedule(self, ts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The schedule at every time of ``ts`` at once (the plan's samples).

        Returns:
            grid indices (n,) int, stepping flags (n,), contact flags (n, n_feet), phases
            (n,): element by element what :meth:`grid_index`, :meth:`stepping_at`,
            :meth:`contact_at` and :meth:`phase` give (the same float operations).
        """
        if self._contact_rows is None:  # row i: contact while pairs[i] swings
            self._contact_rows = np.ones((2, self.n_feet), dtype=bool)
            for i, pair in enumerate(self.pairs):
                self._contact_rows[i, list(pair)] = False
        if self.compiled is not None:
            ts = np.ascontiguousarray(ts, dtype=float)
            n = ts.shape[0]
            k = np.empty(n, dtype=np.int64)
            stepping = np.empty(n, dtype=bool)
            contact = np.empty((n, self.n_feet), dtype=bool)
            phase = np.empty(n)
            self.compiled(
                ts,
                self.swing_duration,
                _GRID_EPS,
                self.start_index is not None,
                self.start_index or 0,
                self.stop_index is not None,
                self.stop_index or 0,
                self._contact_rows,
                k,
                stepping,
                contact,
                phase,
            )
            return k, stepping, contact, phase
        x = np.asarray(ts, dtype=float) / self.swing_duration
        fl = np.floor(x + _GRID_EPS)
        k = fl.astype(np.int64)
        phase = np.minimum(np.maximum(x - fl, 0.0), 1.0 - 1e-12)
        n = k.shape[0]
        if self.start_index is None:
            return k, np.zeros(n, dtype=bool), np.ones((n, self.n_feet), dtype=bool), phase
        stepping = k >= self.start_index
        if self.stop_index is not None:
            stepping &= k < self.stop_index
        contact = self._contact_rows[(k - self.start_index) % 2]
        contact[~stepping] = True
        return k, stepping, contact, phase

    @property
    def stepping(self) -> bool:
        """Stepping has been scheduled (started or about to start) and not yet stopped."""
        return self.start_index is not None
