"""``socnav planners``: every planner a user can pick by name, with its kind and one line on what it is.

Navigators first: what ``--planner`` takes in ``run``, ``evaluate``, ``demo`` and ``collect
--driver`` and the ``planner`` parameter of ``socnav launch`` (a global planner whose path a local
planner follows); then the local planners (each also a navigator on its own, or with
``--global-planner``) and the global planners (``--global-planner``, ``evaluate-global``).
``--kind`` keeps one kind.
"""

from __future__ import annotations

import argparse

from shared.cli import command_parser

KINDS = ("navigator", "local", "global")


def build_parser(prog: str) -> argparse.ArgumentParser:
    parser = command_parser(prog, __doc__)
    parser.add_argument("--kind", choices=KINDS, default=None, help="list only this kind")
    return parser


def run(args: argparse.Namespace) -> int:
    from services.planners import planner_table

    rows = [("NAME", "KIND", "WHAT"), *(row for row in planner_table() if args.kind in (None, row[1]))]
    width = [max(len(row[i]) for row in rows) for i in range(2)]
    for name, kind, what in rows:
        print(f"{name:<{width[0]}}  {kind:<{width[1]}}  {what}")
    return 0
