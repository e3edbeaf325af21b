"""Helpers shared by the test files: the CLI runner, a Zenoh hub, message collection, child processes.

Every Zenoh test uses the same topology: the test's own session is a router listening on a port
the OS picks (no free-port race), and every child process connects to it. The test therefore
sees every message directly, and a router forwards between the children from their first
connection on (peers do not forward, so two children linked only through a peer would depend
on gossip).
"""

from __future__ import annotations

import contextlib
import math
import os
import re
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, NoReturn

import pytest

from services.stack.launch import REPO
from services.stack.processes import kill_all, kill_group
from shared import keys
from shared.bus import Bus, ZenohOptions

QUIET = ("--log-level", "WARNING")


def socnav(*args: str, timeout: float = 300, cwd: Path | str = REPO,
           env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    """Run ``socnav ARGS`` to completion with its output captured (text)."""
    return subprocess.run([sys.executable, "-m", "services.cli", *args], capture_output=True,
                          text=True, timeout=timeout, cwd=cwd, stdin=subprocess.DEVNULL, check=False,
                          env=dict(os.environ, **(env or {})))


def in_ci() -> bool:
    """Whether this run is CI's: the ``CI`` variable set, and not to 0, false or no."""
    return os.environ.get("CI", "").strip().lower() not in ("", "0", "false", "no")


def skip_or_fail(reason: str, what: str) -> NoReturn:
    """Skip the test for ``reason``, except under CI (:func:`in_ci`), where a skip would hide that
    ``what`` never ran and is a failure instead."""
    if in_ci():
        pytest.fail(f"CI is set, so {what} may not be skipped: {reason}")
    pytest.skip(reason)


def wait_until(predicate: Callable[[], Any], timeout: float, interval: float = 0.02) -> Any:
    """Poll ``predicate`` until it returns something truthy (returned) or ``timeout`` s pass (None)."""
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() >= deadline:
            return None
        time.sleep(interval)


def connect_flags(endpoint: str) -> list[str]:
    """The CLI flags for a child that connects to ``endpoint`` (peer, multicast off, listening on
    loopback only, so the direct links between children stay on 127.0.0.1)."""
    return ["--mode", "peer", "--connect", endpoint, "--listen", "tcp/127.0.0.1:0", "--no-multicast"]


@contextlib.contextmanager
def hub() -> Iterator[tuple[Bus, str]]:
    """The test's router session on tcp/127.0.0.1 (OS-chosen port); yields (bus, endpoint)."""
    with Bus.open_router(ZenohOptions(listen=["tcp/127.0.0.1:0"], multicast=False)) as bus:
        yield bus, next(e for e in bus.endpoints() if e.startswith("tcp/"))


class Collector:
    """Keeps every decoded message on some keys as (receive time, key, message)."""

    def __init__(self, bus: Bus, key_expr: str, message_type) -> None:
        self.items: list[tuple[float, str, Any]] = []
        self._cond = threading.Condition()
        bus.subscribe(key_expr, message_type, self._on)

    def _on(self, key: str, message) -> None:
        with self._cond:
            self.items.append((time.monotonic(), key, message))
            self._cond.notify_all()

    def messages(self, since: float = -math.inf, until: float = math.inf) -> list:
        with self._cond:
            return [m for t, _, m in self.items if since < t < until]

    def wait_for(self, predicate: Callable[[Any], bool], timeout: float, since: float = -math.inf):
        """The first (time, message) received after ``since`` whose message satisfies
        ``predicate``, waiting up to ``timeout`` s; None if none came."""
        deadline = time.monotonic() + timeout
        seen = 0
        with self._cond:
            while True:
                for t, _, message in self.items[seen:]:
                    if t > since and predicate(message):
                        return t, message
                seen = len(self.items)
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._cond.wait(left)


LAUNCH_STARTED = re.compile(r"^launch *\| started (\S+) \(pid (\d+)\)", re.MULTILINE)
"""What ``socnav launch`` prints for each node it starts (or restarts)."""


def launched_pids(output: str) -> dict[str, list[int]]:
    """Every pid ``socnav launch`` started, by node, in start order (a restart adds one)."""
    pids: dict[str, list[int]] = {}
    for name, pid in LAUNCH_STARTED.findall(output):
        pids.setdefault(name, []).append(int(pid))
    return pids


def wait_alive(bus: Bus, service: str, timeout: float = 30.0) -> None:
    """Assert that ``socnav/alive/<service>`` appears within ``timeout`` s."""
    seen = threading.Event()
    bus.watch_liveliness(keys.alive(service), lambda _k, alive: alive and seen.set())
    assert seen.wait(timeout), f"{service} never came alive"


def speed(state) -> float:
    return math.hypot(state.vx, state.vy)


class Processes:
    """Child processes with stdout and stderr in files (a chatty child never blocks on a full
    pipe), each in its own process group, all killed at teardown.

    ``child.stdout`` / ``child.stderr`` are readers of those files, so ``.read()`` gives the
    output so far.
    """

    def __init__(self) -> None:
        self.children: list[subprocess.Popen] = []
        self._dir = tempfile.TemporaryDirectory(prefix="socnav-test-")
        self._files: list = []

    def start(self, args: list[str], **kwargs) -> subprocess.Popen:
        env = dict(os.environ, PYTHONUNBUFFERED="1", **kwargs.pop("env", {}))
        kwargs.setdefault("stdin", subprocess.DEVNULL)
        index = len(self.children)
        paths = [Path(self._dir.name) / f"{index}.{name}" for name in ("out", "err")]
        writers = [open(path, "w", encoding="utf-8") for path in paths]  # noqa: SIM115 - closed below
        child = subprocess.Popen(args, stdout=writers[0], stderr=writers[1], text=True, env=env,
                                 cwd=REPO, start_new_session=True, **kwargs)
        for writer in writers:
            writer.close()
        # readers stay open for the child's lifetime; stop_all closes them
        child.stdout, child.stderr = (open(path, encoding="utf-8", errors="replace")  # noqa: SIM115
                                      for path in paths)
        child.output_paths = paths
        self._files += [child.stdout, child.stderr]
        self.children.append(child)
        return child

    def socnav(self, *args: str, **kwargs) -> subprocess.Popen:
        return self.start([sys.executable, "-m", "services.cli", *args], **kwargs)

    @staticmethod
    def text(child: subprocess.Popen, stream: str = "stderr") -> str:
        path = child.output_paths[0 if stream == "stdout" else 1]
        return path.read_text(encoding="utf-8", errors="replace")

    def wait_text(self, child: subprocess.Popen, text: str, stream: str = "stderr",
                  timeout: float = 30.0) -> None:
        """Assert that ``text`` appears in the child's output within ``timeout`` s."""
        def seen() -> bool:
            if text in self.text(child, stream):
                return True
            assert child.poll() is None, (f"exited ({child.returncode}) before printing {text!r}:\n"
                                          f"{self.text(child)[-2000:]}")
            return False
        assert wait_until(seen, timeout, 0.05), f"{text!r} not printed within {timeout} s"

    def lines(self, child: subprocess.Popen, count: int, timeout: float = 30.0) -> list[str]:
        """The first ``count`` complete stdout lines, waiting up to ``timeout`` s for them."""
        def complete() -> list[str] | None:
            text = self.text(child, "stdout")
            lines = text.split("\n")[:-1]
            return lines[:count] if len(lines) >= count else None
        got = wait_until(complete, timeout, 0.05)
        assert got is not None, f"fewer than {count} lines within {timeout} s:\n{self.text(child)[-2000:]}"
        return got

    def exit_code(self, child: subprocess.Popen, timeout: float = 30.0) -> int:
        """Wait for the child to exit; fail the test (with its stderr) if it does not."""
        try:
            return child.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            raise AssertionError(f"did not exit within {timeout} s: {child.args}\n"
                                 f"{self.text(child)[-2000:]}") from None

    def kill(self, child: subprocess.Popen) -> None:
        kill_group(child, signal.SIGKILL)
        child.wait(timeout=10)

    def stop_all(self) -> None:
        kill_all(self.children, timeout=10)
        for reader in self._files:
            reader.close()
        self._dir.cleanup()


def examples_recording() -> bytes:
    """An MCAP recording (the recorder core's) of :func:`shared.examples.example_messages`: every
    message type once."""
    import io

    from services.recorder.core import NS, RecorderCore
    from shared.examples import example_messages

    buffer = io.BytesIO()
    core = RecorderCore(buffer)
    for i, (key, message) in enumerate(example_messages()):
        core.add(key, message.to_msgpack(), 1_700_000_000 * NS + i)
    core.finish()
    return buffer.getvalue()
