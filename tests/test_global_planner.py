"""Global planner cores: geometry, checkpoints in and out, the shipped weights, evaluate-global."""

from __future__ import annotations

import json

import numpy as np
import pytest

from services.global_planner import core, registry
from services.tools import evaluate_global_cmd
from shared import scenarios
from shared.model import CNP, Checkpoint, CheckpointError, CNPConfig, Normaliser, load_checkpoint, save_checkpoint

ROOM = core.DEFAULT_ROOM
# Obstacles on (or within centimetres of) the start-goal line: either way round is as good.
ON_THE_LINE = [((0.0, 0.0), (0.0, 13.0), (0.0, 6.5, 0.4)),
               ((1.0, 0.0), (-1.0, 13.0), (0.02, 6.4, 0.45)),
               ((-2.0, 0.0), (1.0, 13.0), (-0.85, 5.0, 0.35)),
               ((2.0, 0.0), (2.0, 13.0), (2.03, 8.0, 0.5))]


def _obstacles(*rows) -> np.ndarray:
    return np.array([(x, y, r, 0.0, 0.0) for x, y, r in rows], float).reshape(-1, 5)


def test_task_parameters_keep_the_nearest_obstacles_first_and_pad():
    obstacles = _obstacles((3.0, 5.0, 0.3), (0.1, 6.0, 0.4))
    gamma = core.task_parameters((0, 0), (0, 13), obstacles, 3)
    assert gamma.shape == (13,)
    np.testing.assert_allclose(gamma[4:], [0.1, 6.0, 0.4, 3.0, 5.0, 0.3, 0, 0, 0])
    assert core.task_parameters((0, 0), (0, 13), np.zeros((0, 5)), 2).tolist() == [0, 0, 0, 13, 0, 0, 0, 0, 0, 0]


def test_clearance_is_exact_between_path_points_and_counts_walls():
    obstacle = _obstacles((0.0, 5.0, 0.4))
    coarse = np.array([[0.0, 0.0], [0.0, 13.0]])  # two points, far from the obstacle; the segment is not
    assert core.clearance(coarse, obstacle) == pytest.approx(-0.625)
    assert core.clearance(coarse + [1.0, 0.0], obstacle) == pytest.approx(1.0 - 0.625)
    assert core.clearance(np.array([[3.9, 0.0], [3.9, 1.0]]), np.zeros((0, 5))) == pytest.approx(0.1 - 0.225)


def test_straight_planner_is_the_line():
    points, sigmas = core.StraightPlanner(11).plan((0, 0), (1, 10), np.zeros((0, 5)))
    np.testing.assert_allclose(points[5], [0.5, 5.0])
    assert not sigmas.any()


@pytest.fixture(scope="module")
def shipped() -> dict:
    return {name: registry.make(name) for name in ("cnp", "cnp-plain", "ffnn")}


def test_shipped_weights_load_and_are_small(shipped):
    for name, floor in (("cnp", 0.9), ("ffnn", 0.5)):
        path = core.WEIGHTS / f"{name}.pt"
        assert path.stat().st_size < 5e6
        checkpoint = load_checkpoint(path, role="global")
        assert checkpoint.meta["metrics"]["val_collision_free_rate"] > floor
        assert checkpoint.meta["data"]["datasets"]


def test_shipped_cnp_goes_round_where_plain_cnp_and_ffnn_average_into_the_obstacle(shipped):
    """The paper's claim with our conditioning: a via-point picks a side; averaging collides."""
    collided = {"cnp": 0, "cnp-plain": 0, "ffnn": 0}
    for start, goal, obstacle in ON_THE_LINE:
        obstacles = _obstacles(obstacle)
        for name, planner in shipped.items():
            points, sigmas = planner.plan(np.array(start, float), np.array(goal, float), obstacles, ROOM)
            assert points.shape == sigmas.shape == (101, 2)
            collided[name] += core.clearance(points, obstacles, ROOM) <= 0
        points, _ = shipped["cnp"].plan(np.array(start, float), np.array(goal, float), obstacles, ROOM)
        assert np.linalg.norm(points[-1] - goal) < 0.15
    assert collided["cnp"] == 0
    assert collided["cnp-plain"] >= 3 and collided["ffnn"] >= 3, collided


def test_shipped_cnp_handles_several_obstacles(shipped):
    obstacles = _obstacles((0.0, 4.0, 0.4), (0.6, 7.5, 0.35), (-0.3, 10.0, 0.45))
    start, goal = np.array([0.0, 0.0]), np.array([0.5, 13.0])
    points, sigmas = shipped["cnp"].plan(start, goal, obstacles, ROOM)
    assert core.clearance(points, obstacles, ROOM) > 0
    assert np.all(sigmas > 0)


def _tiny_checkpoint(tmp_path, **meta_changes) -> tuple[Checkpoint, str]:
    config = CNPConfig(in_dim=core.feature_spec(1)["in_dim"], out_dim=2, hidden=(8,), latent=8)
    meta = {"features": core.feature_spec(1), **meta_changes}
    norm = Normaliser([0.0] * config.in_dim, [1.0] * config.in_dim, [0.0, 0.0], [1.0, 1.0])
    checkpoint = Checkpoint(role="global", model=CNP(config), normaliser=norm, meta=meta)
    path = tmp_path / "tiny.pt"
    save_checkpoint(path, checkpoint)
    return checkpoint, str(path)


def test_checkpoint_round_trips_through_the_planner(tmp_path):
    checkpoint, path = _tiny_checkpoint(tmp_path)
    obstacles = _obstacles((0.0, 6.0, 0.4))
    for mode_selection in (False, True):
        direct = core.CNPPlanner(checkpoint, mode_selection).plan((0, 0), (0, 13), obstacles, ROOM)
        loaded = core.CNPPlanner(path, mode_selection).plan((0, 0), (0, 13), obstacles, ROOM)
        for a, b in zip(direct, loaded):
            np.testing.assert_allclose(a, b, atol=1e-6)


def test_corrupt_or_mismatched_checkpoints_are_clear_errors(tmp_path):
    _, path = _tiny_checkpoint(tmp_path)
    raw = bytearray(open(path, "rb").read())
    broken = tmp_path / "broken.pt"
    broken.write_bytes(bytes(raw[: len(raw) // 2]))
    with pytest.raises(CheckpointError, match="not a readable checkpoint"):
        core.CNPPlanner(broken)
    with pytest.raises(CheckpointError, match="model kind 'cnp', expected 'ffnn'"):
        core.FFNNPlanner(path)
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        core.CNPPlanner(tmp_path / "missing.pt")
    _, wrong_layout = _tiny_checkpoint(tmp_path, features={"name": "goal,obstacle", "k_obstacles": 1})
    with pytest.raises(CheckpointError, match="meta.features"):
        core.CNPPlanner(wrong_layout)
    checkpoint, _ = _tiny_checkpoint(tmp_path)
    checkpoint.role = "local"
    save_checkpoint(tmp_path / "local.pt", checkpoint)
    with pytest.raises(CheckpointError, match="expected 'global'"):
        core.CNPPlanner(tmp_path / "local.pt")


def test_evaluate_global_writes_the_contract_json_and_the_figure(tmp_path, capsys):
    suite = scenarios.generate("paper", 6, seed=4242)
    suite_path = tmp_path / "suite.json"
    scenarios.save(suite, suite_path)
    out = tmp_path / "global.json"
    args = evaluate_global_cmd.build_parser("socnav evaluate-global").parse_args(
        ["--scenarios", str(suite_path), "--planner", "cnp", "--planner", "straight", "--out", str(out),
         "--figure-scenes", "2", "--no-progress"])
    assert evaluate_global_cmd.run(args) == 0
    results = json.loads(out.read_text())
    assert len(results["scenes"]) == 12
    for name in ("cnp", "straight"):
        summary = results["summary"][name]
        assert summary["scenes"] == 6
        assert {"collision_free_rate", "collision_free_rate_ambiguous", "endpoint_error_median",
                "repaired_rate"} <= set(summary)
    assert all(isinstance(row["repaired"], bool) for row in results["scenes"])
    assert results["summary"]["straight"]["endpoint_error_median"] == 0.0
    assert out.with_suffix(".png").stat().st_size > 10_000
    printed = capsys.readouterr().out
    assert "cnp: 6 scenes" in printed and "repaired 0.000" in printed


def test_push_outs_one_per_hit_obstacle_clear_of_it():
    """Refinement pushes the deepest point of each hit obstacle out beyond its inflated disc."""
    path = np.stack([np.zeros(21), np.linspace(0.0, 10.0, 21)], axis=1)
    obstacles = np.array([[0.1, 3.0, 0.4, 0, 0], [-0.1, 7.0, 0.4, 0, 0], [3.0, 5.0, 0.4, 0, 0]])
    margin = core.ROBOT_RADIUS + 0.45
    pushes = core.CNPPlanner._push_outs(path, obstacles, core.DEFAULT_ROOM, margin)
    assert [k for k, _ in pushes] == [6, 14]
    for (_, point), obstacle in zip(pushes, obstacles):
        assert np.linalg.norm(point - obstacle[:2]) == pytest.approx(obstacle[2] + margin)
        assert np.sign(point[0]) == -np.sign(obstacle[0])


def test_batched_push_outs_are_each_paths_push_outs_bit_for_bit():
    """The batch form refinement uses gives each path's pushes, obstacles and walls, in order."""
    rng = np.random.default_rng(9)
    room = np.array([-2.0, 2.0, -1.0, 11.0])
    paths = np.cumsum(rng.uniform(-0.4, 0.4, (10, 40, 2)), axis=1) + np.array([0.0, 2.0])
    obstacles = np.column_stack([rng.uniform(-2, 2, 7), rng.uniform(0, 10, 7), rng.uniform(0.2, 0.6, 7),
                                 np.zeros(7), np.zeros(7)])
    batch = core.CNPPlanner._push_outs_batch(paths, obstacles, room, 0.8, 0.05)
    assert sum(len(pushes) for pushes in batch) >= 5
    for path, pushes in zip(paths, batch):
        single = core.CNPPlanner._push_outs(path, obstacles, room, 0.8, 0.05)
        assert [k for k, _ in pushes] == [k for k, _ in single]
        assert all(np.array_equal(a, b) for (_, a), (_, b) in zip(pushes, single))


def _line(start=(0.0, 0.0), goal=(0.0, 13.0), count=101) -> np.ndarray:
    return np.linspace(start, goal, count)


@pytest.mark.parametrize("centre_x", [0.0, 0.08])
def test_repair_pushes_a_path_through_a_disc_clear_and_keeps_its_ends(centre_x):
    """Through the centre (no radial direction: the path's normal) or beside it, the band goes round."""
    path = _line()
    obstacles = _obstacles((centre_x, 6.5, 0.4))
    assert core.clearance(path, obstacles) < -0.3
    repaired = core.repair(path, obstacles, ROOM, core.CLEARANCE_MARGIN)
    assert repaired.shape == path.shape
    assert core.clearance(repaired, obstacles) > core.CLEARANCE_MARGIN
    np.testing.assert_array_equal(repaired[[0, -1]], path[[0, -1]])
    assert np.abs(repaired[:, 0]).max() < 0.4 + core.ROBOT_RADIUS + 0.2  # hugs the disc, no wide detour
    assert np.linalg.norm(np.diff(repaired, axis=0), axis=1).max() < 0.2  # no long segment left behind


def test_repair_leaves_a_clear_path_unchanged_and_reports_a_gap_it_cannot_open():
    path = _line()
    beside = _obstacles((1.5, 6.5, 0.4))
    assert core.repair(path, beside, ROOM) is path
    wall_to_wall = _obstacles((0.0, 6.5, 3.9))
    stuck = core.repair(path, wall_to_wall, ROOM)
    assert core.clearance(stuck, wall_to_wall) <= core.CLEARANCE_MARGIN
    np.testing.assert_array_equal(stuck[[0, -1]], path[[0, -1]])


def _failing_scene(index: int) -> tuple[np.ndarray, ...]:
    """A multi-static seed-2026 scene where refinement alone leaves every CNP candidate colliding."""
    from services.learning.evaluate_global import scene_arrays

    return scene_arrays(scenarios.generate("multi-static", index + 1, seed=2026)[index])


def test_shipped_cnp_repairs_a_scene_refinement_leaves_colliding():
    start, goal, obstacles, room = _failing_scene(9)
    plain = core.CNPPlanner(core.WEIGHTS / "cnp.pt", repair=False)
    points, _ = plain.plan(start, goal, obstacles, room)
    assert core.clearance(points, obstacles, room) < 0 and plain.repairs == 0
    planner = core.CNPPlanner(core.WEIGHTS / "cnp.pt")
    candidates = planner.candidates(start, goal, obstacles, room)
    best = planner.choose(candidates)
    assert best.repaired and best.collision_free and not any(c.collision_free for c in candidates if not c.repaired)
    decoded = [c for c in candidates if not c.repaired]
    assert any(best.sigmas is c.sigmas for c in decoded)  # sigma travels with the repaired path
    points, sigmas = planner.plan(start, goal, obstacles, room)
    assert core.clearance(points, obstacles, room) > core.CLEARANCE_MARGIN and planner.repairs == 1
    assert np.linalg.norm(points[-1] - goal) < 0.3 and np.all(sigmas > 0)


def test_shipped_cnp_falls_back_to_most_clearance_when_repair_cannot_help():
    obstacles = _obstacles((0.0, 6.5, 3.9))
    start, goal = np.array([0.0, 0.0]), np.array([0.0, 13.0])
    with_repair = core.CNPPlanner(core.WEIGHTS / "cnp.pt")
    without = core.CNPPlanner(core.WEIGHTS / "cnp.pt", repair=False)
    for a, b in zip(with_repair.plan(start, goal, obstacles, ROOM), without.plan(start, goal, obstacles, ROOM)):
        np.testing.assert_array_equal(a, b)
    assert with_repair.repairs == 0


def test_evaluate_global_rows_say_which_scene_was_repaired():
    from services.learning.evaluate_global import evaluate

    suite = scenarios.generate("multi-static", 10, seed=2026)[8:10]  # 00008 is clear as decoded, 00009 is not
    results = evaluate(suite, {"cnp": registry.make("cnp"), "straight": registry.make("straight")}, progress=False)
    assert [(r["planner"], r["repaired"]) for r in results["scenes"]] == [
        ("cnp", False), ("cnp", True), ("straight", False), ("straight", False)]
    assert results["summary"]["cnp"]["repaired_rate"] == 0.5
    assert results["summary"]["straight"]["repaired_rate"] == 0.0


def test_batched_clearances_are_each_paths_clearance_bit_for_bit():
    """:func:`clearances` (a batch of candidate paths at once, as mode selection ranks them) gives
    each path's :func:`clearance` exactly, with and without obstacles, padding rows ignored."""
    from services.global_planner.geometry import clearance, clearances

    rng = np.random.default_rng(8)
    room = np.array([-4.0, 4.0, -1.0, 14.0])
    paths = np.cumsum(rng.uniform(-0.3, 0.3, (12, 30, 2)), axis=1) + np.array([0.0, 6.0])
    obstacles = np.column_stack([rng.uniform(-3, 3, 6), rng.uniform(1, 12, 6), rng.uniform(0.2, 0.6, 6),
                                 np.zeros(6), np.zeros(6)])
    obstacles[-1, 2] = 0.0  # padding
    for rows in (obstacles, np.zeros((0, 5))):
        batch = clearances(paths, rows, room)
        assert batch.shape == (12,)
        assert [float(g) for g in batch] == [clearance(p, rows, room) for p in paths]
