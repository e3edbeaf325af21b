"""``socnav evaluate``: run a scenario suite with one or more planners, in one process.

Writes the results file (ARCHITECTURE.md) (``episodes`` and per-planner ``summary``), a CSV of the episodes
and a PNG of the outcome rates next to it. Episodes carry the extra metrics (SPL, minimum
time-to-collision, mean distance to people) and, for planners that say who drove, ``drivers``
(``{source: ticks}``); ``socnav report`` turns results files into tables and plots. ``--dt`` is
the control period and sim step (default 0.05 s, 20 Hz; up to 0.5 s), to see how planners fare
embedded in a slower loop; the results record it as a top-level ``dt``. Exits 0 when the run
completed, whatever the outcomes. ``--jobs N`` runs the episodes in N worker processes and
``--ray ADDRESS`` on a Ray cluster (``services.stack.jobs``); the results file is byte for byte
the one of ``--jobs 1``, episodes in the same order.
"""

from __future__ import annotations

import argparse
import csv
import functools
import json
import math
import os
from pathlib import Path

from tqdm import tqdm

from services.global_planner import registry as global_registry
from services.planners import build_navigator, navigator, navigator_help
from services.stack.inprocess import run_episode
from services.stack.jobs import check_jobs, check_ray_address, run_jobs
from shared import scenarios
from shared.cli import command_parser
from shared.episode import DEFAULT_DT
from shared.errors import ConfigError
from shared.metrics import EPISODE_KEYS, EXTRA_KEYS, summarize

MAX_DT = 0.5
"""s: the longest control period ``--dt`` takes (2 Hz; a realtime sim brakes on commands this old)."""


def build_parser(prog: str) -> argparse.ArgumentParser:
    parser = command_parser(prog, __doc__)
    parser.add_argument("--scenarios", required=True, help="scenario or suite JSON file")
    parser.add_argument("--planner", action="append", required=True, metavar="NAME",
                        help=f"repeatable; {navigator_help()}")
    parser.add_argument("--global-planner", default=None, choices=global_registry.names(),
                        help="give every local planner this global planner's path (the SFM expert follows it)")
    parser.add_argument("--out", required=True, help="results JSON file (CSV and PNG go beside it)")
    parser.add_argument("--distributed", action="store_true",
                        help="run every episode as the episode stack of processes in lockstep (slow; same outcomes)")
    parser.add_argument("--dt", type=float, default=DEFAULT_DT, metavar="SECONDS",
                        help=f"control period and sim step, s, in (0, {MAX_DT:g}] (default {DEFAULT_DT}, 20 Hz); "
                             "with --distributed every node of the stack gets it")
    parser.add_argument("--jobs", type=int, default=1, metavar="N",
                        help="worker processes (default 1: this process); results are identical for any N")
    parser.add_argument("--ray", default=None, metavar="ADDRESS",
                        help="run the episodes on the Ray cluster at ADDRESS (HOST:PORT, ray://HOST:PORT or auto; "
                             "needs the ray extra: pip install -e '.[ray]')")
    parser.add_argument("--weights", action="append", default=[], metavar="PLANNER=CHECKPOINT",
                        help="repeatable: drive PLANNER (one of --planner) with the learned model CHECKPOINT instead "
                             "of its shipped weights (e.g. a fold of socnav models rebuild --only human)")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    return parser


def planner_weights(pairs: list[str], planner_names: list[str]) -> dict[str, str]:
    """``--weights PLANNER=CHECKPOINT`` pairs: each planner one of ``planner_names``, with a learned
    model, and a checkpoint file that exists; ConfigError naming the bad one."""
    from services.local_planner.registry import weights_option

    weights: dict[str, str] = {}
    for pair in pairs:
        name, _, path = pair.partition("=")
        if not name or not path:
            raise ConfigError(f"--weights: expected PLANNER=CHECKPOINT, got {pair!r}")
        if name not in planner_names:
            raise ConfigError(f"--weights: {name!r} is not one of the --planner names ({', '.join(planner_names)})")
        if not Path(path).is_file():
            raise ConfigError(f"--weights: {name}: no checkpoint file {path}")
        spec = navigator(name)
        try:
            build_navigator(spec, **{weights_option(spec.local_planner): path})
        except TypeError:
            raise ConfigError(f"--weights: {name} has no learned model to replace") from None
        weights[name] = path
    return weights


def navigator_options(name: str, weights: dict[str, str]) -> dict[str, str]:
    """The local planner options that give navigator ``name`` its ``--weights`` checkpoint, if any."""
    from services.local_planner.registry import weights_option

    return {weights_option(navigator(name).local_planner): weights[name]} if name in weights else {}


def control_period(dt: float) -> float:
    """``dt`` if it is a usable control period (finite, 0 < dt <= MAX_DT); else a ConfigError naming --dt."""
    if not (isinstance(dt, (int, float)) and math.isfinite(dt) and 0.0 < dt <= MAX_DT):
        raise ConfigError(f"--dt: the control period must be a number of seconds in (0, {MAX_DT:g}], got {dt!r}")
    return float(dt)


def evaluate(suite: list[scenarios.Scenario], planner_names: list[str],
             progress: bool = True, global_planner: str | None = None, dt: float = DEFAULT_DT,
             jobs: int = 1, ray: str | None = None, weights: dict[str, str] | None = None) -> dict:
    """Run every scenario with every planner, ticks of ``dt`` s; the results dictionary of
    ARCHITECTURE.md plus ``dt``.

    With ``global_planner`` each episode's local planner gets that planner's path (planned at the
    first tick, as the lockstep service does). ``jobs`` worker processes or the Ray cluster at
    ``ray`` share the episodes; the results do not depend on either. ``weights`` gives planners
    (by name) another checkpoint of their learned model.
    """
    weights = dict(weights or {})
    for name in planner_names:
        navigator(name, global_planner)
    work = [(name, scenario) for name in planner_names for scenario in suite]
    with tqdm(total=len(work), desc="episodes", unit="ep", disable=not progress) as bar:
        def done(row: dict) -> None:
            bar.update(1)
            bar.set_postfix_str(f"{row['planner']}: {row['outcome']}")

        episodes = run_jobs(functools.partial(evaluate_chunk, global_planner=global_planner, dt=dt, weights=weights),
                            work, jobs=jobs, ray=ray, done=done,
                            warm=lambda: _warm(planner_names, global_planner, weights))
    summary: dict = {}
    for name in planner_names:
        summary.update(summarize(episodes, name))
    return {"episodes": episodes, "summary": summary, "dt": dt}


def _warm(planner_names: list[str], global_planner: str | None, weights: dict[str, str] | None = None) -> None:
    """Build each navigator once (and the simulator's modules), so worker processes fork with their
    imports, compiled kernels and weights already loaded."""
    import services.sim.core  # noqa: F401

    for name in planner_names:
        build_navigator(navigator(name, global_planner), **navigator_options(name, weights or {}))


def evaluate_chunk(chunk: list[tuple[str, scenarios.Scenario]], global_planner: str | None = None,
                   dt: float = DEFAULT_DT, done=None, weights: dict[str, str] | None = None) -> list[dict]:
    """The results rows of (planner name, scenario) episodes, in order; every navigator of the chunk
    is built once, before the first episode, and reset for each (``done(row)`` after each)."""
    planners = {name: build_navigator(navigator(name, global_planner), **navigator_options(name, weights or {}))
                for name in dict.fromkeys(n for n, _ in chunk)}
    rows = []
    for name, scenario in chunk:
        planner, replanner = planners[name]
        result = run_episode(scenario, planner, global_planner=replanner, dt=dt)
        row = {"scenario": scenario.name, "planner": name, **result.metrics, "collided_with": result.collided_with}
        if "drivers" in result.info:
            row["drivers"] = result.info["drivers"]
            if result.fallback_source is not None:
                row["fallback"] = result.fallback_source
        rows.append(row)
        if done is not None:
            done(row)
    return rows


def evaluate_distributed(suite_file: str, suite: list[scenarios.Scenario], planner_names: list[str],
                         out_dir: Path, progress: bool = True, global_planner: str | None = None,
                         dt: float = DEFAULT_DT) -> dict:
    """:func:`evaluate`, each episode run by ``socnav run --distributed``'s stack (logs in ``out_dir``);
    every node gets ``dt``."""
    from services.stack.launch import run_distributed

    for name in planner_names:
        navigator(name, global_planner)
    episodes = []
    with tqdm(total=len(suite) * len(planner_names), desc="episodes", unit="ep", disable=not progress) as bar:
        for name in planner_names:
            for index, scenario in enumerate(suite):
                metrics = run_distributed(suite_file, scenario.name, name, out_dir / f"{name}-{index}",
                                          log_level="WARNING", dt=dt, global_planner=global_planner)
                episodes.append({"scenario": scenario.name, "planner": name,
                                 **{key: metrics[key] for key in (*EPISODE_KEYS, *EXTRA_KEYS)},
                                 "collided_with": metrics["collided_with"]})
                bar.update(1)
                bar.set_postfix_str(f"{name}: {metrics['outcome']}")
    summary: dict = {}
    for name in planner_names:
        summary.update(summarize(episodes, name))
    return {"episodes": episodes, "summary": summary, "dt": dt}


def write_results(results: dict, out: Path) -> None:
    """JSON (atomically), CSV of the episodes, and a PNG of outcome rates per planner."""
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    tmp.write_text(json.dumps(results, indent=1) + "\n")
    os.replace(tmp, out)
    columns = ["scenario", "planner", *EPISODE_KEYS, *EXTRA_KEYS, "collided_with"]
    with open(out.with_suffix(".csv"), "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=columns, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(results["episodes"])
    plot_summary(results["summary"], out.with_suffix(".png"))


def plot_summary(summary: dict, out_png: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(summary)
    fig, (rates, times) = plt.subplots(1, 2, figsize=(9, 3.6))
    width = 0.25
    for i, (key, colour) in enumerate((("success_rate", "tab:green"), ("collision_rate", "tab:red"),
                                       ("timeout_rate", "tab:orange"))):
        positions = [j + (i - 1) * width for j in range(len(names))]
        values = [summary[n][key] for n in names]
        rates.bar(positions, values, width, label=key.replace("_rate", ""), color=colour)
    rates.set_xticks(range(len(names)), names)
    rates.set_ylim(0, 1.05)
    rates.set_ylabel("fraction of episodes")
    rates.legend(fontsize=8)
    rates.set_title("outcomes")
    mean_times = [summary[n]["mean_time"] or 0.0 for n in names]
    times.bar(range(len(names)), mean_times, color="tab:blue")
    times.set_xticks(range(len(names)), names)
    times.set_ylabel("mean time to goal (s)")
    times.set_title("successful episodes")
    fig.tight_layout()
    fig.savefig(out_png, dpi=110)
    plt.close(fig)


def run(args: argparse.Namespace) -> int:
    dt = control_period(args.dt)
    jobs = check_jobs(args.jobs)
    ray = None if args.ray is None else check_ray_address(args.ray)
    if args.distributed and (jobs != 1 or ray is not None):
        raise ConfigError("--jobs/--ray: not with --distributed (each episode is already a stack of processes)")
    if ray is not None and jobs != 1:
        raise ConfigError("--jobs/--ray: give one of them (on a Ray cluster its CPUs set the parallelism)")
    suite = scenarios.load(args.scenarios)
    weights = planner_weights(args.weights, args.planner)
    if weights and args.distributed:
        raise ConfigError("--weights: not with --distributed (the services load their shipped weights)")
    out = Path(args.out)
    if args.distributed:
        results = evaluate_distributed(args.scenarios, suite, args.planner, out.with_name(out.stem + "-runs"),
                                       not args.no_progress, args.global_planner, dt)
    else:
        results = evaluate(suite, args.planner, progress=not args.no_progress, global_planner=args.global_planner,
                           dt=dt, jobs=jobs, ray=ray, weights=weights)
    if weights:
        results["weights"] = weights
    write_results(results, out)
    for name, figures in results["summary"].items():
        mean_time = figures["mean_time"]
        print(f"{name}: {figures['episodes']} episodes, success {figures['success_rate']:.3f}, "
              f"collision {figures['collision_rate']:.3f}, timeout {figures['timeout_rate']:.3f}, "
              f"mean time {mean_time:.2f} s" if mean_time is not None else
              f"{name}: {figures['episodes']} episodes, no success")
    print(f"wrote {out}, {out.with_suffix('.csv')}, {out.with_suffix('.png')}")
    return 0
