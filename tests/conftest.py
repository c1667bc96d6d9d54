"""Shared fixtures (the Table II bench, with and without rendering) and one collection fix."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest

try:
    from _pytest.nodeid import coerce_node_id
except ImportError:  # pytest 8 has plain string node ids
    coerce_node_id = None

from servo.sim.rig import table2_rig


@pytest.fixture(scope="session")
def rig():
    return table2_rig()


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


def pytest_collection_modifyitems(items):
    """Give every test a node id of its own. Schemathesis names its items by operation
    (``test_no_server_error[GET /api/state]``) but gives them all one node id, and
    pytest-xdist schedules by node id: the parallel phase of ``scripts/test.sh`` ran one of
    the 34 fuzzed operations and reported nothing of the other 33."""
    count = Counter(item.nodeid for item in items)
    for item in items:
        if count[item.nodeid] > 1 and not item.nodeid.endswith(item.name):
            nodeid = f"{item.nodeid.rsplit('::', 1)[0]}::{item.name}"
            if hasattr(item, "_id"):  # pytest 9 keeps a structured id (no public setter)
                item._id = coerce_node_id(nodeid)
            else:  # pytest 8
                item._nodeid = nodeid
    ids = Counter(item.nodeid for item in items)
    twins = sorted(i for i, n in ids.items() if n > 1)
    if twins:
        raise pytest.UsageError(f"tests sharing a node id (pytest-xdist would run one): {twins}")
