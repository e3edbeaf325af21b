"""``socnav compare``: several planners on one scenario, in process, drawn on one figure: the
room, the other people's tracks, the person the robot replaced (a ``from-dataset`` scenario) and
each planner's track with its outcome. Prints one JSON line per planner (outcome, time, and the
displacement from the person where there is one)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from services.planners import build_navigator, navigator, navigator_help, navigator_names
from services.stack.inprocess import run_episode
from services.tools.evaluate_cmd import control_period, navigator_options, planner_weights
from services.tools.run_cmd import pick_scenario
from shared.cli import command_parser, output_file
from shared.episode import DEFAULT_DT, plot_comparison


def build_parser(prog: str) -> argparse.ArgumentParser:
    parser = command_parser(prog, __doc__)
    parser.add_argument("--scenario", required=True, help="scenario or suite JSON file")
    parser.add_argument("--name", default=None, help="scenario name when the file is a suite (default: first)")
    parser.add_argument("--planner", action="append", required=True, choices=navigator_names(), metavar="NAME",
                        help=f"repeatable; {navigator_help()}")
    parser.add_argument("--weights", action="append", default=[], metavar="PLANNER=CHECKPOINT",
                        help="repeatable: PLANNER with another checkpoint of its learned model (as socnav evaluate)")
    parser.add_argument("--dt", type=float, default=DEFAULT_DT, metavar="SECONDS", help="control period, s")
    parser.add_argument("--out", required=True, metavar="FILE.png", help="the figure")
    return parser


def run(args: argparse.Namespace) -> int:
    scenario = pick_scenario(args.scenario, args.name)
    dt = control_period(args.dt)
    weights = planner_weights(args.weights, args.planner)
    out = output_file(args.out, "--out")
    results = {}
    for name in dict.fromkeys(args.planner):
        planner, replanner = build_navigator(navigator(name), **navigator_options(name, weights))
        result = run_episode(scenario, planner, global_planner=replanner, dt=dt)
        results[name] = result
        row = {"planner": name, "outcome": result.outcome.value, "time": round(result.metrics["time"], 3)}
        if "displacement_mean" in result.metrics:
            row["displacement_mean"] = round(result.metrics["displacement_mean"], 3)
        print(json.dumps(row))
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    plot_comparison(results, scenario, out)
    print(f"wrote {out}")
    return 0
