"""Figures in a document from a JSON file the code wrote: template blocks in Markdown.

A block is a template in an HTML comment (invisible when rendered) followed by its
expansion, which ``tools/make_results.py`` writes and ``--check`` compares::

    <!-- figures from results/bench/wbc_compare.json
    | case | tick CPU p50 before -> after [us] |
    |---|---|
    @each c in cases ~ (.*) ref: | $c | {cases[$c ref].tick_cpu.p50_us:.0f} -> {cases[$c new].tick_cpu.p50_us:.0f} |
    Measured on {@context}.
    -->
    ...the expansion...
    <!-- figures: end -->

Template lines are text with fields in braces (``{{`` and ``}}`` for literal braces):

- ``{PATH}`` or ``{PATH:SPEC}``: the value at PATH in the file, formatted by the Python
  format SPEC; PATH is keys joined by ``.`` or in brackets (``cases[soft/trot ref]``,
  ``context.load_start[0]``). A missing or non-finite value is ``n/a``.
- ``{A % B:SPEC}``: the relative change from A to B in percent, ``100 (B - A) / A``;
  ``{A / B:SPEC}``: the ratio.
- ``{@context}``: the file's machine, load, date and commit (:func:`context_line`).
- A ``[*]`` in PATH takes every key (or item) there: the field is then the range of the
  values, ``1.74-1.87`` (one value if they all format alike).

A line ``@each VAR in PATH: LINE`` repeats LINE for each key of the object (or index of
the list) at PATH, with ``$VAR`` replaced by it; ``@each VAR in PATH ~ REGEX: LINE`` only
for the keys REGEX matches in full, ``$VAR`` being its first group. A line ``@require PATH
OP NUMBER`` (OP one of ``<= < >= > ==``) writes nothing and fails the generator unless
every value at PATH satisfies it: a claim of the prose beside it ("met in every case").
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path
from typing import Any

from sbip.bench.context import context_line

BEGIN = re.compile(r"<!-- figures from (\S+)\n(.*?)\n-->\n", re.S)
END = "<!-- figures: end -->"
_FIELD = re.compile(r"\{\{|\}\}|\{([^{}]*)\}")
_EACH = re.compile(r"@each (\w+) in (\S+?)(?: ~ (.+?))?: (.*)")
_SEGMENT = re.compile(r"\.?([A-Za-z_][\w-]*)|\[([^\]]*)\]")
_REQUIRE = re.compile(r"@require (.+?) (<=|<|>=|>|==) (\S+)")  # a key may hold spaces
_OPS = {
    "<=": lambda a, b: a <= b,
    "<": lambda a, b: a < b,
    ">=": lambda a, b: a >= b,
    ">": lambda a, b: a > b,
    "==": lambda a, b: a == b,
}


class _Many(list):
    """The values a ``[*]`` path gathered (one per key)."""


def lookup(data: Any, path: str) -> Any:
    """The value at ``path`` (``a.b[c d][0]``, ``cases[*].ratio``) in ``data``; KeyError
    names the part missing. A ``[*]`` makes the result a list of values, one per key."""
    values, pos, many = [data], 0, False
    while pos < len(path):
        m = _SEGMENT.match(path, pos)
        if m is None or m.end() == pos:
            raise KeyError(f"bad path {path!r} at {path[pos:]!r}")
        key = m.group(1) if m.group(1) is not None else m.group(2)
        pos = m.end()
        if key == "*" and m.group(2) is not None:
            many = True
            values = [v for value in values for v in _children(value, path)]
        else:
            values = [_child(value, key, path) for value in values]
    return _Many(values) if many else values[0]


def _children(value: Any, path: str) -> list[Any]:
    if isinstance(value, list):
        return list(value)
    if isinstance(value, dict):
        return list(value.values())
    raise KeyError(f"{path!r}: [*] of a {type(value).__name__}")


def _child(value: Any, key: str, path: str) -> Any:
    if isinstance(value, list):
        if not key.isdigit() or int(key) >= len(value):
            raise KeyError(f"{path!r}: no item {key!r}")
        return value[int(key)]
    if isinstance(value, dict) and key in value:
        return value[key]
    raise KeyError(f"{path!r}: no key {key!r}")


def _number(value: Any, path: str) -> float:
    if not isinstance(value, int | float) or isinstance(value, bool):
        raise KeyError(f"{path!r} is not a number: {value!r}")
    return float(value)


def _format(value: Any, spec: str) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "n/a"
    return format(value, spec)


def field(data: Any, text: str) -> str:
    """The expansion of one field ``PATH[:SPEC]``, ``A % B``, ``A / B`` or ``@context``."""
    expr, _, spec = text.partition(":")
    expr = expr.strip()
    if expr == "@context":
        return context_line(lookup(data, "context"))
    for op in (" % ", " / "):
        if op in expr:
            a_path, b_path = (p.strip() for p in expr.split(op))
            a, b = _number(lookup(data, a_path), a_path), _number(lookup(data, b_path), b_path)
            if a == 0 or not (math.isfinite(a) and math.isfinite(b)):
                return "n/a"
            return _format(100.0 * (b - a) / a if op == " % " else a / b if b else math.nan, spec)
    value = lookup(data, expr)
    if not isinstance(value, _Many):
        return _format(value, spec)
    if not value:
        raise KeyError(f"{expr!r} matches nothing")
    nums = sorted(_number(v, expr) for v in value)
    low, high = _format(nums[0], spec), _format(nums[-1], spec)
    return low if low == high else f"{low}-{high}"


def require(data: Any, line: str) -> None:
    """Check one ``@require PATH OP NUMBER`` line; ValueError says which value fails it."""
    m = _REQUIRE.fullmatch(line)
    if m is None:
        raise ValueError(f"want @require PATH OP NUMBER: {line!r}")
    path, op, bound = m.groups()
    value = lookup(data, path)
    for v in value if isinstance(value, _Many) else [value]:
        if not _OPS[op](_number(v, path), float(bound)):
            raise ValueError(f"{line!r} is false: {path} = {v}")


def _line(data: Any, line: str) -> str:
    def one(m: re.Match[str]) -> str:
        if m.group(0) in ("{{", "}}"):
            return m.group(0)[0]
        return field(data, m.group(1))

    return _FIELD.sub(one, line)


def render(data: Any, template: str) -> str:
    """The text of ``template`` (the lines of one block) with ``data``'s figures."""
    out = []
    for line in template.splitlines():
        if line.startswith("@require "):
            require(data, line)
            continue
        each = _EACH.fullmatch(line)
        if not each:
            out.append(_line(data, line))
            continue
        var, path, pattern, body = each.groups()
        items = lookup(data, path)
        keys = [str(i) for i in range(len(items))] if isinstance(items, list) else list(items)
        for key in keys:
            if pattern:
                m = re.fullmatch(pattern, key)
                if m is None:
                    continue
                key = m.group(1) if m.groups() else key
            out.append(_line(data, body.replace(f"${var}", key)))
    return "\n".join(out)


def expand(text: str, root: Path, where: str = "") -> str:
    """``text`` with every block's expansion made anew from its file (relative to ``root``).

    ValueError names the document (``where``), the file and the field that failed."""
    out, pos = [], 0
    for m in BEGIN.finditer(text):
        if m.start() < pos:
            continue
        source, template = m.group(1), m.group(2)
        end = text.find(END, m.end())
        if end < 0:
            raise ValueError(f"{where}: block from {source} has no {END!r}")
        path = root / source
        if not path.is_file():
            raise ValueError(f"{where}: no {source} (a block's source)")
        try:
            body = render(json.loads(path.read_text()), template)
        except (KeyError, ValueError, TypeError) as exc:
            raise ValueError(f"{where}: block from {source}: {exc}") from None
        out += [text[pos : m.end()], body, "\n"]
        pos = end
    out.append(text[pos:])
    return "".join(out)


def has_blocks(text: str) -> bool:
    return BEGIN.search(text) is not None
