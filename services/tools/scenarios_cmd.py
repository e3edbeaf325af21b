"""``socnav scenarios generate|from-dataset|validate``: seeded scenario suites, episodes from real
people (the robot in one person's place, the others replayed) and file checks."""

from __future__ import annotations

import argparse

from shared import people, scenarios
from shared.cli import command_parser


def build_parser(prog: str) -> argparse.ArgumentParser:
    parser = command_parser(prog, __doc__)
    sub = parser.add_subparsers(dest="action", required=True)
    gen = sub.add_parser("generate", help="write a seeded suite of one family")
    gen.add_argument("--family", required=True, choices=sorted(scenarios.FAMILIES))
    gen.add_argument("--count", type=int, required=True)
    gen.add_argument("--seed", type=int, required=True)
    add_family_options(gen)
    gen.add_argument("--out", required=True, help="output suite JSON file")
    real = sub.add_parser("from-dataset", help="episodes from real people: the robot takes one person's place, "
                                               "the others replayed (recordings/human-trajectories)")
    real.add_argument("--dataset", required=True, choices=people.SCENES)
    real.add_argument("--count", type=int, required=True, help="episodes, each a different person's place")
    real.add_argument("--seed", type=int, required=True, help="draws the people")
    real.add_argument("--data", default=str(people.DATA), help="the scenes' folder (default: %(default)s)")
    real.add_argument("--out", required=True, help="output suite JSON file")
    val = sub.add_parser("validate", help="check a scenario or suite file")
    val.add_argument("file")
    return parser


def add_family_options(parser: argparse.ArgumentParser) -> None:
    """The crowd families' options (shared.scenarios.FamilyOptions); omitted ones take the family's defaults."""
    group = parser.add_argument_group("crowd families (" + ", ".join(scenarios.CROWD_FAMILIES) + ")")
    group.add_argument("--humans", type=int, default=None, help="number of pedestrians (family default if omitted)")
    seen = group.add_mutually_exclusive_group()
    seen.add_argument("--visible", dest="visible", action="store_const", const=True, default=None,
                      help="pedestrians see the robot")
    seen.add_argument("--invisible", dest="visible", action="store_const", const=False,
                      help="the robot is invisible to the pedestrians")
    group.add_argument("--model", choices=scenarios.PEDESTRIAN_MODELS, default=None,
                       help="pedestrian model (family default if omitted)")


def family_options(args: argparse.Namespace) -> scenarios.FamilyOptions:
    return scenarios.FamilyOptions(args.humans, args.visible, args.model)


def run(args: argparse.Namespace) -> int:
    if args.action == "generate":
        suite = scenarios.generate(args.family, args.count, args.seed, family_options(args))
        scenarios.save(suite, args.out)
        print(f"wrote {len(suite)} {args.family} scenarios (seed {args.seed}) to {args.out}")
        return 0
    if args.action == "from-dataset":
        suite = people.scenarios_from_dataset(args.dataset, args.count, args.seed, args.data)
        scenarios.save(suite, args.out)
        print(f"wrote {len(suite)} {args.dataset} scenarios (seed {args.seed}; "
              f"{sum(len(s.pedestrians) for s in suite) / len(suite):.0f} replayed people an episode) to {args.out}")
        return 0
    loaded = scenarios.load(args.file)
    print(f"{args.file}: valid, {len(loaded)} scenario{'s' if len(loaded) != 1 else ''}")
    return 0
