from __future__ import annotations

import numpy as np
import pytest


@pytest.fixture
def rng() -> np.random.Generator:
    """The one seeded generator every randomized test draws from."""
    return np.random.default_rng(20261214)


@pytest.fixture(scope="session")
def key() -> bytes:
    """A fixed 32-byte signing key."""
    return bytes(range(1, 33))
