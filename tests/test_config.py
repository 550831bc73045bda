"""The typed configuration: one source of defaults, one validation, clear refusals."""

from __future__ import annotations

import subprocess
import tomllib
from pathlib import Path

import msgspec
import pytest

from sbip.config.layers import ConfigError, complete, resolve, robot_names
from sbip.config.schema import Config, Section
from sbip.docs.configuration import main as config_doc_main
from sbip.paths import data_dir
from sbip.testing import sbip_cmd


def _sections() -> dict[str, type]:
    return {
        f.name: f.type
        for f in msgspec.structs.fields(Config)
        if isinstance(f.type, type) and issubclass(f.type, Section)
    }


def _defaulted(model: type) -> set[str]:
    return {
        f.name
        for f in msgspec.structs.fields(model)
        if f.default is not msgspec.NODEFAULT or f.default_factory is not msgspec.NODEFAULT
    }


def test_stack_file_does_not_restate_a_default():
    # One source per value: a key with a default in the schema is not also in stack.toml.
    stack = tomllib.loads((data_dir("config") / "stack.toml").read_text())
    sections = _sections()
    for name, value in stack.items():
        if isinstance(value, dict):
            restated = set(value) & _defaulted(sections[name])
            assert not restated, f"stack.toml [{name}] restates schema defaults {restated}"


def test_partial_config_gets_the_production_defaults():
    # A config built by hand (tests, benchmarks) with only the keys that have no default
    # runs what production runs: complete() fills in the values resolve() gives.
    full = resolve("anymal_c")
    sections = _sections()
    partial = {
        name: (
            {k: v for k, v in value.items() if k not in _defaulted(sections[name])}
            if isinstance(value, dict)
            else value
        )
        for name, value in full.items()
        if name not in ("sim", "estimator", "recorder")
    }
    assert "velocity_tracking" not in partial["planner"]
    assert complete(partial) == full
    # The two defaults that code and file disagreed on: production's values won.
    assert full["planner"]["velocity_tracking"] == "orbit_mean"
    assert full["wbc"]["terrain_source"] == "config"


@pytest.mark.parametrize(
    "text, message",
    [
        ('[plannr]\nkind = "rigid"\n', "unknown config section [plannr]; did you mean planner?"),
        (
            '[planner]\nknd = "rigid"\n',
            "unknown config key planner.knd; did you mean planner.kind?",
        ),
        ('[wbc]\nterrain_sorce = "estimate"\n', "did you mean wbc.terrain_source?"),
        (
            '[planner]\nkind = "rigd"\n',
            "planner.kind: Invalid enum value 'rigd' (one of: soft, rigid)",
        ),
        ("[wbc]\nmu = -1.0\n", "wbc.mu: Expected `float` > 0.0, got -1.0"),
        ('[rates]\nmpc_hz = "fast"\n', "rates.mpc_hz: Expected `float`, got `str`"),
        ("[rates]\nmpc_hz = 30.0\n", "rates.physics_hz must be a multiple of rates.mpc_hz"),
        ("[terrain]\nincline_deg = 45.0\n", "terrain.incline_deg: Expected `float` <= 30.0"),
    ],
)
def test_bad_user_file_is_refused_with_the_key_named(tmp_path: Path, text: str, message: str):
    path = tmp_path / "user.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as info:
        resolve("anymal_c", user_file=path)
    assert message in str(info.value)
    assert "\n" not in str(info.value)


def test_every_robot_resolves_and_a_robot_file_missing_a_robot_key_is_refused():
    for name in robot_names():
        resolve(name)
    cfg = resolve("solo12")
    del cfg["planner"]["q_dyn"]
    with pytest.raises(ConfigError, match="planner.*q_dyn"):
        complete(cfg)


def test_sbip_up_refuses_an_unknown_key_in_one_line(tmp_path: Path):
    path = tmp_path / "typo.toml"
    path.write_text('[planner]\nknd = "rigid"\n')
    out = tmp_path / "run.mcap"
    proc = subprocess.run(
        sbip_cmd("up", "--config", str(path), "--record", str(out)),
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert lines == [f"sbip up: {path}: unknown config key planner.knd; did you mean planner.kind?"]
    assert not out.exists()


def test_configuration_reference_is_fresh():
    assert config_doc_main(["--check"]) == 0, "run: python -m sbip.docs.configuration"


def test_reference_lists_every_key():
    text = (Path(__file__).resolve().parents[1] / "docs" / "configuration.md").read_text()
    for section, model in _sections().items():
        assert f"## [{section}]" in text
        for field in msgspec.structs.fields(model):
            assert f"| `{field.name}` |" in text, f"{section}.{field.name}"


def test_schema_default_is_what_complete_fills_in_for_a_missing_key():
    """An old recording's config lacks a newer key: its readers take the schema's default,
    the same value ``complete`` gives a config without it."""
    from sbip.config.layers import schema_default

    for section, key in (("backend", "base_measured"), ("recorder", "stop_quiet_s")):
        cfg = resolve("anymal_c")
        del cfg[section][key]
        assert complete(cfg)[section][key] == schema_default(section, key)
    assert schema_default("backend", "base_measured") is True
    with pytest.raises(KeyError, match="robot.name has no default"):
        schema_default("robot", "name")
