"""Reading recordings: messages in log order, decoded on demand, cut-off files included."""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader
from mcap.records import Metadata
from mcap.stream_reader import StreamReader

from sbip.messages import decode, type_for_key


@dataclass(frozen=True)
class Recorded:
    """One recorded message: key (relative), payload, log time [ns wall], stamp [ns]."""

    key: str
    payload: bytes
    log_time: int
    stamp: int

    def decode(self) -> dict[str, Any]:
        return decode(type_for_key(self.key), self.payload)


def read_messages(path: str | Path, keys: set[str] | None = None) -> Iterator[Recorded]:
    """Every message of a recording in file order; a file cut off by a crash is read up
    to its last complete chunk (the truncated tail is ignored)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"recording not found: {path}")
    with path.open("rb") as f:
        reader = NonSeekingReader(f)
        try:
            for _, channel, message in reader.iter_messages(log_time_order=False):
                if keys is None or channel.topic in keys:
                    yield Recorded(
                        channel.topic, message.data, message.log_time, message.publish_time
                    )
        except (McapError, EOFError):
            return  # truncated at a crash: everything before is intact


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
