"""A recorded lockstep session: the ``episode`` stack with its recorder (sim + pedestrians + local
planner (+ global planner) + recorder, each a client of the stack's router).

The sim waits for ``recorder`` among its participants, so recording starts before tick 0; the
recorder is stopped after the other nodes and its final report is returned. Used by
``socnav demo``, ``socnav goldens`` and the tests.
"""

from __future__ import annotations

import contextlib
import json
import time
from collections.abc import Callable
from contextlib import AbstractContextManager
from pathlib import Path
from typing import Any

from services.stack.launch import load_stack, navigator_params, program_launch


def session_params(scenario_file, out_dir, mcap_path, planner: str = "sfm", *, timing: str = "lockstep",
                   scenario_name: str | None = None, metadata: dict[str, str] | None = None,
                   global_planner: str | None = None) -> dict[str, Any]:
    """The ``episode`` stack's parameters for one recorded session (``planner``: a navigator name)."""
    return {"scenario": scenario_file, "scenario_name": scenario_name, "timing": timing, "out": out_dir,
            "recording": mcap_path, **navigator_params(planner, global_planner),
            "metadata": [f"{name}={value}" for name, value in (metadata or {}).items()]}


def record_session(scenario_file, out_dir, mcap_path, planner: str = "sfm", *, scenario_name: str | None = None,
                   metadata: dict[str, str] | None = None, timeout: float = 120.0,
                   log_level: str = "WARNING", global_planner: str | None = None,
                   watch: Callable[[str], AbstractContextManager] | None = None) -> dict[str, Any]:
    """Run one lockstep episode with the recorder; returns {"metrics": sim metrics, "recorder": report}.

    ``watch``, given the router's endpoint once it listens, opens what watches the run (``socnav
    demo --view``'s live view); it is entered before the other nodes start and left after the run.
    No child outlives the call; a failure raises DistributedRunError with the log's tail.
    """
    out = Path(out_dir)
    params = session_params(scenario_file, out, mcap_path, planner, scenario_name=scenario_name,
                            metadata=metadata, global_planner=global_planner)
    deadline = time.monotonic() + timeout
    with program_launch(load_stack("episode"), params, out, log_level) as run:
        run.start(deadline, nodes=[])   # the router alone, so that a watcher is there from the first tick
        with watch(run.connect) if watch is not None else contextlib.nullcontext():
            run.start(deadline)
            reports = run.finish(deadline)
    metrics = json.loads((out / "metrics.json").read_text(encoding="utf-8"))
    return {"metrics": metrics, "recorder": reports["recorder"]}
