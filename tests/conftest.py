"""Shared fixtures: free loopback ports, Zenoh options for isolated sessions, child processes."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from hypothesis import settings

from services.stack.launch import free_port
from shared.bus import ZenohOptions

settings.register_profile("socnav", derandomize=True, deadline=None, database=None,
                          print_blob=True)
settings.load_profile("socnav")

REPO = Path(__file__).resolve().parent.parent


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


def zenoh_cli_flags(endpoint: str, role: str) -> list[str]:
    """The shared CLI flags for a child process that listens on or connects to `endpoint`."""
    flag = "--listen" if role == "listen" else "--connect"
    return ["--mode", "peer", flag, endpoint, "--no-multicast"]


class Processes:
    """Starts child processes and always kills them (process group) at teardown."""

    def __init__(self) -> None:
        self.children: list[subprocess.Popen] = []

    def start(self, args: list[str], **kwargs) -> subprocess.Popen:
        env = dict(os.environ, PYTHONUNBUFFERED="1", **kwargs.pop("env", {}))
        child = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                 env=env, cwd=REPO, start_new_session=True, **kwargs)
        self.children.append(child)
        return child

    def socnav(self, *args: str, **kwargs) -> subprocess.Popen:
        return self.start([sys.executable, "-m", "services.cli", *args], **kwargs)

    def stop_all(self) -> None:
        for child in self.children:
            if child.poll() is None:
                try:
                    os.killpg(child.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
        deadline = time.monotonic() + 5
        for child in self.children:
            try:
                child.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                pass
            for stream in (child.stdout, child.stderr):
                if stream:
                    stream.close()


@pytest.fixture
def processes():
    procs = Processes()
    yield procs
    procs.stop_all()
