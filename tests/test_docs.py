"""The docs cannot rot: what README.md, ARCHITECTURE.md and docs/*.md name must be there.

- Every repository path they name (in a code span, a code block or a link) exists; a glob matches
  something; ``FILE::test_name`` names a test in that file; a link to a heading finds the heading.
- Every ``socnav`` command they show parses with the CLI's own parsers, built in this process
  (``services.cli.COMMANDS``, each module's ``build_parser``) and never run. A literal command is
  parsed whole; a synopsis (``[--flag X]``, ``{a,b}``, ``a|b``, ``FILE``, ``...``) must name a real
  subcommand, only flags that subcommand has, and only choices its arguments accept.
"""

from __future__ import annotations

import argparse
import contextlib
import glob
import importlib
import io
import re
import shlex
import subprocess
import sys
import types
from functools import cache
from pathlib import Path

import pytest

from services.cli import COMMANDS

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", ROOT / "ARCHITECTURE.md", *sorted((ROOT / "docs").glob("*.md"))]

FENCE = re.compile(r"^\s*(```|~~~)")
SPAN = re.compile(r"(`+)(.+?)\1")
LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)")
HEADING = re.compile(r"^(#{1,6})\s+(.*?)\s*#*\s*$")
# Shell operators between commands on one line of a code block (a synopsis's `a|b` has no spaces).
SHELL_SPLIT = re.compile(r"\s(?:&&|\|\||\||;)\s|;\s*$|\s&\s*$|\s&\s")
PLACEHOLDER = re.compile(r"^[A-Z][A-Z0-9_]*(?:\.[a-z0-9]+)?$")
SYNOPSIS_MARKS = ("[", "]", "{", "}", "|", "...", "\u2026", "$", "<", ">")


@cache
def repository_roots() -> frozenset[str]:
    """The top-level names of the checked-out files: a path starting with one names a repository file."""
    try:
        listed = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True).stdout
        names = {line.split("/", 1)[0] for line in listed.splitlines() if line}
    except (OSError, subprocess.CalledProcessError):
        names = {p.name for p in ROOT.iterdir() if not p.name.startswith(".") or p.name == ".ci"}
    names.update(p.relative_to(ROOT).parts[0] for p in DOCS)
    return frozenset(names)


def split_markdown(text: str) -> tuple[list[tuple[str, str]], list[str]]:
    """(code-block lines with their fence's language, prose lines) of a Markdown text."""
    code: list[tuple[str, str]] = []
    prose: list[str] = []
    language = None
    previous = ""
    indented = False
    for line in text.splitlines():
        if FENCE.match(line):
            language = None if language is not None else line.strip().lstrip("`~").strip()
            continue
        if language is not None:
            code.append((language, line))
            continue
        indented = line.startswith("    ") and (indented or not previous.strip())
        if indented:
            code.append(("", line))
        else:
            prose.append(line)
        previous = line
    return code, prose


def code_lines(code: list[tuple[str, str]]) -> list[str]:
    """Shell lines of the code blocks (Python blocks left out), continuation lines joined."""
    joined: list[str] = []
    pending = ""
    for language, line in code:
        if language in ("python", "py", "mermaid", "json", "yaml"):
            continue
        if line.rstrip().endswith("\\"):
            pending += line.rstrip()[:-1] + " "
            continue
        joined.append(pending + line)
        pending = ""
    if pending:
        joined.append(pending)
    return joined


def prose_spans(prose: list[str]) -> list[str]:
    """Inline code spans of the prose, with table pipes unescaped."""
    return [m.group(2).strip().replace("\\|", "|") for line in prose for m in SPAN.finditer(line)]


def slug(heading: str) -> str:
    """GitHub's anchor for a heading: lower case, punctuation dropped, spaces as hyphens."""
    text = re.sub(r"`|\*\*|__", "", heading).strip().lower()
    return re.sub(r"[^\w\- ]", "", text).replace(" ", "-")


def anchors(text: str) -> set[str]:
    found: set[str] = set()
    code, _ = split_markdown(text)
    in_code = {line for _, line in code}
    for line in text.splitlines():
        m = HEADING.match(line)
        if m and line not in in_code:
            base = slug(m.group(2))
            name, n = base, 0
            while name in found:
                n += 1
                name = f"{base}-{n}"
            found.add(name)
    return found


def expand_braces(path: str) -> list[str]:
    m = re.search(r"\{([^{}]*)\}", path)
    if not m:
        return [path]
    return [p for choice in m.group(1).split(",") for p in expand_braces(path[: m.start()] + choice + path[m.end():])]


def path_problem(candidate: str) -> str | None:
    """Why a repository path named in a doc does not hold (None when it holds or is no repository path)."""
    candidate = candidate.strip().strip("'\"").rstrip(".,;:)")
    candidate, _, test_name = candidate.partition("::")
    if not re.fullmatch(r"[\w.\-/*<>{},]+", candidate) or "/" not in candidate and candidate not in repository_roots():
        return None
    if candidate.split("/", 1)[0] not in repository_roots():
        return None
    for variant in expand_braces(re.sub(r"<[^<>/]*>", "*", candidate)):
        matches = glob.glob(variant.rstrip("/"), root_dir=ROOT) if any(c in variant for c in "*?[") else (
            [variant] if (ROOT / variant).exists() else [])
        if not matches:
            return f"no such path: {variant}"
        if test_name:
            name = re.sub(r"\[.*\]$", "", test_name.split("::")[-1])
            source = (ROOT / variant).read_text(encoding="utf-8")
            if not re.search(rf"^\s*(?:async\s+)?def {re.escape(name)}\(", source, re.M):
                return f"no test {name} in {variant}"
    return None


def link_problem(target: str, doc: Path) -> str | None:
    if re.match(r"^[a-z][a-z0-9+.-]*:", target):
        return None
    file_part, _, anchor = target.partition("#")
    path = (doc.parent / file_part).resolve() if file_part else doc
    if not path.exists():
        return f"broken link: {target}"
    if anchor and path.suffix == ".md" and anchor not in anchors(path.read_text(encoding="utf-8")):
        shown = path.relative_to(ROOT) if path.is_relative_to(ROOT) else path.name
        return f"no heading #{anchor} in {shown}"
    return None


@cache
def command_parser(name: str) -> argparse.ArgumentParser:
    return importlib.import_module(COMMANDS[name][0]).build_parser(f"socnav {name}")


def subparsers(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    return {}


def alternatives(token: str) -> list[str]:
    """``{a,b}`` and ``a|b`` as their choices; any other token as itself."""
    token = token.strip("[]()")
    if token.startswith("{") and token.endswith("}"):
        token = token[1:-1]
        return [t.strip() for t in token.split(",")]
    return token.split("|") if "|" in token else [token]


def is_synopsis(tokens: list[str]) -> bool:
    return any(mark in t for t in tokens for mark in SYNOPSIS_MARKS) or any(PLACEHOLDER.match(t) for t in tokens)


def synopsis_problems(parser: argparse.ArgumentParser, tokens: list[str], prog: str) -> list[str]:
    """A synopsis names only the flags, subcommands and choices the parser has."""
    problems: list[str] = []
    subs = subparsers(parser)
    positional_choices = [set(a.choices) for a in parser._actions
                          if not a.option_strings and a.choices and not isinstance(a, argparse._SubParsersAction)]
    for i, raw in enumerate(tokens):
        token = raw.strip("[]()")
        if not token or token in ("...", "\u2026"):
            continue
        if subs and not token.startswith("-") and not any(t.startswith("--") for t in tokens[:i]):
            names = alternatives(token)
            if all(n in subs for n in names):
                for n in names:
                    problems += synopsis_problems(subs[n], tokens[i + 1:], f"{prog} {n}")
                return problems
            if not PLACEHOLDER.match(token):
                return problems + [f"{prog}: no subcommand {token!r} (choices: {', '.join(subs)})"]
        if token.startswith("--"):
            for flag in alternatives(token.split("=", 1)[0]):
                flag = flag.strip("[]")
                if flag not in parser._option_string_actions:
                    problems.append(f"{prog}: no option {flag}")
                    continue
                action = parser._option_string_actions[flag]
                if action.choices and action.nargs != 0 and i + 1 < len(tokens) and not tokens[i + 1].startswith("-"):
                    value = tokens[i + 1]
                    names = alternatives(value)
                    if not is_synopsis([value]) or value.strip("[]").startswith("{") or "|" in value:
                        problems += [f"{prog} {flag}: {n!r} is not a choice" for n in names if n not in action.choices]
        elif token.startswith("{") and positional_choices:
            names = alternatives(token)
            if not any(set(names) <= choices for choices in positional_choices):
                problems.append(f"{prog}: {token} are not the choices of its argument")
    return problems


def command_problems(command: str, literal: bool = True) -> list[str]:
    """Why a ``socnav ...`` command shown in a doc would not parse (empty when it does).

    A command in a code block is there to be copied, so it is parsed whole unless it is a synopsis;
    one in a code span (``literal=False``) names a command and some of its flags, which must exist.
    """
    try:
        tokens = shlex.split(command, comments=True)
    except ValueError as exc:
        return [f"{command}: {exc}"]
    tokens = tokens[1:]
    while tokens[:1] == ["--log-level"]:
        tokens = tokens[2:]
    if not tokens or tokens[0] in ("--help", "-h"):
        return []
    name = tokens[0]
    if name not in COMMANDS:
        return [f"{command}: no command {name!r}"]
    parser, args = command_parser(name), tokens[1:]
    if not literal or is_synopsis(args) or "--help" in args or "-h" in args:
        return [f"{command}: {p}" for p in synopsis_problems(parser, args, f"socnav {name}")]
    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            parser.parse_args(args)
    except SystemExit as exc:
        if exc.code:
            message = err.getvalue().strip().splitlines()
            return [f"{command}: {message[-1] if message else 'exit ' + str(exc.code)}"]
    return []


def shown_commands(text: str) -> list[tuple[str, bool]]:
    """The ``socnav`` commands a Markdown text shows: (command, from a code block) for each."""
    code, prose = split_markdown(text)
    commands = []
    for line in code_lines(code):
        for part in SHELL_SPLIT.split(line):
            part = re.sub(r"^\s*(?:\$\s+|do\s+|then\s+)", "", part).strip()
            if part.startswith("socnav ") or part == "socnav":
                commands.append((part, True))
    commands += [(s, False) for s in prose_spans(prose) if s.startswith("socnav ") or s == "socnav"]
    return commands


def doc_problems(text: str, doc: Path) -> list[str]:
    """Every path, link and ``socnav`` command of one Markdown text that does not hold."""
    code, prose = split_markdown(text)
    problems: list[str] = []
    candidates = prose_spans(prose)
    for line in code_lines(code):
        candidates += [piece for token in line.split() for piece in token.split("=")]
    for candidate in candidates:
        for word in candidate.split() if " " in candidate else [candidate]:
            problem = path_problem(word)
            if problem:
                problems.append(problem)
    for line in prose + [line for _, line in code]:
        for m in LINK.finditer(line):
            problem = link_problem(m.group(1), doc)
            if problem:
                problems.append(problem)
    for command, literal in shown_commands(text):
        problems += command_problems(command, literal)
    return sorted(set(problems))


def section(text: str, title: str) -> str:
    """The text of the section headed ``title`` up to the next heading of its level or above."""
    lines = text.splitlines()
    start = next(i for i, line in enumerate(lines) if HEADING.match(line) and HEADING.match(line).group(2) == title)
    level = len(HEADING.match(lines[start]).group(1))
    end = next((i for i in range(start + 1, len(lines))
                if HEADING.match(lines[i]) and len(HEADING.match(lines[i]).group(1)) <= level), len(lines))
    return "\n".join(lines[start:end])


def python_blocks(text: str) -> list[str]:
    return re.findall(r"^```python\n(.*?)^```", text, re.S | re.M)


@pytest.fixture
def readme_planner(monkeypatch):
    """The README's "Add a planner" example, done as it says: its module, its registration line and its
    contract check, run here (registered for this test only), so its ``--planner`` commands parse."""
    from services.local_planner import registry

    core, registration, check = python_blocks(section((ROOT / "README.md").read_text(encoding="utf-8"),
                                                      "Add a planner"))
    module_name = re.search(r"^from (\S+) import", registration, re.M).group(1)
    module = types.ModuleType(module_name)
    exec(compile(core, module_name, "exec"), module.__dict__)
    monkeypatch.setitem(sys.modules, module_name, module)
    exec(registration, {"register": lambda name, factory: monkeypatch.setitem(registry.PLANNERS, name, factory)})
    exec(check, {})
    command_parser.cache_clear()
    yield
    command_parser.cache_clear()


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_path_and_command_a_doc_names_holds(doc, readme_planner):
    assert doc_problems(doc.read_text(encoding="utf-8"), doc) == []


def test_the_docs_show_commands_and_paths():
    every = "\n".join(doc.read_text(encoding="utf-8") for doc in DOCS)
    assert len(shown_commands(every)) > 50
    assert (ROOT / "docs").is_dir() and len(DOCS) > 3


def test_the_checker_finds_what_has_rotted(tmp_path):
    doc = tmp_path / "doc.md"
    (tmp_path / "there.md").write_text("# A heading\n", encoding="utf-8")
    text = "\n".join([
        "# Page",
        "The runner was `services/runner.py`; the sim is `services/sim/core.py`.",
        "See [there](there.md#a-heading), [gone](gone.md) and [no heading](there.md#nothing).",
        "`tests/test_docs.py::test_the_checker_finds_what_has_rotted`, `tests/test_docs.py::test_gone`",
        "`socnav run --scenario FILE --no-such-flag`, `socnav train {global,nonsense} --data F --out C`",
        "```bash",
        "socnav evaluate --scenarios deploy/scenarios/one-obstacle.json --planner sfm --out r.json",
        "socnav evaluate --scenarios x.json --jobs many --out r.json",
        "socnav bus nonsense",
        "socnav frobnicate",
        "cat deploy/stacks/nothing.yaml",
        "```",
    ])
    problems = doc_problems(text, doc)
    assert "no such path: services/runner.py" in problems
    assert "broken link: gone.md" in problems
    assert "no heading #nothing in" in " ".join(problems)
    assert "no test test_gone in tests/test_docs.py" in problems
    assert "no such path: deploy/stacks/nothing.yaml" in problems
    joined = "\n".join(problems)
    assert "no option --no-such-flag" in joined
    assert "{global,nonsense} are not the choices" in joined
    assert "--jobs: invalid" in joined
    assert "no subcommand 'nonsense'" in joined or "invalid choice: 'nonsense'" in joined
    assert "no command 'frobnicate'" in joined
    assert not any("services/sim/core.py" in p or "one-obstacle" in p or "there.md#a-heading" in p for p in problems)
    assert len(problems) == 10, problems
