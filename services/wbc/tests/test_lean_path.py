"""The lean per-tick path against the original one (its oracle): bit for bit with the piqp
backend, to the QPs' tolerance with the compiled one; and the realtime latency estimate."""

import math

import numpy as np
import pinocchio as pin
import pytest
from sbip_wbc.bench import ScriptedTrot
from sbip_wbc.latency import LatencyEstimator
from sbip_wbc.node import WbcTicker
from sbip_wbc.reference import (
    PlanCursor,
    contact_flags_at,
    force_scale,
    phase_at,
    reference_at,
)

from sbip.config.layers import resolve
from sbip.model.robot_model import build_robot_model
from sbip.runtime.messages import decode, encode, make_header

SOFT = {"anymal_c": "soft_anymal", "solo12": "soft_solo"}  # terrains where seeds apply


def _trot_run(
    robot_name: str,
    kind: str,
    ticks: int,
    early: float,
    backend: str = "piqp",
    tight=False,
    terrain: str | None = None,
    regularization: str = "null",
    history: str = "zero",
):
    """Lean and reference tickers side by side on a scripted trot of the controller's own
    model (the plant follows the lean ticker; both see the same states). ``tight``: the
    reference's piqp tolerances 1000x tighter than the defaults; ``terrain``: the preset
    whose kp, kd the WBC takes (default: the robot's); ``regularization``: sigma of (32)
    on the null space only or on the whole reduced Hessian ("full"); ``history``: the
    touchdown history (wbc.history_init)."""
    over = {
        "kind": kind,
        "early_contact_phase": early,
        "qp_backend": backend,
        "regularization": regularization,
        "history_init": history,
    }
    cfg = resolve(robot_name, terrain, overrides={"wbc": over})
    robot = build_robot_model(cfg["robot"])
    lean, ref = WbcTicker(cfg, robot), WbcTicker(cfg, robot, reference=True)
    if tight:
        h = ref.wbc.hqp
        h.eps_abs = h.eps_gap_abs = 1e-11
        h.eps_rel = h.eps_gap_rel = 1e-12
        h.max_iter = 400
    dt = 1.0 / cfg["rates"]["control_hz"]
    q, v = robot.q_standing.copy(), np.zeros(robot.model.nv)
    script = ScriptedTrot(cfg, q, lean.wbc.foot_positions(q), 0.15, standing=False)
    for k in range(ticks):
        plan = script.sample(k * dt + dt * np.arange(script.n))
        state = {"robot": robot_name, "q": q, "v": v}
        a = lean.tick(int(k * dt * 1e9), state, plan, None)
        b = ref.tick(int(k * dt * 1e9), state, plan, None)
        yield lean, ref, a, b
        if lean.last.found:
            v = v + lean.last.v_dot * dt
            q = pin.integrate(robot.model, q, v * dt)


# (robot, kind, early_contact_phase, history_init): the paper's zero history on both
# robots and both WBCs; each test adds one seeded case.
ZERO_HISTORY_CASES = [
    ("anymal_c", "soft", 0.5, "zero"),
    ("anymal_c", "rigid", 1.0, "zero"),
    ("solo12", "soft", 0.5, "zero"),
]


@pytest.mark.parametrize(
    ("robot_name", "kind", "early", "history"),
    [*ZERO_HISTORY_CASES, ("solo12", "soft", 0.5, "measured")],
)
def test_lean_tick_equals_the_reference_bit_for_bit(robot_name, kind, early, history):
    seeded = 0
    terrain = SOFT[robot_name] if history != "zero" else None  # (rigid: no seeds)
    for lean, ref, a, b in _trot_run(
        robot_name, kind, 120, early, history=history, terrain=terrain
    ):
        seeded += bool(lean.wbc.history_seed2.any())
        assert a["tau"].tobytes() == b["tau"].tobytes()
        for field in ("v_dot", "f_c", "delta_d", "level_residuals"):
            assert getattr(lean.last, field).tobytes() == getattr(ref.last, field).tobytes()
        assert [lv.mode for lv in lean.last.levels] == [lv.mode for lv in ref.last.levels]
        assert (lean.early == ref.early).all()
    assert (seeded > 0) == (history == "measured")  # the seeds were live


@pytest.mark.parametrize(
    ("robot_name", "kind", "early", "history"),
    [*ZERO_HISTORY_CASES, ("anymal_c", "soft", 0.5, "measured")],
)
def test_compiled_tick_agrees_with_the_reference(robot_name, kind, early, history):
    """Compiled HQP against the reference with tight piqp tolerances, 120 closed-loop trot
    ticks. Levels 1-4 reach the same residuals or smaller ones (piqp stops a little short
    of each level's optimum); level 5 (energy and force norms) then moves with the last
    ~1e-9 of room the carried rows leave, and the torques agree to piqp's accuracy."""
    rel = []
    terrain = SOFT[robot_name] if history != "zero" else None
    runs = _trot_run(
        robot_name, kind, 120, early, "compiled", tight=True, history=history, terrain=terrain
    )
    for lean, ref, a, b in runs:
        assert lean.last.found and ref.last.found
        assert (lean.early == ref.early).all()
        ra, rb = lean.last.level_residuals, ref.last.level_residuals
        # (residuals below 1e-8 are the 1e-9 widenings of the carried bounds)
        assert (ra[:4] <= rb[:4] + 1e-8 + 1e-8 * np.abs(rb[:4])).all()
        if not ref.last.levels[4].mode.endswith("_inexact"):
            # (an inexact piqp iterate may violate the scaled carried rows by accept_tol
            # and so reach a lower level-5 objective than the feasible optimum)
            np.testing.assert_allclose(ra[4], rb[4], rtol=1e-5, atol=1e-9)
        rel.append(np.abs(a["tau"] - b["tau"]).max() / np.abs(b["tau"]).max())
    assert lean.wbc.hqp.fallbacks == 0
    # measured: median 2e-10..4e-10, 90 % below 2e-8, the worst tick 1e-3 (rigid: a
    # carried row with 1e-9 of room and a small reduced norm)
    assert np.median(rel) < 1e-8
    assert np.percentile(rel, 90) < 1e-6
    assert max(rel) < 1e-2


@pytest.mark.xfail(
    strict=True,
    raises=AssertionError,
    reason="the default sigma on the null space only leaves the soft WBC's tracking level "
    "ill-posed on rigid ground (kp 1e6): an internal force between the two stance feet moves "
    "the tracking residual by ~1e-12 per N, so each solver picks its own point along it "
    "(piqp at two tolerances disagrees too); (32) as printed is well posed (next test)",
)
def test_compiled_tick_agrees_with_the_reference_soft_wbc_on_rigid_ground():
    """The regime the test above does not cover: measured max |dtau| 36-91 N m on a few of
    120 ticks (median 1e-5), and 38 N m between piqp at its default and at 1000x tighter
    tolerances. When the null-space rule is mended this passes and the strict xfail says
    so."""
    dtau = [
        np.abs(a["tau"] - b["tau"]).max()
        for _, _, a, b in _trot_run(
            "anymal_c", "soft", 120, 0.5, "compiled", tight=True, terrain="rigid"
        )
    ]
    assert max(dtau) < 1e-2 * 80.0  # 1 % of the torque limit


@pytest.mark.parametrize(
    ("robot_name", "terrain"),
    [("anymal_c", "rigid"), ("solo12", "rigid"), ("anymal_c", None), ("solo12", None)],
)
def test_compiled_full_regularisation_agrees_with_the_reference(robot_name, terrain):
    """(32) as printed (sigma on the whole reduced Hessian, ``wbc.regularization =
    "full"``): every level is strictly convex, so the compiled HQP (filtered SVD where the
    normal equations are ill-conditioned) and the reference (tight piqp) end at one point,
    on rigid ground too. Measured max |dtau| 3e-11 (SOLO12 rigid) to 3.2e-5 N m (SOLO12
    soft) over 120 closed-loop soft trot ticks."""
    worst = 0.0
    for lean, ref, a, b in _trot_run(
        robot_name, "soft", 120, 0.5, "compiled", tight=True, terrain=terrain,
        regularization="full",
    ):  # fmt: skip
        assert lean.last.found and ref.last.found
        worst = max(worst, np.abs(a["tau"] - b["tau"]).max())
    assert lean.wbc.hqp.fallbacks == 0
    assert worst < 1e-3  # N m


def test_plan_cursor_equals_reference_at():
    cfg = resolve("anymal_c")
    robot = build_robot_model(cfg["robot"])
    q = robot.q_standing
    feet = WbcTicker(cfg, robot).wbc.foot_positions(q)
    plan = ScriptedTrot(cfg, q, feet, 0.3, standing=False).sample(0.005 * np.arange(80))
    # As decoded from the bus (read-only arrays), and a plan with one sample.
    decoded = decode("plan", encode("plan", {"header": make_header("plan", 0, 0), **plan}))
    one = {k: (v[:1] if isinstance(v, np.ndarray) and v.ndim and len(v) == 80 else v)
           for k, v in plan.items()}  # fmt: skip
    cur = PlanCursor()
    cases = [(plan, t) for t in (-0.01, 0.0, 0.0123, 0.2, 0.2000000001, 0.39, 0.395, 0.5)]
    cases += [(decoded, 0.1234), (one, 0.0), (one, 0.3)]
    for plan, t in cases:
        cur.at(plan, t)
        a, b = cur.reference(), reference_at(plan, t)
        for name in vars(b):
            assert getattr(a, name).tobytes() == getattr(b, name).tobytes(), name
        assert cur.phase() == phase_at(plan, t)
        np.testing.assert_array_equal(cur.contact(), contact_flags_at(plan, t))
        contact = np.array([True, False, False, True])
        np.testing.assert_array_equal(
            cur.force_scale(contact, 0.05, 0.2), force_scale(plan, t, contact, 0.05, 0.2)
        )


def test_latency_estimator_filters_clamps_and_falls_back():
    est = LatencyEstimator(fallback=0.01, max_s=0.02, weight=0.5, source="emulator")
    cfg = resolve("anymal_c")["wbc"]
    assert LatencyEstimator.from_config(cfg).max_s == cfg["latency_max"]  # config/stack.toml
    assert est.value == 0.01  # nothing measured yet
    est.add_emulator(0.0)  # an emulator that does not measure reports 0
    est.add_emulator(math.nan)
    assert est.value == 0.01 and est.samples == 0
    est.add_own(0.004)  # not the selected source
    assert est.samples == 0
    est.add_emulator(0.004)  # the first sample is taken as is
    assert est.value == pytest.approx(0.004)
    est.add_emulator(0.008)  # then filtered: 0.004 + 0.5 (0.008 - 0.004)
    assert est.value == pytest.approx(0.006)
    for _ in range(60):
        est.add_emulator(0.5)  # far above the clamp
    assert est.value == 0.02
    own = LatencyEstimator(fallback=0.05, max_s=0.03, weight=1.0, source="own", transport=0.001)
    assert own.value == 0.03  # the fallback is clamped too
    own.add_own(0.002)
    assert own.value == pytest.approx(0.003)  # own delay + transport
    fixed = LatencyEstimator(fallback=0.01, max_s=0.03, weight=0.2, source="fixed")
    fixed.add_emulator(0.002)
    fixed.add_own(0.002)
    assert fixed.value == 0.01
    with pytest.raises(ValueError):
        LatencyEstimator(0.01, 0.03, 0.2, source="guess")


def test_realtime_ticker_predicts_by_the_measured_latency_lockstep_by_none():
    rt = WbcTicker(resolve("anymal_c", overrides={"mode": "realtime"}))
    assert rt.latency is not None and rt.latency.value == 0.01  # fallback
    rt.latency.add_emulator(0.0042)
    q, v = rt.robot.q_standing.copy(), np.zeros(rt.nv)
    rt.tick(0, {"robot": "anymal_c", "q": q, "v": v}, None, None)
    assert rt.predict == pytest.approx(0.0042)
    lock = WbcTicker(resolve("anymal_c"))
    assert lock.latency is None and lock.predict == 0.0


def test_importing_the_package_stamps_the_kernels_cache_with_their_digest():
    """Kernels call kernels of other modules (hqp_kernel -> hqp_strategy_kernel ->
    active_set_kernel -> dense_kernel): the package's import guards numba's cache with a
    digest of every kernel module (``sbip.runtime.numba_cache``)."""
    import sbip_wbc as package

    from sbip.runtime.numba_cache import sources_digest

    names = {p.name for p in package.kernel_sources()}
    assert {"hqp_kernel.py", "hqp_strategy_kernel.py", "active_set_kernel.py"} <= names
    assert "dense_kernel.py" in names and "node.py" not in names
    if package._CACHE_DIR is None:
        pytest.skip("numba's cache folder could not be located")
    stamp = package._CACHE_DIR / package.STAMP_NAME
    assert stamp.read_text() == sources_digest(package.kernel_sources())
