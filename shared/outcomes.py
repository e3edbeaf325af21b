"""Named episode outcomes (the contract in ARCHITECTURE.md)."""

from __future__ import annotations

from enum import Enum


class Outcome(str, Enum):
    """How an episode ended."""

    SUCCESS = "success"
    COLLISION = "collision"
    TIMEOUT = "timeout"
