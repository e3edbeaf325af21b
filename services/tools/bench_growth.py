"""``socnav bench`` groups for how cost grows with agents, and what every service process holds in memory.

- ``growth``: in process, one thread: the simulator's tick (``Simulator.step``) and the SFM crowd's
  step with 0-200 pedestrians; the crowd-aware local planners' ``step`` (``cnp-crowd``, ``vo``) with
  1-200 agents in view; the ``cnp`` global plan with 1-8 obstacles.
- ``robots``: lockstep ticks/s with 1-4 robots (sim, pedestrians and ``sfm`` local planner each,
  namespaced by robot id as in ``deploy/stacks/robot.yaml``) on one router, per robot and in all.
- ``memory``: steady-state RSS (MB) of every process of the episode stack (router, sim,
  pedestrians, ``cnp`` global planner, local planner, recorder) in a realtime run, with ``sfm``
  and with ``cnp-switch-fallback`` as the local planner, and whether each process loaded torch
  (only model-running ones should). Target: at most 300 MB each.

Each curve gets a growth exponent (:func:`growth_exponent`: about 1 for linear, 2 for quadratic,
0 for flat), reported as ``growth_<curve>_exponent`` with 1.0 as the bound, and
:func:`write_plot` draws every curve into the PNG beside the bench JSON.
"""

from __future__ import annotations

import json
import math
import threading
import time
from pathlib import Path

import numpy as np

from shared import scenarios
from shared.errors import SocnavError

Figures = dict[str, dict]

PEDESTRIANS = (0, 10, 20, 50, 100, 200)
AGENTS = (1, 2, 5, 10, 20, 30, 40, 50, 100, 200)
OBSTACLES = (1, 2, 3, 4, 5, 6, 7, 8)
ROBOTS = (1, 2, 3, 4)
ROBOT_IDS = ("robotino", "beta", "gamma", "delta")
CROWD_GROWTH_LIMIT = 4.0
"""The most a 200-pedestrian crowd step may cost, in 50-pedestrian steps (linear growth)."""
RSS_LIMIT_MB = 300.0
"""The most a service process may hold resident (MB)."""

CURVES: dict[str, tuple[str, tuple[int, ...], str, str]] = {
    "sim_step": ("growth_sim_step_{n}ped_us", PEDESTRIANS, "pedestrians", "simulator tick (us)"),
    "crowd_step": ("growth_crowd_step_{n}ped_us", PEDESTRIANS, "pedestrians", "SFM crowd step (us)"),
    "cnp_crowd_step": ("growth_cnp_crowd_step_{n}agents_us", AGENTS, "agents in view", "cnp-crowd step (us)"),
    "vo_step": ("growth_vo_step_{n}agents_us", AGENTS, "agents in view", "vo step (us)"),
    "global_plan": ("growth_global_plan_{n}obstacles_ms", OBSTACLES, "obstacles", "cnp global plan (ms)"),
    "lockstep_robot": ("growth_lockstep_{n}robots_ticks_per_s", ROBOTS, "robots", "lockstep ticks/s per robot"),
}
"""curve -> (figure name pattern, agent counts, x label, y label)."""


def figure(value: float, unit: str, floor: float | None = None) -> dict:
    return {"value": value, "unit": unit, "floor": floor, "ratio": (value / floor) if floor else None}


def growth_exponent(counts, values, cost: bool = True) -> float:
    """How the cost beyond the smallest count grows over the upper half of the counts: the slope of
    log(cost - cost at the smallest count) against log(count), by least squares (1: linear, 2:
    quadratic; a flat curve about 0, its noise-level extra cost clamped at 1 % of the base).

    ``cost=False`` takes ``values`` as rates (ticks/s) of a shared machine: the cost is 1 / rate and
    the slope is taken over every count without removing a base (1: each added robot slows every
    robot in proportion, as when they share the same cores).
    """
    counts = np.asarray(counts, float)
    if not cost:
        slope, _ = np.polyfit(np.log(counts), -np.log(np.asarray(values, float)), 1)
        return float(slope)
    costs = np.asarray(values, float)
    extra = np.maximum(costs - costs[0], 0.01 * abs(costs[0]) + 1e-12)
    upper = counts >= np.median(counts[1:])
    slope, _ = np.polyfit(np.log(counts[upper]), np.log(extra[upper]), 1)
    return float(slope)


def _exponent_figures(figures: Figures) -> Figures:
    out: Figures = {}
    for curve, (pattern, counts, _x, _y) in CURVES.items():
        names = [pattern.format(n=n) for n in counts]
        if all(name in figures for name in names):
            values = [figures[name]["value"] for name in names]
            exponent = growth_exponent(counts, values, cost=curve != "lockstep_robot")
            out[f"growth_{curve}_exponent"] = figure(exponent, "log-log slope", 1.0)
    return out


def _crowd_of(count: int, seed: int) -> scenarios.Scenario:
    """``count`` looping walkers on a 0.65 m grid over the room (start and goal grid points drawn by
    ``seed``), the robot standing below them at (0, -0.5); more than a scenario file's
    :data:`MAX_PER_FILE` are validated in files of that many and joined."""
    rng = np.random.default_rng(seed)
    grid = [(round(x, 3), round(y, 3)) for y in np.arange(1.0, 13.6, 0.65) for x in np.arange(-3.5, 3.6, 0.65)]
    picks = rng.permutation(len(grid))[:count]
    goals = (picks + rng.integers(1, len(grid), count)) % len(grid)  # never the walker's own start
    walkers = [{"start": list(grid[i]), "goal": list(grid[j]), "loop": True, "speed": 1.0}
               for i, j in zip(picks, goals)]
    base = {"name": f"growth-{count}ped-{seed}", "seed": seed, "time_limit": 1000.0,
            "robot": {"start": [0.0, -0.5], "goal": [0.0, 13.0]},
            "obstacles": [{"center": [2.5, -0.3], "radius": 0.3}]}
    scenario = scenarios.parse(dict(base, pedestrians=walkers[:MAX_PER_FILE]))[0]
    extra = [p for first in range(MAX_PER_FILE, len(walkers), MAX_PER_FILE)
             for p in scenarios.parse(dict(base, pedestrians=walkers[first:first + MAX_PER_FILE]))[0].pedestrians]
    return scenario.model_copy(update={"pedestrians": [*scenario.pedestrians, *extra]}) if extra else scenario


MAX_PER_FILE = 64
"""Pedestrians a scenario file may hold; the in-process crowd takes more (each walker validated)."""


def _time_ticks(count: int, ticks: int, every_pair: bool = False) -> tuple[float, float]:
    """Median (simulator step, crowd step) in us over ``ticks`` ticks with ``count`` pedestrians
    (the robot standing still; an episode that ends early is followed by the next seed); with
    ``every_pair``, each pedestrian feels every other one (the reference of the neighbour cap)."""
    from services.pedestrians import make_crowd
    from services.pedestrians.core import PedestrianCrowd
    from services.sim.core import Simulator

    sim_times: list[float] = []
    crowd_times: list[float] = []
    seed = 0
    while len(sim_times) < ticks:
        scenario = _crowd_of(count, seed)
        sim = Simulator(scenario)
        crowd = None
        if scenario.pedestrians:
            crowd = PedestrianCrowd(scenario, neighbours=None) if every_pair else make_crowd(scenario)
        if crowd is not None:
            sim.place_pedestrians(crowd.states())
        while len(sim_times) < ticks and not sim.done:
            view = sim.view()
            if crowd is not None:
                began = time.perf_counter()
                states = crowd.step(sim.dt, view.robot, view.obstacles)
                crowd_times.append(time.perf_counter() - began)
                sim.set_pedestrians(states)
            began = time.perf_counter()
            sim.step((0.0, 0.0, 0.0))
            sim_times.append(time.perf_counter() - began)
        seed += 1
    return float(np.median(sim_times)) * 1e6, float(np.median(crowd_times or [0.0])) * 1e6


def bench_sim_growth(ticks: int) -> Figures:
    """Median simulator step and SFM crowd step per tick with each pedestrian count, after an untimed
    warm-up (imports, compiled kernels)."""
    _time_ticks(2, 20)
    figures: Figures = {}
    for count in PEDESTRIANS:
        sim_us, crowd_us = _time_ticks(count, ticks)
        figures[CURVES["sim_step"][0].format(n=count)] = figure(sim_us, "us per tick")
        figures[CURVES["crowd_step"][0].format(n=count)] = figure(crowd_us, "us per tick")
    pattern, most = CURVES["crowd_step"][0], max(PEDESTRIANS)
    ratio = figures[pattern.format(n=most)]["value"] / figures[pattern.format(n=50)]["value"]
    figures[f"growth_crowd_step_{most}ped_over_50"] = figure(ratio, "times the 50-pedestrian step", CROWD_GROWTH_LIMIT)
    figures[f"growth_crowd_step_every_pair_{most}ped_us"] = figure(
        _time_ticks(most, ticks, every_pair=True)[1], "us per tick (reference: every pair)")
    return figures


def _agent_views(count: int, steps: int, seed: int) -> list:
    """``steps`` consecutive world views with ``count`` pedestrians 0.8-5 m round the robot (inside
    ``cnp-crowd``'s 6 m agent range), walking at up to 1.2 m/s; seeded."""
    from shared.planning import WorldView

    rng = np.random.default_rng(seed)
    views = []
    for k in range(steps):
        distance = rng.uniform(0.8, 5.0, count)
        angle = rng.uniform(-math.pi, math.pi, count)
        heading = rng.uniform(-math.pi, math.pi, count)
        speed = rng.uniform(0.0, 1.2, count)
        peds = np.column_stack([distance * np.cos(angle), 6.5 + distance * np.sin(angle), np.full(count, 0.3),
                                speed * np.cos(heading), speed * np.sin(heading)])
        views.append(WorldView(time=k * 0.05, robot=np.array([0.0, 6.5, math.pi / 2, 0.0, 0.3, 0.0]),
                               goal=np.array([0.0, 13.0]), obstacles=np.zeros((0, 5)), pedestrians=peds,
                               room=np.array([-4.0, 4.0, -1.0, 14.0])))
    return views


def bench_planner_growth(steps: int) -> Figures:
    """Median ``step`` of ``cnp-crowd`` and ``vo`` with each number of agents in view (one torch thread)."""
    import torch

    from services.local_planner import registry

    torch.set_num_threads(1)
    figures: Figures = {}
    for name, curve in (("cnp-crowd", "cnp_crowd_step"), ("vo", "vo_step")):
        planner = registry.make(name)
        planner.reset()
        for view in _agent_views(5, 20, 0):
            planner.step(view)
        for count in AGENTS:
            planner.reset()
            timings = []
            for view in _agent_views(count, steps, count):
                began = time.perf_counter()
                planner.step(view)
                timings.append((time.perf_counter() - began) * 1e6)
            figures[CURVES[curve][0].format(n=count)] = figure(float(np.median(timings)), "us")
    return figures


def _obstacle_scene(count: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(start, goal, obstacles, room) of a paper-room scene with ``count`` non-overlapping 0.3-0.5 m
    discs between start and goal; seeded."""
    rng = np.random.default_rng(seed)
    discs: list[tuple[float, float, float]] = []
    while len(discs) < count:
        x, y, r = rng.uniform(-2.5, 2.5), rng.uniform(2.0, 11.0), rng.uniform(0.3, 0.5)
        if all(math.hypot(x - a, y - b) > r + c + 0.5 for a, b, c in discs):
            discs.append((x, y, r))
    obstacles = np.array([[x, y, r, 0.0, 0.0] for x, y, r in discs])
    return np.array([0.0, 0.0]), np.array([0.0, 13.0]), obstacles, np.array([-4.0, 4.0, -1.0, 14.0])


def bench_global_growth(scenes: int) -> Figures:
    """Median ``cnp`` (mode selection) plan time over ``scenes`` scenes per obstacle count (one torch thread)."""
    import torch

    from services.global_planner import registry

    torch.set_num_threads(1)
    planner = registry.make("cnp")
    planner.plan(*_obstacle_scene(2, 999))
    figures: Figures = {}
    for count in OBSTACLES:
        timings = []
        for seed in range(scenes):
            scene = _obstacle_scene(count, 1000 * count + seed)
            began = time.perf_counter()
            planner.plan(*scene)
            timings.append((time.perf_counter() - began) * 1e3)
        figures[CURVES["global_plan"][0].format(n=count)] = figure(float(np.median(timings)), "ms")
    return figures


def bench_growth(repeat: int) -> Figures:
    """The in-process growth curves (sim and crowd, local planners, global plan) and their exponents."""
    figures: Figures = {}
    figures.update(bench_sim_growth(200 * max(1, repeat)))
    figures.update(bench_planner_growth(100 * max(1, repeat)))
    figures.update(bench_global_growth(10 * max(1, repeat)))
    figures.update(_exponent_figures(figures))
    return figures


def run_robots(count: int, out: Path, scenario_file: Path, timeout: float = 300.0) -> list[float]:
    """``count`` robots in lockstep on one router (``deploy/stacks/robot.yaml``'s nodes, robot ids
    :data:`ROBOT_IDS`); each sim's ticks/s from its first tick to the outcome."""
    import contextlib

    from services.stack.launch import DistributedRunError, Launch, load_stack

    stack = load_stack("robot")
    deadline = time.monotonic() + timeout
    base = {"scenario": scenario_file, "timing": "lockstep"}
    quiet = {"log_level": "WARNING", "max_restarts": 0, "observe": False}
    try:
        with contextlib.ExitStack() as launches:
            router = launches.enter_context(Launch(stack, base, only=[stack.zenoh.router], log_dir=out, **quiet))
            router.start(deadline)
            robots = [launches.enter_context(Launch(stack, dict(base, robot=robot, connect=router.connect,
                                                                out=out / robot),
                                                    skip=[stack.zenoh.router], log_dir=out / f"{robot}-logs", **quiet))
                      for robot in ROBOT_IDS[:count]]
            for launch in robots:
                launch.start(deadline)
            for launch in robots:  # every node stays up until every sim has finished
                launch.supervise(deadline=deadline)
            for launch in robots:
                launch.finish(deadline)
    except DistributedRunError as exc:
        raise SocnavError(f"bench robots ({count}): {exc}") from None
    return [float(json.loads((out / robot / "metrics.json").read_text())["ticks_per_s"])
            for robot in ROBOT_IDS[:count]]


def bench_robots(repeat: int) -> Figures:
    """Lockstep ticks/s with 1-4 robots at once (5 pedestrians each): per robot (mean) and in all."""
    import tempfile

    from services.tools.bench_cmd import crowd_scenario

    figures: Figures = {}
    with tempfile.TemporaryDirectory() as tmp:
        scenario_file = Path(tmp) / "scenario.json"
        scenarios.save([crowd_scenario(5, 0)], scenario_file)
        for count in ROBOTS:
            best: list[float] = []
            for i in range(max(1, repeat)):
                rates = run_robots(count, Path(tmp) / f"r{count}-{i}", scenario_file)
                best = max(best, rates, key=lambda r: sum(r) if r else 0.0)
            figures[CURVES["lockstep_robot"][0].format(n=count)] = figure(sum(best) / count, "ticks/s")
            figures[f"growth_lockstep_{count}robots_total_ticks_per_s"] = figure(sum(best), "ticks/s")
    figures.update(_exponent_figures(figures))
    return figures


def rss_mb(pid: int) -> float:
    """Resident set size of a process (MB), from /proc."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    raise ValueError(f"/proc/{pid}/status has no VmRSS")


def loads_torch(pid: int) -> bool:
    """Whether a process has torch's shared library mapped."""
    return "libtorch" in Path(f"/proc/{pid}/maps").read_text()


def measure_stack_memory(planner: str, out: Path, settle: float = 4.0, samples: int = 5) -> dict[str, tuple]:
    """The episode stack in realtime (``cnp`` global planner, recorder, ``planner`` local planner) on
    a looping-crowd scene (about 15 s to the goal): per node, (median RSS over ``samples`` samples, MB, taken ``settle`` s
    after tick 0 and 0.5 s apart, torch loaded)."""
    from services.stack.launch import load_stack, program_launch
    from services.tools.bench_cmd import crowd_scenario
    from shared import keys
    from shared.bus import Bus, ZenohOptions
    from shared.messages import ClockTick

    out.mkdir(parents=True, exist_ok=True)
    scenario_file = out / "scenario.json"
    scenarios.save([crowd_scenario(10, 3).model_copy(update={"time_limit": 600.0})], scenario_file)
    params = {"scenario": scenario_file, "planner": planner, "global_planner": "cnp", "timing": "realtime",
              "out": out / "run", "recording": out / "run.mcap"}
    deadline = time.monotonic() + 120
    measured: dict[str, tuple] = {}
    with program_launch(load_stack("episode"), params, out, "WARNING") as run:
        run.start(deadline, nodes=[])
        with Bus.open(ZenohOptions(mode="client", connect=[run.connect], multicast=False)) as bus:
            ticked = threading.Event()
            bus.subscribe(keys.RobotKeys().clock, ClockTick, lambda _k, tick: tick.tick >= 1 and ticked.set())
            run.start(deadline)
            if not ticked.wait(60.0):
                raise SocnavError(f"bench memory ({planner}): the stack never ticked")
        time.sleep(settle)
        children = run.children
        readings: dict[str, list[float]] = {name: [] for name in children}
        for _ in range(samples):
            for name, child in children.items():
                if child.poll() is None:
                    readings[name].append(rss_mb(child.pid))
            time.sleep(0.5)
        for name, child in children.items():
            if not readings[name]:
                raise SocnavError(f"bench memory ({planner}): {name} exited before it was measured")
            measured[name] = (float(np.median(readings[name])), loads_torch(child.pid))
    return measured


def bench_memory(repeat: int) -> Figures:
    """Steady-state RSS of every service process, with ``sfm`` and ``cnp-switch-fallback`` as the
    local planner (the other nodes from the ``sfm`` run), and whether each loaded torch."""
    import tempfile

    figures: Figures = {}
    with tempfile.TemporaryDirectory() as tmp:
        for planner, tag in (("sfm", "sfm"), ("cnp-switch-fallback", "cnp")):
            measured = measure_stack_memory(planner, Path(tmp) / tag)
            for node, (rss, torch_loaded) in measured.items():
                if tag == "cnp" and node != "local-planner":
                    continue
                label = node.replace("-", "_") + (f"_{tag}" if node == "local-planner" else "")
                figures[f"rss_{label}_mb"] = figure(rss, "MB", RSS_LIMIT_MB)
                figures[f"torch_loaded_{label}"] = figure(float(torch_loaded), "bool")
    return figures


GROUPS = {"growth": bench_growth, "robots": bench_robots, "memory": bench_memory}
"""This module's ``socnav bench`` groups."""


def write_plot(figures: Figures, out_png: Path) -> bool:
    """Every growth curve present in ``figures`` as one panel of ``out_png`` (nothing written, False, when none)."""
    panels = []
    for curve, (pattern, counts, xlabel, ylabel) in CURVES.items():
        points = [(n, figures[pattern.format(n=n)]["value"]) for n in counts if pattern.format(n=n) in figures]
        if points:
            exponent = figures.get(f"growth_{curve}_exponent", {}).get("value")
            panels.append((curve, points, xlabel, ylabel, exponent))
    if not panels:
        return False
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    columns = min(3, len(panels))
    rows = math.ceil(len(panels) / columns)
    fig, axes = plt.subplots(rows, columns, figsize=(4.2 * columns, 3.3 * rows), squeeze=False)
    for ax, (curve, points, xlabel, ylabel, exponent) in zip(axes.flat, panels):
        xs, ys = zip(*points)
        ax.plot(xs, ys, "o-", color="tab:blue")
        if len(xs) > 1 and curve != "lockstep_robot":
            slope = (ys[-1] - ys[0]) / (xs[-1] - xs[0])
            ax.plot(xs, [ys[0] + slope * (x - xs[0]) for x in xs], "--", color="0.6", label="linear through ends")
            ax.legend(fontsize=7)
        ax.set_xlabel(xlabel)
        ax.set_ylabel(ylabel)
        ax.set_title(curve.replace("_", " ") + ("" if exponent is None else f"  (exponent {exponent:.2f})"),
                     fontsize=9)
        ax.set_ylim(bottom=0)
    for ax in list(axes.flat)[len(panels):]:
        ax.axis("off")
    fig.tight_layout()
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png, dpi=100)
    plt.close(fig)
    return True
