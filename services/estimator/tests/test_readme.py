"""The filter figures the README quotes are the code's (beta of (23) for each robot's
terrain prior, its time constant, the Fig. 3 terrain's frequency and the share of it that
passes), to the digits shown. Cost: about a second (two robot models, no runs)."""

from __future__ import annotations

import ast
import math
import re
from pathlib import Path

import pytest
from sbip_estimator.core import (
    EstimatorParams,
    first_order_filter_gain,
    terrain_oscillation_frequency,
)

from sbip.config.layers import resolve
from sbip.model.robot_model import build_robot_model

README = (Path(__file__).resolve().parents[1] / "README.md").read_text()
TEXT = " ".join(README.split())  # line breaks folded


def _figure(pattern: str) -> tuple[str, ...]:
    m = re.search(pattern, TEXT)
    assert m, f"the README no longer says {pattern!r}"
    return m.groups()


def _params(robot: str, kp: float, kd: float) -> EstimatorParams:
    cfg = resolve(robot)
    cfg["terrain"] = {**cfg["terrain"], "kp": kp, "kd": kd}
    cfg["estimator"] = {**cfg["estimator"], "prior_from_terrain": True}
    return EstimatorParams.from_config(cfg, build_robot_model(cfg["robot"]).mass)


def _same(text: str, value: float) -> None:
    """``text`` is ``value`` rounded to the decimals shown."""
    decimals = len(text.partition(".")[2])
    assert float(text) == pytest.approx(round(value, decimals), abs=0.51 * 10**-decimals), (
        text,
        value,
    )


def test_the_readme_beta_figures_are_the_configured_filter():
    kp, kd, beta, tau = _figure(
        r"ANYmal C on \((\d+), (\d+)\): beta = (\d+(?:\.\d+)?) \(time constant (\d+(?:\.\d+)?) s\)"
    )
    anymal = _params("anymal_c", float(kp), float(kd))
    _same(beta, anymal.beta)
    _same(tau, -anymal.dt / math.log(anymal.beta))
    kp, kd, beta = _figure(r"SOLO12 on \((\d+), (\d+)\): (\d+(?:\.\d+)?)")
    _same(beta, _params("solo12", float(kp), float(kd)).beta)
    kp, kd, b_anymal, b_solo = _figure(
        r"rigid \(([\de.]+), (\d+)\): (\d+(?:\.\d+)?) / (\d+(?:\.\d+)?)"
    )
    _same(b_anymal, _params("anymal_c", float(kp), float(kd)).beta)
    _same(b_solo, _params("solo12", float(kp), float(kd)).beta)
    kp, kd, f_d, passed = _figure(
        r"kp = (\d+) N/m, kd = (\d+) N s/m, a quarter of ANYmal C: f_d = (\d+(?:\.\d+)?) Hz\) "
        r"the configured ANYmal beta passes (\d+(?:\.\d+)?) %"
    )
    cfg = resolve("anymal_c")
    omega = terrain_oscillation_frequency(
        float(kp), float(kd), build_robot_model(cfg["robot"]).mass / 4
    )
    _same(f_d, omega / (2 * math.pi))
    configured = EstimatorParams.from_config(cfg, build_robot_model(cfg["robot"]).mass)
    _same(passed, 100 * first_order_filter_gain(configured.beta, omega, configured.dt))


# ---- the tests' bounds the README quotes (services/estimator/tests/test_core.py) -----------

TEST_CORE = Path(__file__).resolve().parent / "test_core.py"


def _test_source(name: str) -> str:
    """The source of test function ``name`` in test_core.py (line breaks folded)."""
    tree = ast.parse(TEST_CORE.read_text())
    for node in tree.body:
        if isinstance(node, ast.FunctionDef) and node.name == name:
            return " ".join(ast.get_source_segment(TEST_CORE.read_text(), node).split())
    raise AssertionError(f"test_core.py has no {name}: the README's bounds name its tests")


def _constant(source: str, pattern: str) -> float:
    m = re.search(pattern, source)
    assert m, f"test_core.py no longer checks {pattern!r}"
    return float(m.group(1))


def _percent(text: str) -> float:
    return float(text) / 100.0


def test_the_readme_quotes_the_bounds_of_the_estimator_tests():
    """Each bound of the README's "Figures" paragraph is the constant its test asserts, so
    changing the test or the README alone fails here."""
    msd_kp, msd_kd = _figure(r"forced mass-spring-damper within (\d+) % / (\d+) %")
    src = _test_source("test_rls_recovers_kp_kd_of_a_mass_spring_damper")
    assert _percent(msd_kp) == _constant(src, r"kp_est == pytest\.approx\(kp, rel=([\d.e-]+)\)")
    assert _percent(msd_kd) == _constant(src, r"kd_est == pytest\.approx\(kd, rel=([\d.e-]+)\)")

    kp, kd, speed, prior_kp, prior_kd, b_kp, b_kd, seconds = _figure(
        r"ANYmal C bouncing on \((\d+), (\d+)\) after landing at ([\d.]+) m/s from a wrong "
        r"prior \((\d+), (\d+)\): within (\d+) % / (\d+) % after ([\d.]+) s"
    )
    src = _test_source("test_estimator_follows_a_robot_sinking_into_soft_ground")
    assert (float(kp), float(kd)) == (
        _constant(src, r"kp, kd = ([\d.]+), [\d.]+"),
        _constant(src, r"kp, kd = [\d.]+, ([\d.]+)"),
    )
    assert float(prior_kp) == _constant(src, r'"kp": ([\d.]+)')
    assert float(prior_kd) == _constant(src, r'"kd": ([\d.]+)')
    assert float(speed) == _constant(src, r"_msd_free_response\([^)]*, ([\d.]+), t\)")
    assert float(seconds) == _constant(src, r"np\.arange\(int\(([\d.]+) / DT\)\)")
    assert _percent(b_kp) == _constant(
        src, r'last\["kp_est"\] == pytest\.approx\(kp, rel=([\d.]+)\)'
    )
    assert _percent(b_kd) == _constant(
        src, r'last\["kd_est"\] == pytest\.approx\(kd, rel=([\d.]+)\)'
    )

    (share,) = _figure(r"the CoM term leaves less than (a tenth|a fifth|half) of the IMU-alone")
    src = _test_source("test_total_force_includes_the_legs_share_of_the_com_acceleration")
    words = {"a tenth": 0.1, "a fifth": 0.2, "half": 0.5}
    assert words[share] == _constant(src, r"errors\[True\] < ([\d.]+) \* errors\[False\]")
