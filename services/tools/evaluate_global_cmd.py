"""``socnav evaluate-global``: global planners on a scenario suite, offline (no simulation).

Writes the results file (ARCHITECTURE.md) ``{"scenes": [...], "summary": {NAME: {...}}}`` (collision-free
rate overall, on ambiguous scenes (an obstacle centre within 0.1 m of the start-goal line) and on
blocking scenes (the straight line collides), endpoint error median, plan time, the rate of
scenes whose path was repaired) and, beside it, a PNG in the manner of the paper's comparison: a
grid of scenes with the expert's, the CNP's and the FFNN's paths. ``--planner`` may repeat. Exits 0 when the run completed.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

from services.global_planner import registry
from services.learning.evaluate_global import evaluate, plot_comparison
from shared import scenarios
from shared.cli import command_parser, output_file
from shared.errors import ConfigError
from shared.model import CheckpointError


def build_parser(prog: str) -> argparse.ArgumentParser:
    parser = command_parser(prog, __doc__)
    parser.add_argument("--scenarios", required=True, help="scenario or suite JSON file")
    parser.add_argument("--planner", action="append", required=True, choices=registry.names(),
                        help="global planner (repeatable)")
    parser.add_argument("--out", required=True, help="results JSON file (the PNG goes beside it)")
    parser.add_argument("--cnp-weights", default=None, help="CNP checkpoint (default: the shipped one)")
    parser.add_argument("--ffnn-weights", default=None, help="FFNN checkpoint (default: the shipped one)")
    parser.add_argument("--figure-scenes", type=int, default=8, help="scenes in the figure (default 8; 0: no figure)")
    parser.add_argument("--no-expert", action="store_true", help="leave the SFM expert out of the figure")
    parser.add_argument("--no-progress", action="store_true")
    return parser


def _planner(name: str, args: argparse.Namespace):
    weights = args.ffnn_weights if name == "ffnn" else args.cnp_weights
    return registry.make(name, weights)


def run(args: argparse.Namespace) -> int:
    out = output_file(args.out, "--out")
    if args.figure_scenes < 0:
        raise ConfigError(f"--figure-scenes: must be >= 0 (0: no figure), got {args.figure_scenes}")
    if args.figure_scenes > 0 and out.suffix.lower() == ".png":
        raise ConfigError(f"--out: {out} would be overwritten by the figure, which goes beside it as .png")
    for flag, weights in (("--cnp-weights", args.cnp_weights), ("--ffnn-weights", args.ffnn_weights)):
        if weights is not None and not Path(weights).is_file():
            raise ConfigError(f"{flag}: {weights}: no such checkpoint file")
    import torch

    torch.set_num_threads(1)  # plans are small batches: threads only contend
    suite = scenarios.load(args.scenarios)
    names = list(dict.fromkeys(args.planner))
    planners = {name: _planner(name, args) for name in names}
    results = evaluate(suite, planners, progress=not args.no_progress)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    tmp.write_text(json.dumps(results, indent=1) + "\n")
    os.replace(tmp, out)
    if args.figure_scenes > 0:
        shown = dict(planners)
        for name in ("cnp", "ffnn"):
            if name not in shown:
                try:
                    shown[name] = _planner(name, args)
                except CheckpointError:
                    pass
        columns = 4
        rows = max(1, -(-args.figure_scenes // columns))
        plot_comparison(suite, shown, out.with_suffix(".png"), columns=min(columns, args.figure_scenes),
                        rows=rows, expert=not args.no_expert)
    for name, s in results["summary"].items():
        amb = s["collision_free_rate_ambiguous"]
        blk = s["collision_free_rate_blocking"]
        print(f"{name}: {s['scenes']} scenes, collision-free {s['collision_free_rate']:.3f} "
              f"(ambiguous {s['ambiguous_scenes']}: {'-' if amb is None else f'{amb:.3f}'}, "
              f"blocking {s['blocking_scenes']}: {'-' if blk is None else f'{blk:.3f}'}), "
              f"endpoint error median {s['endpoint_error_median']:.3f} m, plan {s['plan_ms_median']:.1f} ms, "
              f"repaired {s['repaired_rate']:.3f}")
    print(f"wrote {out}" + (f" and {out.with_suffix('.png')}" if args.figure_scenes > 0 else ""))
    return 0
