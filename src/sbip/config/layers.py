"""Layered configuration: stack defaults, then robot file, then terrain preset, then the
user's file, then command-line overrides. Validated once, passed to constructors, and
written into every recording so that a run can be reproduced from its file alone.
"""

from __future__ import annotations

import copy
import difflib
import functools
import math
import tomllib
import typing
from pathlib import Path
from typing import Any

import msgspec

from sbip.config.schema import Config, Section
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


def startup_timeout(cfg: dict[str, Any]) -> float:
    """[s wall] how long the robot waits for the services' liveliness in ``cfg``'s mode."""
    key = "startup_lockstep" if cfg["mode"] == "lockstep" else "startup"
    return float(cfg["timeouts"][key])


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
        A dict with every section and key of ``sbip.config.schema.Config`` (defaults
        filled in; docs/configuration.md lists them).
    """
    cfg = _read_toml(data_dir("config") / "stack.toml")
    cfg = deep_merge(cfg, load_robot(robot))
    if user_file is not None:
        user = _read_toml(Path(user_file))
        try:
            _unknown_keys(user, Config)
        except ConfigError as exc:
            raise ConfigError(f"{user_file}: {exc}") from None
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
    return complete(cfg)


@functools.cache
def _fields(model: type) -> dict[str, Any]:
    # name -> annotated type; msgspec evaluates the annotations on every call.
    return {f.name: f.type for f in msgspec.structs.fields(model)}


def schema_default(section: str, key: str) -> Any:
    """The schema's default of ``[section] key``, for a recording made before the key
    existed (its recorded config lacks it); KeyError if the key has no default."""
    model = _fields(Config)[section]
    for f in msgspec.structs.fields(model):
        if f.name == key and f.default is not msgspec.NODEFAULT:
            return copy.deepcopy(f.default)
    raise KeyError(f"{section}.{key} has no default")


def _unknown_keys(raw: dict[str, Any], model: type, prefix: str = "") -> None:
    # One line naming the first unknown key and the nearest valid one, before msgspec's
    # own check (which names the key but suggests nothing).
    by_name = _fields(model)
    for key, value in raw.items():
        name = f"{prefix}{key}"
        if key not in by_name:
            near = difflib.get_close_matches(str(key), list(by_name), n=1, cutoff=0.6)
            what = f"section [{name}]" if isinstance(value, dict) else f"key {name}"
            hint = f"; did you mean {prefix}{near[0]}?" if near else ""
            valid = "" if near else f"; valid: {', '.join(by_name)}"
            raise ConfigError(f"unknown config {what}{hint}{valid}")
        sub = by_name[key]
        if isinstance(value, dict) and isinstance(sub, type) and issubclass(sub, Section):
            _unknown_keys(value, sub, f"{name}.")


def _cross_checks(cfg: dict[str, Any]) -> None:
    # What one field's type cannot say: relations between fields.
    rates = cfg["rates"]
    for key in ("control_hz", "mpc_hz"):
        ratio = rates["physics_hz"] / rates[key]
        if abs(ratio - round(ratio)) > 1e-9:
            raise ConfigError(f"rates.physics_hz must be a multiple of rates.{key}")
    ratio = rates["control_hz"] / rates["mpc_hz"]
    if abs(ratio - round(ratio)) > 1e-9:
        raise ConfigError("rates.control_hz must be a multiple of rates.mpc_hz")
    for key in ("vx", "vy", "yaw_rate", "start_time", "ramp_step"):
        if not math.isfinite(cfg["command"][key]):
            raise ConfigError(f"command.{key} must be a finite number, got {cfg['command'][key]}")
    if not cfg["backend"]["base_measured"] and cfg["state"]["source"] != "estimate":
        raise ConfigError(
            "backend.base_measured = false (no motion capture): the controllers need "
            '--state-source estimate (state.source = "estimate")'
        )
    feet = cfg["robot"]["feet"]
    for pair in cfg["robot"]["diagonal_pairs"]:
        unknown = [f for f in pair if f not in feet]
        if unknown:
            raise ConfigError(f"robot.diagonal_pairs: {unknown} not in robot.feet {feet}")


def _explain(text: str, cfg: dict[str, Any]) -> str:
    # msgspec says "Expected `float` > 0.0 - at `$.wbc.mu`": name the key first, add the
    # value given and, for a choice, the valid ones.
    message, sep, where = text.rpartition(" - at `$.")
    if not sep:
        return f"config: {text}"
    path = where.rstrip("`")
    value: Any = cfg
    model: Any = Config
    for part in path.split("."):
        value = value.get(part) if isinstance(value, dict) else None
        fields = _fields(model) if model else {}
        model = fields.get(part)
        model = model if isinstance(model, type) and issubclass(model, Section) else model
    out = f"config {path}: {message}"
    if value is not None and "got" not in message and "Invalid enum" not in message:
        out += f", got {value!r}"
    choices = _choices(model)
    if choices:
        out += f" (one of: {', '.join(choices)})"
    return out


def _choices(tp: Any) -> tuple[str, ...]:
    if tp is None or isinstance(tp, type):
        return ()
    if typing.get_origin(tp) is typing.Annotated:
        return _choices(typing.get_args(tp)[0])
    if typing.get_origin(tp) is typing.Literal:
        return tuple(str(a) for a in typing.get_args(tp))
    return ()


def complete(cfg: dict[str, Any]) -> dict[str, Any]:
    """Validate a merged config and return it with every default of
    ``sbip.config.schema`` filled in; ConfigError (one line) naming the first bad key.

    This is the one check of a configuration: ``resolve`` ends with it, and code that
    builds a config by hand (tests, benchmarks, a recorded config with overrides) passes
    it here, so that it runs with the same defaults as production.
    """
    _unknown_keys(cfg, Config)
    try:
        typed = msgspec.convert(cfg, Config)
    except msgspec.ValidationError as exc:
        raise ConfigError(_explain(str(exc), cfg)) from None
    out = msgspec.to_builtins(typed)
    _cross_checks(out)
    return out


def validate(cfg: dict[str, Any]) -> None:
    """Raise ConfigError naming the first bad value (see ``complete``)."""
    complete(cfg)
