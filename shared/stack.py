"""Stack files (``deploy/stacks/*.yaml``): which nodes run, with which arguments, how they connect.

A stack file is the one description of a topology: each node's ``socnav`` command with
``{placeholders}``, the keys it reads and writes, whether the clock node waits for it
(``lockstep``), its restart policy, and when it is started at all. The launcher
(``services.stack.launch``), ``socnav stack compose``, ``socnav stack acl`` and the tests all
read it; this module only loads, validates and expands it, it starts nothing. See
ARCHITECTURE.md for the picture.

Expansion rules (:meth:`Stack.argv`): a placeholder takes the parameter's value; a list value
makes one argument per item (none for an empty list); two are computed, never given:
``{participants}``, the comma-separated lockstep nodes that run, the clock node excepted (whose
liveliness it waits for), and ``{answers}``, the clock node's reads that those nodes write (what
it waits for every tick in lockstep), so the clock node names no other node. An ``options``
entry is added only when its parameter is set, a ``when`` node runs only when its parameter is
set, and a command that needs an unset parameter is an error naming the node and the parameter.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, PrivateAttr, ValidationError

from shared import keys
from shared.errors import SocnavError, yaml_problem
from shared.topics import TOPICS


class StackError(SocnavError, ValueError):
    """A stack file or its parameters are invalid; the message names the file and the field."""


ParamValue = str | int | float | bool | list[str] | None

ROBOT = keys.RobotKeys()
KEYS: dict[str, str] = {name: topic.key(ROBOT) for name, topic in TOPICS.items()}
"""The names ``reads`` and ``writes`` may use (``shared.topics``), and the Zenoh key each stands
for with the default robot (``**`` is every ``socnav/`` key, ``notices`` every node's notices)."""

PARTICIPANTS, ANSWERS = "participants", "answers"
DERIVED = (PARTICIPANTS, ANSWERS)
"""The placeholders computed from the nodes, never parameters."""
_PLACEHOLDER = re.compile(r"\{([A-Za-z_][A-Za-z0-9_]*)\}")


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Node(_Strict):
    command: list[str] = Field(min_length=1)
    """The ``socnav`` subcommand and its arguments, with ``{placeholders}``."""
    options: dict[str, list[str]] = {}
    """Arguments added only when the named parameter is set."""
    when: str | None = None
    """The node runs only when this parameter is set."""
    reads: list[str] = []
    """The topics (``shared.topics``) it subscribes to: those its service declares (a test holds
    them equal)."""
    writes: list[str] = []
    """The topics it publishes on: the ACL lets it write these and no others."""
    lockstep: bool = False
    """The clock node waits for it: its liveliness before the first tick, in lockstep timing its
    answer to every tick."""
    report: bool = False
    """Its last stdout line is a JSON report; the launcher stops it after the other nodes."""
    restart: Literal["no", "on-failure", "unless-stopped"] = "no"


class Zenoh(_Strict):
    router: str
    """The node every other node connects to as a client (``{connect}``)."""
    multicast: bool = False


class ComposeVariant(_Strict):
    node: str
    """The node it stands in for: its command (with ``params`` over the compose ones), keys and
    liveliness name."""
    profile: str
    """It starts only with this compose profile."""
    params: dict[str, ParamValue] = {}


class Compose(_Strict):
    params: dict[str, ParamValue] = {}
    profiles: dict[str, str] = {}
    ports: dict[str, list[str]] = {}
    volumes: list[str] = []
    environment: dict[str, str] = {}
    """Set in every service but the router, besides the Zenoh variables."""
    restart: dict[str, str] = {}
    """A node's restart policy in compose instead of its own (a value may name ``${VARIABLE}``)."""
    variants: dict[str, ComposeVariant] = {}
    """Extra services, each another instance of a node, started only with its profile."""


class Stack(_Strict):
    name: str
    summary: str = ""
    zenoh: Zenoh
    clock: str
    params: dict[str, ParamValue] = {}
    nodes: dict[str, Node] = Field(min_length=1)
    compose: Compose | None = None
    _source: str = PrivateAttr(default="<stack>")

    @property
    def source(self) -> str:
        """The file it came from, for error messages."""
        return self._source

    def resolve(self, given: dict[str, Any] | None = None) -> dict[str, ParamValue]:
        """The defaults overridden by ``given``; an undeclared parameter is an error."""
        values = dict(self.params)
        for name, value in (given or {}).items():
            if name not in self.params:
                raise StackError(f"{self.source}: params.{name}: not a parameter of this stack "
                                 f"(known: {', '.join(self.params)})")
            values[name] = _normalise(value, self.source, name)
        return values

    def active(self, given: dict[str, Any] | None = None) -> list[str]:
        """The nodes that run with these parameters, in file order."""
        values = self.resolve(given)
        return [name for name, node in self.nodes.items() if node.when is None or _is_set(values[node.when])]

    def participants(self, given: dict[str, Any] | None = None, leave_out: tuple[str, ...] = ()) -> list[str]:
        """The lockstep nodes that run, the clock node and ``leave_out`` excepted."""
        return [name for name in self.active(given)
                if self.nodes[name].lockstep and name != self.clock and name not in leave_out]

    def answers(self, given: dict[str, Any] | None = None, leave_out: tuple[str, ...] = ()) -> list[str]:
        """The clock node's reads that a participant writes, in its order: what it waits for
        every tick in lockstep (``sim --answers``)."""
        written = {topic for name in self.participants(given, leave_out) for topic in self.nodes[name].writes}
        return [topic for topic in self.nodes[self.clock].reads if topic in written]

    def writers(self, topic: str) -> list[str]:
        """The nodes that write ``topic``, in file order."""
        return [name for name, node in self.nodes.items() if topic in node.writes]

    def argv(self, name: str, given: dict[str, Any] | None = None, *, zenoh: bool = True,
             leave_out: tuple[str, ...] = ()) -> list[str]:
        """One node's ``socnav`` arguments; with ``zenoh`` also its flags for joining the router."""
        if name not in self.nodes:
            raise StackError(f"{self.source}: nodes.{name}: no such node (known: {', '.join(self.nodes)})")
        values = self.resolve(given)
        values[PARTICIPANTS] = ",".join(self.participants(given, leave_out))
        values[ANSWERS] = ",".join(self.answers(given, leave_out))
        node = self.nodes[name]
        args = _expand(node.command, values, f"{self.source}: nodes.{name}.command")
        for param, extra in node.options.items():
            if _is_set(values[param]):
                args += _expand(extra, values, f"{self.source}: nodes.{name}.options.{param}")
        if zenoh:
            args += self.zenoh_flags(name, values)
        return args

    def zenoh_flags(self, name: str, given: dict[str, Any] | None = None) -> list[str]:
        """The router listens (its command names ``{listen}``); every other node is its client."""
        values = self.resolve({k: v for k, v in (given or {}).items() if k not in DERIVED})
        multicast = [] if self.zenoh.multicast else ["--no-multicast"]
        if name == self.zenoh.router:
            return multicast
        if not _is_set(values.get("connect")):
            raise StackError(f"{self.source}: params.connect: unset, so {name} cannot reach the router")
        return ["--mode", "client", "--connect", str(values["connect"]), *multicast]

    def keys_of(self, name: str) -> tuple[list[str], list[str]]:
        """The Zenoh keys a node reads and writes."""
        node = self.nodes[name]
        return [KEYS[k] for k in node.reads], [KEYS[k] for k in node.writes]


def _is_set(value: ParamValue) -> bool:
    return value is not None and value is not False


def _normalise(value: Any, source: str, name: str) -> ParamValue:
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, (tuple, list)):
        return [str(item) for item in value]
    if value is None or isinstance(value, (str, int, float, bool)):
        return value
    raise StackError(f"{source}: params.{name}: {type(value).__name__} is not a string, number or list")


def _format(value: ParamValue) -> str:
    return repr(value) if isinstance(value, float) else str(value)


def _expand(template: list[str], values: dict[str, ParamValue], where: str) -> list[str]:
    args: list[str] = []
    for arg in template:
        names = _PLACEHOLDER.findall(arg)
        for name in names:
            if not _is_set(values.get(name)):
                raise StackError(f"{where}: needs parameter {name!r}, which is unset")
        lists = [name for name in names if isinstance(values[name], list)]
        if lists:
            if len(names) > 1:
                raise StackError(f"{where}: {arg!r}: a list parameter ({lists[0]}) must be the only "
                                 "placeholder of its argument")
            args += [arg.replace("{" + lists[0] + "}", item) for item in values[lists[0]]]
        else:
            args.append(_PLACEHOLDER.sub(lambda m: _format(values[m.group(1)]), arg))
    return args


def _check(stack: Stack) -> None:
    """The cross-references a schema cannot state; errors name the field."""
    src = stack.source
    for derived in DERIVED:
        if derived in stack.params:
            raise StackError(f"{src}: params.{derived}: computed from the lockstep nodes, not a parameter")
    known = {*stack.params, *DERIVED}
    for name, node in stack.nodes.items():
        where = f"{src}: nodes.{name}"
        try:
            keys.check_segment(name, "node name")
        except SocnavError as exc:
            raise StackError(f"{where}: {exc}") from None
        templates = {"command": node.command, **{f"options.{p}": a for p, a in node.options.items()}}
        for field, template in templates.items():
            for arg in template:
                for placeholder in _PLACEHOLDER.findall(arg):
                    if placeholder not in known:
                        raise StackError(f"{where}.{field}: unknown parameter {{{placeholder}}} "
                                         f"(declare it under params)")
        for param in node.options:
            if param not in stack.params:
                raise StackError(f"{where}.options.{param}: not a parameter of this stack")
        if node.when is not None and node.when not in stack.params:
            raise StackError(f"{where}.when: {node.when!r} is not a parameter of this stack")
        for field in ("reads", "writes"):
            for key in getattr(node, field):
                if key not in KEYS:
                    raise StackError(f"{where}.{field}: unknown key {key!r} (known: {', '.join(KEYS)})")
    for field, name in (("clock", stack.clock), ("zenoh.router", stack.zenoh.router)):
        if name not in stack.nodes:
            raise StackError(f"{src}: {field}: {name!r} is not a node")
        if stack.nodes[name].when is not None:
            raise StackError(f"{src}: {field}: {name!r} must always run (it has a when)")
    if stack.nodes[stack.zenoh.router].lockstep:
        raise StackError(f"{src}: nodes.{stack.zenoh.router}.lockstep: the router takes no part in lockstep")
    if "listen" not in stack.params or "connect" not in stack.params:
        raise StackError(f"{src}: params: a stack declares listen and connect (the router's endpoints)")
    if stack.compose is not None:
        for param in stack.compose.params:
            if param not in stack.params:
                raise StackError(f"{src}: compose.params.{param}: not a parameter of this stack")
        for field in ("profiles", "ports", "restart"):
            for name in getattr(stack.compose, field):
                if name not in stack.nodes:
                    raise StackError(f"{src}: compose.{field}.{name}: not a node")
        for name, variant in stack.compose.variants.items():
            if name in stack.nodes:
                raise StackError(f"{src}: compose.variants.{name}: a node has that name")
            if variant.node not in stack.nodes or variant.node == stack.zenoh.router:
                raise StackError(f"{src}: compose.variants.{name}.node: {variant.node!r} is not a client node")
            for param in variant.params:
                if param not in stack.params:
                    raise StackError(f"{src}: compose.variants.{name}.params.{param}: not a parameter of this stack")


def parse(data: Any, source: str = "<stack>") -> Stack:
    """A stack from already-parsed YAML; StackError names the source and the field."""
    if not isinstance(data, dict):
        raise StackError(f"{source}: a stack file is a mapping (name, zenoh, clock, params, nodes)")
    try:
        stack = Stack.model_validate(data)
    except ValidationError as exc:
        error = exc.errors()[0]
        field = ".".join(str(part) for part in error["loc"]) or "stack"
        raise StackError(f"{source}: {field}: {error['msg']}") from None
    stack._source = source
    _check(stack)
    return stack


def load(path: str | Path) -> Stack:
    """Load and validate one stack file."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise StackError(f"{path}: cannot read: {exc.strerror or exc}") from None
    except UnicodeDecodeError as exc:
        raise StackError(f"{path}: not UTF-8 text (byte {exc.start})") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise StackError(f"{path}: not valid YAML: {yaml_problem(exc)}") from None
    return parse(data, str(path))
