"""``socnav models rebuild [--only global|local]``: make the shipped weights again from scratch.

Collects the documented demonstration datasets (families, counts and seeds below, SFM expert
noise as in ``socnav collect``, always with the simulator engine, ``--engine sim``, which the
shipped weights were trained on) into ``--work`` and trains every shipped model with its default
hyper-parameters and seed 0, writing ``services/global_planner/weights/{cnp,ffnn}.pt`` and
``services/local_planner/weights/{cnp,ffnn}.pt`` (or under ``--weights-root``).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from shared import scenarios
from services.stack.launch import REPO



def dataset(spec: dict, work: Path, progress: bool) -> Path:
    """The dataset of a (family, count, seed, noise_std) spec, collected once into ``work``."""
    from services.learning.collect import collect

    path = work / f"{spec['family']}-{spec['count']}-s{spec['seed']}-n{spec['noise_std']}.npz"
    if not path.exists():
        suite = scenarios.generate(spec["family"], spec["count"], spec["seed"])
        meta = {"family": spec["family"], "count": spec["count"], "seed": spec["seed"]}
        collect(suite, spec["noise_std"], progress=progress, meta=meta, engine="sim").save(path)
    return path


def rebuild(only: str | None, work: Path, weights_root: Path, seed: int = 0, progress: bool = True) -> dict:
    """Collect and train; returns each model's training summary."""
    work.mkdir(parents=True, exist_ok=True)
    jobs = []
    if only in (None, "global"):
        from services.learning.train_global import DEFAULT_DATA, train as train_global

        data = [str(dataset(spec, work, progress)) for spec in DEFAULT_DATA]
        target = weights_root / "services/global_planner/weights"
        jobs += [(train_global, "global", data, target / "cnp.pt"),
                 (train_global, "ffnn-global", data, target / "ffnn.pt")]
    if only in (None, "local"):
        from services.learning.train_local import DEFAULT_DATA as LOCAL_DATA, train as train_local

        data = str(dataset(LOCAL_DATA, work, progress))
        target = weights_root / "services/local_planner/weights"
        jobs += [(train_local, "local", data, target / "cnp.pt"),
                 (train_local, "ffnn-local", data, target / "ffnn.pt")]
    results = {}
    for train, kind, data, out in jobs:
        began = time.perf_counter()
        result = train(kind, data, str(out), seed=seed, progress=progress)
        results[kind] = {"out": str(out), "seconds": round(time.perf_counter() - began, 1),
                         "metrics": result.get("metrics")}
    return results


def build_parser(prog: str) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=prog, description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="action", required=True)
    again = sub.add_parser("rebuild", help="collect the documented datasets and train every shipped model")
    again.add_argument("--only", choices=("global", "local"), default=None)
    again.add_argument("--work", default="/tmp/socnav-models", help="dataset directory (default /tmp/socnav-models)")
    again.add_argument("--weights-root", default=str(REPO), help="where services/*/weights/ live (default: this checkout)")
    again.add_argument("--seed", type=int, default=0, help="training seed (default 0: the shipped weights')")
    again.add_argument("--no-progress", action="store_true")
    return parser


def run(args: argparse.Namespace) -> int:
    results = rebuild(args.only, Path(args.work), Path(args.weights_root), args.seed, not args.no_progress)
    print(json.dumps(results, indent=1, default=str))
    return 0
