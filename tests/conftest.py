"""Shared fixtures: Zenoh endpoints and options for isolated sessions, child processes.

The helpers themselves live in ``tests/helpers.py``; the names below stay importable from
``conftest`` for the files that use them.
"""

from __future__ import annotations

import pytest
from helpers import REPO, Processes, hub
from hypothesis import settings

from services.stack.launch import free_port
from shared.bus import ZenohOptions

__all__ = ["REPO", "free_port", "zenoh_cli_flags"]

settings.register_profile("socnav", derandomize=True, deadline=None, database=None,
                          print_blob=True)
settings.load_profile("socnav")


@pytest.fixture
def zenoh_endpoint() -> str:
    """A fresh tcp/127.0.0.1 endpoint, so tests never see each other."""
    return f"tcp/127.0.0.1:{free_port()}"


@pytest.fixture
def listener_options(zenoh_endpoint: str) -> ZenohOptions:
    return ZenohOptions(mode="peer", listen=[zenoh_endpoint], multicast=False)


@pytest.fixture
def connector_options(zenoh_endpoint: str) -> ZenohOptions:
    return ZenohOptions(mode="peer", connect=[zenoh_endpoint], multicast=False)


@pytest.fixture
def zenoh_hub():
    """The test's router session on an OS-chosen loopback port: (bus, endpoint) for children."""
    with hub() as (bus, endpoint):
        yield bus, endpoint


def zenoh_cli_flags(endpoint: str, role: str) -> list[str]:
    """The shared CLI flags for a child process that listens on or connects to `endpoint`."""
    flag = "--listen" if role == "listen" else "--connect"
    return ["--mode", "peer", flag, endpoint, "--no-multicast"]


@pytest.fixture
def processes():
    procs = Processes()
    yield procs
    procs.stop_all()
