"""A local planner that picks one of two by what is in view: people or only obstacles. No I/O.

``cnp-switch`` drives with the crowd-aware local CNP (``cnp-crowd``, taught by ``vo``) while any
pedestrian is in the view, and with the path-conditioned local CNP (``cnp-path``, taught by the
SFM expert) when there are only obstacles. Each learned its own setting from its own teacher:
``cnp-crowd`` drives at ``vo``'s 1.0 m/s and passes obstacles closely, which costs it collisions
with obstacles where ``cnp-path`` keeps the SFM expert's pace and clearance; ``cnp-path`` never
saw a crowd. Like a Nav2 controller selector, the switch only chooses; the planner it chose does
the work, and the attributes the fallback reads (``last_sigma``, ``last_support_gap``, ...) are
the chosen planner's. The newly chosen planner is reset when the choice changes, so no stale
state of minutes ago (a period tracker, a side memory) carries over.
"""

from __future__ import annotations

import math

from shared.planning import LocalPlanner, Twist, WorldView, people_in_view

FORWARDED = ("last_sigma", "last_input_z", "last_support_gap", "last_context", "last_agents")
"""The chosen planner's per-step readings the switch passes on (NaN or 0 when it has none)."""


class SceneSwitch:
    """``crowd`` while a person is in view, else ``obstacles`` (:class:`shared.planning.LocalPlanner`)."""

    def __init__(self, obstacles: LocalPlanner, crowd: LocalPlanner):
        self.obstacles, self.crowd = obstacles, crowd
        self.reset()

    @property
    def name(self) -> str:
        """The chosen planner's name, so commands and driver counts say which network drove
        (``obstacles``' before the first step)."""
        return (self.active or self.obstacles).name

    def reset(self) -> None:
        self.obstacles.reset()
        self.crowd.reset()
        self.active: LocalPlanner | None = None
        self.switches = 0

    def __getattr__(self, attribute: str):
        if attribute in FORWARDED:
            chosen = self.active or self.obstacles
            return getattr(chosen, attribute, 0 if attribute in ("last_context", "last_agents") else math.nan)
        raise AttributeError(attribute)

    def step(self, view: WorldView) -> Twist:
        chosen = self.crowd if people_in_view(view) else self.obstacles
        if self.active is not None and chosen is not self.active:
            chosen.reset()  # both were reset with the switch; only a later change needs one
            self.switches += 1
        self.active = chosen
        return chosen.step(view)
