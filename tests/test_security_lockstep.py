"""Security does not change what a lockstep run computes (docs/security.md): a run with
per-run credentials, mutual TLS and access rules (``[security] enabled = true``, the
default) and one with security off give byte-identical payloads on every key but the
statuses (whose notes hold wall-clock figures). Cost: two 1 s ANYmal C lockstep stacks,
about 30 s."""

from __future__ import annotations

from sbip.recording.mcap_io import read_messages, recorded_config
from sbip.runtime.security import CREDENTIALS_ENV, SECURITY_ENV
from sbip.testing import free_port_block, run_sbip


def _run(tmp_path, name: str, port: int, *flags: str) -> tuple[dict, dict[str, list[bytes]]]:
    path = tmp_path / f"{name}.mcap"
    out = run_sbip(
        "up",
        "--mode",
        "lockstep",
        "--robot",
        "anymal_c",
        "--duration",
        "1.0",
        "--record",
        str(path),
        "--base-port",
        str(port),
        "--no-kpi",
        *flags,
        timeout=300,
    )
    assert out.returncode == 0, out.stdout + out.stderr
    payloads: dict[str, list[bytes]] = {}
    for m in read_messages(path):
        if not m.key.endswith("/status"):
            payloads.setdefault(m.key, []).append(m.payload)
    return recorded_config(path), payloads


def test_a_secured_lockstep_run_is_byte_identical_to_an_open_one(tmp_path, base_port, monkeypatch):
    # The launcher makes this run's credentials itself: nothing inherited decides it.
    monkeypatch.delenv(CREDENTIALS_ENV, raising=False)
    monkeypatch.delenv(SECURITY_ENV, raising=False)
    off = tmp_path / "open.toml"
    off.write_text("[security]\nenabled = false\n")
    secured_cfg, secured = _run(tmp_path, "secured", base_port)
    open_cfg, open_ = _run(tmp_path, "open", free_port_block(), "--config", str(off))
    assert secured_cfg["security"]["enabled"] is True
    assert open_cfg["security"]["enabled"] is False
    assert {"robot/state", "robot/command", "planner/plan", "estimator/terrain"} <= set(secured)
    assert secured.keys() == open_.keys()
    for key in secured:
        assert len(secured[key]) == len(open_[key]), key
        assert secured[key] == open_[key], f"{key} differs between a secured and an open run"
