"""``sbip regress``'s configuration: ``--set`` overrides, the recorded config they apply
to, the tolerance file, and a resolved config written back as TOML (``--live``)."""

from __future__ import annotations

import copy
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from sbip.config.layers import ConfigError, complete, deep_merge, resolve
from sbip.paths import data_dir
from sbip.recording.mcap_io import recorded_config


def parse_set(items: list[str]) -> dict[str, Any]:
    """``["wbc.base_linear_kp=120", "planner.kind=rigid"]`` -> nested overrides.

    Values are TOML values (numbers, booleans, arrays, quoted strings); anything that
    does not parse as one is taken as a plain string.
    """
    out: dict[str, Any] = {}
    for item in items:
        path, sep, text = item.partition("=")
        parts = [p.strip() for p in path.split(".")]
        if not sep or not all(parts):
            raise ConfigError(f"--set {item!r}: expected section.key=value")
        try:
            value = tomllib.loads(f"v = {text.strip()}")["v"]
        except tomllib.TOMLDecodeError:
            value = text.strip()
        node = out
        for part in parts[:-1]:
            node = node.setdefault(part, {})
        node[parts[-1]] = value
    return out


def _check_override_keys(cfg: dict[str, Any], overrides: dict[str, Any], prefix: str = "") -> None:
    # A typo in --set would silently test nothing: every key must exist already.
    for key, value in overrides.items():
        name = f"{prefix}{key}"
        if key not in cfg:
            raise ConfigError(f"--set {name}: no such key in the recorded config")
        if isinstance(value, dict) and isinstance(cfg[key], dict):
            _check_override_keys(cfg[key], value, name + ".")


def apply_overrides(cfg: dict[str, Any], overrides: dict[str, Any]) -> dict[str, Any]:
    """The recorded config with ``overrides`` merged in, validated."""
    _check_override_keys(cfg, overrides)
    return complete(deep_merge(cfg, overrides))


@dataclass(frozen=True)
class Tolerances:
    """Per-field tolerances: ``|replayed - recorded| <= atol + rtol * |recorded|``."""

    default: tuple[float, float]
    per_field: dict[str, dict[str, tuple[float, float]]] = field(default_factory=dict)

    def of(self, key: str, name: str) -> tuple[float, float]:
        table = self.per_field.get(key, {})
        return table.get(name, table.get("*", self.default))


def default_tolerance_file() -> Path:
    return data_dir("config") / "regress_tolerances.toml"


def load_tolerances(path: str | Path | None = None) -> Tolerances:
    """Read a tolerance file (format: see ``config/regress_tolerances.toml``)."""
    path = Path(path) if path is not None else default_tolerance_file()
    if not path.is_file():
        raise ConfigError(f"tolerance file not found: {path}")
    try:
        raw = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from exc

    def pair(spec: Any, where: str) -> tuple[float, float]:
        if not isinstance(spec, dict) or not set(spec) <= {"atol", "rtol"}:
            raise ConfigError(f"{path}: {where} must be a table of atol and rtol")
        atol, rtol = float(spec.get("atol", 0.0)), float(spec.get("rtol", 0.0))
        if not (atol >= 0 and rtol >= 0):
            raise ConfigError(f"{path}: {where}: tolerances must be >= 0")
        return atol, rtol

    default = pair(raw.pop("default", {"atol": 1e-9, "rtol": 1e-9}), "[default]")
    per_field: dict[str, dict[str, tuple[float, float]]] = {}
    for key, table in raw.items():
        if not isinstance(table, dict):
            raise ConfigError(f"{path}: [{key!r}] must be a table of fields")
        per_field[key] = {name: pair(spec, f"{key}.{name}") for name, spec in table.items()}
    return Tolerances(default, per_field)


def _absent_keys(base: dict[str, Any], cfg: dict[str, Any], prefix: str = "") -> list[str]:
    out = []
    for key, value in base.items():
        if key not in cfg:
            out.append(prefix + key)
        elif isinstance(value, dict) and isinstance(cfg[key], dict):
            out += _absent_keys(value, cfg[key], f"{prefix}{key}.")
    return out


def _without(cfg: dict[str, Any], dotted: list[str]) -> dict[str, Any]:
    """A copy of ``cfg`` without the ``dotted`` keys (``section.key``)."""
    out = copy.deepcopy(cfg)
    for name in dotted:
        *path, last = name.split(".")
        node = out
        for part in path:
            node = node[part]
        del node[last]
    return out


def recording_config(
    path: str | Path, overrides: dict[str, Any], notes: list[str] | None = None
) -> dict[str, Any]:
    """The recorded config with overrides; ConfigError if absent or not lockstep.

    Keys added to the project's config after the recording was made (which the current
    code may read) take today's defaults for the recorded robot and terrain; every
    recorded value wins. Such keys are listed in ``notes``.
    """
    recorded = recorded_config(path)
    if recorded is None:
        raise ConfigError(f"{path}: no config metadata (not an sbip recording?)")
    try:
        base = resolve(recorded["robot"]["name"], recorded["terrain"]["name"])
    except (ConfigError, KeyError):
        base = {}
    absent = _absent_keys(base, recorded)
    if absent and notes is not None:
        notes.append(f"not in the recorded config, today's defaults used: {', '.join(absent)}")
    # A recorded config was validated when it was recorded: a key today's config lacks was
    # retired since (e.g. sim.realtime_batch_steps), not mistyped.
    retired = _absent_keys(recorded, base) if base else []
    if retired:
        recorded = _without(recorded, retired)
        if notes is not None:
            notes.append(f"retired since the recording, ignored: {', '.join(retired)}")
    cfg = apply_overrides(deep_merge(base, recorded), overrides)
    if cfg["mode"] != "lockstep":
        raise ConfigError(f"{path}: a {cfg['mode']} recording: regress needs lockstep")
    return cfg
