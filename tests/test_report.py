"""`socnav report` and the metrics it needs: Wilson intervals, SPL, time-to-collision, mean distance
to people, who drove, the paired gap to the expert, merged files and bad input."""

from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest

from helpers import socnav
from services.local_planner.registry import make
from services.stack.inprocess import run_episode
from services.tools.evaluate_cmd import evaluate, write_results
from services.tools.report_cmd import PLOTS
from shared import report, scenarios
from shared.metrics import episode_metrics
from shared.planning import ROBOT_RADIUS
from shared.scenarios import GOAL_TOLERANCE

Z95 = 1.959963984540054  # the standard normal's 97.5 % quantile


def wilson_by_formula(k: int, n: int) -> tuple[float, float]:
    p = k / n
    centre = (p + Z95 ** 2 / (2 * n)) / (1 + Z95 ** 2 / n)
    half = Z95 / (1 + Z95 ** 2 / n) * math.sqrt(p * (1 - p) / n + Z95 ** 2 / (4 * n * n))
    return centre - half, centre + half


@pytest.mark.parametrize("k", [0, 5, 10])
def test_wilson_interval_matches_the_formula(k):
    estimate = report.wilson(k, 10)
    low, high = wilson_by_formula(k, 10)
    assert estimate.value == k / 10 and estimate.n == 10
    assert estimate.low == pytest.approx(max(0.0, low), abs=1e-9)
    assert estimate.high == pytest.approx(min(1.0, high), abs=1e-9)


def test_wilson_interval_known_values():
    """Table values: 5 of 10 gives [0.2366, 0.7634]; 0 of 10 reaches up to 0.2775."""
    half = report.wilson(5, 10)
    assert (round(half.low, 4), round(half.high, 4)) == (0.2366, 0.7634)
    assert round(report.wilson(0, 10).high, 4) == 0.2775
    assert report.wilson(0, 0).value is None


def test_mean_interval_is_seeded_and_bounded():
    values = [0.9, 1.0, 1.0, 0.8, 1.0]
    first, second = report.mean_interval(values), report.mean_interval(values)
    assert first == second and first.value == pytest.approx(0.94)
    assert 0.8 <= first.low < first.value < first.high <= 1.0
    assert report.mean_interval([None, 2.0]) == report.Estimate(2.0, None, None, 1)


def straight(times, speed=1.0):
    return np.column_stack((speed * times, np.zeros_like(times)))


def test_spl_on_hand_made_tracks():
    times = np.arange(0.0, 5.01, 0.1)
    xy = np.column_stack((np.zeros_like(times), times))  # 0 -> 5 m along y
    goal = (0.0, 5.0)
    # Shortest l = 5 - 0.2 = 4.8 m; the path is 5 m long.
    assert episode_metrics(times, xy, None, None, "success", goal)["spl"] == pytest.approx(4.8 / 5.0)
    assert episode_metrics(times, xy, None, None, "timeout", goal)["spl"] == 0.0
    detour = np.array([[0.0, 0.0], [3.0, 0.0], [3.0, 4.0], [0.0, 4.0]])  # 10 m to a goal 4 m away
    m = episode_metrics([0.0, 1.0, 2.0, 3.0], detour, None, None, "success", (0.0, 4.0))
    assert m["spl"] == pytest.approx((4.0 - GOAL_TOLERANCE) / 10.0)


def test_time_to_collision_on_hand_made_tracks():
    times = np.arange(0.0, 1.01, 0.1)
    xy = straight(times)  # +x at 1 m/s
    reach = 0.3 + ROBOT_RADIUS
    ahead = np.tile([5.0, 0.0, 0.3, 0.0, 0.0], (len(times), 1, 1))
    # Static person 5 m ahead: TTC = (5 - t - reach) / 1, smallest at the last sample with a velocity (t = 0.9).
    m = episode_metrics(times, xy, ahead, None, "timeout", (10.0, 0.0))
    assert m["min_time_to_collision"] == pytest.approx(5.0 - 0.9 - reach)
    oncoming = ahead.copy()
    oncoming[:, 0, 0] = 5.0 - times
    oncoming[:, 0, 3] = -1.0
    m = episode_metrics(times, xy, oncoming, None, "timeout", (10.0, 0.0))
    assert m["min_time_to_collision"] == pytest.approx((5.0 - 2 * 0.9 - reach) / 2.0)
    beside = np.tile([0.0, 2.0, 0.3, 1.0, 0.0], (len(times), 1, 1))
    beside[:, 0, 0] = times  # walks alongside 2 m away: never on a collision course
    assert episode_metrics(times, xy, beside, None, "timeout", (10.0, 0.0))["min_time_to_collision"] is None
    # A static obstacle does not count; the same disc moving does.
    assert episode_metrics(times, xy, None, ahead, "timeout", (10.0, 0.0))["min_time_to_collision"] is None
    m = episode_metrics(times, xy, None, oncoming, "timeout", (10.0, 0.0))
    assert m["min_time_to_collision"] == pytest.approx((5.0 - 2 * 0.9 - reach) / 2.0)
    touching = np.tile([0.4, 0.0, 0.3, 0.0, 0.0], (len(times), 1, 1))
    assert episode_metrics(times, xy, touching, None, "collision", (10.0, 0.0))["min_time_to_collision"] == 0.0


def test_mean_pedestrian_distance_on_hand_made_tracks():
    times = np.array([0.0, 0.1, 0.2])
    xy = np.zeros((3, 2))
    peds = np.zeros((3, 2, 5))
    peds[:, 0] = (2.0, 0.0, 0.3, 0.0, 0.0)  # gap 1.475 m throughout
    peds[:, 1, 2] = 0.3
    peds[:, 1, 0] = (3.0, 1.0, 0.5)  # gaps 2.475, 0.475 and overlapping (0)
    m = episode_metrics(times, xy, peds, None, "timeout", (5.0, 0.0))
    assert m["mean_pedestrian_distance"] == pytest.approx((1.475 + 0.475 + 0.0) / 3)
    assert episode_metrics(times, xy, None, None, "timeout", (5.0, 0.0))["mean_pedestrian_distance"] is None


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    """Two real results files from the same 5 crowd scenes: sfm, and the guarded CNP."""
    root = tmp_path_factory.mktemp("report")
    suite = scenarios.generate("crowd", 5, 3)
    paths = {}
    for name in ("sfm", "cnp-local-fallback"):
        paths[name] = root / f"{name}.json"
        write_results(evaluate(suite, [name], progress=False), paths[name])
    return root, suite, paths


def test_drivers_are_counted_per_tick_without_changing_the_run(results):
    _, suite, paths = results
    guarded = json.loads(paths["cnp-local-fallback"].read_text())["episodes"]
    assert all(set(e["drivers"]) <= {"cnp-local", "sfm"} for e in guarded)
    assert "drivers" not in json.loads(paths["sfm"].read_text())["episodes"][0], "sfm reports no sources"
    result = run_episode(suite[0], make("cnp-local-fallback"))
    assert sum(result.info["drivers"].values()) == len(result.times) - 1
    assert result.metrics == {k: v for k, v in guarded[0].items() if k in result.metrics}


def test_report_writes_table_csv_and_plots(results):
    root, _, paths = results
    out = root / "out"
    done = socnav("report", str(paths["sfm"]), str(paths["cnp-local-fallback"]), "--out", str(out))
    assert done.returncode == 0, done.stderr
    for name in ("report.md", "report.csv", *PLOTS):
        assert (out / name).stat().st_size > 200, name
    table = (out / "report.md").read_text()
    assert "| sfm | 5 |" in table and "| cnp-local-fallback | 5 |" in table and "success" in table
    with open(out / "report.csv", newline="") as handle:
        rows = {r["planner"]: r for r in csv.DictReader(handle)}
    assert set(rows) == {"sfm", "cnp-local-fallback"}
    sfm = json.loads(paths["sfm"].read_text())["episodes"]
    cnp = json.loads(paths["cnp-local-fallback"].read_text())["episodes"]
    wins = sum(e["outcome"] == "success" for e in sfm)
    low, high = wilson_by_formula(wins, 5)
    assert float(rows["sfm"]["success_rate_low"]) == pytest.approx(max(0.0, low), abs=1e-9)
    assert float(rows["sfm"]["success_rate_high"]) == pytest.approx(min(1.0, high), abs=1e-9)
    # The paired gap by hand: time differences on the scenes both succeeded.
    both = [(c["time"] - s["time"]) for c, s in zip(cnp, sfm)
            if c["outcome"] == s["outcome"] == "success" and c["scenario"] == s["scenario"]]
    assert both, "the suite must have scenes both planners finish"
    assert int(rows["cnp-local-fallback"]["time_difference_n"]) == len(both)
    assert float(rows["cnp-local-fallback"]["time_difference"]) == pytest.approx(np.mean(both))
    assert float(rows["cnp-local-fallback"]["success_rate_difference"]) == pytest.approx(
        (sum(e["outcome"] == "success" for e in cnp) - wins) / 5)
    ticks = [sum(e["drivers"].values()) for e in cnp]
    expert = sum(e["drivers"].get("sfm", 0) for e in cnp)
    assert float(rows["cnp-local-fallback"]["expert_share"]) == pytest.approx(expert / sum(ticks))
    assert rows["sfm"]["expert_share"] == "" and rows["sfm"]["time_difference"] == ""


def test_same_planner_in_two_files_merges_disjoint_scenes_and_rejects_overlaps(results):
    root, _, paths = results
    data = json.loads(paths["sfm"].read_text())
    first, second = root / "sfm-a.json", root / "sfm-b.json"
    first.write_text(json.dumps({"episodes": data["episodes"][:2]}))
    second.write_text(json.dumps({"episodes": data["episodes"][2:]}))
    merged = report.compare(report.gather([first, second]))
    whole = report.compare(report.gather([paths["sfm"]]))
    assert merged == whole and merged[0]["episodes"] == 5
    with pytest.raises(report.ResultsError, match=f"{first}.*{paths['sfm']}"):
        report.gather([first, paths["sfm"]])


def test_bad_input_names_the_file_and_field(tmp_path, results):
    _, _, paths = results
    missing = tmp_path / "nope.json"
    not_results = tmp_path / "other.json"
    not_results.write_text(json.dumps({"scenes": []}))
    empty = tmp_path / "empty.json"
    empty.write_text(json.dumps({"episodes": []}))
    broken = tmp_path / "broken.json"
    episodes = json.loads(paths["sfm"].read_text())["episodes"]
    del episodes[1]["outcome"]
    broken.write_text(json.dumps({"episodes": episodes}))
    for path, field in ((missing, "no such file"), (not_results, "episodes: missing"), (empty, "episodes: empty"),
                        (broken, "episodes[1].outcome: missing")):
        done = socnav("report", str(paths["sfm"]), str(path), "--out", str(tmp_path / "out"))
        assert done.returncode != 0 and str(path) in done.stderr and field in done.stderr, done.stderr
    assert not (tmp_path / "out" / "report.md").exists()


def test_the_expert_share_counts_each_episodes_own_fallback_expert():
    episodes = {f"s{i}": {"scenario": f"s{i}", "planner": "cnp", "outcome": "success", "time": 10.0,
                          "drivers": {"cnp-crowd": 90, "vo": 10}, "fallback": "vo"} for i in range(3)}
    episodes["s3"] = {"scenario": "s3", "planner": "cnp", "outcome": "success", "time": 10.0,
                      "drivers": {"cnp-path": 70, "sfm": 30}}  # no fallback field: the SFM expert, as before
    row = report.planner_row("cnp", episodes, None)
    assert row["expert_share"] == pytest.approx((3 * 10 + 30) / 400)


def test_an_evaluated_fallback_planner_names_its_expert(tmp_path):
    suite = scenarios.generate("paper", 2, 5)
    results = evaluate(suite, ["cnp-crowd-fallback"], progress=False)
    assert {e["fallback"] for e in results["episodes"]} == {"vo"}
    assert all(set(e["drivers"]) <= {"cnp-crowd", "vo"} for e in results["episodes"])


def test_episodes_in_a_persons_place_get_the_human_columns():
    from services.tools.report_cmd import HUMAN_COLUMNS, markdown

    def episode(i, outcome, by, displacement):
        return {"scenario": f"s{i}", "planner": "vo", "outcome": outcome, "time": 10.0, "path_length": 8.0,
                "min_pedestrian_distance": 0.1, "min_obstacle_distance": None, "personal_space_time": 1.0,
                "jerk": 1.0, "displacement_mean": displacement, "displacement_final": 2 * displacement,
                "human_path_ratio": 1.1, "human_time_ratio": 1.5 if outcome == "success" else None,
                "collision_by": by}
    episodes = {e["scenario"]: e for e in (episode(0, "success", None, 1.0), episode(1, "collision", "robot", 2.0),
                                           episode(2, "collision", "pedestrian", 3.0),
                                           episode(3, "success", None, 2.0))}
    row = report.planner_row("vo", episodes, None)
    assert row["robot_collision_rate"].value == pytest.approx(0.25)
    assert row["pedestrian_collision_rate"].value == pytest.approx(0.25)
    assert row["displacement_mean"].value == pytest.approx(2.0)
    assert row["displacement_final"].value == pytest.approx(4.0)
    assert row["human_time_ratio"].value == pytest.approx(1.5) and row["human_time_ratio"].n == 2, "successes only"
    table = markdown([row])
    assert all(title in table for _, title in HUMAN_COLUMNS)
    plain = report.planner_row("vo", {k: {f: v for f, v in e.items() if f not in ("displacement_mean", "collision_by")}
                                      for k, e in episodes.items()}, None)
    assert "robot_collision_rate" not in plain and HUMAN_COLUMNS[0][1] not in markdown([plain])
