"""Layered configuration: stack defaults, then robot file, then terrain preset, then the
user's file, then command-line overrides. Validated once, passed to constructors, and
written into every recording so that a run can be reproduced from its file alone.
"""

from __future__ import annotations

import copy
import math
import tomllib
from pathlib import Path
from typing import Any

from sbip.paths import data_dir


class ConfigError(ValueError):
    """A configuration value is missing, unknown or out of range."""


def _read_toml(path: Path) -> dict[str, Any]:
    if not path.is_file():
        raise ConfigError(f"config file not found: {path}")
    try:
        with path.open("rb") as f:
            return tomllib.load(f)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from exc


def robot_names() -> list[str]:
    """Names of the robots with a config file."""
    return sorted(p.stem for p in (data_dir("config") / "robots").glob("*.toml"))


def terrain_presets() -> dict[str, dict[str, float]]:
    """The named terrain presets (kp [N/m], kd [N s/m], mu, incline_deg)."""
    return _read_toml(data_dir("config") / "terrains" / "presets.toml")


def load_robot(name: str) -> dict[str, Any]:
    """Return the robot's config file as a dict; a clear error for unknown names."""
    names = robot_names()
    if name not in names:
        raise ConfigError(f"unknown robot {name!r}; known robots: {', '.join(names)}")
    return _read_toml(data_dir("config") / "robots" / f"{name}.toml")


def default_terrain(robot: str) -> str:
    """The soft preset the paper uses for this robot."""
    return {"anymal_c": "soft_anymal", "solo12": "soft_solo"}.get(robot, "rigid")


def deep_merge(base: dict[str, Any], override: dict[str, Any]) -> dict[str, Any]:
    """Return ``base`` updated recursively by ``override`` (neither is modified)."""
    out = copy.deepcopy(base)
    for key, value in override.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = deep_merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def resolve(
    robot: str = "anymal_c",
    terrain: str | None = None,
    user_file: str | Path | None = None,
    overrides: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Build and validate the full configuration of one run.

    Args:
        robot: robot name (a file in ``config/robots``).
        terrain: terrain preset name; None picks the paper's soft preset for the robot.
        user_file: optional TOML file merged over the defaults.
        overrides: nested dict merged last (command-line flags).

    Returns:
        A dict with sections ``robot gait planner wbc estimator terrain rates latency
        timeouts bus command sim`` and top-level ``mode`` and ``duration``.
    """
    cfg = _read_toml(data_dir("config") / "stack.toml")
    cfg = deep_merge(cfg, load_robot(robot))
    if user_file is not None:
        user = _read_toml(Path(user_file))
        robot = user.get("robot", {}).get("name", robot)
        cfg = deep_merge(cfg, user)
    terrain_name = terrain or cfg.get("terrain", {}).get("name") or default_terrain(robot)
    presets = terrain_presets()
    if terrain_name not in presets:
        raise ConfigError(
            f"unknown terrain {terrain_name!r}; presets: {', '.join(sorted(presets))}"
        )
    cfg["terrain"] = deep_merge(presets[terrain_name], cfg.get("terrain", {}))
    cfg["terrain"]["name"] = terrain_name
    if overrides:
        cfg = deep_merge(cfg, overrides)
    validate(cfg)
    return cfg


def _positive(cfg: dict[str, Any], section: str, key: str, allow_zero: bool = False) -> None:
    value = cfg[section][key]
    if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value):
        raise ConfigError(f"{section}.{key} must be a finite number, got {value!r}")
    if value < 0 or (value == 0 and not allow_zero):
        raise ConfigError(f"{section}.{key} must be {'>= 0' if allow_zero else '> 0'}, got {value}")


def validate(cfg: dict[str, Any]) -> None:
    """Raise ConfigError naming the first bad value."""
    for section in ("robot", "gait", "planner", "wbc", "terrain", "rates", "latency", "bus"):
        if section not in cfg:
            raise ConfigError(f"config section [{section}] is missing")
    if cfg.get("mode") not in ("lockstep", "realtime"):
        raise ConfigError(f"mode must be 'lockstep' or 'realtime', got {cfg.get('mode')!r}")
    _positive(cfg, "terrain", "kp")
    _positive(cfg, "terrain", "kd", allow_zero=True)
    _positive(cfg, "terrain", "mu")
    incline = cfg["terrain"]["incline_deg"]
    if not isinstance(incline, (int, float)) or not -30.0 <= incline <= 30.0:
        raise ConfigError(f"terrain.incline_deg must be within [-30, 30], got {incline!r}")
    for key in ("physics_hz", "control_hz", "mpc_hz"):
        _positive(cfg, "rates", key)
    rates = cfg["rates"]
    for key in ("control_hz", "mpc_hz"):
        ratio = rates["physics_hz"] / rates[key]
        if abs(ratio - round(ratio)) > 1e-9:
            raise ConfigError(f"rates.physics_hz must be a multiple of rates.{key}")
    ratio = rates["control_hz"] / rates["mpc_hz"]
    if abs(ratio - round(ratio)) > 1e-9:
        raise ConfigError("rates.control_hz must be a multiple of rates.mpc_hz")
    _positive(cfg, "latency", "plan", allow_zero=True)
    _positive(cfg, "latency", "terrain", allow_zero=True)
    _positive(cfg, "latency", "state", allow_zero=True)
    if cfg["planner"].get("kind") not in ("soft", "rigid"):
        raise ConfigError(
            f"planner.kind must be 'soft' or 'rigid', got {cfg['planner'].get('kind')!r}"
        )
    if cfg["wbc"].get("kind") not in ("soft", "rigid"):
        raise ConfigError(f"wbc.kind must be 'soft' or 'rigid', got {cfg['wbc'].get('kind')!r}")
    state = cfg.get("state")
    if state is None:
        raise ConfigError("config section [state] is missing")
    for key, allowed in (
        ("source", ("mocap", "estimate")),
        ("contact_model", ("soft", "rigid")),
        ("terrain_source", ("config", "estimate")),
        ("force_model", ("dynamic", "quasi_static")),
    ):
        if state.get(key) not in allowed:
            raise ConfigError(f"state.{key} must be one of {allowed}, got {state.get(key)!r}")
    duration = cfg.get("duration")
    if not isinstance(duration, (int, float)) or duration <= 0:
        raise ConfigError(f"duration must be > 0 seconds, got {duration!r}")
    for key in ("vx", "vy", "yaw_rate", "start_time", "ramp_step", "ramp_period"):
        value = cfg["command"][key]
        if not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ConfigError(f"command.{key} must be a finite number, got {value!r}")
    _positive(cfg, "command", "ramp_period")
    _positive(cfg, "robot", "torque_limit")
    if len(cfg["robot"]["feet"]) != 4:
        raise ConfigError("robot.feet must name exactly four feet")
