"""Trot scheduler: phase, t_rem, diagonal pairs, clean start and stop."""

from __future__ import annotations

import numpy as np
import pytest
from sbip_planner.gait import TrotGait, pair_indices

TS = 0.2
FEET = ["LF_FOOT", "LH_FOOT", "RF_FOOT", "RH_FOOT"]
PAIRS = [["LF_FOOT", "RH_FOOT"], ["RF_FOOT", "LH_FOOT"]]


def make() -> TrotGait:
    return TrotGait(TS, pair_indices(FEET, PAIRS))


def run(gait: TrotGait, t_end: float, cmd, dt: float = 0.01) -> list[tuple[float, np.ndarray]]:
    out = []
    for i in range(int(round(t_end / dt)) + 1):
        t = i * dt
        gait.update(t, cmd(t))
        out.append((t, gait.contact_at(t)))
    return out


def test_pairs_by_name() -> None:
    assert pair_indices(FEET, PAIRS) == [(0, 3), (2, 1)]
    with pytest.raises(ValueError, match="XX_FOOT"):
        pair_indices(FEET, [["LF_FOOT", "XX_FOOT"], ["RF_FOOT", "LH_FOOT"]])
    with pytest.raises(ValueError, match="two pairs"):
        pair_indices(FEET, [["LF_FOOT", "RH_FOOT"], ["LF_FOOT", "LH_FOOT"]])


def test_phase_and_remaining_time() -> None:
    g = make()
    for t, ph in [
        (0.0, 0.0),
        (0.05, 0.25),
        (0.19, 0.95),
        (0.2, 0.0),
        (1.0 - 1e-12, 0.0),
        (0.31, 0.55),
    ]:
        assert g.phase(t) == pytest.approx(ph, abs=1e-6)
        assert g.remaining(t) == pytest.approx(TS * (1 - g.phase(t)), abs=1e-12)
    # times built from integer ns stamps land on the boundary they mean
    assert g.phase(600_000_000 * 1e-9) == pytest.approx(0.0, abs=1e-9)


def test_stands_until_command_then_starts_at_a_boundary() -> None:
    g = make()
    log = run(g, 2.0, lambda t: t >= 0.53)
    for t, c in log:
        if t < 0.6 - 1e-9:
            assert c.all(), t  # all four in contact before the first boundary after 0.53 s
    # from 0.6 s: pair 0 (LF, RH) swings first, then the pairs alternate every T_s
    for t, c in log:
        if t >= 0.6 - 1e-9:
            k = int(np.floor((t - 0.6) / TS + 1e-9))
            swing = [0, 3] if k % 2 == 0 else [2, 1]
            assert not c[swing].any() and c.sum() == 2, t


def test_start_exactly_on_a_boundary_steps_at_once() -> None:
    g = make()
    g.update(0.4, True)
    assert g.swing_pair_at(0.4) == (0, 3)


def test_stop_finishes_the_current_step_then_stands() -> None:
    g = make()
    log = run(g, 3.0, lambda t: 0.2 <= t < 1.25)
    # 1.25 s is inside the step [1.2, 1.4): it is finished, then stand
    for t, c in log:
        if 1.2 - 1e-9 <= t < 1.4 - 1e-9:
            assert c.sum() == 2, t
        if t >= 1.4 - 1e-9:
            assert c.all(), t
    assert not g.stepping


def test_a_command_that_returns_before_the_stop_keeps_stepping() -> None:
    g = make()
    log = run(g, 2.0, lambda t: not (1.05 <= t < 1.12))
    swings = [c.sum() == 2 for t, c in log if t >= 0.0]
    assert all(swings)  # never stood: the stop at 1.2 s was cancelled at 1.12 s


def test_schedule_is_a_function_of_time_and_command() -> None:
    cmd = lambda t: 0.3 <= t < 1.7 or t > 2.3  # noqa: E731
    a = run(make(), 3.0, cmd, dt=0.01)
    b = run(make(), 3.0, cmd, dt=0.005)  # a planner ticking faster sees the same schedule
    b = {round(t, 6): c for t, c in b}
    for t, c in a:
        np.testing.assert_array_equal(c, b[round(t, 6)])


def test_future_schedule_is_known_now() -> None:
    g = make()
    g.update(0.1, True)  # starts at 0.2
    assert g.contact_at(0.15).all()
    assert g.swing_pair_at(0.25) == (0, 3)
    assert g.swing_pair_at(0.45) == (2, 1)
    g.update(0.5, False)  # stop at 0.6
    assert g.swing_pair_at(0.55) == (2, 1)
    assert g.swing_pair_at(0.65) is None
