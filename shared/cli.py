"""Command-line helpers every ``socnav`` subcommand shares: its parser, repeatable NAME=VALUE
flags, the scenario flags and the checks of output paths."""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
from collections.abc import Iterator
from pathlib import Path

from shared.errors import ConfigError


class CommandParser(argparse.ArgumentParser):
    """An ArgumentParser whose usage errors are one line on stderr, ``PROG: error: MESSAGE``, exit
    status 2: the form of every other refusal of bad input (``services.cli``), without the usage
    block (``--help`` shows it)."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def command_parser(prog: str, doc: str | None) -> argparse.ArgumentParser:
    """A subcommand's parser, its module docstring as the description (line breaks kept)."""
    return CommandParser(prog=prog, description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)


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


def output_file(path: str | Path, flag: str) -> Path:
    """``path`` if a command can write a file there: not a directory, in a directory that exists or
    can be made. A ConfigError naming the flag otherwise; checked before any work, creating nothing."""
    path = Path(path)
    if path.is_dir():
        raise ConfigError(f"{flag}: {path} is a directory, not a file")
    _check_creatable(path.parent, flag)
    return path


def output_dir(path: str | Path, flag: str) -> Path:
    """``path`` if a command can write files in it: a directory, or one that can be made (ConfigError
    naming the flag otherwise; creates nothing)."""
    path = Path(path)
    _check_creatable(path, flag)
    return path


def _check_creatable(directory: Path, flag: str) -> None:
    """A ConfigError unless ``directory`` is, or its nearest existing ancestor is, a writable directory."""
    existing = directory
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    if not existing.is_dir():
        raise ConfigError(f"{flag}: {existing} is not a directory")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise ConfigError(f"{flag}: {existing} is not writable")


@contextlib.contextmanager
def atomic_output(path: Path) -> Iterator[Path]:
    """A temporary file beside ``path`` to write, moved onto it when the block ends well. When it
    raises, the temporary file and every directory made for it are removed: input found bad while
    being read leaves nothing behind (and a reader never sees half a file)."""
    made = [parent for parent in (path.parent, *path.parent.parents) if not parent.exists()]
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        for directory in made:
            with contextlib.suppress(OSError):
                directory.rmdir()
        raise


def warn(text: str) -> None:
    """A line on stderr, flushed: what a command says beside its output (data lost, a fallback taken)."""
    print(text, file=sys.stderr, flush=True)
