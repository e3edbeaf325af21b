"""``socnav bench`` growth, robots and memory groups (services/tools/bench_growth.py): the growth
exponent, the plot, the scenes the curves are measured on, which service processes import torch,
and (slow) the real memory and many-robot runs."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from helpers import socnav
from services.tools import bench_cmd, bench_growth
from services.tools.bench_growth import CURVES, growth_exponent, write_plot


def test_growth_exponent_tells_flat_linear_and_quadratic_apart():
    counts = [0, 10, 20, 50, 100, 200]
    n = np.asarray(counts, float)
    assert growth_exponent(counts, 30.0 + 4.0 * n) == pytest.approx(1.0, abs=0.01)
    assert growth_exponent(counts, 30.0 + 0.2 * n**2) == pytest.approx(2.0, abs=0.01)
    assert growth_exponent(counts, np.full(6, 30.0) + [0, 0.1, -0.1, 0.05, 0, 0.1]) < 0.3
    robots = np.array([1, 2, 3, 4], float)
    assert growth_exponent(robots, 900.0 / robots, cost=False) == pytest.approx(1.0, abs=0.01)
    assert growth_exponent(robots, 900.0 / robots**2, cost=False) == pytest.approx(2.0, abs=0.01)


def test_exponent_figures_and_plot_come_from_the_json_figures(tmp_path):
    pattern, counts, _x, _y = CURVES["crowd_step"]
    figures = {pattern.format(n=c): bench_growth.figure(5.0 + 0.1 * c * c, "us") for c in counts}
    exponents = bench_growth._exponent_figures(figures)
    assert set(exponents) == {"growth_crowd_step_exponent"}
    assert exponents["growth_crowd_step_exponent"]["value"] == pytest.approx(2.0, abs=0.01)
    assert exponents["growth_crowd_step_exponent"]["floor"] == 1.0
    assert write_plot({**figures, **exponents}, tmp_path / "bench.png")
    assert (tmp_path / "bench.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not write_plot({"sim_tick_10ped_us": bench_growth.figure(1.0, "us")}, tmp_path / "none.png")
    assert not (tmp_path / "none.png").exists()


def test_the_groups_are_registered_with_socnav_bench():
    for group in ("growth", "robots", "memory"):
        assert bench_cmd.GROUPS[group] is bench_growth.GROUPS[group]
    done = socnav("bench", "no-such-group")
    assert done.returncode != 0 and "growth, robots, memory" in done.stderr


def test_crowds_beyond_a_scenario_files_limit_are_built_and_stepped():
    crowd = bench_growth._crowd_of(200, 0)
    assert len(crowd.pedestrians) == 200 > bench_growth.MAX_PER_FILE
    starts = np.array([p.start for p in crowd.pedestrians])
    gaps = np.hypot(*(starts[:, None, :] - starts[None, :, :]).transpose(2, 0, 1)) + np.eye(200) * 9
    assert gaps.min() > 2 * 0.3  # no two walkers start in contact
    sim_us, crowd_us = bench_growth._time_ticks(200, 3)
    assert sim_us > 0 and crowd_us > 0
    assert bench_growth._time_ticks(200, 3, every_pair=True)[1] > 0
    assert bench_growth._time_ticks(0, 3)[1] == 0.0


def test_agent_views_and_obstacle_scenes_hold_what_the_curve_says():
    views = bench_growth._agent_views(30, 4, 1)
    assert len(views) == 4 and all(v.pedestrians.shape == (30, 5) for v in views)
    distances = np.hypot(views[0].pedestrians[:, 0] - views[0].robot[0], views[0].pedestrians[:, 1] - views[0].robot[1])
    assert distances.min() >= 0.8 and distances.max() <= 5.0
    start, goal, obstacles, room = bench_growth._obstacle_scene(8, 3)
    assert obstacles.shape == (8, 5) and np.all(obstacles[:, 2] >= 0.3)


def test_services_that_run_no_model_do_not_import_torch():
    """The sim, pedestrians, recorder, an ``sfm`` local planner and ``cnp``'s (its models run in
    numpy; and the CLI that starts them) never load torch; the global planner, which runs the CNP
    in torch, does."""
    code = ("import sys\n"
            "import services.cli, services.sim.node, services.pedestrians.node, services.recorder.node\n"
            "import services.local_planner.node\n"
            "from services.local_planner import registry\n"
            "from services.pedestrians import make_crowd\n"
            "from shared import scenarios\n"
            "registry.make('sfm'); registry.make('vo'); registry.make('cnp-switch-fallback')\n"
            "make_crowd(scenarios.generate('crowd', 1, 0)[0])\n"
            "assert 'torch' not in sys.modules, 'torch imported'\n"
            "import services.global_planner.node\n"
            "assert 'torch' in sys.modules\n")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]


@pytest.mark.slow
def test_every_service_process_stays_under_300_mb_and_only_the_global_planner_loads_torch(tmp_path):
    figures = bench_growth.bench_memory(1)
    for name in ("router", "sim", "pedestrians", "global_planner", "local_planner_sfm", "local_planner_cnp",
                 "recorder"):
        assert 0 < figures[f"rss_{name}_mb"]["value"] <= bench_growth.RSS_LIMIT_MB, name
        expected = name == "global_planner"
        assert figures[f"torch_loaded_{name}"]["value"] == float(expected), name


@pytest.mark.slow
def test_two_robots_in_lockstep_on_one_router_both_finish(tmp_path):
    from services.tools.bench_cmd import crowd_scenario
    from shared import scenarios

    scenario_file = tmp_path / "scenario.json"
    scenarios.save([crowd_scenario(5, 0)], scenario_file)
    rates = bench_growth.run_robots(2, tmp_path / "run", scenario_file)
    assert len(rates) == 2 and all(rate > 0 for rate in rates)
    for robot in bench_growth.ROBOT_IDS[:2]:
        assert (tmp_path / "run" / robot / "metrics.json").is_file()


@pytest.mark.slow
def test_bench_growth_writes_every_curve_in_the_contract_and_the_png_beside_it(tmp_path):
    import json
    import math

    out = tmp_path / "bench.json"
    done = socnav("bench", "growth", "--repeat", "1", "--out", str(out), timeout=900)
    assert done.returncode == 0, done.stderr[-3000:]
    figures = json.loads(out.read_text())
    for curve, (pattern, counts, _x, _y) in CURVES.items():
        if curve == "lockstep_robot":
            continue
        for n in counts:
            entry = figures[pattern.format(n=n)]
            assert set(entry) == {"value", "unit", "floor", "ratio"} and math.isfinite(entry["value"])
        assert figures[f"growth_{curve}_exponent"]["floor"] == 1.0
    assert figures["growth_crowd_step_200ped_us"]["value"] > figures["growth_crowd_step_10ped_us"]["value"]
    assert figures["growth_crowd_step_200ped_over_50"]["floor"] == bench_growth.CROWD_GROWTH_LIMIT
    assert figures["growth_crowd_step_every_pair_200ped_us"]["value"] > figures["growth_crowd_step_200ped_us"]["value"]
    assert (tmp_path / "bench.png").read_bytes()[:4] == b"\x89PNG"
