"""``sbip recover IN OUT``: rewrite a recording cut off by a crash into a complete MCAP file.

A recorder killed mid-run leaves a file without summary, indexes or footer: the standard
indexed reader (``mcap.reader.make_reader(...).iter_messages()``) refuses it, only a
streaming read in file order works. ``recover`` streams every complete record up to the
cut (schemas, channels, messages, metadata; the half-written chunk at the tail is dropped)
and writes them into a new file with summary and indexes, like ``mcap recover``.
"""

from __future__ import annotations

import argparse
import struct
import sys
from dataclasses import dataclass
from pathlib import Path

import zstandard
from mcap.exceptions import EndOfFile, McapError
from mcap.records import Channel, Message, Metadata, Schema
from mcap.stream_reader import CRCValidationError, StreamReader
from mcap.writer import CompressionType, Writer

from sbip.recording.mcap_io import RecordingError, check_recording


@dataclass
class Recovered:
    """What a recovery kept: messages, channels, metadata records, and whether the input
    ended cleanly (False: it was cut and its tail dropped)."""

    messages: int = 0
    channels: int = 0
    metadata: int = 0
    complete: bool = True


def recover(src: str | Path, dst: str | Path) -> Recovered:
    """Copy every complete record of ``src`` into a new, indexed MCAP file ``dst``.

    Raises:
        RecordingError: ``src`` is missing, not an MCAP file, or corrupt (a cut is fine).
        ValueError: ``dst`` is ``src``.
    """
    src, dst = Path(src), Path(dst)
    if dst.resolve() == src.resolve():
        raise ValueError("recover writes a new file: OUT must differ from IN")
    # The shared rules: missing, tiny, non-MCAP and corrupt inputs are refused; a
    # truncated one is what recover is for.
    check_recording(src)
    out = Recovered()
    schema_ids: dict[int, int] = {}
    channel_ids: dict[int, int] = {}
    dst.parent.mkdir(parents=True, exist_ok=True)
    damage = None
    with src.open("rb") as f, dst.open("wb") as g:
        writer = Writer(g, compression=CompressionType.ZSTD)
        writer.start(profile="", library="sbip-recover")
        try:
            for record in StreamReader(f, skip_magic=False, validate_crcs=True).records:
                if isinstance(record, Schema):
                    if record.id not in schema_ids:
                        schema_ids[record.id] = writer.register_schema(
                            record.name, record.encoding, record.data
                        )
                elif isinstance(record, Channel):
                    if record.id not in channel_ids:
                        channel_ids[record.id] = writer.register_channel(
                            record.topic,
                            record.message_encoding,
                            schema_ids.get(record.schema_id, 0),
                            dict(record.metadata),
                        )
                        out.channels += 1
                elif isinstance(record, Message):
                    writer.add_message(
                        channel_ids[record.channel_id],
                        record.log_time,
                        record.data,
                        record.publish_time,
                        record.sequence,
                    )
                    out.messages += 1
                elif isinstance(record, Metadata):
                    writer.add_metadata(record.name, dict(record.metadata))
                    out.metadata += 1
        except (EndOfFile, EOFError, struct.error):
            # The cut: a record or chunk that ends early (or inside a fixed-size field).
            # What came before it is complete and kept.
            out.complete = False
        except (McapError, CRCValidationError, KeyError, zstandard.ZstdError) as exc:
            damage = exc  # a damaged record (a CRC that does not match): not a cut
        writer.finish()
    if damage is not None:
        dst.unlink()
        raise RecordingError(f"{src} is corrupt: {damage or type(damage).__name__}")
    return out


def main(argv: list[str] | None = None) -> int:
    """``sbip recover IN OUT``: exit 0 with a one-line summary, 2 on a bad input (missing,
    not MCAP, corrupt). A truncated input is recover's purpose: it is not refused."""
    parser = argparse.ArgumentParser(
        prog="sbip recover",
        description="Rewrite a recording cut off by a crash (no summary or footer) into a "
        "complete, indexed MCAP file, keeping everything up to its last complete chunk.",
    )
    parser.add_argument("input", help="the cut recording")
    parser.add_argument("output", help="the new file")
    args = parser.parse_args(argv)
    try:
        got = recover(args.input, args.output)
    except (FileNotFoundError, ValueError) as exc:
        print(f"sbip recover: {exc}", file=sys.stderr)
        return 2
    state = "complete input" if got.complete else "input was cut: tail dropped"
    print(
        f"sbip recover: {got.messages} messages on {got.channels} channels and "
        f"{got.metadata} metadata records written to {args.output} ({state})"
    )
    return 0
