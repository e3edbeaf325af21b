"""The project's error types: one per kind of failure a user can act on."""

from __future__ import annotations


class SocnavError(Exception):
    """Base of every error socnav raises on purpose."""


class DecodeError(SocnavError, ValueError):
    """A payload could not be decoded into a message.

    `field` names the offending field (dotted path, e.g. ``pedestrians.3.vx``) or ``payload`` when
    the bytes themselves are bad. This is the only exception a decoder lets out.
    """

    def __init__(self, message_type: str, field: str, reason: str):
        self.message_type = message_type
        self.field = field
        self.reason = reason
        super().__init__(f"{message_type}.{field}: {reason}")


class ScenarioError(SocnavError, ValueError):
    """A scenario file or value is invalid; the message names the file and the field path."""


class ConfigError(SocnavError, ValueError):
    """Bad command-line or configuration input (Zenoh options, key segments, ...)."""
