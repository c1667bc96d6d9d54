"""Shared fixtures: the Table II bench, with and without rendering."""

from __future__ import annotations

import numpy as np
import pytest

from servo.sim.rig import table2_rig


@pytest.fixture(scope="session")
def rig():
    return table2_rig()


@pytest.fixture
def rng():
    return np.random.default_rng(12345)
