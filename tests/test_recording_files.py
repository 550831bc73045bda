"""Exits that tell the truth: every command that reads a recording, on real bad files.

Files: 3 bytes, random bytes, a text file, MCAP magic followed by random bytes, a golden
recording with a damaged chunk, and a golden recording cut in half with ``truncate``.
One line on stderr and exit 2 for a bad file; exit 3 for a truncated one, unless
``--allow-truncated``.
"""

import os
import shutil
import subprocess
from pathlib import Path

import pytest

from sbip.cli.main import main
from sbip.recording.mcap_io import (
    RecordingError,
    TruncatedRecordingError,
    check_recording,
    open_recording,
    read_messages,
)
from sbip.testing import sbip_cmd

GOLDEN = Path(__file__).parent / "golden" / "anymal_soft.mcap"
OTHER = Path(__file__).parent / "golden" / "anymal_rigid.mcap"


@pytest.fixture(scope="module")
def files(tmp_path_factory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("recordings")
    rng = __import__("random").Random(7)
    out = {
        "tiny": d / "tiny.mcap",
        "random": d / "random.mcap",
        "text": d / "text.mcap",
        "magic_then_noise": d / "magic_then_noise.mcap",
        "damaged": d / "damaged.mcap",
        "half": d / "half.mcap",
    }
    out["tiny"].write_bytes(b"abc")
    out["random"].write_bytes(bytes(rng.randrange(256) for _ in range(20000)))
    out["text"].write_text("time,vx\n0.0,0.15\n0.1,0.15\n")
    out["magic_then_noise"].write_bytes(
        b"\x89MCAP0\r\n" + bytes(rng.randrange(256) for _ in range(5000))
    )
    data = bytearray(GOLDEN.read_bytes())
    mid = len(data) // 2
    data[mid : mid + 64] = bytes(b ^ 0xFF for b in data[mid : mid + 64])  # inside a chunk
    out["damaged"].write_bytes(bytes(data))
    shutil.copy(GOLDEN, out["half"])
    subprocess.run(
        ["truncate", "-s", str(GOLDEN.stat().st_size // 2), str(out["half"])], check=True
    )
    return out


BAD = ("tiny", "random", "text", "magic_then_noise", "damaged")


def _commands(path: Path, tmp: Path) -> dict[str, list[str]]:
    return {
        "kpi": ["kpi", str(path)],
        "compare": ["compare", str(GOLDEN), str(path), "--no-kpi"],
        "info": ["info", str(path)],
        "replay": ["replay", str(path), "--quiet", "--rate", "0", "--base-port", "1"],
        "regress": ["regress", str(path), "--service", "wbc", "--max-ticks", "5"],
        "recover": ["recover", str(path), str(tmp / "recovered.mcap")],
    }


def _run(argv: list[str], capsys) -> tuple[int, str]:
    code = main(argv)
    return code, capsys.readouterr().err


@pytest.mark.parametrize("kind", BAD)
def test_bad_files_give_one_line_and_exit_2_in_every_command(files, kind, tmp_path, capsys):
    for name, argv in _commands(files[kind], tmp_path).items():
        code, err = _run(argv, capsys)
        assert code == 2, (name, kind, err)
        lines = err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith(f"sbip {name}:"), (name, kind, err)
        assert "Traceback" not in err
        assert not (tmp_path / "recovered.mcap").exists()  # bad input changes nothing


def test_the_reason_names_what_is_wrong(files):
    reasons = {}
    for kind in BAD:
        with pytest.raises(RecordingError) as info:
            check_recording(files[kind]) if kind != "damaged" else list(read_messages(files[kind]))
        reasons[kind] = str(info.value)
    assert "3 bytes: too short" in reasons["tiny"]
    assert "not an MCAP recording" in reasons["random"] and "not an MCAP" in reasons["text"]
    assert "corrupt" in reasons["magic_then_noise"]
    assert "corrupt" in reasons["damaged"] and "crc" in reasons["damaged"].lower()


def test_a_truncated_recording_is_named_and_exits_3(files, tmp_path, capsys):
    status = check_recording(files["half"])
    stamps = [m.stamp for m in read_messages(files["half"], {"robot/state"})]
    assert not status.closed and status.end_s == pytest.approx(max(stamps) / 1e9)
    assert 0.5 < status.end_s < 1.9  # the golden runs 2 s: half of it is kept
    with pytest.raises(TruncatedRecordingError, match=rf"ends at {status.end_s:.2f} s, truncated"):
        open_recording(files["half"])
    assert check_recording(GOLDEN).closed
    for name, argv in _commands(files["half"], tmp_path).items():
        if name == "recover":
            continue  # a truncated input is what recover is for
        code, err = _run(argv, capsys)
        assert code == 3, (name, err)
        assert f"ends at {status.end_s:.2f} s, truncated" in err and len(err.splitlines()) == 1


def test_allow_truncated_reads_what_it_holds(files, tmp_path, capsys):
    code, err = _run(["kpi", str(files["half"]), "--allow-truncated", "--json"], capsys)
    assert code == 0 and "warning" in err and "truncated" in err
    code, _ = _run(["info", str(files["half"]), "--allow-truncated"], capsys)
    assert code == 0
    code, err = _run(["recover", str(files["half"]), str(tmp_path / "whole.mcap")], capsys)
    assert code == 0 and check_recording(tmp_path / "whole.mcap").closed


def test_compare_exits_1_when_recordings_differ(capsys):
    assert _run(["compare", str(GOLDEN), str(GOLDEN), "--no-kpi"], capsys)[0] == 0
    assert _run(["compare", str(GOLDEN), str(OTHER), "--no-kpi"], capsys)[0] == 1


def test_a_bad_file_gives_no_traceback_from_the_command_line(files):
    """The installed entry point (a real process), not only main()."""
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    out = subprocess.run(
        sbip_cmd("kpi", str(files["tiny"])), capture_output=True, text=True, env=env, timeout=60
    )
    assert out.returncode == 2 and out.stderr.count("\n") == 1, out.stderr
