"""A run's recording segments: a restarted recorder writes run.1.mcap, run.2.mcap, ...;
what ``sbip up`` reports about them at the end (the gaps between segments, the messages
the recorder's count check found missing)."""

from __future__ import annotations

import json
import os
from pathlib import Path


def segment_path(record: str | Path, index: int) -> Path:
    """The file of recording segment ``index``: run.mcap, run.1.mcap, run.2.mcap, ..."""
    record = Path(record)
    return record if index == 0 else record.with_name(f"{record.stem}.{index}{record.suffix}")


def missed_messages(path: Path) -> list[str]:
    """The recorder's count check (metadata ``recording.gaps``): per key, recorded vs what
    its publishers counted; empty when nothing is missing or the file has no summary."""
    from sbip.recording.mcap_io import read_metadata

    if not path.is_file():
        return []
    raw = read_metadata(path).get("recording", {}).get("gaps")
    return list(json.loads(raw)) if raw else []


def recording_gaps(segments: list[Path]) -> list[str]:
    """Mend cut segments in place (``sbip recover``) and describe the gap between each
    segment and the next (wall time between their last and first recorded messages)."""
    from sbip.recording.mcap_io import read_messages
    from sbip.recording.mcap_recover import recover

    spans = []
    for path in segments:
        times = [m.log_time for m in read_messages(path)] if path.is_file() else []
        spans.append((min(times), max(times)) if times else None)
        if path.is_file() and path != segments[-1]:
            mended = path.with_name(path.name + ".recovering")
            recover(path, mended)
            os.replace(mended, path)
    gaps = []
    for i in range(len(segments) - 1):
        prev, nxt, a, b = spans[i], spans[i + 1], segments[i], segments[i + 1]
        if prev is not None and nxt is not None:
            gaps.append(f"{(nxt[0] - prev[1]) / 1e6:.0f} ms between {a.name} and {b.name}")
        else:
            gaps.append(f"between {a.name} and {b.name} (a segment is empty)")
    return gaps
