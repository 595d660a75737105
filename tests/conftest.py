"""Shared pytest configuration.

The helpers and hypothesis strategies live in ``tests/strategies.py``; this directory is put on
``sys.path`` so test modules can ``from strategies import ...`` whether or not ``tests`` is a
package.
"""

from __future__ import annotations

import os
import sys

import numpy as np
import pytest
from hypothesis import HealthCheck, settings

_HERE = os.path.dirname(os.path.abspath(__file__))
if _HERE not in sys.path:
    sys.path.insert(0, _HERE)

# Deterministic example generation by default (reproducible CI); HYPOTHESIS_PROFILE=explore
# draws fresh examples on every run.
settings.register_profile(
    "default",
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
settings.register_profile(
    "explore",
    deadline=None,
    derandomize=False,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "default"))


@pytest.fixture
def rng() -> np.random.Generator:
    """A seeded generator: every test that uses it is reproducible."""
    return np.random.default_rng(20240607)


@pytest.fixture(scope="session")
def default_spec():
    """The paper's mobile-robot PT-RAS task with the project's two default obstacles."""
    from strategies import default_spec as make

    return make()
