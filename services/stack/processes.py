"""One node's OS process, as the launcher (``services.stack.launch``) runs it.

:class:`NodeProcess` is the only place in ``services/stack/`` that starts a ``socnav`` process: in a
process group of its own (so a signal reaches whatever it forks), SIGTERMed when the launcher dies,
its stdout and stderr read line by line into :class:`Output` (prefixed by the node's name) and
``DIR/<node>.log``, and the last lines kept for error messages and the node's JSON report.
"""

from __future__ import annotations

import collections
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Callable, TextIO


def kill_group(child: subprocess.Popen, sig: int) -> None:
    """Send ``sig`` to a child's whole process group (it leads a process group of its own)."""
    try:
        os.killpg(child.pid, sig)
    except (ProcessLookupError, PermissionError):
        pass


def kill_all(children, timeout: float = 5.0) -> None:
    """SIGKILL every child still running (its whole process group) and reap them all."""
    children = list(children)
    for child in children:
        if child.poll() is None:
            kill_group(child, signal.SIGKILL)
    for child in children:
        try:
            child.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            pass


def _die_with_parent() -> None:  # pragma: no cover - runs in the child between fork and exec
    """SIGTERM the child when the launcher dies, however it dies (Linux prctl PR_SET_PDEATHSIG)."""
    try:
        _LIBC.prctl(1, signal.SIGTERM)
    except Exception:  # noqa: BLE001 - best effort, not every platform has prctl
        pass


try:
    import ctypes
    _LIBC = ctypes.CDLL(None, use_errno=True)
except OSError:  # pragma: no cover
    _LIBC = None


class Output:
    """Lines from many threads to one stream, each whole and prefixed by its source; with no
    stream (a launch run by a program, not a user) the lines go only to the nodes' logs."""

    def __init__(self, stream: TextIO | None, width: int):
        self.stream, self.width = stream, width
        self._lock = threading.Lock()

    def line(self, source: str, text: str) -> None:
        if self.stream is None:
            return
        with self._lock:
            try:
                self.stream.write(f"{source:<{self.width}} | {text.rstrip()}\n")
                self.stream.flush()
            except (OSError, ValueError):  # a closed stdout (`| head`): keep draining the children
                pass


class NodeProcess:
    """One node of a launch: its ``socnav`` process (started again on restart), whose stdout and
    stderr go, line by line and prefixed by the node's name, to the launcher's output and to
    ``DIR/<node>.log`` (one file per launch; a restart appends to it)."""

    TAIL = 40
    """Lines kept for error messages and the report."""

    def __init__(self, name: str, argv: list[str], restart: str, output: Output, log_level: str,
                 log_dir: Path | None, cwd: Path, on_line: Callable[[str], None] | None = None):
        self.name, self.argv, self.restart = name, argv, restart
        self.output, self.log_level, self.cwd, self.on_line = output, log_level, cwd, on_line
        self.child: subprocess.Popen | None = None
        self.restarts = 0
        self.restart_at: float | None = None
        self.started_at = 0.0
        self.done = False
        """Exited cleanly and not to be restarted."""
        self.tail: collections.deque[str] = collections.deque(maxlen=self.TAIL)
        self.pids: list[int] = []
        self._reader: threading.Thread | None = None
        self._log = open(log_dir / f"{name}.log", "w", encoding="utf-8") if log_dir else None  # noqa: SIM115

    def start(self) -> None:
        self.restart_at = None
        self.started_at = time.monotonic()
        self.child = subprocess.Popen(
            [sys.executable, "-m", "services.cli", "--log-level", self.log_level, *self.argv],
            stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
            errors="replace", env=dict(os.environ, PYTHONUNBUFFERED="1"), cwd=self.cwd, start_new_session=True,
            preexec_fn=_die_with_parent if _LIBC is not None else None)  # noqa: PLW1509 - one libc call
        self.pids.append(self.child.pid)
        self.output.line("launch", f"started {self.name} (pid {self.child.pid}): socnav {' '.join(self.argv)}")
        self._reader = threading.Thread(target=self._read, args=(self.child,), name=f"{self.name}-output",
                                        daemon=True)
        self._reader.start()

    def _read(self, child: subprocess.Popen) -> None:
        for line in child.stdout:
            self.tail.append(line.rstrip("\n"))
            self.output.line(self.name, line)
            if self._log is not None:
                self._log.write(line)
                self._log.flush()
            if self.on_line is not None:
                self.on_line(line)

    @property
    def running(self) -> bool:
        return self.child is not None and self.child.poll() is None

    @property
    def returncode(self) -> int | None:
        return None if self.child is None else self.child.poll()

    def signal(self, sig: int) -> None:
        if self.running:
            kill_group(self.child, sig)

    def wait(self, timeout: float) -> bool:
        """Wait up to ``timeout`` s for the process to end (and its output to be read); True if it did."""
        if self.child is None:
            return True
        try:
            self.child.wait(timeout=max(0.0, timeout))
        except subprocess.TimeoutExpired:
            return False
        if self._reader is not None:
            self._reader.join(timeout=2.0)
        return True

    def _drain(self) -> None:
        """Once the process ended, wait until its last lines are read."""
        if self.child is not None and not self.running:
            self.wait(0.0)

    def last_lines(self, lines: int = 15) -> str:
        """The end of the node's output, for an error message."""
        self._drain()
        return "\n".join(list(self.tail)[-lines:])

    def report(self) -> dict | None:
        """The JSON report a reporting node printed last, if any."""
        self._drain()
        for line in reversed(self.tail):
            try:
                value = json.loads(line)
            except ValueError:
                continue
            if isinstance(value, dict):
                return value
        return None

    def close(self) -> None:
        if self.child is not None:
            if self.child.poll() is None:  # never signal a reaped pid's group: it may be reused
                kill_group(self.child, signal.SIGKILL)
            self.wait(5.0)
            if self.child.stdout is not None:
                self.child.stdout.close()
        if self._log is not None:
            self._log.close()
            self._log = None
