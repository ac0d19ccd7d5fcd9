"""Fixtures for the multi-host tests: skip once where namespaces cannot be made, and a
whole farm on a private LAN per test (tests/multihost/hosts.py), always torn down."""

import pytest

from tests.multihost import hosts


@pytest.fixture(scope="session")
def namespaces():
    """Skip, with the reason, where network namespaces, veths or redis-server are missing."""
    reason = hosts.unavailable_reason()
    if reason:
        pytest.skip(f"multi-host tests need network namespaces as root: {reason}")


@pytest.fixture
def farm(namespaces, tmp_path):
    """A started :class:`hosts.Farm` (Redis + scheduler on the hub, workers w1..w3 on
    their own hosts); every process killed and every namespace deleted afterwards."""
    lan_farm = hosts.Farm(tmp_path)
    try:
        lan_farm.start()
        yield lan_farm
    finally:
        lan_farm.close()
