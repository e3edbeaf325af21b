"""``socnav planners``: every planner name a user can pick, navigators first, each with its kind and
one line on what it is; ``--planner``'s help shows the navigators first too."""

from __future__ import annotations

import re

import pytest

from helpers import socnav
from services.planners import NAVIGATORS, global_planner_names, local_planner_names, navigator_names
from shared.errors import ConfigError
from shared.registry import Registry


def _rows(stdout: str) -> list[tuple[str, str, str]]:
    return [tuple(re.split(r" {2,}", line.rstrip(), maxsplit=2)) for line in stdout.splitlines()]


def test_the_listing_names_every_planner_once_by_kind_navigators_first_each_with_one_line():
    done = socnav("planners")
    assert done.returncode == 0 and done.stderr == "", done.stderr
    header, *rows = _rows(done.stdout)
    assert header == ("NAME", "KIND", "WHAT")
    kinds = [kind for _, kind, _ in rows]
    assert kinds == sorted(kinds, key=("navigator", "local", "global").index), "navigators, then local, then global"
    by_kind = {kind: [name for name, k, _ in rows if k == kind] for kind in ("navigator", "local", "global")}
    assert by_kind == {"navigator": [name for name in NAVIGATORS if name in navigator_names()],
                       "local": local_planner_names(), "global": global_planner_names()}
    assert all(len(row) == 3 and row[2].strip() for row in rows), [row for row in rows if len(row) < 3]
    what = {(name, kind): line for name, kind, line in rows}
    assert what[("cnp", "navigator")].endswith("(global cnp, local cnp-switch-fallback)")
    assert what[("cnp", "global")] != what[("cnp", "navigator")], "the navigator and its global planner differ"
    only = socnav("planners", "--kind", "global")
    assert [name for name, _, _ in _rows(only.stdout)[1:]] == global_planner_names()


@pytest.mark.parametrize("command", ["run", "evaluate", "demo"])
def test_the_planner_flags_help_names_the_navigators_first(command):
    done = socnav(command, "--help")
    assert done.returncode == 0, done.stderr
    text = " ".join(done.stdout.split())
    help_text = text[text.index("--planner NAME "):]
    composites = [name for name in NAVIGATORS if name in navigator_names()]
    assert help_text.index("a navigator") < help_text.index(", ".join(composites)) < help_text.index(
        "or a local planner"), help_text[:300]
    assert "socnav planners" in help_text


def test_an_unknown_planner_is_refused_with_the_navigators_named_first():
    done = socnav("run", "--scenario", "deploy/scenarios/one-obstacle.json", "--planner", "nope")
    assert done.returncode == 2
    named = re.findall(r"'([^']+)'", done.stderr.split("choose from", 1)[1])
    assert named == navigator_names() and named[:len(NAVIGATORS)] == list(NAVIGATORS)


def test_a_description_is_one_line_of_a_registered_name():
    registry: Registry[object] = Registry("thing")
    registry.register("a", object, "what a is")
    assert registry.description("a") == "what a is"
    registry.register("a", object)
    assert registry.description("a") == "", "registering again replaces the description too"
    with pytest.raises(ConfigError, match="a description is one non-empty line"):
        registry.describe("a", "two\nlines")
    with pytest.raises(ConfigError, match="unknown thing 'b'"):
        registry.describe("b", "no such thing")
