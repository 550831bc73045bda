"""Services forked from the preloaded server (``[supervision] start = "forkserver"``):
real forks of a real server, real stacks, recordings read back."""

from __future__ import annotations

import os
import signal
import subprocess
import time

import pytest

from sbip.recording.mcap_io import read_messages
from sbip.runtime.forkserver import fork_service, start_server
from sbip.testing import run_sbip


def _payloads(path) -> dict[str, list[bytes]]:
    out: dict[str, list[bytes]] = {}
    for m in read_messages(path):
        if not m.key.endswith("/status"):  # wall-clock figures (CPU, tick times)
            out.setdefault(m.key, []).append(m.payload)
    return out


def test_a_forked_service_exits_with_its_code_and_logs_to_its_file(tmp_path):
    log = tmp_path / "x.log"
    proc = fork_service(["service", "no-such-service"], dict(os.environ), log, "x")
    assert proc.wait(timeout=60) == 2
    assert proc.poll() == 2 and proc.returncode == 2
    assert "unknown service 'no-such-service'" in log.read_text()


def test_a_forked_command_runs_in_the_callers_working_directory(tmp_path, monkeypatch):
    start_server([])  # the server runs (started here or by an earlier test) in another folder
    monkeypatch.chdir(tmp_path)
    proc = fork_service(["certs", "creds", "--quiet"], dict(os.environ), tmp_path / "c.log", "c")
    assert proc.wait(timeout=120) == 0, (tmp_path / "c.log").read_text()
    assert (tmp_path / "creds" / "ca.pem").is_file()


def test_a_forked_service_reads_its_stdin_pipe_shows_its_command_and_dies_by_signal(tmp_path):
    record = tmp_path / "r.mcap"
    argv = ["service", "recorder", "--record", str(record), "--standby"]
    # The standby recorder reads one line 'INDEX PATH' from stdin before anything else:
    # a line that is not one ends it with the error, which proves the line got through.
    log = tmp_path / "standby.log"
    proc = fork_service(argv, dict(os.environ), log, "recorder", stdin_pipe=True)
    proc.stdin.write(b"not-an-index path\n")
    proc.stdin.close()
    assert proc.wait(timeout=60) == 1
    assert "invalid literal for int() with base 10: 'not-an-index'" in log.read_text()

    # A second standby waits on its pipe: ps sees the command line and the name of the
    # service, and a signal ends it with Popen's code (-N).
    proc = fork_service(argv, dict(os.environ), tmp_path / "b.log", "recorder", stdin_pipe=True)
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:  # the child names itself first thing after the fork
        with open(f"/proc/{proc.pid}/cmdline", "rb") as f:
            cmdline = f.read().replace(b"\0", b" ").decode()
        if "multiprocessing" not in cmdline:
            break
        time.sleep(0.05)
    assert "-m sbip service recorder --record" in cmdline and "--standby" in cmdline
    with open(f"/proc/{proc.pid}/comm") as f:
        assert f.read().strip() == "sbip-recorder"
    with pytest.raises(subprocess.TimeoutExpired):
        proc.wait(timeout=0.5)
    assert proc.poll() is None
    proc.send_signal(signal.SIGKILL)
    assert proc.wait(timeout=30) == -signal.SIGKILL
    proc.send_signal(signal.SIGINT)  # a signal to a process that ended is no error
    assert proc.stdin is not None
    proc.stdin.close()
    assert not record.exists()


@pytest.mark.timeout(900)
def test_a_lockstep_run_records_the_same_bytes_forked_or_spawned(tmp_path):
    spawn = tmp_path / "spawn.toml"
    spawn.write_text('[supervision]\nstart = "spawn"\n')
    runs = {}
    for name, extra in (("forkserver", ()), ("spawn", ("--config", str(spawn)))):
        path = tmp_path / f"{name}.mcap"
        t0 = time.monotonic()
        res = run_sbip(
            "up", "--duration", "1.5", "--record", str(path), "--no-kpi", "--quiet", *extra
        )
        assert res.returncode == 0, res.stdout + res.stderr
        runs[name] = _payloads(path)
        print(f"{name}: {time.monotonic() - t0:.1f} s wall")
    forked, spawned = runs["forkserver"], runs["spawn"]
    assert len(forked["robot/state"]) == 301  # t = 0 .. 1.5 s at 200 Hz
    assert forked.keys() == spawned.keys()
    for key in forked:
        assert forked[key] == spawned[key], key


def test_the_wbcs_lapack_survives_the_emulators_kernels_in_one_process(tmp_path):
    """The fork server holds every service's kernels in one process. The emulator's bind
    numpy's OpenBLAS by symbol; made global, its symbols once took over LAPACK helpers of
    scipy's OpenBLAS (numba's np.linalg): the WBC's SVD path (sigma on the whole Hessian)
    then aborted the process. Checked in a fresh interpreter, then as a forked stack."""
    import sys

    code = (
        "import sbip_sim.node\n"  # the emulator's native kernels, as the fork server has them
        "from sbip.config.layers import resolve\n"
        "from sbip_wbc.node import WbcTicker\n"
        "cfg = resolve('anymal_c', overrides={'wbc': {'regularization': 'full'}})\n"
        "print(WbcTicker(cfg).warm_up() >= 0)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0 and out.stdout.strip() == "True", out.stderr[-600:]
    path = tmp_path / "full.mcap"
    res = run_sbip(
        "up", "--duration", "1", "--record", str(path), "--no-kpi", "--quiet",
        "--config", "config/ablations/wbc_full_regularization.toml",
    )  # fmt: skip
    assert res.returncode == 0, res.stdout + res.stderr
    assert len(_payloads(path)["robot/command"]) >= 190  # the WBC commanded the whole run
