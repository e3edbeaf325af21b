"""``socnav bench control``: the realtime control loop of the ``control`` stacks as processes
(``deploy/stacks/control.yaml``, ``control-composed.yaml``), its state -> command latency seen by
an observer and its floors measured in the same run (``services.tools.bench_cmd`` describes the
figures)."""

from __future__ import annotations

import threading
import time
from pathlib import Path

from shared import scenarios
from shared.errors import SocnavError

Figures = dict[str, dict]

CONTROL_MEDIAN_CAP = 0.5
"""ms: the state -> command median's floor is at most this."""
CONTROL_P99 = 2.0
"""ms: the state -> command p99's floor."""
CONTROL_PERIOD = 0.05
"""s: the spacing of the paced probes, the sim's control period (20 Hz)."""
CONTROL_PLANNERS = (("cnp-local", "control_latency"), ("sfm", "control_latency_sfm"), ("cnp", "control_latency_cnp"))
"""The local planners (or navigators: ``cnp`` adds its global planner as a process) of the bench."""


def _step_times(planners: list[str], scenario: scenarios.Scenario) -> dict[str, float]:
    """Median ``step`` time (ms) of each local planner in this process on one thread, on the world
    views of an expert episode of the bench's scenario: the model's part of the control floor. A
    navigator's local planner steps on the views with its global planner's path in them."""
    import torch

    from services.planners import build_navigator, navigator
    from services.tools.bench_cmd import expert_views, percentile

    torch.set_num_threads(1)
    views = expert_views([scenario])
    medians = {}
    for name in planners:
        planner, replanner = build_navigator(navigator(name))
        planner.reset()
        if replanner is not None:
            replanner.reset()
        timings = []
        for view in views:
            if replanner is not None:
                replanner.update(view)
                view = replanner.with_path(view)
            began = time.perf_counter()
            planner.step(view)
            timings.append((time.perf_counter() - began) * 1e3)
        medians[name] = percentile(timings, 50)
    return medians


CONTROL_STACKS = (("control", "", {}), ("control-composed", "_composed", {}),
                  ("control-composed", "_composed_rt", {"cpu_latency": 0}))
"""The control loop as separate processes, then with the sim and the planner composed into one
(``socnav compose``; figures ``*_composed_*``), then composed and holding a PM QoS request that
keeps the CPUs from halting (``--cpu-latency 0``, root only; ``*_composed_rt_*``)."""


def _control_latencies(stack_name: str, planner: str, scenario_file: Path, out: Path, repeat: int,
                       ping: bool, extra: dict) -> tuple[list[float], dict | None, dict | None]:
    """State -> command latencies (ms) of one run of a control stack seen from this observer, and
    with ``ping`` the back-to-back and paced round trips to its pong (no latency taken meanwhile)."""
    from services.planners import navigator
    from services.stack.launch import load_stack, program_launch
    from services.tools.bus_cmd import measure_round_trips
    from shared import keys
    from shared.bus import Bus, ZenohOptions
    from shared.messages import RobotState, VelocityCommand

    robot = keys.RobotKeys()
    state_at: dict[int, float] = {}
    command_at: dict[int, float] = {}
    pinging = threading.Event()
    rtt = paced = None
    spec = navigator(planner)
    params = {"scenario": scenario_file, "planner": spec.local_planner, "global_planner": spec.global_planner,
              "max_ticks": 300 * max(1, repeat), **extra}
    deadline = time.monotonic() + 60 + 15 * repeat
    with program_launch(load_stack(stack_name), params, out, "WARNING") as run:
        run.start(deadline, nodes=[])
        with Bus.open(ZenohOptions(mode="client", connect=[run.connect], multicast=False)) as bus:
            bus.subscribe(robot.state, RobotState, lambda _k, m: pinging.is_set()
                          or state_at.setdefault(m.seq, time.perf_counter()))
            bus.subscribe(robot.cmd_vel, VelocityCommand,
                          lambda _k, m: command_at.setdefault(m.seq, time.perf_counter()))
            run.start(deadline)
            if ping:
                alive = threading.Event()
                bus.watch_liveliness(keys.alive("pong"), lambda _k, up: up and alive.set())
                if not alive.wait(30.0):
                    raise SocnavError("bench control: the pong process never came alive")
                pinging.set()
                rtt = measure_round_trips(bus, 500 * max(1, repeat))
                paced = measure_round_trips(bus, 100 * max(1, repeat), interval=CONTROL_PERIOD)
                time.sleep(0.01)
                pinging.clear()
            run.finish(deadline)
    latencies = [(command_at[k] - state_at[k]) * 1e3 for k in state_at if k in command_at]
    if len(latencies) < 50:
        raise SocnavError(f"bench control ({stack_name}, {planner}): only {len(latencies)} commands matched a state")
    return latencies, rtt, paced


def bench_control(repeat: int) -> Figures:
    """The ``control`` stack (deploy/stacks/control.yaml) as OS processes over Zenoh (loopback):
    a realtime sim, a local planner and a ``socnav bus pong``, clients of the stack's router, as
    is this observer process; then ``control-composed``, the same with the sim and the planner in
    one process on one session. Control latency = time from a robot state to the planner's
    command for it (matched by seq), both seen here; Zenoh RTT = ping to the pong (through the
    router). The floors come from the same run: the round trip and each planner's step in this
    process."""
    import tempfile

    from services.tools.bench_cmd import figure, percentile

    figures: Figures = {}
    scenario = scenarios.generate("paper", 1, 7)[0]
    latencies: dict[tuple[str, str], list[float]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        scenario_file = Path(tmp) / "scenario.json"
        scenarios.save([scenario], scenario_file)
        for stack_name, suffix, extra in CONTROL_STACKS:
            for planner, _ in CONTROL_PLANNERS:
                ping = stack_name == "control" and planner == "sfm"
                measured, round_trip, paced_trip = _control_latencies(
                    stack_name, planner, scenario_file, Path(tmp) / f"{stack_name}{suffix}" / planner, repeat,
                    ping, extra)
                latencies[suffix, planner] = measured
                if ping:
                    rtt, paced = round_trip, paced_trip
    steps = _step_times([planner for planner, _ in CONTROL_PLANNERS], scenario)
    figures["zenoh_rtt_median_ms"] = figure(rtt["median_ms"], "ms")
    figures["zenoh_rtt_p99_ms"] = figure(rtt["p99_ms"], "ms")
    figures["zenoh_rtt_20hz_median_ms"] = figure(paced["median_ms"], "ms")
    figures["zenoh_rtt_20hz_p99_ms"] = figure(paced["p99_ms"], "ms")
    for planner, name in CONTROL_PLANNERS:
        figures[f"{name}_step_ms"] = figure(steps[planner], "ms")
        floor = min(3.0 * (rtt["median_ms"] + steps[planner]), CONTROL_MEDIAN_CAP)
        for _, suffix, _ in CONTROL_STACKS:
            values = latencies[suffix, planner]
            figures[f"{name}{suffix}_median_ms"] = figure(percentile(values, 50), "ms", floor)
            figures[f"{name}{suffix}_p99_ms"] = figure(percentile(values, 99), "ms", CONTROL_P99)
    return figures


GROUPS = {"control": bench_control}
"""This module's ``socnav bench`` group."""
