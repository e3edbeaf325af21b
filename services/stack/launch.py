"""One episode as separate services over Zenoh (lockstep), for ``socnav run --distributed``.

Starts three OS processes on loopback: the sim (peer, listening on a free tcp/127.0.0.1 port,
multicast off, ``--timing lockstep``, ``--out DIR``), the pedestrians service and the local
planner (both connecting to the sim). Waits for the sim to finish the episode and exit, then
stops the others with SIGTERM. Children run in their own process groups and are always killed
on any error or timeout. Each child's output goes to ``DIR/<service>.log``.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from shared.errors import SocnavError

REPO = Path(__file__).resolve().parents[2]
"""The checkout (or installed tree) holding ``services/``, ``shared/`` and ``deploy/``."""


class DistributedRunError(SocnavError):
    """The distributed episode did not complete (a service failed or the run timed out)."""


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def kill_group(child: subprocess.Popen, sig: int) -> None:
    """Send ``sig`` to a child's whole process group (it runs in a session of its own)."""
    try:
        os.killpg(child.pid, sig)
    except (ProcessLookupError, PermissionError):
        pass


def _tail(path: Path, lines: int = 15) -> str:
    try:
        return "\n".join(path.read_text(errors="replace").splitlines()[-lines:])
    except OSError:
        return ""


class ServiceGroup:
    """The ``socnav`` service processes of one run.

    Each child runs in its own process group with its output in ``DIR/<name>.log`` (stdout may be
    captured instead); leaving the ``with`` block kills every child still alive and closes the logs,
    so no process outlives the run, whatever happened.
    """

    def __init__(self, out: Path, log_level: str = "INFO"):
        self.out, self.log_level = out, log_level
        self.children: dict[str, subprocess.Popen] = {}
        self._logs: list = []

    def start(self, name: str, args: list[str], capture_stdout: bool = False) -> subprocess.Popen:
        log_file = open(self.out / f"{name}.log", "w", encoding="utf-8")
        self._logs.append(log_file)
        child = subprocess.Popen(
            [sys.executable, "-m", "services.cli", "--log-level", self.log_level, *args],
            stdin=subprocess.DEVNULL, stdout=subprocess.PIPE if capture_stdout else log_file,
            stderr=log_file, env=dict(os.environ, PYTHONUNBUFFERED="1"), cwd=REPO,
            start_new_session=True, text=True)
        self.children[name] = child
        return child

    def wait_for(self, main: str, deadline: float) -> None:
        """Wait until ``main`` exits with code 0; any other child exiting first is an error."""
        child = self.children[main]
        while child.poll() is None:
            for name, other in self.children.items():
                if name != main and other.poll() is not None:
                    raise DistributedRunError(f"{name} exited with code {other.returncode} during the "
                                              f"episode:\n{self.tail(name)}")
            if time.monotonic() > deadline:
                raise DistributedRunError("the episode did not finish in time")
            time.sleep(0.05)
        if child.returncode != 0:
            raise DistributedRunError(f"{main} exited with code {child.returncode}:\n{self.tail(main)}")

    def stop(self, names: list[str], deadline: float) -> None:
        """SIGTERM the named children and wait (bounded) for them to finish cleanly."""
        for name in names:
            kill_group(self.children[name], signal.SIGTERM)
        for name in names:
            try:
                self.children[name].wait(timeout=max(1.0, min(10.0, deadline - time.monotonic())))
            except subprocess.TimeoutExpired:
                pass

    def tail(self, name: str) -> str:
        return _tail(self.out / f"{name}.log")

    def __enter__(self) -> "ServiceGroup":
        return self

    def __exit__(self, *exc: object) -> None:
        for child in self.children.values():
            if child.poll() is None:
                kill_group(child, signal.SIGKILL)
        for child in self.children.values():
            try:
                child.wait(timeout=5.0)
            except subprocess.TimeoutExpired:
                pass
        for log_file in self._logs:
            log_file.close()


def run_distributed(scenario_file, scenario_name: str | None, planner: str, out_dir,
                    timeout: float = 300.0, log_level: str = "INFO", dt: float | None = None,
                    global_planner: str | None = None) -> dict[str, Any]:
    """Run one scenario distributed in lockstep; returns the sim's metrics.json as a dict.

    With ``global_planner`` a ``socnav global-planner`` process joins and the local planner
    waits for its path of every tick (``--path``).

    Raises DistributedRunError when a service fails, the scenario is bad or ``timeout`` (s,
    wall clock for the whole run) passes; no child process outlives the call.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    scenario_args = ["--scenario", str(scenario_file)]
    if scenario_name is not None:
        scenario_args += ["--scenario-name", scenario_name]
    timing = ["--timing", "lockstep"] + (["--dt", repr(dt)] if dt is not None else [])
    listen = ["--mode", "peer", "--listen", endpoint, "--no-multicast"]
    connect = ["--mode", "peer", "--connect", endpoint, "--no-multicast"]
    participants = "pedestrians,local-planner" + (",global-planner" if global_planner else "")
    commands = {
        "sim": ["sim", *scenario_args, *timing, "--participants", participants, "--planner", planner, "--out", str(out), *listen],
        "pedestrians": ["pedestrians", *scenario_args, *timing, *connect],
        "local-planner": ["local-planner", "--planner", planner, *timing, *connect,
                          *(["--path"] if global_planner else [])],
    }
    if global_planner:
        commands["global-planner"] = ["global-planner", "--planner", global_planner, *timing, *connect]
    metrics_path = out / "metrics.json"
    if metrics_path.exists():
        metrics_path.unlink()
    deadline = time.monotonic() + timeout
    with ServiceGroup(out, log_level) as group:
        for name, args in commands.items():
            group.start(name, args)
        group.wait_for("sim", deadline)
        group.stop([name for name in commands if name != "sim"], deadline)
    try:
        return json.loads(metrics_path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise DistributedRunError(f"sim wrote no readable {metrics_path}: {exc}") from None
