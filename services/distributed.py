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

REPO = Path(__file__).resolve().parent.parent


class DistributedRunError(SocnavError):
    """The distributed episode did not complete (a service failed or the run timed out)."""


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _kill(child: subprocess.Popen, sig: int) -> None:
    try:
        os.killpg(child.pid, sig)
    except (ProcessLookupError, PermissionError):
        pass


def _tail(path: Path, lines: int = 15) -> str:
    try:
        return "\n".join(path.read_text(errors="replace").splitlines()[-lines:])
    except OSError:
        return ""


def run_distributed(scenario_file, scenario_name: str | None, planner: str, out_dir,
                    timeout: float = 300.0, log_level: str = "INFO", dt: float | None = None) -> dict[str, Any]:
    """Run one scenario distributed in lockstep; returns the sim's metrics.json as a dict.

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
    commands = {
        "sim": ["sim", *scenario_args, *timing, "--participants", "pedestrians,local-planner",
                "--out", str(out), *listen],
        "pedestrians": ["pedestrians", *scenario_args, *timing, *connect],
        "local-planner": ["local-planner", "--planner", planner, *timing, *connect],
    }
    children: dict[str, subprocess.Popen] = {}
    logs = []
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    metrics_path = out / "metrics.json"
    if metrics_path.exists():
        metrics_path.unlink()
    deadline = time.monotonic() + timeout
    try:
        for name, args in commands.items():
            log_file = open(out / f"{name}.log", "w", encoding="utf-8")
            logs.append(log_file)
            children[name] = subprocess.Popen(
                [sys.executable, "-m", "services.cli", "--log-level", log_level, *args],
                stdin=subprocess.DEVNULL, stdout=log_file, stderr=subprocess.STDOUT, env=env,
                cwd=REPO, start_new_session=True)
        sim = children["sim"]
        while sim.poll() is None:
            for name, child in children.items():
                if name != "sim" and child.poll() is not None:
                    raise DistributedRunError(f"{name} exited with code {child.returncode} during the episode:\n"
                                              f"{_tail(out / f'{name}.log')}")
            if time.monotonic() > deadline:
                raise DistributedRunError(f"the episode did not finish within {timeout:.0f} s")
            time.sleep(0.05)
        if sim.returncode != 0:
            raise DistributedRunError(f"sim exited with code {sim.returncode}:\n{_tail(out / 'sim.log')}")
        for name, child in children.items():
            if name != "sim":
                _kill(child, signal.SIGTERM)
        for name, child in children.items():
            try:
                child.wait(timeout=max(1.0, min(10.0, deadline - time.monotonic())))
            except subprocess.TimeoutExpired:
                pass
        try:
            return json.loads(metrics_path.read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:
            raise DistributedRunError(f"sim wrote no readable {metrics_path}: {exc}") from None
    finally:
        for child in children.values():
            if child.poll() is None:
                _kill(child, signal.SIGKILL)
        for child in children.values():
            try:
                child.wait(timeout=5.0)
            except subprocess.TimeoutExpired:
                pass
        for log_file in logs:
            log_file.close()
