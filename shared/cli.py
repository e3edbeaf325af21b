"""Command-line helpers every ``socnav`` subcommand shares: its parser, repeatable NAME=VALUE
flags and the scenario flags."""

from __future__ import annotations

import argparse

from shared.errors import ConfigError


def command_parser(prog: str, doc: str | None) -> argparse.ArgumentParser:
    """A subcommand's parser, its module docstring as the description (line breaks kept)."""
    return argparse.ArgumentParser(prog=prog, description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)


def name_value_pairs(items: list[str], flag: str) -> dict[str, str]:
    """``NAME=VALUE`` arguments of a repeatable flag as a dict (ConfigError naming the flag)."""
    pairs = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or not name:
            raise ConfigError(f"{flag}: expected NAME=VALUE, got {item!r}")
        pairs[name] = value
    return pairs


def add_scenario_arguments(parser: argparse.ArgumentParser) -> None:
    """--scenario FILE and --scenario-name NAME (which scenario of a suite)."""
    parser.add_argument("--scenario", required=True, metavar="FILE", help="scenario or suite JSON file")
    parser.add_argument("--scenario-name", default=None, metavar="NAME", help="the scenario to use from a suite")


def known_names(given: list[str], known, what: str, flag: str) -> list[str]:
    """``given`` if every name is in ``known``; else a ConfigError naming the first stranger."""
    unknown = [name for name in given if name not in known]
    if unknown:
        raise ConfigError(f"{flag}: unknown {what} {unknown[0]!r} (known: {', '.join(known)})")
    return given
