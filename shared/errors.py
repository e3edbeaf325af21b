"""The project's error types: one per kind of failure a user can act on."""

from __future__ import annotations

import math


class SocnavError(Exception):
    """Base of every error socnav raises on purpose. A command that stops on one exits with its
    ``exit_status``: 2, bad input (run again the same way, it fails the same way)."""

    exit_status = 2


class DecodeError(SocnavError, ValueError):
    """A payload could not be decoded into a message.

    `field` names the offending field (dotted path, e.g. ``pedestrians.3.vx``) or ``payload`` when
    the bytes themselves are bad. `kind` sorts the rejection for the counters on the status keys
    (``shared.messages.REJECTION_KINDS``). This is the only exception a decoder lets out.
    """

    def __init__(self, message_type: str, field: str, reason: str, kind: str = "invalid"):
        self.message_type = message_type
        self.field = field
        self.reason = reason
        self.kind = kind
        super().__init__(f"{message_type}.{field}: {reason}")


class ScenarioError(SocnavError, ValueError):
    """A scenario file or value is invalid; the message names the file and the field path."""


class ConfigError(SocnavError, ValueError):
    """Bad command-line or configuration input (Zenoh options, key segments, ...)."""


class UnavailableError(SocnavError):
    """Something a command needs cannot be reached now (the Zenoh router or peers it connects to).
    Not bad input: it exits 1, so a launcher's restart policy tries again (exit 2 it does not)."""

    exit_status = 1


def require_numbers(owner: str, values: dict[str, object], minimum: float = 0.0, strict: bool = True) -> None:
    """A ConfigError naming ``owner field`` unless every value is a finite number above ``minimum``
    (or at least it, when not ``strict``): the check of a config dataclass's numeric fields."""
    for name, value in values.items():
        number = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
        if not (number and (value > minimum if strict else value >= minimum)):
            bound = f"> {minimum:g}" if strict else f">= {minimum:g}"
            raise ConfigError(f"{owner} {name}: must be a number {bound}, got {value!r}")


def yaml_problem(exc: Exception) -> str:
    """A YAML parse error in one line, what is wrong and where (``line L, column C``, from 1), for a
    message that names the file itself: PyYAML's own text spans lines and names the parser's input."""
    mark = getattr(exc, "problem_mark", None)
    problem = getattr(exc, "problem", None) or str(exc)
    where = f"line {mark.line + 1}, column {mark.column + 1}: " if mark is not None else ""
    return " ".join(f"{where}{problem}".split())
