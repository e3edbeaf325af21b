"""``socnav bench``: speed benchmarks, written as ``{"NAME": {"value", "unit", "floor", "ratio"}}``.

``floor`` is the target a value must reach (None when there is none) and ``ratio`` is
value / floor. Benchmarks are grouped; name the groups to run (default: all).

- ``sim``: in-process episode speed (simulator + SFM crowd + SFM expert) with 0, 10 and 20
  pedestrians, as a multiple of real time; target 200x with 10 pedestrians.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path
from typing import Callable

import numpy as np

from shared import scenarios
from shared.errors import SocnavError

Figures = dict[str, dict]


def figure(value: float, unit: str, floor: float | None = None) -> dict:
    return {"value": value, "unit": unit, "floor": floor,
            "ratio": (value / floor) if floor else None}


def crowd_scenario(pedestrians: int, seed: int) -> scenarios.Scenario:
    """Paper start/goal, one obstacle and `pedestrians` looping walkers, so none stop early."""
    rng = np.random.default_rng(seed)
    walkers = []
    for i in range(pedestrians):
        y = 1.5 + 11.0 * (i + 0.5) / max(pedestrians, 1)
        side = 1.0 if i % 2 else -1.0
        walkers.append({"start": [round(side * 3.4, 3), round(y, 3)],
                        "goal": [round(-side * 3.4, 3), round(float(rng.uniform(1.5, 12.5)), 3)],
                        "speed": 1.2, "loop": True})
    return scenarios.parse({
        "name": f"bench-{pedestrians}ped-{seed}", "seed": seed, "time_limit": 40.0,
        "robot": {"start": [-1.0, 0.0], "goal": [1.0, 13.0]},
        "obstacles": [{"center": [0.3, 6.5], "radius": 0.4}],
        "pedestrians": walkers,
    })[0]


def bench_sim(repeat: int) -> Figures:
    from services.local_planner import registry
    from services.runner import run_episode

    figures: Figures = {}
    for count in (0, 10, 20):
        sim_time = wall = 0.0
        ticks = 0
        for seed in range(repeat):
            scenario = crowd_scenario(count, seed)
            planner = registry.make("sfm")
            start = time.perf_counter()
            result = run_episode(scenario, planner)
            wall += time.perf_counter() - start
            sim_time += float(result.times[-1])
            ticks += len(result.times)
        figures[f"sim_realtime_factor_{count}ped"] = figure(
            sim_time / wall, "x real time", 200.0 if count == 10 else None)
        figures[f"sim_tick_{count}ped_us"] = figure(wall / ticks * 1e6, "us per tick")
    return figures


GROUPS: dict[str, Callable[[int], Figures]] = {"sim": bench_sim}


def build_parser(prog: str) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=prog, description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("groups", nargs="*", metavar="GROUP",
                        help=f"benchmark groups to run: {', '.join(GROUPS)} (default: all)")
    parser.add_argument("--out", default="out/bench.json", help="output JSON file")
    parser.add_argument("--repeat", type=int, default=3, help="episodes per measurement")
    return parser


def run(args: argparse.Namespace) -> int:
    unknown = [g for g in args.groups if g not in GROUPS]
    if unknown:
        raise SocnavError(f"GROUP: unknown benchmark group {unknown[0]!r} (known: {', '.join(GROUPS)})")
    figures: Figures = {}
    for group in args.groups or list(GROUPS):
        figures.update(GROUPS[group](args.repeat))
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    tmp.write_text(json.dumps(figures, indent=1) + "\n")
    os.replace(tmp, out)
    for name, entry in figures.items():
        target = f" (target {entry['floor']:g}, ratio {entry['ratio']:.2f})" if entry["floor"] else ""
        print(f"{name}: {entry['value']:.1f} {entry['unit']}{target}")
    return 0
