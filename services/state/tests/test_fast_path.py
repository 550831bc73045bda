"""The lean state tick (compiled kernels, one Pinocchio pass) against the frozen reference
(``state_reference``, the numpy tick before it): the same inputs give the same estimates,
tick by tick, to 1e-12 (relative to max(1, |value|); the contact set exactly).

On the golden recording (``tests/golden/anymal_soft_state.mcap``: ANYmal C, soft ground,
noise on, its inputs replayed as ``sbip regress`` does, which also checks the golden
still reproduces), and on the bench's scripted trot for the branches the golden does not
take (SOLO12, the rigid model, quasi-static forces, no ground update). ~15 s.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
from sbip_state.bench import scripted
from sbip_state.node import StateTick

import sbip.regress.offline as regress
from sbip.config.layers import resolve
from sbip.regress.config import load_tolerances

sys.path.insert(0, str(Path(__file__).parent))
from state_reference.node import StateTick as ReferenceTick  # noqa: E402

GOLDEN = Path(__file__).parents[3] / "tests" / "golden" / "anymal_soft_state.mcap"
TOL = 1e-12


class Paired:
    """Runs the lean tick and the reference on the same inputs; keeps the worst gap."""

    def __init__(self, cfg: dict) -> None:
        self.lean = StateTick(None, cfg)
        self.ref = ReferenceTick(None, cfg)
        self.worst: dict[str, float] = {}
        self.ticks = 0

    def __call__(self, t_ns: int, state: dict, inputs: dict) -> dict:
        out = self.lean(t_ns, state, inputs)
        ref = self.ref(t_ns, state, inputs)
        a, b = out["state/estimate"], ref["state/estimate"]
        assert a.keys() == b.keys()
        for key in a:
            x, y = np.asarray(a[key]), np.asarray(b[key])
            assert x.shape == y.shape, key
            if key == "contact":
                assert np.array_equal(x, y), (t_ns, key)
                continue
            gap = float(np.max(np.abs(x - y) / np.maximum(1.0, np.abs(y))))
            self.worst[key] = max(self.worst.get(key, 0.0), gap)
        assert self.lean.failures == self.ref.failures
        self.ticks += 1
        return out


def test_lean_tick_matches_the_reference_on_the_golden(monkeypatch) -> None:
    pairs: list[Paired] = []
    load = regress.load_target

    def paired_target(service: str, cfg: dict):
        target = load(service, cfg)
        pairs.append(Paired(cfg))
        target.tick = pairs[-1]
        return target

    monkeypatch.setattr(regress, "load_target", paired_target)
    result = regress.run_regress(GOLDEN, "state", load_tolerances())
    assert result.ok, [f.as_dict() for f in result.failures] + result.notes
    (pair,) = pairs
    assert pair.ticks == result.ticks == 401
    assert max(pair.worst.values()) <= TOL, pair.worst
    # the run exercised the filter: feet swung and sank
    assert pair.lean.filter.delta.max() > 1e-3
    # Decoded inputs are read-only arrays (the terrain normal here): none may reach the
    # kernel, whose read-only signature would compile at the first tick that passes one
    # (measured 30+ s in CI: a lockstep timeout), not at install.
    from numba.core import types
    from sbip_state import kernels

    for kernel in (kernels.ekf_step, kernels.quat_to_matrix):
        for sig in kernel.signatures:
            assert all(a.mutable for a in sig if isinstance(a, types.Array)), sig


CASES = {
    "solo12_soft_dynamic": ("solo12", {}),
    "solo12_rigid": ("solo12", {"contact_model": "rigid"}),
    "anymal_quasi_static_no_ground": (
        "anymal_c",
        {"force_model": "quasi_static", "ground_update": False},
    ),  # fmt: skip
}


@pytest.mark.parametrize("name", sorted(CASES))
def test_lean_tick_matches_the_reference_on_a_scripted_trot(name: str) -> None:
    robot, state_overrides = CASES[name]
    cfg = resolve(robot)
    cfg["state"].update(state_overrides)
    pair = Paired(cfg)
    for t_ns, state, inputs in scripted(cfg, 300):
        pair(t_ns, state, inputs)
    assert max(pair.worst.values()) <= TOL, pair.worst
    assert pair.lean.filter.stance.sum() < 4  # a trot: the last tick has feet in swing
