from __future__ import annotations

import pytest

from mavlink_bridge import dialect


@pytest.fixture(scope="session")
def mavmod():
    """The generated swarm_ranging pymavlink module."""
    return dialect.load()
