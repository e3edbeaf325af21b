"""Shared fixtures: the test's Zenoh hub and child processes (the helpers are in ``tests/helpers.py``)."""

from __future__ import annotations

import pytest
from hypothesis import settings

from helpers import Processes, hub

settings.register_profile("socnav", derandomize=True, deadline=None, database=None,
                          print_blob=True)
settings.load_profile("socnav")


@pytest.fixture
def zenoh_hub():
    """The test's router session on an OS-chosen loopback port: (bus, endpoint) for children."""
    with hub() as (bus, endpoint):
        yield bus, endpoint


@pytest.fixture
def processes():
    procs = Processes()
    yield procs
    procs.stop_all()
