"""Reading recordings: the one place that opens, validates and streams an MCAP file.

The rules every command that reads a recording applies (kpi, compare, info, replay,
regress, recover, experiment):

- a missing file, a file too short to hold the MCAP magic, a file that does not start with
  it (text, random bytes) or whose records cannot be parsed (a bad length, a chunk whose
  CRC does not match) is a :class:`RecordingError`: one line, exit 2;
- a file that starts as MCAP but has no footer (the recorder was killed, or the file was
  cut) is *truncated*: readable up to its last complete chunk, named as such
  (:class:`TruncatedRecordingError`, "ends at 5.09 s, truncated") and exit 3 unless the
  command was given ``--allow-truncated``.

Library readers (:func:`read_messages`) stay lenient about the cut, so a recording being
written or cut by a crash can still be read up to it; commands call
:func:`open_recording` first.
"""

from __future__ import annotations

import argparse
import json
import struct
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zstandard
from mcap.exceptions import EndOfFile, McapError
from mcap.reader import NonSeekingReader, make_reader
from mcap.records import Metadata
from mcap.stream_reader import CRCValidationError, StreamReader

from sbip.runtime.messages import decode, type_for_key

MCAP_MAGIC = b"\x89MCAP0\r\n"
EXIT_BAD_RECORDING = 2
EXIT_TRUNCATED = 3
# What a damaged record raises inside the mcap reader (besides its own McapError).
_DAMAGED = (McapError, CRCValidationError, KeyError, zstandard.ZstdError)


class RecordingError(ValueError):
    """Not a readable recording: missing, too short, not MCAP, or corrupt (exit 2)."""

    exit_code = EXIT_BAD_RECORDING


class TruncatedRecordingError(RecordingError):
    """A recording without its footer, refused unless truncated files are allowed (exit 3)."""

    exit_code = EXIT_TRUNCATED

    def __init__(self, path: Path, end_s: float | None) -> None:
        self.path, self.end_s = path, end_s
        where = f"ends at {end_s:.2f} s" if end_s is not None else "holds no message"
        super().__init__(
            f"{path} {where}, truncated (no footer: the recorder was killed or the file was "
            "cut); --allow-truncated uses what it holds, 'sbip recover' makes it whole"
        )


def is_sim_stamped(key: str) -> bool:
    """True for keys stamped with sim (robot) time; status keys carry wall time."""
    return not key.endswith("/status") and not key.startswith("alive/")


@dataclass(frozen=True)
class Recorded:
    """One recorded message: key (relative), payload, log time [ns wall], stamp [ns]."""

    key: str
    payload: bytes
    log_time: int
    stamp: int

    def decode(self) -> dict[str, Any]:
        return decode(type_for_key(self.key), self.payload)


def _opening(path: str | Path) -> tuple[Path, bool]:
    """The path, and whether the file ends with the MCAP magic (closed: footer written).

    Raises:
        RecordingError: missing, too short, or not starting with the MCAP magic.
    """
    path = Path(path)
    if not path.is_file():
        raise RecordingError(f"recording not found: {path}")
    size = path.stat().st_size
    with path.open("rb") as f:
        head = f.read(len(MCAP_MAGIC))
        if size < len(MCAP_MAGIC):
            raise RecordingError(f"{path} is {size} bytes: too short to be an MCAP recording")
        if head != MCAP_MAGIC:
            raise RecordingError(f"{path} is not an MCAP recording (no MCAP magic at its start)")
        if size < 2 * len(MCAP_MAGIC):
            return path, False
        f.seek(-len(MCAP_MAGIC), 2)
        return path, f.read(len(MCAP_MAGIC)) == MCAP_MAGIC


def iter_records(path: str | Path) -> Iterator[tuple[Any, Any, Any]]:
    """``(schema, channel, message)`` mcap records of every message in file order, chunk
    CRCs checked (what :func:`read_messages` and ``sbip info`` read).

    A file without footer (cut off by a crash, or still being written) is read up to its
    last complete chunk; a damaged record (bad length, CRC mismatch) raises.

    Raises:
        RecordingError: not a recording, or corrupt before its end.
    """
    path, closed = _opening(path)
    with path.open("rb") as f:
        reader = NonSeekingReader(f, validate_crcs=True)
        try:
            yield from reader.iter_messages(log_time_order=False)
        except (EndOfFile, EOFError, struct.error):  # struct: a cut in a fixed-size field
            if closed:
                raise RecordingError(f"{path} is corrupt: a record runs past its end") from None
            return  # the cut of a truncated file: everything before it is intact
        except _DAMAGED as exc:
            raise RecordingError(f"{path} is corrupt: {exc or type(exc).__name__}") from None


def read_messages(path: str | Path, keys: set[str] | None = None) -> Iterator[Recorded]:
    """Every message of a recording (of ``keys`` if given) in file order; the rules of
    :func:`iter_records` (lenient about a cut, raises RecordingError on damage)."""
    for _, channel, message in iter_records(path):
        if keys is None or channel.topic in keys:
            yield Recorded(channel.topic, message.data, message.log_time, message.publish_time)


@dataclass(frozen=True)
class RecordingStatus:
    """What opening a recording found: closed (footer and summary) or truncated, and for a
    truncated one the robot time [s] of its last sim-stamped message."""

    path: Path
    closed: bool
    end_s: float | None = None


def check_recording(path: str | Path) -> RecordingStatus:
    """Validate a recording: a closed file's summary must parse; a truncated file is read
    up to its cut to find where it ends.

    Raises:
        RecordingError: not a recording, or corrupt.
    """
    path, closed = _opening(path)
    if closed:
        try:
            with path.open("rb") as f:
                if make_reader(f).get_summary() is None:
                    raise RecordingError(f"{path} is corrupt: it ends like MCAP but has no summary")
        except (*_DAMAGED, struct.error) as exc:
            raise RecordingError(f"{path} is corrupt: its summary cannot be read ({exc})") from None
        return RecordingStatus(path, True)
    stamps = [m.stamp for m in read_messages(path) if is_sim_stamped(m.key)]
    return RecordingStatus(path, False, max(stamps) / 1e9 if stamps else None)


def open_recording(
    path: str | Path, allow_truncated: bool = False, prog: str | None = None
) -> RecordingStatus:
    """:func:`check_recording`, refusing a truncated file unless ``allow_truncated``; with
    ``prog``, an allowed truncated file is named on stderr (one line).

    Raises:
        RecordingError: see :func:`check_recording`.
        TruncatedRecordingError: truncated and not allowed.
    """
    status = check_recording(path)
    if not status.closed:
        if not allow_truncated:
            raise TruncatedRecordingError(status.path, status.end_s)
        if prog:
            end = f"ends at {status.end_s:.2f} s" if status.end_s is not None else "is empty"
            print(
                f"{prog}: warning: {status.path} {end}, truncated: using what it holds",
                file=sys.stderr,
            )
    return status


def add_allow_truncated(parser: argparse.ArgumentParser) -> None:
    """The ``--allow-truncated`` flag of the commands that read recordings."""
    parser.add_argument(
        "--allow-truncated",
        action="store_true",
        help="read a recording without footer (cut by a crash) up to its last complete "
        "chunk instead of refusing it (exit 3)",
    )


def recording_exit(prog: str, exc: RecordingError) -> int:
    """Print the one-line reason and return the exit code (2 bad file, 3 truncated)."""
    print(f"{prog}: {exc}", file=sys.stderr)
    return exc.exit_code


def read_metadata(path: str | Path) -> dict[str, dict[str, str]]:
    """The metadata records (config, recording counts) of a recording."""
    out: dict[str, dict[str, str]] = {}
    with Path(path).open("rb") as f:
        try:
            for record in StreamReader(f).records:
                if isinstance(record, Metadata):
                    out[record.name] = dict(record.metadata)
        except (McapError, EOFError):
            pass  # truncated file: the metadata written before the cut is returned
    return out


def recorded_config(path: str | Path) -> dict[str, Any] | None:
    """The resolved configuration the run was started with, if recorded."""
    meta = read_metadata(path).get("config")
    return json.loads(meta["json"]) if meta else None
