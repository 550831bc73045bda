"""Generate ``docs/configuration.md`` from ``sbip.config.schema``.

``python -m sbip.docs.configuration`` writes it; ``python -m sbip.docs.configuration --check`` exits 1
when the file is stale (a test runs the check).
"""

from __future__ import annotations

import argparse
import sys
import typing
from pathlib import Path
from typing import Any

import msgspec

from sbip.config.layers import _read_toml, robot_names
from sbip.config.schema import Config, Section
from sbip.docs.generated import write_or_check
from sbip.paths import data_dir

DOC = Path(__file__).resolve().parents[3] / "docs" / "configuration.md"

_INTRO = """# Configuration reference

Generated from `src/sbip/config/schema.py` by `python -m sbip.docs.configuration` (a test fails
when this file is stale). A run's configuration is layered (`sbip.config.layers.resolve`):
the defaults below, `config/stack.toml` (the stack: mode, rates, latencies, timeouts,
bus, security, the operator's command), the robot file `config/robots/<robot>.toml`, the
terrain preset `config/terrains/presets.toml`, the user's `--config FILE`, then
command-line flags. The merged result is validated once: a key that is not listed here is
refused with the nearest valid one suggested (`unknown config key planner.knd; did you
mean planner.kind?`), a value outside its range or choices is refused with the key named.
Every recording carries the resolved configuration (MCAP metadata `config`).

A key whose default is "stack.toml", "robot file" or "preset" has no default in code: the
file named sets it.
"""


def _strip(tp: Any) -> tuple[Any, list[msgspec.Meta]]:
    metas: list[msgspec.Meta] = []
    while typing.get_origin(tp) is typing.Annotated:
        args = typing.get_args(tp)
        tp = args[0]
        metas.extend(m for m in args[1:] if isinstance(m, msgspec.Meta))
    return tp, metas


def _type_name(tp: Any) -> str:
    tp, metas = _strip(tp)
    if typing.get_origin(tp) is typing.Literal:
        name = " \\| ".join(f'"{a}"' for a in typing.get_args(tp))
    elif typing.get_origin(tp) in (list, dict):
        args = ", ".join(_type_name(a) for a in typing.get_args(tp))
        name = f"{typing.get_origin(tp).__name__}[{args}]"
    else:
        name = getattr(tp, "__name__", str(tp))
    bounds = []
    for meta in metas:
        for attr, sign in (("gt", ">"), ("ge", ">="), ("lt", "<"), ("le", "<=")):
            value = getattr(meta, attr)
            if value is not None:
                bounds.append(f"{sign} {value}")
        if meta.min_length is not None and meta.min_length == meta.max_length:
            bounds.append(f"length {meta.min_length}")
    return name + (f" ({', '.join(bounds)})" if bounds else "")


def _description(tp: Any) -> str:
    _, metas = _strip(tp)
    return " ".join(m.description for m in metas if m.description)


def _value(value: Any) -> str:
    if isinstance(value, str):
        return f'`"{value}"`'
    if isinstance(value, bool):
        return f"`{str(value).lower()}`"
    if isinstance(value, dict) and not value:
        return "`{}`"
    return f"`{value}`"


def _source(section: str, key: str, stack: dict[str, Any], robots: dict[str, Any]) -> str:
    if section == "terrain":
        return "preset" if key != "name" else "preset name"
    table = stack if section == "" else stack.get(section, {})
    if key in table:
        return f"stack.toml: {_value(table[key])}"
    per_robot = [
        f"{name}: {_value(cfg[section][key])}"
        for name, cfg in robots.items()
        if key in cfg.get(section, {})
    ]
    return "robot file (" + ", ".join(per_robot) + ")" if per_robot else "required"


def _rows(model: type, section: str, stack: dict, robots: dict) -> list[str]:
    rows = []
    for field in msgspec.structs.fields(model):
        tp, _ = _strip(field.type)
        if isinstance(tp, type) and issubclass(tp, Section):
            continue
        if field.default is not msgspec.NODEFAULT:
            default = _value(field.default)
        elif field.default_factory is not msgspec.NODEFAULT:
            default = _value(field.default_factory())
        else:
            default = _source(section, field.name, stack, robots)
        overrides = [
            f"{name}: {_value(cfg[section][field.name])}"
            for name, cfg in robots.items()
            if section
            and field.default is not msgspec.NODEFAULT
            and field.name in cfg.get(section, {})
        ]
        if overrides:
            default += " (robot file: " + ", ".join(overrides) + ")"
        text = _description(field.type).replace("|", "\\|")
        rows.append(f"| `{field.name}` | {_type_name(field.type)} | {default} | {text} |")
    return rows


def render() -> str:
    """The text of docs/configuration.md."""
    stack = _read_toml(data_dir("config") / "stack.toml")
    robots = {
        name: _read_toml(data_dir("config") / "robots" / f"{name}.toml") for name in robot_names()
    }
    out = [_INTRO]
    header = ["| key | type | default | meaning |", "|---|---|---|---|"]
    out += ["## Top level", "", *header, *_rows(Config, "", stack, robots), ""]
    for field in msgspec.structs.fields(Config):
        tp, _ = _strip(field.type)
        if not (isinstance(tp, type) and issubclass(tp, Section)):
            continue
        out += [f"## [{field.name}]", ""]
        doc = (tp.__doc__ or "").strip()
        if doc and doc != Section.__doc__:
            out += [doc, ""]
        out += [*header, *_rows(tp, field.name, stack, robots), ""]
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="exit 1 if the file is stale")
    args = parser.parse_args(argv)
    return write_or_check({DOC: render()}, "python -m sbip.docs.configuration", args.check)


if __name__ == "__main__":
    sys.exit(main())
