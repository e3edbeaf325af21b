"""The secure profile's access control, generated from a stack's ``reads`` and ``writes``
(``socnav stack acl``; the committed ``deploy/secure/acl.yaml`` is its output for
``deploy/stacks/episode.yaml``, held equal by a test).

Zenoh's ``access_control`` section (eclipse-zenoh 1.10), default deny, one subject per node of the
stack by certificate common name (``socnav certs make`` makes one certificate per subject) and the
read-only :data:`MONITOR`. What node N may do, each rule in both key layouts (the default robot's
and any other robot's, ``shared.keys``):

- ``N-publishes`` / ``N-finds-subscribers``: ``put`` ingress and ``declare_subscriber`` egress on
  what it writes and its status key (for ``notices``: it puts on its own, and is told of the
  subscribers to every node's, as ``events/*`` subscribers declare them);
- ``N-subscribes`` / ``N-receives``: ``declare_subscriber`` ingress and ``put`` egress on what it
  reads (``**``: all of ``socnav/**``);
- ``N-alive``: its own liveliness token;
- ``N-watches-liveliness`` / ``N-sees-liveliness``: the tokens it follows: every one for the clock
  node (it waits for the participants'), and for any other node those of the writers of each
  topic it reads that ``follows_writer`` (``shared.topics``: the clock's, the path's).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import yaml

from shared import keys
from shared import stack as stacks
from shared.topics import TOPICS

MONITOR = "monitor"
"""The identity of read-only tools in the secure profile (the launcher's observer, ``socnav bus``,
the compose health checks)."""
_OTHER = "ROBOT"
"""A robot id standing for any robot other than the default one."""

HEADER = """\
# The router's access control in the secure profile: Zenoh's `access_control` section (eclipse-zenoh
# 1.10), loaded by `socnav router --acl deploy/secure/acl.yaml`. Every client reaches the router over
# mutual TLS; a subject is the common name of the certificate it presented (made by `socnav certs
# make`, one per identity below). Anything not allowed here is denied, including everything from a
# certificate whose name no subject lists.
#
# Flows are seen from the router: `ingress` is what a client sends it, `egress` what it forwards to a
# client. Publishing key K takes `put` ingress on K and `declare_subscriber` egress on K: a Zenoh
# client sends a sample only once the router has told it a subscriber exists, so an identity that may
# not publish on K is never told of K's subscribers and its own session drops what it writes there;
# whatever reaches the router anyway is dropped at ingress. The router forwards a subscriber only to
# an identity whose rule holds its whole key expression, so a recorder on `socnav/**` would hear only
# keys some other node subscribes to exactly: under this file the recorder subscribes to every key
# expression some identity may put on (`socnav recorder --acl`), and a node that writes notices is
# told of the subscribers to every service's (`events/*`, as the launcher and `socnav bus echo`
# subscribe) while it may put only on its own. Subscribing to K takes `declare_subscriber` ingress and
# `put` egress on K. A liveliness token takes `liveliness_token` ingress on its own key only (no
# service can pose as another); watching tokens takes `declare_liveliness_subscriber` ingress and
# `liveliness_token` egress: the clock node watches every one, a participant the clock node's (a
# restarted sim resets it), the local planner the global planner's (it keeps the last path when that
# goes). Every identity publishes its own input counters on its status key and nothing else there.
#
# Keys (shared/keys.py): `socnav/<robot>/{state,cmd_vel,goal,path,events}`, a service's notices at
# `socnav/<robot>/events/<service>`; the default robot's world, clock, liveliness and status at
# `socnav/{world/*,clock,alive/*,status/*}`, any other robot's under `socnav/<robot>/`, so each world
# key is listed in both forms.
"""


def every_robot(key_of: Callable[[keys.RobotKeys], str]) -> list[str]:
    """The key expressions of one key for every robot: the default robot's and any other's, each
    with the robot id a ``*`` (one expression where both layouts are the same)."""
    forms = []
    for robot in (keys.DEFAULT_ROBOT, _OTHER):
        key = key_of(keys.RobotKeys(robot))
        forms.append("/".join("*" if segment == robot else segment for segment in key.split("/")))
    return list(dict.fromkeys(forms))


def _topic(name: str, node: str | None) -> list[str]:
    topic = TOPICS[name]
    return every_robot(lambda robot: topic.key(robot, node))


def admitted(stack: stacks.Stack, given: dict[str, Any] | None = None) -> list[str]:
    """The nodes the ACL admits: every node but the router that runs with ``given``, a ``when``
    node counted as running unless its parameter is given unset (the router loads the ACL once, and
    an optional node may join at any time). The writers come first, then the readers, in file order."""
    given = dict(given or {})
    stack.resolve(given)  # an unknown parameter is an error naming it
    names = [name for name, node in stack.nodes.items() if name != stack.zenoh.router
             and (node.when is None or node.when not in given or given[node.when] not in (None, False))]
    return [name for name in names if stack.nodes[name].writes] + [name for name in names if not stack.nodes[name].writes]


def _rule(rule_id: str, messages: list[str], flow: str, key_exprs: list[str]) -> dict:
    return {"id": rule_id, "messages": messages, "flows": [flow], "permission": "allow", "key_exprs": key_exprs}


def node_rules(stack: stacks.Stack, name: str) -> list[dict]:
    """The rules of one node (see the module docstring)."""
    node = stack.nodes[name]
    status = every_robot(lambda robot: robot.status(name))
    puts = [expr for topic in node.writes for expr in _topic(topic, name)] + status
    told = [expr for topic in node.writes for expr in _topic(topic, None)] + status
    rules = [_rule(f"{name}-publishes", ["put"], "ingress", list(dict.fromkeys(puts))),
             _rule(f"{name}-finds-subscribers", ["declare_subscriber"], "egress", list(dict.fromkeys(told)))]
    if node.reads:
        reads = list(dict.fromkeys(expr for topic in node.reads for expr in _topic(topic, None)))
        rules += [_rule(f"{name}-subscribes", ["declare_subscriber"], "ingress", reads),
                  _rule(f"{name}-receives", ["put"], "egress", reads)]
    rules.append(_rule(f"{name}-alive", ["liveliness_token"], "ingress", every_robot(lambda robot: robot.alive(name))))
    if name == stack.clock:
        watched = every_robot(lambda robot: robot.alive_all)
    else:
        writers = [writer for topic in node.reads if TOPICS[topic].follows_writer
                   for writer in stack.writers(topic) if writer != name]
        watched = [expr for writer in dict.fromkeys(writers)
                   for expr in every_robot(lambda robot, writer=writer: robot.alive(writer))]
    if watched:
        rules += [_rule(f"{name}-watches-liveliness", ["declare_liveliness_subscriber"], "ingress", watched),
                  _rule(f"{name}-sees-liveliness", ["liveliness_token"], "egress", watched)]
    return rules


def monitor_rules() -> list[dict]:
    """The read-only tools: every ``socnav/`` message and token, and the router's guard report."""
    every, router = [keys.ALL], [f"{keys.ROOT}-diag/router/**"]
    return [_rule(f"{MONITOR}-subscribes", ["declare_subscriber"], "ingress", every),
            _rule(f"{MONITOR}-receives", ["put"], "egress", every),
            _rule(f"{MONITOR}-watches-liveliness", ["declare_liveliness_subscriber", "liveliness_query"], "ingress", every),
            _rule(f"{MONITOR}-sees-liveliness", ["liveliness_token", "reply"], "egress", every),
            _rule(f"{MONITOR}-asks-the-router", ["query"], "ingress", router),
            _rule(f"{MONITOR}-hears-the-router", ["reply"], "egress", router)]


def acl(stack: stacks.Stack, given: dict[str, Any] | None = None) -> dict:
    """The ``access_control`` section for the :func:`admitted` nodes and the monitor."""
    by_identity = {name: node_rules(stack, name) for name in admitted(stack, given)}
    by_identity[MONITOR] = monitor_rules()
    return {"enabled": True, "default_permission": "deny",
            "rules": [rule for rules in by_identity.values() for rule in rules],
            "subjects": [{"id": name, "cert_common_names": [name]} for name in by_identity],
            "policies": [{"id": name, "subjects": [name], "rules": [rule["id"] for rule in rules]}
                         for name, rules in by_identity.items()]}


def _describe(stack: stacks.Stack, name: str) -> str:
    if name == MONITOR:
        return f"# {MONITOR}: read-only tools; subscribes to everything, sees every token, asks the router for its guard report."
    node = stack.nodes[name]
    parts = [f"writes {', '.join(node.writes)}" if node.writes else "writes nothing but its status",
             f"reads {', '.join(node.reads)}" if node.reads else "reads nothing"]
    return f"# {name}{' (the clock node)' if name == stack.clock else ''}: " + "; ".join(parts) + "."


class _Dumper(yaml.SafeDumper):
    """Every list written out in full (no ``&id001`` anchors), its items indented under its key."""

    def ignore_aliases(self, data) -> bool:
        return True

    def increase_indent(self, flow: bool = False, indentless: bool = False):
        return super().increase_indent(flow, False)


def render(stack: stacks.Stack, file_name: str, given: dict[str, Any] | None = None) -> str:
    """The ACL file: a header saying how it is made, then :func:`acl` with each identity's rules
    under a comment saying what that node reads and writes."""
    section = acl(stack, given)
    body = yaml.dump(section, Dumper=_Dumper, sort_keys=False, default_flow_style=None, width=100)
    firsts = {policy["rules"][0]: policy["id"] for policy in section["policies"]}
    lines = []
    for line in body.splitlines():
        item = line.strip().removeprefix("- id: ")
        if line.startswith("  - id: ") and item in firsts:
            lines.append("  " + _describe(stack, firsts[item]))
        lines.append(line)
    return (f"# Generated by `socnav stack acl {file_name}` from its nodes' reads and writes: edit that file, "
            "not this one.\n" + HEADER + "\n".join(lines) + "\n")
