"""``sbip compare A.mcap B.mcap``: two recordings side by side.

Per key: message counts in each file. Per field of every sim-stamped key (everything but
``*/status``, whose stamps are wall time): the largest and the mean absolute difference
over the messages whose stamps both files hold (booleans count as 0/1, a string that
differs or a shape that differs counts as an infinite difference). Then the KPIs of each
(``sbip.analysis.kpi_mcap.kpis_from_mcap``) and their differences.

The field statistics (``FieldDelta``, ``field_delta``) are shared with ``sbip regress``.

Example:
    sbip compare tests/golden/anymal_soft.mcap runs/anymal_soft_new.mcap --json
"""

from __future__ import annotations

import argparse
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sbip.recording.mcap_io import (
    RecordingError,
    add_allow_truncated,
    is_sim_stamped,
    open_recording,
    read_messages,
    recording_exit,
)
from sbip.runtime.messages import MessageError, decode, type_for_key

_EMPTY = np.zeros(0)


def _as_values(value: Any) -> np.ndarray | str | None:
    if value is None or isinstance(value, str):
        return value
    if isinstance(value, dict):
        return json.dumps(value, sort_keys=True, default=str)
    return np.asarray(value, dtype=float)


def field_delta(ref: Any, new: Any) -> tuple[np.ndarray, np.ndarray]:
    """Element-wise ``|new - ref|`` and ``|ref|`` of one field, flattened.

    Booleans count as 0/1. Two Nones give empty arrays; a None against a value, a differing
    string or differing shapes give one infinite difference.
    """
    a, b = _as_values(ref), _as_values(new)
    if a is None and b is None:
        return _EMPTY, _EMPTY
    if isinstance(a, str) or isinstance(b, str):
        return np.array([0.0 if a == b else math.inf]), np.zeros(1)
    if a is None or b is None or a.shape != b.shape:
        return np.array([math.inf]), np.zeros(1)
    return np.abs(b - a).ravel(), np.abs(a).ravel()


@dataclass
class FieldDelta:
    """Running statistics of one field's differences over aligned messages.

    With a tolerance (``atol``, ``rtol``) a message fails when any element has
    ``|new - ref| > atol + rtol * |ref|``; the first failing stamp is kept.
    """

    key: str
    field: str
    atol: float | None = None
    rtol: float = 0.0
    messages: int = 0
    elements: int = 0
    sum_abs: float = 0.0
    max_abs: float = 0.0
    max_stamp: int | None = None
    failed: int = 0
    first_fail_stamp: int | None = None
    first_fail_error: float | None = None

    def add(self, stamp: int, ref: Any, new: Any) -> None:
        diff, scale = field_delta(ref, new)
        self.messages += 1
        if diff.size == 0:
            return
        self.elements += diff.size
        self.sum_abs += float(diff.sum())
        worst = float(diff.max())
        if worst > self.max_abs or self.max_stamp is None:
            self.max_abs, self.max_stamp = worst, stamp
        if self.atol is not None and np.any(diff > self.atol + self.rtol * scale):
            self.failed += 1
            if self.first_fail_stamp is None:
                self.first_fail_stamp, self.first_fail_error = stamp, worst

    @property
    def mean_abs(self) -> float:
        return self.sum_abs / self.elements if self.elements else 0.0

    @property
    def ok(self) -> bool:
        return self.failed == 0

    def as_dict(self) -> dict[str, Any]:
        out = {
            "key": self.key,
            "field": self.field,
            "messages": self.messages,
            "max_abs": _finite(self.max_abs),
            "mean_abs": _finite(self.mean_abs),
            "max_stamp": self.max_stamp,
        }
        if self.atol is not None:
            out.update(
                atol=self.atol,
                rtol=self.rtol,
                failed=self.failed,
                first_fail_stamp=self.first_fail_stamp,
                first_fail_error=_finite(self.first_fail_error),
                ok=self.ok,
            )
        return out


def _finite(x: float | None) -> float | str | None:
    """JSON-safe number: infinities (a shape or string mismatch) become ``"inf"``."""
    if x is None or math.isfinite(x):
        return x
    return "inf"


def fields_of(msg: dict[str, Any]) -> list[str]:
    """The data fields of a decoded message (everything but the header)."""
    return [k for k in msg if k != "header"]


def load_by_stamp(path: str | Path) -> tuple[dict[str, int], dict[str, dict[int, bytes]]]:
    """Per-key message counts, and the payloads of the sim-stamped keys by stamp."""
    counts: dict[str, int] = {}
    by_stamp: dict[str, dict[int, bytes]] = {}
    for rec in read_messages(path):
        counts[rec.key] = counts.get(rec.key, 0) + 1
        if is_sim_stamped(rec.key):
            by_stamp.setdefault(rec.key, {})[rec.stamp] = rec.payload
    return counts, by_stamp


def compare_recordings(path_a: str | Path, path_b: str | Path, kpis: bool = True) -> dict:
    """Counts, per-field deltas on common stamps (B - A) and KPIs of two recordings."""
    counts_a, msgs_a = load_by_stamp(path_a)
    counts_b, msgs_b = load_by_stamp(path_b)
    keys = sorted(set(counts_a) | set(counts_b))
    report: dict[str, Any] = {
        "a": str(path_a),
        "b": str(path_b),
        "counts": {k: {"a": counts_a.get(k, 0), "b": counts_b.get(k, 0)} for k in keys},
        "keys": {},
        "fields": [],
    }
    for key in keys:
        if key not in msgs_a or key not in msgs_b:
            continue
        common = sorted(set(msgs_a[key]) & set(msgs_b[key]))
        report["keys"][key] = {
            "common_stamps": len(common),
            "only_a": len(msgs_a[key]) - len(common),
            "only_b": len(msgs_b[key]) - len(common),
        }
        stats: dict[str, FieldDelta] = {}
        msg_type = type_for_key(key)
        bad = 0
        for stamp in common:
            try:
                a = decode(msg_type, msgs_a[key][stamp])
                b = decode(msg_type, msgs_b[key][stamp])
            except MessageError:
                bad += 1
                continue
            for name in dict.fromkeys([*fields_of(a), *fields_of(b)]):
                entry = stats.setdefault(name, FieldDelta(key, name))
                entry.add(stamp, a.get(name), b.get(name))
        report["keys"][key]["undecodable"] = bad
        report["fields"] += [s.as_dict() for s in stats.values()]
    report["identical"] = (
        all(c["a"] == c["b"] for k, c in report["counts"].items() if is_sim_stamped(k))
        and all(
            k["only_a"] == k["only_b"] == k["undecodable"] == 0 for k in report["keys"].values()
        )
        and all(f["max_abs"] == 0.0 for f in report["fields"])
    )
    if kpis:
        report["kpis"] = kpi_table(path_a, path_b)
    return report


def kpi_table(path_a: str | Path, path_b: str | Path) -> dict[str, dict[str, Any]]:
    """KPIs of both recordings and B - A for the numeric ones."""
    from sbip.analysis.kpi_mcap import kpis_from_mcap

    out: dict[str, dict[str, Any]] = {}
    results = []
    for path in (path_a, path_b):
        try:
            results.append(kpis_from_mcap(path))
        except RecordingError:
            raise
        except ValueError as exc:  # e.g. no robot/state: not a stack recording
            results.append({"error": str(exc)})
    ka, kb = results
    for name in dict.fromkeys([*ka, *kb]):
        a, b = ka.get(name), kb.get(name)
        row: dict[str, Any] = {"a": _json_value(a), "b": _json_value(b)}
        if _is_number(a) and _is_number(b):
            row["b_minus_a"] = _json_value(b - a)
        out[name] = row
    return out


def _is_number(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def _json_value(x: Any) -> Any:
    if isinstance(x, float) and not math.isfinite(x):
        return None if math.isnan(x) else ("inf" if x > 0 else "-inf")
    return x


def _fmt(x: Any) -> str:
    if x is None:
        return "-"
    if _is_number(x):
        return f"{x:.6g}"
    return str(x)


def format_report(r: dict[str, Any]) -> str:
    """Human-readable comparison."""
    lines = [f"A: {r['a']}", f"B: {r['b']}", "", "messages per key:"]
    lines.append(f"  {'key':<22} {'A':>7} {'B':>7}  common  only A  only B")
    for key, c in r["counts"].items():
        k = r["keys"].get(key)
        extra = (
            f"  {k['common_stamps']:>6}  {k['only_a']:>6}  {k['only_b']:>6}"
            if k
            else ("   (wall-stamped)" if not is_sim_stamped(key) else "")
        )
        flag = "" if c["a"] == c["b"] else "  <- differs"
        lines.append(f"  {key:<22} {c['a']:>7} {c['b']:>7}{extra}{flag}")
    lines += ["", "field deltas |B - A| on common stamps:"]
    lines.append(f"  {'key.field':<42} {'max':>11} {'mean':>11}  at stamp [s]")
    for f in r["fields"]:
        at = f"{f['max_stamp'] / 1e9:.3f}" if f["max_stamp"] is not None else "-"
        lines.append(
            f"  {f['key'] + '.' + f['field']:<42} {_fmt(f['max_abs']):>11} "
            f"{_fmt(f['mean_abs']):>11}  {at}"
        )
    if "kpis" in r:
        lines += ["", "KPIs:", f"  {'name':<22} {'A':>12} {'B':>12} {'B - A':>12}"]
        for name, row in r["kpis"].items():
            lines.append(
                f"  {name:<22} {_fmt(row['a']):>12} {_fmt(row['b']):>12} "
                f"{_fmt(row.get('b_minus_a')):>12}"
            )
    lines += ["", "identical" if r["identical"] else "recordings differ"]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """``sbip compare A B [--json] [--no-kpi]``: exit 0 identical, 1 the recordings differ,
    2 a bad file, 3 a truncated one."""
    p = argparse.ArgumentParser(
        prog="sbip compare",
        description="Align two recordings by stamp: per-key counts, per-field max/mean "
        "deltas on common stamps, KPIs side by side.",
        epilog="example: sbip compare tests/golden/anymal_soft.mcap run.mcap --json",
    )
    p.add_argument("a", help="reference recording (A)")
    p.add_argument("b", help="recording to compare (B)")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.add_argument("--no-kpi", action="store_true", help="skip the KPIs")
    add_allow_truncated(p)
    args = p.parse_args(argv)
    try:
        for path in (args.a, args.b):
            open_recording(path, args.allow_truncated, prog="sbip compare")
        report = compare_recordings(args.a, args.b, kpis=not args.no_kpi)
    except RecordingError as exc:
        return recording_exit("sbip compare", exc)
    print(json.dumps(report, sort_keys=True) if args.json else format_report(report))
    return 0 if report["identical"] else 1
