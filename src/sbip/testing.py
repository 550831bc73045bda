"""Helpers for tests that start real processes (used by every service's tests)."""

from __future__ import annotations

import os
import socket
import subprocess
import sys


def _port_free(port: int) -> bool:
    with socket.socket() as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def free_port_block(size: int = 10) -> int:
    """First port of ``size`` consecutive free loopback ports."""
    for _ in range(500):
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        if port + size < 65000 and all(_port_free(port + i) for i in range(size)):
            return port
    raise RuntimeError("no free block of loopback ports")


def sbip_cmd(*args: str) -> list[str]:
    """Command line of ``sbip`` run by this interpreter."""
    return [sys.executable, "-m", "sbip", *args]


def run_sbip(
    *args: str, timeout: float = 600, cwd: str | None = None
) -> subprocess.CompletedProcess:
    """Run ``sbip`` to completion, capturing its output."""
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.run(
        sbip_cmd(*args), capture_output=True, text=True, timeout=timeout, env=env, cwd=cwd
    )
