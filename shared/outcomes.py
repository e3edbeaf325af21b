"""Named episode outcomes (the contract in ARCHITECTURE.md): the one vocabulary the sim, the
launcher, the recordings and the dataset tools name an episode's end with."""

from __future__ import annotations

from enum import Enum


class Outcome(str, Enum):
    """How an episode that ran to its end ended (what summaries and rates count)."""

    SUCCESS = "success"
    COLLISION = "collision"
    TIMEOUT = "timeout"


STOPPED = "stopped"
"""The end of an episode stopped before it had an outcome (``--max-ticks``, a signal to the sim):
the sim's events and metrics.json say it; an in-process run never does, so it is no Outcome."""
ENDINGS: tuple[str, ...] = (*(outcome.value for outcome in Outcome), STOPPED)
"""Every way a distributed episode's record ends: an outcome or :data:`STOPPED`."""
