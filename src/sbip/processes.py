"""Running sbip processes on this host: the command line of ``sbip`` and free ports.

Used by the tools that start stacks of their own (``sbip regress --live``,
``sbip experiment``, ``sbip bench bus``) and by the tests (through ``sbip.testing``).
"""

from __future__ import annotations

import socket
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
