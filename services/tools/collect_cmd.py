"""``socnav collect``: SFM expert demonstrations for a scenario family, as a dataset file.

With ``--from-dataset SCENE...`` the demonstrators are real people (``services.learning.from_people``).

The expert's desired direction gets small seeded noise (``--noise-std``, rad); only successful
episodes are kept unless ``--keep-failures``. Engines and output: ``services.learning.collect``.

With ``--driver NAVIGATOR`` (DAgger, ``services.learning.dagger``) that navigator drives (its
checkpoint ``--driver-weights``, its path from ``--global-planner``) and the noise-free expert
(``--expert``) labels every state it visits; every episode is kept. ``--dt`` sets the control
period (demonstrations at several rates, for a model that takes the period as an input).

``--jobs N`` spreads the episodes over N worker processes (default: every CPU with the
simulator, 1 with the batch engine), ``--ray ADDRESS`` over a Ray cluster; the dataset holds the
same arrays for any N, in suite order.
"""

from __future__ import annotations

import argparse

from services.learning.collect import DEFAULT_NOISE_STD, ENGINES, EXPERTS, collect
from services.stack.jobs import check_jobs, check_ray_address
from services.tools.evaluate_cmd import MAX_DT, control_period
from services.tools.scenarios_cmd import add_family_options, family_options
from shared import people, scenarios
from shared.cli import command_parser, known_names
from shared.episode import DEFAULT_DT
from shared.errors import ConfigError, require_numbers


def build_parser(prog: str) -> argparse.ArgumentParser:
    parser = command_parser(prog, __doc__)
    parser.add_argument("--family", choices=sorted(scenarios.FAMILIES), default=None)
    parser.add_argument("--count", type=int, default=None)
    parser.add_argument("--seed", type=int, default=None)
    parser.add_argument("--scenarios", default=None, help="a suite file instead of --family/--count/--seed")
    parser.add_argument("--from-dataset", nargs="+", default=None, choices=people.SCENES, metavar="SCENE",
                        help="real people instead of an expert: each person's walk in these scenes "
                             f"({', '.join(people.SCENES)}), seen from its place, its velocity the label")
    parser.add_argument("--keep-clear", nargs=2, type=float, default=None, metavar=("HORIZON", "MARGIN"),
                        help="with --from-dataset: where a person's velocity, held HORIZON s, would bring the "
                             "robot's disc within MARGIN m of someone, vo labels the sample instead (e.g. 1.0 0.05)")
    add_family_options(parser)
    parser.add_argument("--out", required=True, help="output dataset (.npz)")
    parser.add_argument("--noise-std", type=float, default=DEFAULT_NOISE_STD,
                        help=f"expert heading noise, rad (default {DEFAULT_NOISE_STD})")
    parser.add_argument("--engine", choices=ENGINES, default=None,
                        help="batch (numpy, all episodes at once; no pedestrians) or sim (the pymunk "
                             "simulator per episode); default: batch unless the suite has pedestrians")
    parser.add_argument("--jobs", "--workers", dest="jobs", type=int, default=None, metavar="N",
                        help="worker processes (default: CPUs with --engine sim, 1 with batch); same data for any N")
    parser.add_argument("--ray", default=None, metavar="ADDRESS",
                        help="run the episodes on the Ray cluster at ADDRESS (HOST:PORT, ray://HOST:PORT or auto; "
                             "needs the ray extra: pip install -e '.[ray]')")
    parser.add_argument("--expert", choices=EXPERTS, default="sfm",
                        help="demonstrator / DAgger labeller: sfm (the paper's), vo (the crowd expert) or "
                             "vo-privileged (vo told the crowd's future tracks, a teacher for slow control rates)")
    parser.add_argument("--keep-failures", action="store_true", help="keep collisions and timeouts")
    parser.add_argument("--driver", default=None, metavar="NAVIGATOR",
                        help="DAgger: this navigator drives, the SFM expert labels its states")
    parser.add_argument("--driver-weights", default=None, help="checkpoint of the driver's local planner")
    parser.add_argument("--global-planner", default=None, help="global planner giving the driver a path")
    parser.add_argument("--dt", type=float, default=DEFAULT_DT, metavar="SECONDS",
                        help=f"control period and sim step, s, in (0, {MAX_DT:g}] (default {DEFAULT_DT:g}); "
                             "the simulator engine only")
    parser.add_argument("--no-progress", action="store_true")
    return parser


def run(args: argparse.Namespace) -> int:
    control_period(args.dt)
    if args.jobs is not None:
        check_jobs(args.jobs)
    if args.ray is not None:
        check_ray_address(args.ray)
        if args.jobs is not None:
            raise ConfigError("--jobs/--ray: give one of them (on a Ray cluster its CPUs set the parallelism)")
    if args.from_dataset:
        return run_people(args)
    if args.keep_clear is not None:
        raise ConfigError("--keep-clear: only with --from-dataset (it relabels people's samples)")
    if args.scenarios:
        suite = scenarios.load(args.scenarios)
        meta = {"scenarios": args.scenarios}
    else:
        missing = [f"--{n}" for n in ("family", "count", "seed") if getattr(args, n) is None]
        if missing:
            raise scenarios.ScenarioError(f"{', '.join(missing)}: required without --scenarios")
        options = family_options(args)
        suite = scenarios.generate(args.family, args.count, args.seed, options)
        meta = {"family": args.family, "count": args.count, "seed": args.seed,
                **{name: value for name, value in vars(options).items() if value is not None}}
    if args.driver is not None:
        return run_dagger(args, suite, meta)
    if args.driver_weights is not None or args.global_planner is not None:
        raise ConfigError("--driver-weights/--global-planner: only with --driver")
    engine = args.engine or ("sim" if args.expert != "sfm" or any(s.pedestrians for s in suite) else "batch")
    data = collect(suite, args.noise_std, args.jobs, args.keep_failures, not args.no_progress, meta,
                   engine=engine, expert=args.expert, ray=args.ray, dt=args.dt)
    data.save(args.out)
    print(f"wrote {len(data)} demonstrations ({data.samples} samples; "
          f"{data.meta['episodes_run'] - len(data)} failures dropped; engine {engine}) to {args.out}")
    return 0


def run_people(args: argparse.Namespace) -> int:
    from services.learning.from_people import KeepClear, collect_people

    given = [flag for flag, value in (("--family", args.family), ("--scenarios", args.scenarios),
                                      ("--driver", args.driver), ("--count", args.count), ("--seed", args.seed))
             if value is not None]
    if given:
        raise ConfigError(f"{', '.join(given)}: not with --from-dataset "
                          "(every person of the scenes is a demonstration)")
    keep_clear = None
    if args.keep_clear is not None:
        horizon, margin = args.keep_clear
        require_numbers("--keep-clear", {"HORIZON": horizon})
        require_numbers("--keep-clear", {"MARGIN": margin}, strict=False)
        keep_clear = KeepClear(horizon, margin)
    data = collect_people(list(dict.fromkeys(args.from_dataset)), dt=args.dt, keep_clear=keep_clear)
    data.save(args.out)
    relabelled = (f"; {data.meta['keep_clear']['relabelled']} labelled by vo to keep the robot clear"
                  if keep_clear is not None else "")
    print(f"wrote {len(data)} demonstrations of people ({data.samples} samples; scenes "
          f"{', '.join(data.meta['scenes'])}{relabelled}) to {args.out}")
    return 0


def run_dagger(args: argparse.Namespace, suite: list[scenarios.Scenario], meta: dict) -> int:
    from services.global_planner.registry import names as global_names
    from services.learning.dagger import collect_dagger
    from services.planners import navigator_names

    known_names([args.driver], navigator_names(), "navigator", "--driver")
    if args.global_planner is not None:
        known_names([args.global_planner], global_names(), "global planner", "--global-planner")
    if args.engine == "batch":
        raise ConfigError("--engine batch: a --driver runs in the simulator (--engine sim)")
    if args.ray is not None:
        raise ConfigError("--ray: a --driver collects in local processes only (use --jobs)")
    data = collect_dagger(suite, args.driver, args.global_planner, args.driver_weights, args.jobs,
                          not args.no_progress, meta, expert=args.expert, dt=args.dt)
    data.save(args.out)
    print(f"wrote {len(data)} labelled episodes ({data.samples} samples; driver {args.driver} "
          f"succeeded in {data.meta['driver_success_rate']:.3f}) to {args.out}")
    return 0
