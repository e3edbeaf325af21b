"""``socnav run``: one episode, all cores in one process (fast) or each service as its own process.

Writes ``metrics.json`` (the per-episode metrics of ARCHITECTURE.md), ``trajectory.npz``,
``trajectory.png`` (room, obstacles, pedestrians' tracks, the global path with its 2-sigma band,
the robot's track coloured by time, the ticks a fallback drove) and ``trajectory.gif`` (the same
animated; ``--no-gif`` skips it) to ``--out``. ``--distributed`` starts the ``episode`` stack (``deploy/stacks/episode.yaml``: the sim,
pedestrians, local planner and, with ``--global-planner``, the global planner) as separate OS
processes talking over Zenoh on loopback in lockstep, which gives the same trajectory; there the
sim writes the files and sees neither the path nor who drove, so no GIF is written (``socnav demo``
rebuilds both from its recording).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from services.global_planner import registry as global_registry
from services.planners import build_navigator, navigator, navigator_help, navigator_names
from services.stack.inprocess import run_episode
from services.tools.evaluate_cmd import MAX_DT, control_period
from shared import scenarios
from shared.cli import command_parser
from shared.episode import DEFAULT_DT, write_episode
from shared.errors import ScenarioError


def build_parser(prog: str) -> argparse.ArgumentParser:
    parser = command_parser(prog, __doc__)
    parser.add_argument("--scenario", required=True, help="scenario or suite JSON file")
    parser.add_argument("--name", default=None, help="scenario name when the file is a suite (default: first)")
    parser.add_argument("--planner", default="sfm", choices=navigator_names(), metavar="NAME",
                        help=navigator_help("sfm"))
    parser.add_argument("--global-planner", default=None, choices=global_registry.names(),
                        help="give a local planner this global planner's path (the SFM expert follows it)")
    parser.add_argument("--distributed", action="store_true",
                        help="run each service as its own process over Zenoh (lockstep)")
    parser.add_argument("--out", default="out/run", help="output directory (default out/run)")
    parser.add_argument("--dt", type=float, default=DEFAULT_DT, metavar="SECONDS",
                        help=f"control period and sim step, s, in (0, {MAX_DT:g}] (default {DEFAULT_DT}, 20 Hz), "
                             "as socnav evaluate --dt; with --distributed every node gets it")
    parser.add_argument("--no-gif", dest="gif", action="store_false",
                        help="do not write trajectory.gif (in process)")
    parser.add_argument("--timeout", type=float, default=300.0,
                        help="wall-clock limit for a distributed run, s")
    return parser


def pick_scenario(path: str, name: str | None) -> scenarios.Scenario:
    suite = scenarios.load(path)
    if name is None:
        return suite[0]
    for scenario in suite:
        if scenario.name == name:
            return scenario
    raise ScenarioError(f"{path}: --name: no scenario named {name!r}")


def run(args: argparse.Namespace) -> int:
    scenario = pick_scenario(args.scenario, args.name)
    spec = navigator(args.planner, args.global_planner)
    dt = control_period(args.dt)
    out = Path(args.out)
    if args.distributed:
        from services.stack.launch import run_distributed

        metrics = run_distributed(args.scenario, scenario.name, spec.name, out, args.timeout,
                                  dt=dt, global_planner=args.global_planner)
    else:
        planner, replanner = build_navigator(spec)
        result = run_episode(scenario, planner, dt=dt, global_planner=replanner)
        metrics = write_episode(result, scenario, out, spec.name, {"local_planner": spec.local_planner,
                                                                   "global_planner": spec.global_planner},
                                gif=args.gif)
    written = ["metrics.json", "trajectory.npz", "trajectory.png"]
    if args.gif and not args.distributed:
        written.append("trajectory.gif")
    print(json.dumps(metrics))
    print("wrote " + ", ".join(f"{out}/{name}" for name in written))
    return 0
