"""Fixtures of the system tests."""

import pytest

from sbip.testing import free_port_block


@pytest.fixture
def base_port() -> int:
    """A block of free loopback ports for one stack."""
    return free_port_block()
