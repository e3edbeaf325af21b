"""`socnav run` and `socnav evaluate` end to end, and the SFM expert as a teacher."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from helpers import socnav
from services.local_planner.registry import make
from services.stack.inprocess import run_episode
from services.tools.evaluate_cmd import evaluate
from shared import scenarios
from shared.metrics import EPISODE_KEYS

EXAMPLE = "deploy/scenarios/one-obstacle.json"


def test_run_in_process_writes_metrics_trajectory_and_plot(tmp_path):
    result = socnav("run", "--scenario", EXAMPLE, "--planner", "sfm", "--out", str(tmp_path))
    assert result.returncode == 0, result.stderr
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert set(EPISODE_KEYS) <= set(metrics) and metrics["planner"] == "sfm"
    assert metrics["outcome"] == "success"
    trajectory = np.load(tmp_path / "trajectory.npz")
    assert trajectory["robot"].shape[1] == 6 and trajectory["pedestrians"].shape[1] == 1
    final = trajectory["robot"][-1, :2]
    assert np.hypot(*(final - np.array([-1.2, 13.0]))) <= 0.2
    assert (tmp_path / "trajectory.png").stat().st_size > 10_000


def test_run_takes_the_control_period(tmp_path):
    """``socnav run --dt 0.25`` steps the episode at 4 Hz, as ``socnav evaluate --dt`` does; a bad
    period is an error naming the flag."""
    result = socnav("run", "--scenario", EXAMPLE, "--planner", "sfm", "--dt", "0.25", "--no-gif", "--out", str(tmp_path))
    assert result.returncode == 0, result.stderr
    times = np.load(tmp_path / "trajectory.npz")["times"]
    assert np.allclose(np.diff(times)[:-1], 0.25) and 0.0 < times[-1] - times[-2] <= 0.25  # the last ends on arrival
    bad = socnav("run", "--scenario", EXAMPLE, "--dt", "0", "--out", str(tmp_path / "bad"))
    assert bad.returncode == 2 and "--dt" in bad.stderr, bad.stderr


def test_evaluate_writes_the_results_of_each_episode_and_their_summary(tmp_path):
    """Each episode row is what ``run_episode`` gives for that scenario alone, and the summary
    counts those rows."""
    suite_scenarios = scenarios.generate("multi", 6, 42)
    suite = tmp_path / "suite.json"
    scenarios.save(suite_scenarios, suite)
    out = tmp_path / "results.json"
    result = socnav("evaluate", "--scenarios", str(suite), "--planner", "sfm", "--out", str(out),
                    "--no-progress")
    assert result.returncode == 0, result.stderr
    results = json.loads(out.read_text())
    episodes = results["episodes"]
    assert [e["scenario"] for e in episodes] == [sc.name for sc in suite_scenarios]
    for episode, scenario in zip(episodes, suite_scenarios):
        alone = run_episode(scenario, make("sfm")).metrics
        assert episode["planner"] == "sfm" and set(EPISODE_KEYS) <= set(episode)
        assert episode["outcome"] == alone["outcome"], scenario.name
        assert episode["path_length"] == pytest.approx(alone["path_length"], rel=1e-9), scenario.name
    summary = results["summary"]["sfm"]
    outcomes = [e["outcome"] for e in episodes]
    assert summary["episodes"] == 6
    for kind in ("success", "collision", "timeout"):
        assert summary[f"{kind}_rate"] == pytest.approx(outcomes.count(kind) / 6), kind
    successes = [e["time"] for e in episodes if e["outcome"] == "success"]
    assert successes and summary["mean_time"] == pytest.approx(np.mean(successes))
    with open(out.with_suffix(".csv"), newline="") as rows:
        table = list(csv.DictReader(rows))
    assert [(r["scenario"], r["outcome"]) for r in table] == [(e["scenario"], e["outcome"]) for e in episodes]


@pytest.mark.slow  # 9 s; test_run_with_a_global_planner_in_process is the default tier's
def test_evaluate_with_a_global_planner_gives_the_expert_its_path(tmp_path):
    suite = tmp_path / "suite.json"
    scenarios.save(scenarios.generate("paper", 3, 7), suite)
    runs = {}
    for extra in ([], ["--global-planner", "cnp"]):
        out = tmp_path / f"r{len(extra)}.json"
        result = socnav("evaluate", "--scenarios", str(suite), "--planner", "sfm", "--out", str(out),
                        "--no-progress", *extra)
        assert result.returncode == 0, result.stderr
        runs[len(extra)] = [e["path_length"] for e in json.loads(out.read_text())["episodes"]]
    assert runs[0] != runs[2], "following the CNP's path must change the expert's runs"
    bad = socnav("evaluate", "--scenarios", str(suite), "--planner", "sfm", "--global-planner", "nope",
                 "--out", str(tmp_path / "x.json"))
    assert bad.returncode == 2 and "nope" in bad.stderr, bad.stderr
    assert out.with_suffix(".png").stat().st_size > 5_000


def test_evaluate_runs_at_the_control_period_dt_and_records_it(tmp_path):
    """``--dt 0.25``: every episode is ``run_episode`` at 4 Hz (not the 20 Hz run), and the results say so."""
    suite_scenarios = scenarios.generate("crowd", 2, 5)
    suite = tmp_path / "suite.json"
    scenarios.save(suite_scenarios, suite)
    out = tmp_path / "results.json"
    result = socnav("evaluate", "--scenarios", str(suite), "--planner", "sfm", "--out", str(out),
                    "--no-progress", "--dt", "0.25")
    assert result.returncode == 0, result.stderr
    results = json.loads(out.read_text())
    assert results["dt"] == 0.25 and set(results) >= {"episodes", "summary"}
    for episode, scenario in zip(results["episodes"], suite_scenarios, strict=True):
        slow = run_episode(scenario, make("sfm"), dt=0.25).metrics
        fast = run_episode(scenario, make("sfm")).metrics
        assert episode["outcome"] == slow["outcome"], scenario.name
        assert episode["path_length"] == pytest.approx(slow["path_length"], rel=1e-9), scenario.name
        assert episode["path_length"] != pytest.approx(fast["path_length"], rel=1e-9), scenario.name
    assert evaluate(suite_scenarios[:1], ["sfm"], progress=False)["dt"] == 0.05


@pytest.mark.parametrize("value", ["0", "-0.05", "0.51", "nan", "inf", "fast"])
def test_evaluate_refuses_a_bad_dt_naming_the_flag(tmp_path, value):
    result = socnav("evaluate", "--scenarios", EXAMPLE, "--planner", "sfm", "--out", str(tmp_path / "r.json"),
                    f"--dt={value}")
    assert result.returncode == 2 and "--dt" in result.stderr, result.stderr
    assert not (tmp_path / "r.json").exists()


@pytest.mark.slow  # 8 s; test_run_distributed_matches_in_process and test_evaluate_runs_at_the_control_period_dt_and_records_it are the default tier's
def test_evaluate_distributed_passes_dt_to_the_stack(tmp_path):
    """With ``--distributed`` every node runs at ``--dt``: the same episode as in process at that dt."""
    suite = tmp_path / "crowd.json"
    scenario = scenarios.generate("crowd", 1, 77)[0].model_copy(update={"time_limit": 6.0})
    scenarios.save([scenario], suite)
    runs = {}
    for extra in ([], ["--distributed"]):
        out = tmp_path / f"r{len(extra)}.json"
        result = socnav("--log-level", "WARNING", "evaluate", "--scenarios", str(suite), "--planner", "sfm",
                        "--out", str(out), "--no-progress", "--dt", "0.1", *extra)
        assert result.returncode == 0, result.stderr[-3000:]
        runs[bool(extra)] = json.loads(out.read_text())
    assert runs[True]["dt"] == runs[False]["dt"] == 0.1
    local, distributed = runs[False]["episodes"][0], runs[True]["episodes"][0]
    assert local["outcome"] == distributed["outcome"] and local["time"] == distributed["time"]
    assert local["path_length"] == pytest.approx(distributed["path_length"], abs=1e-9)
    assert local["path_length"] != pytest.approx(run_episode(scenario, make("sfm")).metrics["path_length"], abs=1e-6)


def test_bad_input_gives_a_clear_error(tmp_path):
    """Bad input exits 2 (a usage error, which a launcher never restarts) with a line naming it."""
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"name": "x", "robot": {"start": [0, 0], "goal": [0, 13]}, "oops": 1}))
    result = socnav("evaluate", "--scenarios", str(bad), "--planner", "sfm", "--out", str(tmp_path / "r.json"))
    assert result.returncode == 2 and "oops: unknown field" in result.stderr, result.stderr
    result = socnav("evaluate", "--scenarios", EXAMPLE, "--planner", "nope", "--out", str(tmp_path / "r.json"))
    assert result.returncode == 2 and "--planner: unknown planner 'nope'" in result.stderr, result.stderr
    result = socnav("run", "--scenario", EXAMPLE, "--name", "missing", "--out", str(tmp_path))
    assert result.returncode == 2 and "no scenario named 'missing'" in result.stderr, result.stderr


def test_run_with_a_global_planner_in_process(tmp_path):
    """``socnav run --global-planner cnp``: the expert follows the CNP's path to the goal."""
    suite = tmp_path / "paper.json"
    scenario = scenarios.generate("paper", 1, 7)[0]
    scenarios.save([scenario], suite)
    runs = {}
    for extra in ([], ["--global-planner", "cnp"]):
        out = tmp_path / ("cnp" if extra else "alone")
        result = socnav("run", "--scenario", str(suite), "--planner", "sfm", *extra, "--no-gif", "--out", str(out))
        assert result.returncode == 0, result.stderr
        runs[bool(extra)] = json.loads((out / "metrics.json").read_text())
        assert (out / "trajectory.png").stat().st_size > 5_000
    assert runs[True]["outcome"] == "success" and set(EPISODE_KEYS) <= set(runs[True])
    assert runs[True]["path_length"] != runs[False]["path_length"], "the path must change the run"
    bad = socnav("run", "--scenario", str(suite), "--global-planner", "nope", "--out", str(tmp_path / "x"))
    assert bad.returncode == 2 and "--global-planner" in bad.stderr


def test_sfm_expert_is_a_good_teacher_on_200_paper_scenes():
    """The demonstrator's acceptance figure: success >= 0.98 and no collision."""
    results = evaluate(scenarios.generate("paper", 200, 2026), ["sfm"], progress=False)
    summary = results["summary"]["sfm"]
    assert summary["episodes"] == 200
    assert summary["success_rate"] >= 0.98, summary
    assert summary["collision_rate"] == 0.0, summary


def test_run_distributed_matches_in_process(tmp_path):
    suite = tmp_path / "crowd.json"
    scenario = scenarios.generate("crowd", 1, 77)[0].model_copy(update={"time_limit": 6.0})
    scenarios.save([scenario], suite)
    local = socnav("run", "--scenario", str(suite), "--no-gif", "--out", str(tmp_path / "local"))
    assert local.returncode == 0, local.stderr
    distributed = socnav("run", "--scenario", str(suite), "--distributed", "--out", str(tmp_path / "dist"))
    assert distributed.returncode == 0, distributed.stderr
    a = np.load(tmp_path / "local" / "trajectory.npz")["robot"]
    b = np.load(tmp_path / "dist" / "trajectory.npz")["robot"]
    assert a.shape == b.shape and np.max(np.abs(a[:, :2] - b[:, :2])) < 1e-6
    assert (tmp_path / "dist" / "trajectory.png").exists()
