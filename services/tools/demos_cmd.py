"""``socnav demos-from-recordings IN.mcap [...] --out FILE.npz``: learn from your own sessions.

Turns the episodes in MCAP recordings (see services.recorder.episodes) into one demonstration
dataset in the training format (shared.dataset.Demonstrations): per sample the robot state, the
command it was given (as a world-frame twist), obstacles and pedestrians; per episode start, goal,
outcome and scenario. ``--outcome`` keeps only episodes with those outcomes (default: success).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from mcap.exceptions import McapError

from services.recorder.core import read_salvaged
from services.recorder.episodes import RecordingError, split_episodes, to_demonstrations
from shared import keys
from shared.cli import command_parser, output_file, warn
from shared.dataset import Demonstrations
from shared.errors import ConfigError, DecodeError
from shared.outcomes import ENDINGS, Outcome


def demonstrations_from_recordings(paths: list[str | Path], outcomes: tuple[str, ...] | None = (Outcome.SUCCESS.value,),
                                   robot: str = keys.DEFAULT_ROBOT) -> Demonstrations:
    """Every episode of the recordings (with a wanted outcome; None: all) as one dataset."""
    episodes = []
    sources = []
    for path in paths:
        try:
            found = split_episodes(read_salvaged(path, report=warn), robot)
        except (OSError, McapError, ValueError, DecodeError) as exc:
            raise RecordingError(f"{path}: not a readable recording ({type(exc).__name__}: {exc})") from None
        episodes.extend(found)
        sources.append({"file": str(path), "episodes": len(found)})
    meta = {"source": "recordings", "recordings": sources, "outcomes": list(outcomes) if outcomes else None}
    try:
        return to_demonstrations(episodes, meta, outcomes)
    except RecordingError as exc:
        raise RecordingError(f"{', '.join(str(p) for p in paths)}: {exc}") from None


def build_parser(prog: str) -> argparse.ArgumentParser:
    parser = command_parser(prog, __doc__)
    parser.add_argument("inputs", nargs="+", metavar="IN.mcap", help="recordings")
    parser.add_argument("--out", required=True, metavar="FILE.npz", help="dataset to write")
    parser.add_argument("--outcome", action="append", choices=ENDINGS, default=None,
                        help="keep episodes with this outcome (repeatable; default success)")
    parser.add_argument("--all-outcomes", action="store_true", help="keep every episode")
    parser.add_argument("--robot", default=keys.DEFAULT_ROBOT, help=f"robot id (default {keys.DEFAULT_ROBOT})")
    return parser


def run(args: argparse.Namespace) -> int:
    if args.all_outcomes and args.outcome:
        raise ConfigError("--outcome and --all-outcomes exclude each other")
    outcomes = None if args.all_outcomes else tuple(args.outcome or (Outcome.SUCCESS.value,))
    out = output_file(args.out, "--out")
    keys.check_robot(args.robot, "--robot")
    dataset = demonstrations_from_recordings(args.inputs, outcomes, args.robot)
    dataset.save(out)
    sys.stdout.write(json.dumps({"out": args.out, "episodes": len(dataset), "samples": dataset.samples}) + "\n")
    return 0
