"""Shared fixtures: the shipped default scenario and small generated ones."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import settings

from wncs import scenario as scn

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = ROOT / "scenarios"
DEFAULT = SCENARIOS / "L5-N5-M5.json"

settings.register_profile("wncs", deadline=None, max_examples=40)
settings.load_profile("wncs")


@pytest.fixture(scope="session")
def default_scenario():
    return scn.load(DEFAULT)


@pytest.fixture(scope="session")
def small_scenario():
    """K = 3, M = 3, N = 2, L = 3 (five devices, three channels)."""
    return scn.generate(3, 3, 2, 3, seed=11, bad_bias=1.5)


def random_spd(rng, n, scale=1.0):
    X = rng.standard_normal((n, n))
    return scale * (X @ X.T / n + np.eye(n))


@pytest.fixture
def front():
    """(TestClient, zenoh session) of an app with the zenoh front (service_helpers.zenoh_front)."""
    from service_helpers import zenoh_front

    with zenoh_front() as pair:
        yield pair
