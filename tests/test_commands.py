"""`socnav run`, `socnav evaluate` and `socnav bench` end to end, and the SFM expert's figures."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from services.tools.evaluate_cmd import evaluate
from shared import scenarios
from shared.metrics import EPISODE_KEYS

EXAMPLE = "deploy/scenarios/one-obstacle.json"


def socnav(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "services.cli", *args], capture_output=True,
                          text=True, timeout=timeout)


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


def test_evaluate_writes_the_design_results(tmp_path):
    suite = tmp_path / "suite.json"
    scenarios.save(scenarios.generate("multi", 6, 42), suite)
    out = tmp_path / "results.json"
    result = socnav("evaluate", "--scenarios", str(suite), "--planner", "sfm", "--out", str(out),
                    "--no-progress")
    assert result.returncode == 0, result.stderr
    results = json.loads(out.read_text())
    assert len(results["episodes"]) == 6
    episode = results["episodes"][0]
    assert episode["planner"] == "sfm" and set(EPISODE_KEYS) <= set(episode)
    summary = results["summary"]["sfm"]
    assert summary["episodes"] == 6
    assert summary["success_rate"] + summary["collision_rate"] + summary["timeout_rate"] == pytest.approx(1.0)
    assert out.with_suffix(".csv").read_text().count("\n") == 7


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
    assert bad.returncode != 0 and "nope" in bad.stderr
    assert out.with_suffix(".png").stat().st_size > 5_000


def test_bad_input_gives_a_clear_error(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"name": "x", "robot": {"start": [0, 0], "goal": [0, 13]}, "oops": 1}))
    result = socnav("evaluate", "--scenarios", str(bad), "--planner", "sfm", "--out", str(tmp_path / "r.json"))
    assert result.returncode != 0 and "oops: unknown field" in result.stderr
    result = socnav("evaluate", "--scenarios", EXAMPLE, "--planner", "nope", "--out", str(tmp_path / "r.json"))
    assert result.returncode != 0 and "unknown local planner 'nope'" in result.stderr
    result = socnav("run", "--scenario", EXAMPLE, "--name", "missing", "--out", str(tmp_path))
    assert result.returncode != 0 and "no scenario named 'missing'" in result.stderr


def test_bench_sim_writes_the_contract_format(tmp_path):
    out = tmp_path / "bench.json"
    result = socnav("bench", "sim", "--repeat", "1", "--out", str(out))
    assert result.returncode == 0, result.stderr
    figures = json.loads(out.read_text())
    entry = figures["sim_realtime_factor_10ped"]
    assert set(entry) == {"value", "unit", "floor", "ratio"} and entry["floor"] == 200.0
    assert entry["value"] > 0 and entry["ratio"] == pytest.approx(entry["value"] / 200.0)
    assert socnav("bench", "nonsense").returncode != 0


def test_bench_planners_times_the_shipped_planners(tmp_path):
    out = tmp_path / "bench.json"
    result = socnav("bench", "planners", "--repeat", "1", "--out", str(out))
    assert result.returncode == 0, result.stderr
    figures = json.loads(out.read_text())
    for name, unit in (("local_step_median_us", "us"), ("local_step_sfm_median_us", "us"), ("global_path_ms", "ms")):
        assert figures[name]["unit"] == unit and figures[name]["value"] > 0 and figures[name]["floor"] is None
    # mode selection decodes and scores several candidates, so it costs more than one plain plan
    assert figures["global_path_ms"]["value"] > figures["global_path_plain_ms"]["value"]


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
    local = socnav("run", "--scenario", str(suite), "--out", str(tmp_path / "local"))
    assert local.returncode == 0, local.stderr
    distributed = socnav("run", "--scenario", str(suite), "--distributed", "--out", str(tmp_path / "dist"))
    assert distributed.returncode == 0, distributed.stderr
    a = np.load(tmp_path / "local" / "trajectory.npz")["robot"]
    b = np.load(tmp_path / "dist" / "trajectory.npz")["robot"]
    assert a.shape == b.shape and np.max(np.abs(a[:, :2] - b[:, :2])) < 1e-6
    assert (tmp_path / "dist" / "trajectory.png").exists()
