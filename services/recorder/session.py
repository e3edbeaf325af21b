"""A recorded lockstep session: sim + pedestrians + local planner + recorder as OS processes.

Topology (loopback, multicast off): the recorder listens on its own endpoint and every service
connects to it directly, so no message reaches the recorder second-hand; the sim listens on a
second endpoint the participants connect to. The sim waits for ``recorder`` among its
participants, so recording starts before tick 0. Used by ``socnav goldens`` and the tests.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from services.distributed import REPO, DistributedRunError, _kill, _tail, free_port


def service_commands(scenario_file, out_dir, mcap_path, planner: str = "sfm", *, timing: str = "lockstep",
                     scenario_name: str | None = None, metadata: dict[str, str] | None = None,
                     sim_args: list[str] | None = None) -> dict[str, list[str]]:
    """The ``socnav`` argument lists of the four services, recorder first."""
    sim_endpoint, rec_endpoint = f"tcp/127.0.0.1:{free_port()}", f"tcp/127.0.0.1:{free_port()}"
    scenario = ["--scenario", str(scenario_file)] + (["--scenario-name", scenario_name] if scenario_name else [])
    base = ["--mode", "peer", "--no-multicast"]
    peer = [*base, "--connect", sim_endpoint, "--connect", rec_endpoint]
    meta = [f"--metadata={name}={value}" for name, value in (metadata or {}).items()]
    return {
        "recorder": ["recorder", "--out", str(mcap_path), *meta, *base, "--listen", rec_endpoint],
        "sim": ["sim", *scenario, "--timing", timing, "--participants", "pedestrians,local-planner,recorder",
                "--out", str(out_dir), *(sim_args or []), *base, "--listen", sim_endpoint,
                "--connect", rec_endpoint],
        "pedestrians": ["pedestrians", *scenario, "--timing", timing, *peer],
        "local-planner": ["local-planner", "--planner", planner, "--timing", timing, *peer],
    }


def record_session(scenario_file, out_dir, mcap_path, planner: str = "sfm", *, scenario_name: str | None = None,
                   metadata: dict[str, str] | None = None, timeout: float = 120.0,
                   log_level: str = "WARNING") -> dict[str, Any]:
    """Run one lockstep episode with the recorder; returns {"metrics": sim metrics, "recorder": report}.

    No child outlives the call; a failure raises DistributedRunError with the log's tail.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    commands = service_commands(scenario_file, out, mcap_path, planner, scenario_name=scenario_name,
                                metadata=metadata)
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    children: dict[str, subprocess.Popen] = {}
    logs = []
    deadline = time.monotonic() + timeout
    try:
        for name, args in commands.items():
            log_file = open(out / f"{name}.log", "w", encoding="utf-8")
            logs.append(log_file)
            children[name] = subprocess.Popen(
                [sys.executable, "-m", "services.cli", "--log-level", log_level, *args],
                stdin=subprocess.DEVNULL, stdout=subprocess.PIPE if name == "recorder" else log_file,
                stderr=log_file, env=env, cwd=REPO, start_new_session=True, text=True)
        sim = children["sim"]
        while sim.poll() is None:
            for name, child in children.items():
                if name != "sim" and child.poll() is not None:
                    raise DistributedRunError(f"{name} exited with code {child.returncode}:\n{_tail(out / f'{name}.log')}")
            if time.monotonic() > deadline:
                raise DistributedRunError(f"the episode did not finish within {timeout:.0f} s")
            time.sleep(0.05)
        if sim.returncode != 0:
            raise DistributedRunError(f"sim exited with code {sim.returncode}:\n{_tail(out / 'sim.log')}")
        for name in ("pedestrians", "local-planner", "recorder"):
            _kill(children[name], signal.SIGTERM)
        report_line, _ = children["recorder"].communicate(timeout=max(5.0, deadline - time.monotonic()))
        if children["recorder"].returncode != 0:
            raise DistributedRunError(f"recorder exited with code {children['recorder'].returncode}:\n"
                                      f"{_tail(out / 'recorder.log')}")
        metrics = json.loads((out / "metrics.json").read_text(encoding="utf-8"))
        return {"metrics": metrics, "recorder": json.loads(report_line.strip().splitlines()[-1])}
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
