"""Every planner name ``--planner`` takes (local planners and composite navigators) runs in
``socnav evaluate``, in process and as the distributed stack, with the same outcomes."""

from __future__ import annotations

import json

import pytest

from helpers import socnav
from services.planners import NAVIGATORS, navigator, navigator_names
from services.tools.evaluate_cmd import evaluate
from shared import scenarios
from shared.errors import ConfigError

NAMES = navigator_names()


@pytest.fixture(scope="module")
def suite(tmp_path_factory):
    path = tmp_path_factory.mktemp("suite") / "paper.json"
    scenarios.save(scenarios.generate("paper", 2, 4242), path)
    return path


def _evaluate(suite, name, out, *extra):
    done = socnav("--log-level", "WARNING", "evaluate", "--scenarios", str(suite), "--planner", name,
                  "--no-progress", "--out", str(out), *extra)
    assert done.returncode == 0, done.stderr[-3000:]
    return json.loads(out.read_text())


def test_the_composites_are_named_with_their_parts():
    assert {"cnp", "cnp-nofallback", "ffnn", "sfm"} <= set(NAMES)
    assert navigator("cnp").global_planner == "cnp" and navigator("cnp").local_planner == "cnp-switch-fallback"
    assert navigator("cnp-nofallback").local_planner == "cnp-switch"
    assert navigator("ffnn") == NAVIGATORS["ffnn"] and navigator("ffnn").local_planner == "ffnn-local"
    assert navigator("sfm").global_planner is None
    assert navigator("sfm", "straight").global_planner == "straight"
    with pytest.raises(ConfigError, match="--global-planner: 'cnp' already plans with 'cnp'"):
        navigator("cnp", "straight")
    with pytest.raises(ConfigError, match="--planner: unknown planner 'nope'"):
        navigator("nope")


@pytest.mark.slow
@pytest.mark.parametrize("name", NAMES)
def test_evaluate_runs_the_name_in_process_and_distributed_alike(suite, tmp_path, name):
    """Slow (10-25 s a name); the default suite holds lockstep runs of the stack bit for bit to the
    in-process ones in tests/test_distributed.py and tests/test_global_planner_node.py."""
    local = _evaluate(suite, name, tmp_path / "local.json")
    distributed = _evaluate(suite, name, tmp_path / "distributed.json", "--distributed")
    assert list(local["summary"]) == list(distributed["summary"]) == [name]
    assert local["summary"][name]["episodes"] == 2
    for a, b in zip(local["episodes"], distributed["episodes"], strict=True):
        assert (a["scenario"], a["planner"], a["outcome"]) == (b["scenario"], b["planner"], b["outcome"])
        assert a["time"] == b["time"] and a["path_length"] == pytest.approx(b["path_length"], abs=1e-9)


@pytest.mark.parametrize("name", NAMES)
def test_every_name_runs_in_process(suite, name):
    results = evaluate(scenarios.load(suite), [name], progress=False)
    assert [e["planner"] for e in results["episodes"]] == [name, name]
    assert all(e["outcome"] in ("success", "collision", "timeout") for e in results["episodes"])
    assert results["summary"][name]["episodes"] == 2
