"""What one ``sbip regress`` run found, how each output is compared with the recorded one
(the tolerances applied field by field) and the report it prints."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import Any

from sbip.analysis.compare import FieldDelta, fields_of
from sbip.regress.config import Tolerances


@dataclass
class RegressResult:
    """What one regress run found."""

    file: str
    service: str
    mode: str
    ticks: int = 0
    compared: int = 0
    missing_recorded: list[int] = field(default_factory=list)
    missing_replayed: list[int] = field(default_factory=list)
    input_stamp_mismatches: int = 0
    stopped_at: int | None = None
    stop_reason: str = ""
    notes: list[str] = field(default_factory=list)
    fields: list[FieldDelta] = field(default_factory=list)
    overrides: dict[str, Any] = field(default_factory=dict)
    tolerance_file: str = ""

    @property
    def failures(self) -> list[FieldDelta]:
        return sorted(
            (f for f in self.fields if not f.ok),
            key=lambda f: (f.first_fail_stamp, f.key, f.field),
        )

    @property
    def ok(self) -> bool:
        return (
            not self.failures
            and not self.missing_recorded
            and not self.missing_replayed
            and self.input_stamp_mismatches == 0
            and self.compared > 0
            and self.stopped_at is None
        )

    def as_dict(self) -> dict[str, Any]:
        first = self.failures[0] if self.failures else None
        return {
            "file": self.file,
            "service": self.service,
            "mode": self.mode,
            "ok": self.ok,
            "ticks": self.ticks,
            "compared": self.compared,
            "missing_recorded": self.missing_recorded[:20],
            "n_missing_recorded": len(self.missing_recorded),
            "missing_replayed": self.missing_replayed[:20],
            "n_missing_replayed": len(self.missing_replayed),
            "input_stamp_mismatches": self.input_stamp_mismatches,
            "stopped_at": self.stopped_at,
            "stop_reason": self.stop_reason,
            "notes": self.notes,
            "overrides": self.overrides,
            "tolerance_file": self.tolerance_file,
            "first_failure": first.as_dict() if first else None,
            "failures": [f.as_dict() for f in self.failures],
            "fields": [f.as_dict() for f in self.fields],
        }


class Comparer:
    """FieldDelta per (key, field) with the tolerances applied."""

    def __init__(self, result: RegressResult, tol: Tolerances) -> None:
        self.result = result
        self.tol = tol
        self.stats: dict[tuple[str, str], FieldDelta] = {}

    def add(self, key: str, stamp: int, recorded: dict, replayed: dict) -> None:
        for name in dict.fromkeys([*fields_of(recorded), *fields_of(replayed)]):
            entry = self.stats.get((key, name))
            if entry is None:
                atol, rtol = self.tol.of(key, name)
                entry = FieldDelta(key, name, atol, rtol)
                self.stats[(key, name)] = entry
                self.result.fields.append(entry)
            entry.add(stamp, recorded.get(name), replayed.get(name))


# ---- report ---------------------------------------------------------------------------
def _t(stamp: int | None) -> str:
    return "-" if stamp is None else f"{stamp / 1e9:.3f} s ({stamp} ns)"


def format_result(r: RegressResult) -> str:
    """Human-readable report: one line per field, then the failures."""
    head = (
        f"regress {r.service} ({r.mode}) on {r.file}: {r.ticks} ticks, {r.compared} outputs "
        f"compared"
    )
    if r.overrides:
        head += f", overrides {json.dumps(r.overrides, sort_keys=True)}"
    lines = [head]
    for f in r.fields:
        where = f" at {f.max_stamp / 1e9:.3f} s" if f.max_stamp is not None and f.max_abs else ""
        lines.append(
            f"  {'ok  ' if f.ok else 'FAIL'} {f.key + '.' + f.field:<40} max |err| {f.max_abs:.3g}"
            f"{where}  (atol {f.atol:g}, rtol {f.rtol:g})"
        )
    for note in r.notes:
        lines.append(f"  note: {note}")
    if r.missing_recorded:
        lines.append(
            f"  FAIL {len(r.missing_recorded)} ticks have no recorded output "
            f"(first at {_t(r.missing_recorded[0])})"
        )
    if r.missing_replayed:
        lines.append(
            f"  FAIL {len(r.missing_replayed)} ticks produced no output "
            f"(first at {_t(r.missing_replayed[0])})"
        )
    if r.input_stamp_mismatches:
        lines.append(
            f"  FAIL {r.input_stamp_mismatches} outputs whose header.input_stamp is not the tick's"
        )
    if r.stopped_at is not None:
        lines.append(f"  FAIL stopped at {_t(r.stopped_at)}: {r.stop_reason}")
    if r.compared == 0:
        lines.append("  FAIL nothing was compared")
    for f in r.failures:
        lines.append(
            f"MISMATCH {f.key} field {f.field}: first diverging stamp {_t(f.first_fail_stamp)}, "
            f"largest error {f.max_abs:.6g} at {_t(f.max_stamp)}, {f.failed} of "
            f"{f.messages} messages outside atol {f.atol:g} + rtol {f.rtol:g}"
        )
    lines.append("OK" if r.ok else "FAILED")
    return "\n".join(lines)
