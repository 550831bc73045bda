"""The filter figures the README quotes are the code's (beta of (23) for each robot's
terrain prior, its time constant, the Fig. 3 terrain's frequency and the share of it that
passes), to the digits shown. Cost: about a second (two robot models, no runs)."""

from __future__ import annotations

import math
import re
from pathlib import Path

import pytest
from sbip_estimator.core import (
    EstimatorParams,
    first_order_filter_gain,
    terrain_oscillation_frequency,
)

from sbip.config import resolve
from sbip.robot_model import build_robot_model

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
