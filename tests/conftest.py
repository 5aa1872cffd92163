"""Fixtures shared by the test files."""

import pytest

from hil.loop import shm


@pytest.fixture
def prefix():
    """A fresh shared-memory prefix for one loop's segments; the test fails if any of them
    is left behind."""
    p = shm.new_prefix("hiltest")
    yield p
    leaked = shm.unlink_prefix(p)
    assert not leaked, f"leaked shared memory: {leaked}"
