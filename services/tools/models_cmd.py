"""``socnav models rebuild [--only global|local|crowd|human]``: make the shipped weights again from scratch.

Collects the documented demonstration datasets (``services.learning.collect.DEFAULT_DATA``: SFM
expert noise as in ``socnav collect``, always with the simulator engine, ``--engine sim``, which
the shipped weights were trained on) into ``--work``, once (a file already there is reused), and
trains every shipped model with its default hyper-parameters and seed 0, writing ``services/global_planner/weights/{cnp,ffnn}.pt`` and
``services/local_planner/weights/{cnp,ffnn}.pt`` (or under ``--weights-root``). The crowd model
``services/local_planner/weights/cnp_crowd.pt`` follows its own recipe
(:mod:`services.learning.crowd_recipe`: ``vo``'s demonstrations, a base model, DAgger rounds), its
datasets in ``--work``/crowd; it runs for about an hour on two cores, so it is rebuilt only when
asked (``--only crowd``). ``--only human`` makes ``cnp-human``'s ``cnp_human.pt`` from real people
(:func:`services.learning.from_people.rebuild_human`: the ETH/UCY scenes but ZARA02); with
``--held-out SCENE`` another fold (trained without that scene), written into ``--work``/human.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from services.stack.launch import REPO
from services.tools.train_cmd import check_options, train_option
from shared import people
from shared.cli import command_parser, output_dir
from shared.errors import ConfigError

SHIPPED = (("global", "global", "services/global_planner/weights/cnp.pt"),
           ("ffnn-global", "global", "services/global_planner/weights/ffnn.pt"),
           ("local", "local", "services/local_planner/weights/cnp.pt"),
           ("ffnn-local", "local", "services/local_planner/weights/ffnn.pt"))
"""(kind, planner, weights path under the weights root) of every shipped model made by plain training."""
CROWD = "services/local_planner/weights/cnp_crowd.pt"
"""The crowd model, made by :func:`services.learning.crowd_recipe.rebuild_crowd`."""
HUMAN = "services/local_planner/weights/cnp_human.pt"
"""``cnp-human``'s model (the fold without ZARA02), made by :func:`services.learning.from_people.rebuild_human`."""


def rebuild(only: str | None, work: Path, weights_root: Path, seed: int = 0, progress: bool = True,
            held_out: str | None = None, **overrides) -> dict:
    """Collect and train (``overrides``: training options for every kind); returns each model's summary."""
    from services.learning.collect import default_datasets
    from services.learning.train import train

    work.mkdir(parents=True, exist_ok=True)
    results = {}
    if only == "crowd":
        from services.learning.crowd_recipe import rebuild_crowd
        began = time.perf_counter()
        stages = rebuild_crowd(work / "crowd", weights_root / CROWD, progress=progress, **overrides)
        results["crowd-local"] = {"out": str(weights_root / CROWD), "seconds": round(time.perf_counter() - began, 1),
                                  "stages": stages}
        return results
    if only == "human":
        from services.learning.from_people import HELD_OUT, rebuild_human
        held_out = held_out or HELD_OUT
        out = weights_root / HUMAN if held_out == HELD_OUT else work / "human" / f"cnp_human-without-{held_out}.pt"
        results["crowd-local"] = rebuild_human(work / "human", out, held_out, progress, seed, **overrides)
        return results
    for kind, planner, target in SHIPPED:
        if only not in (None, planner):
            continue
        data = [str(p) for p in default_datasets(planner, work, progress)]
        out = weights_root / target
        began = time.perf_counter()
        meta = train(kind, data if len(data) > 1 else data[0], str(out), seed=seed, progress=progress, **overrides)
        results[kind] = {"out": str(out), "seconds": round(time.perf_counter() - began, 1),
                         "metrics": meta["metrics"]}
    return results


def build_parser(prog: str) -> argparse.ArgumentParser:
    parser = command_parser(prog, __doc__)
    sub = parser.add_subparsers(dest="action", required=True)
    again = sub.add_parser("rebuild", help="collect the documented datasets and train every shipped model")
    again.add_argument("--only", choices=("global", "local", "crowd", "human"), default=None,
                       help="one planner's models (crowd: the crowd model's recipe, about an hour; "
                            "human: cnp-human from real people, about 20 minutes)")
    again.add_argument("--held-out", default=None, choices=people.SCENES,
                       help="with --only human: the scene left out (default zara02, the shipped weights'; "
                            "another writes into --work/human)")
    again.add_argument("--work", default="/tmp/socnav-models", help="dataset directory (default /tmp/socnav-models)")
    again.add_argument("--weights-root", default=str(REPO), help="where services/*/weights/ live (default: this checkout)")
    again.add_argument("--seed", type=int, default=0, help="training seed (default 0: the shipped weights')")
    again.add_argument("--set", dest="overrides", action="append", type=train_option, default=[],
                       metavar="NAME=VALUE", help="override a training option of every model (repeatable)")
    again.add_argument("--no-progress", action="store_true")
    return parser


def run(args: argparse.Namespace) -> int:
    overrides = dict(args.overrides)
    if args.held_out is not None and args.only != "human":
        raise ConfigError("--held-out: only with --only human")
    trained = ["crowd-local"] if args.only in ("crowd", "human") else [
        kind for kind, planner, _ in SHIPPED if args.only in (None, planner)]
    check_options(trained, overrides)
    if args.seed < 0:
        raise ConfigError(f"--seed: must be >= 0, got {args.seed}")
    work, weights_root = output_dir(args.work, "--work"), output_dir(args.weights_root, "--weights-root")
    results = rebuild(args.only, work, weights_root, args.seed, not args.no_progress, args.held_out, **overrides)
    print(json.dumps(results, indent=1, default=str))
    return 0
