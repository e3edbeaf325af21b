"""``socnav collect``: SFM expert demonstrations for a scenario family, as a dataset file.

Each scenario of the seeded family is driven by the SFM expert in the simulator (all cores in
one process, as in ``socnav run``); episodes run in parallel worker processes with a progress
bar. The expert's desired direction gets small seeded noise (``--noise-std``, rad) so the side it
takes round an obstacle near the start-goal line is genuinely two-modal. Only successful
episodes are kept unless ``--keep-failures``. Output: the format of ``shared.dataset``.
"""

from __future__ import annotations

import argparse
import os
from concurrent.futures import ProcessPoolExecutor

from tqdm import tqdm

from shared import scenarios
from shared.dataset import Demonstrations, from_episode

DEFAULT_NOISE_STD = 0.15


def demonstrate(scenario: scenarios.Scenario, noise_std: float = DEFAULT_NOISE_STD) -> Demonstrations:
    """One expert episode of a scenario as a one-episode dataset (seeded by the scenario)."""
    from services.local_planner.sfm_expert import SFMExpert
    from services.runner import run_episode

    expert = SFMExpert(seed=scenario.seed, noise_std=noise_std)
    result = run_episode(scenario, expert)
    return from_episode(result.times, result.robot, result.twists, result.obstacles,
                        result.pedestrians, scenario.robot.start, scenario.robot.goal,
                        result.outcome.value, scenario.name)


def _demonstrate(job: tuple[scenarios.Scenario, float]) -> Demonstrations:
    return demonstrate(*job)


def collect(suite: list[scenarios.Scenario], noise_std: float = DEFAULT_NOISE_STD,
            workers: int | None = None, keep_failures: bool = False, progress: bool = True,
            meta: dict | None = None) -> Demonstrations:
    """Demonstrations of every scenario, in suite order (deterministic for any worker count)."""
    workers = workers or min(len(suite), os.cpu_count() or 1)
    jobs = [(scenario, noise_std) for scenario in suite]
    with tqdm(total=len(jobs), desc="demonstrations", unit="ep", disable=not progress) as bar:
        if workers <= 1:
            parts = []
            for job in jobs:
                parts.append(_demonstrate(job))
                bar.update(1)
        else:
            with ProcessPoolExecutor(max_workers=workers) as pool:
                parts = []
                for part in pool.map(_demonstrate, jobs, chunksize=8):
                    parts.append(part)
                    bar.update(1)
    kept = [p for p in parts if keep_failures or p.outcome[0] == "success"]
    info = {"source": "collect", "expert": "sfm", "noise_std": noise_std,
            "episodes_run": len(parts), "episodes_kept": len(kept), **(meta or {})}
    return Demonstrations.concatenate(kept, meta=info)


def build_parser(prog: str) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=prog, description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--family", choices=sorted(scenarios.FAMILIES), default=None)
    parser.add_argument("--count", type=int, default=None)
    parser.add_argument("--seed", type=int, default=None)
    parser.add_argument("--scenarios", default=None, help="a suite file instead of --family/--count/--seed")
    parser.add_argument("--out", required=True, help="output dataset (.npz)")
    parser.add_argument("--noise-std", type=float, default=DEFAULT_NOISE_STD,
                        help=f"expert heading noise, rad (default {DEFAULT_NOISE_STD})")
    parser.add_argument("--workers", type=int, default=None, help="worker processes (default: CPUs)")
    parser.add_argument("--keep-failures", action="store_true", help="keep collisions and timeouts")
    parser.add_argument("--no-progress", action="store_true")
    return parser


def run(args: argparse.Namespace) -> int:
    if args.scenarios:
        suite = scenarios.load(args.scenarios)
        meta = {"scenarios": args.scenarios}
    else:
        missing = [f"--{n}" for n in ("family", "count", "seed") if getattr(args, n) is None]
        if missing:
            raise scenarios.ScenarioError(f"{', '.join(missing)}: required without --scenarios")
        suite = scenarios.generate(args.family, args.count, args.seed)
        meta = {"family": args.family, "count": args.count, "seed": args.seed}
    data = collect(suite, args.noise_std, args.workers, args.keep_failures, not args.no_progress, meta)
    data.save(args.out)
    print(f"wrote {len(data)} demonstrations ({data.samples} samples; "
          f"{data.meta['episodes_run'] - len(data)} failures dropped) to {args.out}")
    return 0
