"""``sbip recover`` keeps what came before a cut wherever the cut falls (found by the docs'
command test: a cut inside a message index's fixed-size field raised struct.error).
Cost: ~5 s idle, ~25 s at load 6 (in-process, one golden recording cut at 20 offsets)."""

from __future__ import annotations

from pathlib import Path

from mcap.reader import make_reader

from sbip.recording.mcap_recover import recover

GOLDEN = Path(__file__).resolve().parent / "golden" / "anymal_soft.mcap"


def test_a_cut_anywhere_keeps_the_complete_records_before_it(tmp_path):
    data = GOLDEN.read_bytes()
    whole = recover(GOLDEN, tmp_path / "whole.mcap")
    assert whole.complete and whole.messages > 1000
    kept = []
    for cut in range(1000, len(data), len(data) // 20):
        src, dst = tmp_path / "cut.mcap", tmp_path / "fixed.mcap"
        src.write_bytes(data[:cut])
        out = recover(src, dst)
        assert not out.complete, cut
        with dst.open("rb") as f:  # the standard indexed reader reads the result
            assert sum(1 for _ in make_reader(f).iter_messages()) == out.messages, cut
        kept.append(out.messages)
    assert kept == sorted(kept) and 0.8 * whole.messages < kept[-1] <= whole.messages
