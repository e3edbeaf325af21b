"""``socnav train KIND --data FILE [FILE ...] --out CKPT``.

Trains one model from demonstration datasets (``socnav collect``): seeded, with a progress bar,
validation on held-out demonstrations, and an atomically written checkpoint holding the config,
normalisation, data provenance and metrics. Several datasets are joined (e.g. paper +
multi-static); ``--set NAME=VALUE`` overrides any training option (e.g. ``--set steps=2000``;
the options: ``services.learning.train.TrainConfig`` and each kind's config). The one training
loop of every kind is ``services.learning.train``, and the kinds are its tasks' (:func:`kinds`).
"""

from __future__ import annotations

import argparse
import ast
import json
from dataclasses import fields

from shared.cli import command_parser
from shared.errors import ConfigError


def kinds() -> list[str]:
    """The command's choices: every model kind the training code has a task for."""
    from services.learning.train import kinds as training_kinds

    return training_kinds()


def train_option(text: str) -> tuple[str, object]:
    """``NAME=VALUE`` of ``--set``: the value as a Python literal, else as text."""
    name, sep, value = text.partition("=")
    if not sep or not name:
        raise argparse.ArgumentTypeError(f"{text!r}: expected NAME=VALUE")
    try:
        return name.replace("-", "_"), ast.literal_eval(value)
    except (ValueError, SyntaxError):
        return name.replace("-", "_"), value


def check_options(model_kinds: list[str], overrides: dict[str, object]) -> None:
    """Refuse before any work (a ConfigError naming ``--set NAME``) an option one of ``model_kinds`` does not
    have, or a value of another type than its default's (a tuple may be given as a list)."""
    from services.learning.train import task_type

    if "seed" in overrides:
        raise ConfigError("--set seed: the seed is --seed")
    for kind in model_kinds:
        defaults = task_type(kind)[1][kind]
        known = sorted(f.name for f in fields(defaults) if f.name != "seed")
        for name, value in overrides.items():
            if name not in known:
                raise ConfigError(f"--set {name}: not a training option of {kind} (known: {', '.join(known)})")
            default = getattr(defaults, name)
            wanted = {float: (int, float), tuple: (tuple, list)}.get(type(default), (type(default),))
            if not isinstance(value, wanted) or isinstance(value, bool) != isinstance(default, bool):
                raise ConfigError(f"--set {name}: expected {type(default).__name__} like {default!r}, got {value!r}")


def build_parser(prog: str) -> argparse.ArgumentParser:
    parser = command_parser(prog, __doc__)
    parser.add_argument("kind", choices=kinds(), help="the model kind: %(choices)s")
    parser.add_argument("--data", nargs="+", required=True, help="demonstration dataset(s) (.npz)")
    parser.add_argument("--out", required=True, help="checkpoint file to write (.pt)")
    parser.add_argument("--seed", type=int, default=0, help="training seed (default 0)")
    parser.add_argument("--steps", type=int, default=None, help="optimiser steps (default: the kind's)")
    parser.add_argument("--set", dest="overrides", action="append", type=train_option, default=[],
                        metavar="NAME=VALUE", help="override a training option (repeatable)")
    parser.add_argument("--no-progress", action="store_true")
    return parser


def run(args: argparse.Namespace) -> int:
    from services.learning.train import train

    overrides = dict(args.overrides)
    if args.steps is not None:
        overrides["steps"] = args.steps
    check_options([args.kind], overrides)
    data = args.data[0] if len(args.data) == 1 else list(args.data)
    meta = train(args.kind, data, args.out, seed=args.seed, progress=not args.no_progress, **overrides)
    print(json.dumps(meta["metrics"], indent=1, default=str))
    print(f"wrote {args.out}")
    return 0
