"""The stack parameters a user picks by name, resolved and checked before any node starts.

``planner`` is a navigator, resolved the one way every command resolves ``--planner``
(``services.planners.navigator``): ``planner=cnp`` becomes the local planner
``cnp-switch-fallback`` and the global planner ``cnp``, whose node then runs; a local planner name
keeps ``global_planner`` as given. ``navigator``, the name the sim's metrics.json gives what
drives, follows from them: a composite's name, or unset for a local planner alone (the sim then
names the source of the commands, that planner). A ``navigator`` given must name the pair that
drives, so a label never names something else. Every error is a StackError naming the parameter.

:func:`resolve_planners` and then :func:`check_params` (the scenario file, the timing and the tick
period of the nodes that run here) are what ``socnav launch`` runs before it starts anything.
"""

from __future__ import annotations

import math
from typing import Any

from services.planners import Navigator, navigator
from shared import stack as stacks
from shared.errors import SocnavError
from shared.node import TIMINGS, load_scenario

PLANNER, GLOBAL_PLANNER, NAVIGATOR = "planner", "global_planner", "navigator"


def resolve_planners(stack: stacks.Stack, params: dict[str, Any]) -> tuple[dict[str, Any], Navigator | None]:
    """``params`` with ``planner`` (a navigator name) resolved into the local planner, the global
    planner and the label; the navigator that drives (None: the stack has no ``planner``)."""
    if PLANNER not in stack.params:
        return dict(params), None
    values = stack.resolve(params)
    where = f"{stack.source}: params."
    name, global_name = values[PLANNER], values.get(GLOBAL_PLANNER)
    if not isinstance(name, str) or not name:
        raise stacks.StackError(f"{where}{PLANNER}: {name!r} is not a planner name (socnav planners lists them)")
    try:
        spec = navigator(name, None if global_name is None else str(global_name),
                         planner_flag=f"params.{PLANNER}", global_flag=f"params.{GLOBAL_PLANNER}")
    except SocnavError as exc:
        raise stacks.StackError(f"{stack.source}: {exc}") from None
    if spec.global_planner is not None and GLOBAL_PLANNER not in stack.params:
        raise stacks.StackError(f"{where}{PLANNER}: {name!r} plans with the global planner {spec.global_planner!r}, "
                                f"which the {stack.name} stack does not run (no {GLOBAL_PLANNER} parameter); "
                                "pick a local planner")
    resolved = {**params, PLANNER: spec.local_planner}
    if GLOBAL_PLANNER in stack.params:
        resolved[GLOBAL_PLANNER] = spec.global_planner
    if NAVIGATOR in stack.params:
        resolved[NAVIGATOR] = _label(spec, values[NAVIGATOR], stack.source)
    return resolved, spec


def _label(spec: Navigator, given: Any, source: str) -> str | None:
    """The name metrics.json gives what drives; a ``given`` one must name the same pair."""
    if given is None:
        return spec.name if spec.name != spec.local_planner else None
    try:
        named = navigator(str(given), planner_flag=f"params.{NAVIGATOR}")
    except SocnavError as exc:
        raise stacks.StackError(f"{source}: {exc}") from None
    if (named.local_planner, named.global_planner) != (spec.local_planner, spec.global_planner):
        raise stacks.StackError(f"{source}: params.{NAVIGATOR}: {given!r} is {named.parts()}, but what drives is "
                                f"{spec.parts()}; set {PLANNER}={given} instead ({NAVIGATOR} follows from it)")
    return named.name


def _uses(stack: stacks.Stack, nodes: list[str], param: str) -> bool:
    """Whether a command (or an option) of one of ``nodes`` names ``{param}``."""
    placeholder = "{" + param + "}"
    return any(placeholder in arg for name in nodes for template in
               (stack.nodes[name].command, *stack.nodes[name].options.values()) for arg in template)


def check_params(stack: stacks.Stack, params: dict[str, Any], nodes: list[str]) -> None:
    """What ``nodes`` would refuse at their start: the scenario (``scenario``, ``scenario_name``)
    loads, ``timing`` is one the nodes know, ``dt`` is a positive number."""
    values = stack.resolve(params)
    where = f"{stack.source}: params."
    if _uses(stack, nodes, "scenario") and values.get("scenario") is not None:
        name = values.get("scenario_name")
        try:
            load_scenario(str(values["scenario"]), None if name is None else str(name))
        except SocnavError as exc:
            text = str(exc)
            param, flag = (("scenario_name", "--scenario-name: ") if text.startswith("--scenario-name: ")
                           else ("scenario", "--scenario: "))
            raise stacks.StackError(f"{where}{param}: {text.removeprefix(flag)}") from None
    timing = values.get("timing")
    if _uses(stack, nodes, "timing") and timing is not None and timing not in TIMINGS:
        raise stacks.StackError(f"{where}timing: {timing!r} is not one of {', '.join(TIMINGS)}")
    dt = values.get("dt")
    if _uses(stack, nodes, "dt") and dt is not None:
        try:
            seconds = float(dt)
        except (TypeError, ValueError):
            seconds = math.nan
        if not (math.isfinite(seconds) and seconds > 0.0):
            raise stacks.StackError(f"{where}dt: {dt!r} is not a positive number of seconds")
