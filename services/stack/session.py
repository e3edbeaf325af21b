"""A recorded lockstep session: sim + pedestrians + local planner (+ global planner) + recorder as
OS processes.

Topology (loopback, multicast off): the recorder listens on its own endpoint and every service
connects to it directly, so no message reaches the recorder second-hand; the sim listens on a
second endpoint the participants connect to. The sim waits for ``recorder`` among its
participants, so recording starts before tick 0. Used by ``socnav goldens`` and the tests.
"""

from __future__ import annotations

import json
import signal
import time
from pathlib import Path
from typing import Any

from services.stack.launch import DistributedRunError, ServiceGroup, kill_group, free_port


def service_commands(scenario_file, out_dir, mcap_path, planner: str = "sfm", *, timing: str = "lockstep",
                     scenario_name: str | None = None, metadata: dict[str, str] | None = None,
                     sim_args: list[str] | None = None, global_planner: str | None = None) -> dict[str, list[str]]:
    """The ``socnav`` argument lists of the services, recorder first (a global planner too if named)."""
    sim_endpoint, rec_endpoint = f"tcp/127.0.0.1:{free_port()}", f"tcp/127.0.0.1:{free_port()}"
    scenario = ["--scenario", str(scenario_file)] + (["--scenario-name", scenario_name] if scenario_name else [])
    base = ["--mode", "peer", "--no-multicast"]
    peer = [*base, "--connect", sim_endpoint, "--connect", rec_endpoint]
    meta = [f"--metadata={name}={value}" for name, value in (metadata or {}).items()]
    participants = "pedestrians,local-planner,recorder" + (",global-planner" if global_planner else "")
    commands = {
        "recorder": ["recorder", "--out", str(mcap_path), *meta, *base, "--listen", rec_endpoint],
        "sim": ["sim", *scenario, "--timing", timing, "--participants", participants, "--planner", planner,
                "--out", str(out_dir), *(sim_args or []), *base, "--listen", sim_endpoint,
                "--connect", rec_endpoint],
        "pedestrians": ["pedestrians", *scenario, "--timing", timing, *peer],
        "local-planner": ["local-planner", "--planner", planner, "--timing", timing, *peer,
                          *(["--path"] if global_planner else [])],
    }
    if global_planner:
        commands["global-planner"] = ["global-planner", "--planner", global_planner, "--timing", timing, *peer]
    return commands


def record_session(scenario_file, out_dir, mcap_path, planner: str = "sfm", *, scenario_name: str | None = None,
                   metadata: dict[str, str] | None = None, timeout: float = 120.0,
                   log_level: str = "WARNING", global_planner: str | None = None) -> dict[str, Any]:
    """Run one lockstep episode with the recorder; returns {"metrics": sim metrics, "recorder": report}.

    No child outlives the call; a failure raises DistributedRunError with the log's tail.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    commands = service_commands(scenario_file, out, mcap_path, planner, scenario_name=scenario_name,
                                metadata=metadata, global_planner=global_planner)
    deadline = time.monotonic() + timeout
    with ServiceGroup(out, log_level) as group:
        for name, args in commands.items():
            group.start(name, args, capture_stdout=name == "recorder")
        group.wait_for("sim", deadline)
        group.stop([name for name in commands if name not in ("sim", "recorder")], deadline)
        recorder = group.children["recorder"]
        kill_group(recorder, signal.SIGTERM)
        report_line, _ = recorder.communicate(timeout=max(5.0, deadline - time.monotonic()))
        if recorder.returncode != 0:
            raise DistributedRunError(f"recorder exited with code {recorder.returncode}:\n"
                                      f"{group.tail('recorder')}")
    metrics = json.loads((out / "metrics.json").read_text(encoding="utf-8"))
    return {"metrics": metrics, "recorder": json.loads(report_line.strip().splitlines()[-1])}
