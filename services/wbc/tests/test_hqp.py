"""Hierarchical QP (paper (25)-(36)) against an independent lexicographic reference."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from sbip_wbc.hqp import HierarchicalQP
from sbip_wbc.hqp_reference import solve_reference
from sbip_wbc.hqp_types import Level, level_residuals
from scipy.optimize import minimize

# derandomize: the same examples on every run (no flaky seeds in CI).
SETTINGS = settings(
    max_examples=25,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.too_slow],
)


def random_levels(seed: int, n: int, n_levels: int) -> list[Level]:
    """Random well-scaled levels; some rows conflict, some bounds are infinite."""
    rng = np.random.default_rng(seed)
    levels = []
    for _ in range(n_levels):
        me = int(rng.integers(0, 5))
        mi = int(rng.integers(0, 5))
        A = rng.standard_normal((me, n))
        b = rng.standard_normal(me)
        C = rng.standard_normal((mi, n))
        centre = rng.standard_normal(mi)
        width = rng.uniform(-0.5, 2.0, mi)  # negative: the row pair is infeasible
        lower = centre - np.abs(width)
        upper = centre + np.abs(width)
        kind = rng.integers(0, 3, mi)  # 0 upper only, 1 lower only, 2 both
        lower[kind == 0] = -np.inf
        upper[kind == 1] = np.inf
        if mi >= 2 and rng.uniform() < 0.5:
            # A contradictory pair: c x <= -1 and c x >= 1.
            C[1] = C[0]
            upper[0], lower[0] = -1.0, -np.inf
            upper[1], lower[1] = np.inf, 1.0
        levels.append(Level.make(n, A, b, C, upper, lower))
    return levels


def _signed_violation(C: np.ndarray, lo: np.ndarray, hi: np.ndarray, x: np.ndarray) -> np.ndarray:
    cx = C @ x
    return np.maximum(cx - hi, 0.0) - np.maximum(lo - cx, 0.0)


def lexicographic_reference(levels: list[Level], n: int, tol: float = 1e-9) -> list[tuple]:
    """Level by level: min ||A_p x - b_p||^2 + ||viol_p(x)||^2 (no slack variables: the
    violation enters as a C1 piecewise quadratic) subject to every higher level fixed at its
    optimum: A_j x = A_j x_j* (as an orthonormal row basis) and the higher inequalities
    with their optimal violations. Solved with scipy's SLSQP."""
    x_prev = np.zeros(n)
    Q = np.zeros((n, 0))
    car_C, car_lo, car_hi = np.zeros((0, n)), np.zeros(0), np.zeros(0)
    out = []
    for lv in levels:
        A, b, C, lo, hi = lv.A, lv.b, lv.C, lv.lower, lv.upper

        def fun(x, A=A, b=b, C=C, lo=lo, hi=hi):
            r = A @ x - b
            v = _signed_violation(C, lo, hi, x)
            return r @ r + v @ v, 2 * A.T @ r + 2 * C.T @ v

        cons = []
        if Q.shape[1]:
            q0 = Q.T @ x_prev
            Qt = Q.T.copy()
            cons.append(
                {
                    "type": "eq",
                    "fun": lambda x, Qt=Qt, q0=q0: Qt @ x - q0,
                    "jac": lambda x, Qt=Qt: Qt,
                }
            )
        up = np.isfinite(car_hi)
        dn = np.isfinite(car_lo)
        if up.any():
            Cu, hu = car_C[up], car_hi[up]
            cons.append(
                {
                    "type": "ineq",
                    "fun": lambda x, Cu=Cu, hu=hu: hu - Cu @ x,
                    "jac": lambda x, Cu=Cu: -Cu,
                }
            )
        if dn.any():
            Cd, ld = car_C[dn], car_lo[dn]
            cons.append(
                {
                    "type": "ineq",
                    "fun": lambda x, Cd=Cd, ld=ld: Cd @ x - ld,
                    "jac": lambda x, Cd=Cd: Cd,
                }
            )
        res = minimize(
            fun,
            x_prev,
            jac=True,
            method="SLSQP",
            constraints=cons,
            options={"ftol": 1e-16, "maxiter": 2000},
        )
        x = res.x
        eq, viol = level_residuals(lv, x)
        out.append((eq, viol))
        cx = C @ x
        car_C = np.vstack([car_C, C])
        car_lo = np.concatenate([car_lo, lo - np.maximum(lo - cx, 0.0) - tol])
        car_hi = np.concatenate([car_hi, hi + np.maximum(cx - hi, 0.0) + tol])
        if A.shape[0]:
            stacked = np.hstack([Q, A.T])
            U, sv, _ = np.linalg.svd(stacked, full_matrices=False)
            Q = U[:, sv > 1e-10 * sv.max()]
        x_prev = x
    return out


problem = st.tuples(st.integers(0, 2**31 - 1), st.integers(3, 8), st.integers(1, 4))


@SETTINGS
@given(problem)
def test_matches_lexicographic_reference(p):
    seed, n, n_levels = p
    levels = random_levels(seed, n, n_levels)
    sol = HierarchicalQP(sigma=1e-8).solve(levels, n)
    assert sol.found
    assert np.all(np.isfinite(sol.x))
    ref = lexicographic_reference(levels, n)
    for lv_sol, (eq_ref, viol_ref) in zip(sol.levels, ref, strict=True):
        # The squared objective of each level is what both minimise.
        got = lv_sol.eq_residual**2 + lv_sol.ineq_violation**2
        want = eq_ref**2 + viol_ref**2
        assert got == pytest.approx(want, rel=1e-4, abs=1e-6)
        assert lv_sol.eq_residual == pytest.approx(eq_ref, rel=1e-3, abs=1e-4)
        assert lv_sol.ineq_violation == pytest.approx(viol_ref, rel=1e-3, abs=1e-4)


@SETTINGS
@given(problem)
def test_lower_levels_never_change_higher_residuals(p):
    seed, n, n_levels = p
    levels = random_levels(seed, n, n_levels)
    hqp = HierarchicalQP()
    full = hqp.solve(levels, n)
    assert full.found
    for k in range(1, n_levels + 1):
        part = hqp.solve(levels[:k], n)
        for j in range(k):
            assert full.levels[j].eq_residual == pytest.approx(
                part.levels[j].eq_residual, rel=1e-5, abs=1e-6
            )
            assert full.levels[j].ineq_violation == pytest.approx(
                part.levels[j].ineq_violation, rel=1e-5, abs=1e-6
            )
    # And the final x keeps each level's residuals from the moment it was solved.
    for lv, lv_sol in zip(levels, full.levels, strict=True):
        eq, viol = level_residuals(lv, full.x)
        assert eq == pytest.approx(lv_sol.eq_residual, rel=1e-6, abs=1e-7)
        assert viol <= lv_sol.ineq_violation + 1e-6


@SETTINGS
@given(problem)
def test_nullspace_basis_equals_projector_form(p):
    seed, n, n_levels = p
    levels = random_levels(seed, n, n_levels)
    # Tight solver tolerances: directions whose only curvature is sigma are determined to
    # about eps_abs / sigma, in both forms alike.
    tight = {
        "sigma": 1e-4,
        "eps_abs": 1e-10,
        "eps_rel": 1e-10,
        "eps_gap_abs": 1e-10,
        "eps_gap_rel": 1e-10,
    }
    a = HierarchicalQP(method="nullspace", **tight).solve(levels, n)
    b = HierarchicalQP(method="projector", **tight).solve(levels, n)
    assert a.found and b.found
    np.testing.assert_allclose(a.x, b.x, atol=1e-5)
    np.testing.assert_allclose(a.residuals, b.residuals, atol=1e-6)


def test_infeasible_inequalities_are_absorbed_by_finite_slacks():
    # x0 <= -1 and x0 >= 1 cannot both hold: the optimum splits the violation, x0 = 0.
    n = 2
    C = np.array([[1.0, 0.0], [1.0, 0.0]])
    lv1 = Level.make(n, C=C, d=np.array([-1.0, np.inf]), d_lower=np.array([-np.inf, 1.0]))
    # A lower level asks x0 = 5: it must not move x0 (the slacks are carried down).
    lv2 = Level.make(n, A=np.array([[1.0, 0.0], [0.0, 1.0]]), b=np.array([5.0, 3.0]))
    sol = HierarchicalQP(sigma=1e-10).solve([lv1, lv2], n)
    assert sol.found
    assert np.all(np.isfinite(sol.x))
    assert sol.levels[0].ineq_violation == pytest.approx(np.sqrt(2.0), abs=1e-6)
    assert sol.x[0] == pytest.approx(0.0, abs=1e-6)
    assert sol.x[1] == pytest.approx(3.0, abs=1e-6)  # the free direction is still used


def test_equality_levels_match_sequential_kkt():
    # Equality-only hierarchy: level 2 solved by an explicit KKT system with level 1 fixed.
    rng = np.random.default_rng(3)
    n = 6
    A1, b1 = rng.standard_normal((2, n)), rng.standard_normal(2)
    A2, b2 = rng.standard_normal((7, n)), rng.standard_normal(7)  # over-determined
    x1 = np.linalg.lstsq(A1, b1, rcond=None)[0]
    K = np.block([[A2.T @ A2, A1.T], [A1, np.zeros((2, 2))]])
    rhs = np.concatenate([A2.T @ b2, A1 @ x1])
    x2 = np.linalg.solve(K, rhs)[:n]
    sol = HierarchicalQP(sigma=1e-12).solve(
        [Level.make(n, A=A1, b=b1), Level.make(n, A=A2, b=b2)], n
    )
    assert sol.found
    np.testing.assert_allclose(sol.x, x2, atol=1e-8)
    assert sol.levels[1].eq_residual == pytest.approx(np.linalg.norm(A2 @ x2 - b2), rel=1e-9)


def test_nan_input_reports_failure_without_nan():
    n = 3
    A = np.eye(n)
    A[0, 0] = np.nan
    sol = HierarchicalQP().solve([Level.make(n, A=A, b=np.zeros(n))], n)
    assert not sol.found
    assert np.all(np.isfinite(sol.x))


def test_qp_solvers_are_reused_across_solves():
    levels = random_levels(7, 6, 3)
    hqp = HierarchicalQP(backend="piqp")
    first = hqp.solve(levels, 6)
    n_solvers = len(hqp._solvers)
    second = hqp.solve(levels, 6)
    assert len(hqp._solvers) == n_solvers
    np.testing.assert_allclose(first.x, second.x, atol=1e-9)


def test_regularisation_modes():
    """'null' meets a solvable equality level exactly whatever sigma; 'full' (32 as
    printed) biases it by sigma / s^2, the ridge-regression shrinkage."""
    n = 3
    A = np.diag([1.0, 0.1, 0.0])[:2]  # singular values 1 and 0.1; x2 is free
    b = np.array([1.0, 1.0])
    sigma = 1e-3
    exact = HierarchicalQP(sigma=sigma, regularization="null").solve([Level.make(n, A, b)], n)
    ridge = HierarchicalQP(sigma=sigma, regularization="full").solve([Level.make(n, A, b)], n)
    np.testing.assert_allclose(exact.x, [1.0, 10.0, 0.0], atol=1e-12)
    s = np.array([1.0, 0.1])
    np.testing.assert_allclose(ridge.x[:2], s * b / (s**2 + sigma), rtol=1e-12)
    assert ridge.x[2] == 0.0


@SETTINGS
@given(problem)
def test_deferring_inequality_levels_gives_the_same_hierarchy(p):
    """Inequality-only levels carried hard to the next level (defer) or solved on their
    own: the same residuals at every level, feasible or not (then the deferred level is
    solved with its slacks after all)."""
    seed, n, n_levels = p
    levels = random_levels(seed, n, n_levels)
    # Make every other level inequality-only, the pattern the deferral acts on.
    for lv in levels[::2]:
        lv.A, lv.b = np.zeros((0, n)), np.zeros(0)
    a = HierarchicalQP(defer=True).solve(levels, n)
    b = HierarchicalQP(defer=False).solve(levels, n)
    assert a.found and b.found
    np.testing.assert_allclose(a.residuals, b.residuals, rtol=1e-5, atol=1e-6)


def _outcome(sol) -> tuple:
    return (
        sol.x.tobytes(),
        sol.found,
        [(s.mode, s.eq_residual, s.ineq_violation, s.null_dim, s.iterations) for s in sol.levels],
    )


@pytest.mark.parametrize("defer", [True, False])
@pytest.mark.parametrize("seed", range(40))
def test_fast_solve_equals_the_reference_bit_for_bit(seed, defer):
    """The lean solve is the reference's arithmetic: same x, same levels, to the bit."""
    rng = np.random.default_rng(seed)
    n = int(rng.integers(3, 9))
    levels = random_levels(seed, n, int(rng.integers(1, 5)))
    if seed % 3 == 0:  # a level with a violated row fixed below it, an equality-free top
        levels.insert(0, Level.make(n, C=np.ones((1, n)), d=np.array([-1.0])))
    # Separate instances: a piqp solver that is updated rounds differently from a fresh one.
    fast = HierarchicalQP(defer=defer, backend="piqp").solve(levels, n)
    assert _outcome(fast) == _outcome(solve_reference(HierarchicalQP(defer=defer), levels, n))


def tight_reference(**kw) -> HierarchicalQP:
    """The reference solve with piqp's tolerances 1000x tighter than the defaults (the
    oracle of the compiled solve: piqp's 1e-8 leaves that much slack in each level)."""
    return HierarchicalQP(
        eps_abs=1e-11, eps_rel=1e-12, eps_gap_abs=1e-11, eps_gap_rel=1e-12, max_iter=400, **kw
    )


def lexicographically_no_worse(a: np.ndarray, b: np.ndarray, tol: float) -> bool:
    """Per-level [eq, viol] residuals ``a`` are the same as ``b`` (to ``tol``, absolute and
    relative) up to the first level where they differ, and smaller there: the optimum is
    lexicographic, and a level whose optimum is not unique (or that a 1e-9 widening of a
    carried bound moves) may change everything below it."""
    for va, vb in zip(np.ravel(a), np.ravel(b), strict=True):
        if abs(va - vb) > tol * (1.0 + abs(vb)):
            return va < vb
    return True


@pytest.mark.parametrize("defer", [True, False])
@pytest.mark.parametrize("seed", range(60))
def test_compiled_solve_is_lexicographically_optimal_against_piqp(seed, defer):
    """The compiled solve (QR null spaces, dual active-set QPs) against the piqp solve with
    tight tolerances: the same per-level residuals, or better at the first level where they
    differ (by more than piqp's tolerance); the solution itself where every level agrees."""
    rng = np.random.default_rng(seed)
    n = int(rng.integers(3, 9))
    levels = random_levels(seed, n, int(rng.integers(1, 5)))
    if seed % 3 == 0:
        levels.insert(0, Level.make(n, C=np.ones((1, n)), d=np.array([-1.0])))
    hqp = HierarchicalQP(defer=defer)
    fast = hqp.solve(levels, n)
    ref = solve_reference(tight_reference(defer=defer), levels, n)
    assert hqp.fallbacks == 0 and fast.found == ref.found
    assert np.isfinite(fast.x).all()
    if fast.residuals.shape != ref.residuals.shape:
        return  # a failed level: both stop there
    assert lexicographically_no_worse(fast.residuals, ref.residuals, 1e-7)
    if np.allclose(fast.residuals, ref.residuals, rtol=1e-9, atol=1e-9) and all(
        lv.mode.startswith(m)
        for lv, m in zip(ref.levels, [v.mode for v in fast.levels], strict=True)
    ):
        # every level agrees: a unique lexicographic optimum, to the QPs' tolerance times
        # the levels' conditioning (seed 39 on an AMD EPYC: 1.7e-6 apart, 1e-6 elsewhere)
        np.testing.assert_allclose(fast.x, ref.x, rtol=1e-5, atol=1e-5)


def test_dual_active_set_matches_the_kkt_conditions():
    """The compiled QP: primal feasible, multipliers of the right sign, stationary."""
    from sbip_wbc.active_set_kernel import QP_SOLVED, dual_active_set

    rng = np.random.default_rng(5)
    for _ in range(30):
        n, m = 8, 14
        M = rng.standard_normal((n, n))
        P = M @ M.T + 0.1 * np.eye(n)
        c = rng.standard_normal(n)
        G = rng.standard_normal((m, n))
        lo = np.where(rng.uniform(size=m) < 0.5, -np.inf, -rng.uniform(0.1, 1.0, m))
        hi = rng.uniform(0.1, 1.0, m)
        st, x, _ = dual_active_set(P, c, G, lo, hi, False, 500)
        assert st == QP_SOLVED
        g = G @ x
        assert (g <= hi + 1e-10).all() and (g >= lo - 1e-10).all()
        # stationarity with the active rows: P x + c = G_a' lam, least squares
        act = (np.abs(g - hi) < 1e-9) | (np.abs(g - lo) < 1e-9)
        grad = P @ x + c
        lam = np.linalg.lstsq(G[act].T, -grad, rcond=None)[0] if act.any() else np.zeros(0)
        np.testing.assert_allclose(G[act].T @ lam, -grad, atol=1e-8)
        side = np.where(np.abs(g[act] - hi[act]) < 1e-9, 1.0, -1.0)
        assert (side * lam >= -1e-8).all()  # an upper bound pushes down, a lower one up
    # an infeasible pair of rows
    st, _, _ = dual_active_set(
        np.eye(2),
        np.zeros(2),
        np.array([[1.0, 0.0], [1.0, 0.0]]),
        np.array([1.0, -np.inf]),
        np.array([np.inf, -1.0]),
        True,
        100,
    )
    assert st != QP_SOLVED
