"""Running sbip processes on this host: the command line of ``sbip`` and free ports.

Used by the tools that start stacks of their own (``sbip regress --live``,
``sbip experiment``, ``sbip bench bus``) and by the tests (through ``sbip.testing``).
"""

from __future__ import annotations

import random
import socket
import sys


def _port_free(port: int) -> bool:
    with socket.socket() as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def _ephemeral_range() -> tuple[int, int]:
    """The kernel's range for outgoing connections' source ports (Linux; else IANA's)."""
    try:
        low, high = open("/proc/sys/net/ipv4/ip_local_port_range").read().split()
        return int(low), int(high)
    except (OSError, ValueError):
        return 49152, 65535


def free_port_block(size: int = 10) -> int:
    """First port of ``size`` consecutive free loopback ports, below the ephemeral range.

    Outgoing connections (every Zenoh peer connects to the others) take their source ports
    from the ephemeral range, so a block chosen there can be taken between the check and
    the listen: a stack's own connections or a neighbour test's ("port ... is already in
    use"). Below it only listeners compete; a random start keeps parallel callers apart.
    """
    low, high = _ephemeral_range()
    if low - size > 20000:
        first, last = 20000, low - size
    elif high + size < 65000:
        first, last = high + 1, 65000 - size
    else:  # no range free of ephemeral ports: the best effort is anywhere
        first, last = 1024, 65000 - size
    rng = random.SystemRandom()
    for _ in range(500):
        port = rng.randrange(first, last)
        if all(_port_free(port + i) for i in range(size)):
            return port
    raise RuntimeError("no free block of loopback ports")


def sbip_cmd(*args: str) -> list[str]:
    """Command line of ``sbip`` run by this interpreter."""
    return [sys.executable, "-m", "sbip", *args]
