"""Fixtures of the robot-backend conformance suite (see conformance_harness.py)."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

# The harness is a plain module beside the tests (import mode importlib: no package).
sys.path.insert(0, str(Path(__file__).parent))

from conformance_harness import Setup, connect, hold_policy, load_setup, stop  # noqa: E402


@pytest.fixture(scope="session")
def setup() -> Setup:
    return load_setup()


@pytest.fixture(scope="module")
def realtime(setup: Setup):
    """A backend in realtime mode, answered by a joint PD on its first joint positions."""
    peer = connect(setup, "realtime", "--duration", "300")
    try:
        first = peer.wait_states(1, timeout=60.0, start=0)[0].msg
        peer.stand_target = peer.hold_target = first["q"][7:].copy()
        peer.policy = hold_policy(setup, peer.hold_target)
        peer.wait_states(20)
        yield peer
    finally:
        if not peer.closed:
            stop(peer)
