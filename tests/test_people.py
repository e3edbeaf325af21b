"""Real people: the ETH/UCY loader, the replayed crowd, episodes that put the robot in a person's place."""

from __future__ import annotations

import json

import numpy as np
import pytest

from helpers import REPO, socnav
from services.local_planner.registry import make
from services.pedestrians import make_crowd
from services.pedestrians.replay import ReplayCrowd
from services.sim.core import Simulator
from services.stack.inprocess import run_episode
from shared import people, scenarios
from shared.errors import ScenarioError
from shared.metrics import collision_by, episode_metrics, human_metrics
from shared.planning import DEFAULT_MAX_SPEED
from shared.wire import pedestrian_slots, pedestrians_array, pedestrians_message

README_PEOPLE = {"eth": 360, "hotel": 390, "zara01": 148, "zara02": 204, "univ": 428}
"""People per scene, as the data's README counts them."""

ROW = "   {frame:.7e}   {person:.7e}   {x:.7e}   0.0000000e+00   {y:.7e}   1.0e+00   0.0e+00   0.0e+00"


def obsmat(rows) -> str:
    return "\n".join(ROW.format(frame=f, person=p, x=x, y=y) for f, p, x, y in rows) + "\n"


def test_every_scene_loads_with_the_people_its_readme_counts():
    for name, count in README_PEOPLE.items():
        scene = people.load_scene(name)
        assert len(scene.tracks) == count, name
        for track in scene.tracks.values():
            assert np.all(np.diff(track.times) > 0) and track.positions.shape == (len(track.times), 2)
        steps = np.concatenate([np.diff(t.times) for t in scene.tracks.values()])
        assert np.allclose(np.min(steps), people.FRAME_PERIOD), name


@pytest.mark.parametrize("line, reason", [
    ("   1.0e+01   1.0e+00   2.0e+00   0.0e+00   3.0e+00   1.0e+00   0.0e+00", "7 fields, expected 8"),
    ("   1.0e+01   1.0e+00   2.0e+00   0.0e+00   nan   1.0e+00   0.0e+00   0.0e+00", "not finite"),
    ("   1.0e+01   1.0e+00   two   0.0e+00   3.0e+00   1.0e+00   0.0e+00   0.0e+00", "not a number"),
    ("   1.05e+01   1.0e+00   2.0e+00   0.0e+00   3.0e+00   1.0e+00   0.0e+00   0.0e+00", "frame 10.5"),
    ("   1.0e+01   1.0e+00   2.0e+00   0.0e+00   3.0e+00   1.0e+00   0.0e+00   0.0e+00", "frame 10 twice"),
    ("   1.3e+01   1.0e+00   2.0e+00   0.0e+00   3.0e+00   1.0e+00   0.0e+00   0.0e+00", "steps 3 frames"),
])
def test_a_malformed_row_is_an_error_naming_the_file_and_line(tmp_path, line, reason):
    good = obsmat([(0, 1, 0.0, 0.0), (10, 1, 0.5, 0.0), (0, 2, 3.0, 3.0), (10, 2, 3.0, 3.5)])
    root = tmp_path / "data"
    (root / "eth").mkdir(parents=True)
    lines = good.splitlines()
    (root / "eth" / "obsmat.txt").write_text("\n".join(lines[:2] + [line] + lines[2:]) + "\n")
    with pytest.raises(people.PeopleDataError) as error:
        people.load_scene("eth", root)
    message = str(error.value)
    assert message.startswith(f"{root / 'eth' / 'obsmat.txt'}:3: ") and reason in message, message


def test_the_loader_turns_frames_into_seconds_per_person(tmp_path):
    root = tmp_path / "data"
    (root / "hotel").mkdir(parents=True)
    (root / "hotel" / "obsmat.txt").write_text(obsmat([(100, 4, 0.0, 0.0), (110, 4, 0.4, 0.0), (130, 4, 1.2, 0.0),
                                                       (120, 5, 2.0, 2.0), (110, 5, 2.0, 1.6)]))
    scene = people.load_scene("hotel", root)
    assert scene.frame_step == 10 and sorted(scene.tracks) == [4, 5]
    assert np.allclose(scene.tracks[4].times, [0.0, 0.4, 1.2]), "a frame left out is a longer step"
    assert np.allclose(scene.tracks[5].times, [0.4, 0.8]) and np.allclose(scene.tracks[5].positions[0], [2.0, 1.6])
    assert np.allclose(scene.tracks[4].position_at(0.8), [0.8, 0.0])


def replay_scenario(tracks, robot_start=(-3.0, -3.0), robot_goal=(3.0, -3.0), time_limit=5.0) -> scenarios.Scenario:
    return scenarios.Scenario(name="replay", time_limit=time_limit,
                              room=scenarios.RoomSpec(x_min=-5, x_max=5, y_min=-5, y_max=5),
                              robot=scenarios.RobotSpec(start=robot_start, goal=robot_goal),
                              pedestrians=[scenarios.PedestrianSpec(start=t[0][1:], goal=t[-1][1:], track=t)
                                           for t in tracks],
                              pedestrian_model="replay")


TRACKS = [[(0.0, 0.0, 0.0), (0.4, 0.4, 0.0), (0.8, 0.8, 0.4)],   # there from the start
          [(1.0, -1.0, 2.0), (1.4, -1.0, 1.6)]]                    # comes at 1 s, leaves at 1.4 s


def test_replayed_people_are_at_their_recorded_places_at_their_recorded_times():
    crowd = make_crowd(replay_scenario(TRACKS))
    assert isinstance(crowd, ReplayCrowd) and crowd.count == 2
    states = {0: crowd.states()}
    for k in range(1, 41):
        states[k] = crowd.step(0.05, None, None)
    assert np.allclose(states[8][0, :2], [0.4, 0.0]) and np.allclose(states[16][0, :2], [0.8, 0.4])
    assert np.allclose(states[4][0, :2], [0.2, 0.0]) and np.allclose(states[4][0, 3:], [1.0, 0.0])
    assert np.allclose(states[12][0, 3:], [1.0, 1.0]), "the velocity of the segment it is on"
    assert np.allclose(states[24][1, :2], [-1.0, 1.8]) and states[24][1, 2] == pytest.approx(0.3)


def test_replayed_people_appear_and_leave_when_they_did():
    crowd = make_crowd(replay_scenario(TRACKS))
    radius = [crowd.states()[:, 2]]
    for _ in range(40):
        radius.append(crowd.step(0.05, None, None)[:, 2])
    radius = np.array(radius)
    times = np.arange(41) * 0.05
    assert np.array_equal(radius[:, 0] > 0, times <= 0.8 + 1e-9), "the first leaves after its last sample"
    assert np.array_equal(radius[:, 1] > 0, (times >= 1.0 - 1e-9) & (times <= 1.4 + 1e-9))
    assert np.array_equal(crowd.arrived, [True, True])
    gone = crowd.states()
    assert np.allclose(gone[0, :2], [0.8, 0.4]) and np.all(gone[:, 3:] == 0.0), "standing where it left"


def test_the_sim_shows_only_who_is_there_and_nobody_absent_touches_the_robot():
    # the second person's track runs through the robot's start before it appears
    tracks = [TRACKS[0], [(1.0, -3.0, -3.0), (1.4, -3.0, -2.0)]]
    scenario = replay_scenario([TRACKS[0], [(1.0, 4.0, 4.0), (1.4, 4.0, 3.6)]])
    scenario = scenario.model_copy(update={"pedestrians": [
        scenarios.PedestrianSpec(start=t[0][1:], goal=t[-1][1:], track=t) for t in tracks]})
    sim, crowd = Simulator(scenario), make_crowd(scenario)
    sim.place_pedestrians(crowd.states())
    seen = []
    for _ in range(10):
        seen.append(len(sim.view().pedestrians))
        sim.set_pedestrians(crowd.step(sim.dt, sim.view().robot, None))
        sim.step((0.0, 0.0, 0.0))
    assert seen == [1] * 10 and sim.outcome is None, "absent at the robot's start, it touched nothing"
    while not sim.done and sim.time < 2.0:
        sim.set_pedestrians(crowd.step(sim.dt, sim.view().robot, None))
        sim.step((0.0, 0.0, 0.0))
    assert sim.outcome is not None and sim.outcome.value == "collision" and sim.collided_with == "pedestrian:1"


def test_messages_leave_out_who_is_not_there_and_the_sim_puts_them_back_by_id():
    states = np.array([[0.0, 0.0, 0.3, 1.0, 0.0], [5.0, 5.0, 0.0, 0.0, 0.0], [1.0, 2.0, 0.25, 0.0, -1.0]])
    message = pedestrians_message(states, 1.0, 3)
    assert [p.id for p in message.pedestrians] == [0, 2]
    assert np.array_equal(pedestrians_array(message), states[[0, 2]])
    previous = states.copy()
    previous[1, :2] = (4.0, 4.5)
    slots = pedestrian_slots(message, previous)
    assert np.array_equal(slots[[0, 2]], states[[0, 2]]) and np.array_equal(slots[1], [4.0, 4.5, 0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="id 2 is not one of the 2"):
        pedestrian_slots(message, previous[:2])


def test_a_replay_scenario_checks_its_tracks():
    data = {**scenarios.scenario_dict(replay_scenario([TRACKS[0]])),
            "pedestrians": [{"start": [0, 0], "goal": [1, 0], "track": [[0, 0, 0], [0, 1, 0]]}]}
    with pytest.raises(ScenarioError, match=r"<data>: pedestrians\[0\]\.track\[1\]: t 0.0 does not follow 0.0"):
        scenarios.parse(data)
    with pytest.raises(ValueError, match=r"pedestrians\[0\]\.track: overlaps the robot's start at time 0"):
        replay_scenario([[(-1.0, -3.0, -4.5), (1.0, -3.0, -1.5)]])
    with pytest.raises(ValueError, match=r"pedestrians\[0\]\.goal: .* is not the track's last point"):
        scenarios.Scenario(name="x", robot=scenarios.RobotSpec(start=(0, 0), goal=(0, 3)), pedestrian_model="replay",
                           pedestrians=[scenarios.PedestrianSpec(start=(1, 1), goal=(1, 2),
                                                                 track=[(0, 1, 1), (1, 1, 3)])])
    with pytest.raises(ValueError, match=r"pedestrians\[0\]\.track: only replayed pedestrians have a track"):
        scenarios.Scenario(name="x", robot=scenarios.RobotSpec(start=(0, 0), goal=(0, 3)),
                           pedestrians=[scenarios.PedestrianSpec(start=(1, 1), goal=(1, 2),
                                                                 track=[(0, 1, 1), (1, 1, 2)])])


def test_metrics_count_only_who_is_in_the_scene():
    times = np.array([0.0, 0.5, 1.0])
    robot = np.array([[0.0, 0.0], [0.5, 0.0], [1.0, 0.0]])
    # one person 1 m to the side, in the scene only at the middle sample; elsewhere radius 0 beside the robot
    peds = np.zeros((3, 1, 5))
    peds[:, 0, :2] = [[0.0, 0.1], [0.5, 1.0], [1.0, 0.1]]
    peds[1, 0, 2] = 0.3
    metrics = episode_metrics(times, robot, peds, np.zeros((3, 0, 5)), "timeout", (5.0, 0.0))
    gap = 1.0 - 0.3 - 0.225
    assert metrics["min_pedestrian_distance"] == pytest.approx(gap)
    assert metrics["mean_pedestrian_distance"] == pytest.approx(gap), "averaged over the samples with someone there"
    assert metrics["personal_space_time"] == pytest.approx(0.5) and metrics["min_time_to_collision"] is None
    nobody = episode_metrics(times, robot, np.zeros((3, 1, 5)), np.zeros((3, 0, 5)), "timeout", (5.0, 0.0))
    assert nobody["min_pedestrian_distance"] is None and nobody["personal_space_time"] == 0.0


def test_the_scenario_maker_is_seeded_and_puts_the_robot_in_a_persons_place(tmp_path):
    a = tmp_path / "a.json"
    done = socnav("scenarios", "from-dataset", "--dataset", "zara01", "--count", "3", "--seed", "3", "--out", str(a))
    assert done.returncode == 0, done.stderr
    again, other = (scenarios.to_json(people.scenarios_from_dataset("zara01", 3, seed)) for seed in (3, 4))
    assert a.read_text() == again and again != other
    scene = people.load_scene("zara01")
    for scenario in scenarios.load(a):
        person = int(scenario.name.split("-")[1])
        track = scene.tracks[person]
        assert scenario.pedestrian_model == "replay" and person in people.eligible(scene)
        assert np.allclose(scenario.robot.start, track.positions[0], atol=1e-6)
        assert np.allclose(scenario.robot.goal, track.positions[-1], atol=1e-6)
        own = max(track.duration, track.length / DEFAULT_MAX_SPEED)
        assert scenario.time_limit == pytest.approx(people.TIME_FACTOR * own)
        assert np.allclose(np.array(scenario.reference)[:, 0], track.times - track.start, atol=1e-6)
        others = [t for p, t in scene.tracks.items() if p != person and t.end >= track.start
                  and t.start <= track.start + scenario.time_limit and len(t.times) > 1]
        assert len(scenario.pedestrians) == len(others), "everyone else there at the time is replayed"


def test_from_dataset_refuses_more_episodes_than_people(tmp_path):
    done = socnav("scenarios", "from-dataset", "--dataset", "hotel", "--count", "5000", "--seed", "1",
                  "--out", str(tmp_path / "x.json"))
    assert done.returncode == 2 and "--count: 5000 is not between 1 and" in done.stderr
    assert "Traceback" not in done.stderr and not (tmp_path / "x.json").exists()


def test_a_replayed_episode_in_lockstep_equals_the_in_process_run(tmp_path):
    scenario = people.scenarios_from_dataset("zara02", 1, 5)[0].model_copy(update={"time_limit": 6.0})
    path = tmp_path / "scene.json"
    scenarios.save([scenario], path)
    local = run_episode(scenario, make("vo"))
    done = socnav("run", "--scenario", str(path), "--planner", "vo", "--distributed", "--out", str(tmp_path / "dist"))
    assert done.returncode == 0, done.stderr
    distributed = np.load(tmp_path / "dist" / "trajectory.npz")
    assert np.array_equal(distributed["robot"], local.robot), "bit for bit"
    assert np.array_equal(distributed["pedestrians"], local.pedestrians)
    present = (local.pedestrians[..., 2] > 0).sum(axis=1)
    assert present.min() < present.max() or present.max() < len(scenario.pedestrians), "people came and went"


def test_against_the_person_it_replaced_by_hand():
    times = np.array([0.0, 1.0, 2.0, 3.0])
    robot = np.array([[0.0, 0.0], [1.0, 1.0], [2.0, 0.0], [3.0, 0.0]])
    reference = [(0.0, 0.0, 0.0), (2.0, 2.0, 0.0)]   # the person: 1 m/s along x, done at 2 s
    metrics = human_metrics(times, robot, reference, "success", 3.0, 2.0 * np.sqrt(2.0) + 1.0)
    assert metrics["displacement_mean"] == pytest.approx((0.0 + 1.0 + 0.0) / 3), "up to the person's end"
    assert metrics["displacement_final"] == pytest.approx(0.0)
    assert metrics["human_path_ratio"] == pytest.approx((2.0 * np.sqrt(2.0) + 1.0) / 2.0)
    assert metrics["human_time_ratio"] == pytest.approx(1.5)
    assert human_metrics(times, robot, reference, "timeout", 3.0, 1.0)["human_time_ratio"] is None
    person = np.array([1.0, 0.0, 0.3, -1.0, 0.0])
    assert collision_by(np.array([0.0, 0.0, 0.0, 0.01, 0.0, 0.0]), person) == "pedestrian", "standing"
    assert collision_by(np.array([0.0, 0.0, 0.0, -0.5, 0.2, 0.0]), person) == "pedestrian", "backing away"
    assert collision_by(np.array([0.0, 0.0, 0.0, 0.5, 0.0, 0.0]), person) == "robot"


def test_a_replayed_episode_reports_the_human_metrics():
    scenario = people.scenarios_from_dataset("hotel", 1, 2)[0]
    metrics = run_episode(scenario, make("sfm")).metrics
    for key in ("displacement_mean", "displacement_final", "human_path_ratio", "collision_by"):
        assert key in metrics
    assert metrics["displacement_mean"] >= 0.0 and metrics["human_path_ratio"] > 0.0
    assert (metrics["collision_by"] is None) == (metrics["outcome"] != "collision")


def test_the_table_of_a_steady_period_is_the_tick_by_tick_replay():
    scenario = people.scenarios_from_dataset("univ", 1, 3)[0]
    table, direct = ReplayCrowd(scenario), ReplayCrowd(scenario)
    for k in range(int(scenario.time_limit / 0.05) + 20):
        dt = 0.05 if k != 300 else 0.1   # one odd period: a new table from there
        a = table.step(dt, None, None)
        direct.time += dt
        direct._states = direct._at(direct.time)
        b = direct._states
        assert np.array_equal(a[:, 2] > 0, b[:, 2] > 0), k
        assert np.allclose(a, b, rtol=0, atol=1e-12), k
    assert table.arrived.all()


def test_people_become_demonstrations_of_what_they_did(tmp_path):
    from services.learning.from_people import collect_people

    root = tmp_path / "data"
    (root / "eth").mkdir(parents=True)
    # person 1 walks 4.8 m along x in 4.8 s; person 2 stands 1 m beside its path; person 3 comes late
    rows = [(6 * k, 1, 0.4 * k, 0.0) for k in range(13)] + [(6 * k, 2, 2.0, 1.0 + 0.001 * k) for k in range(13)]
    rows += [(6 * k, 3, -3.0, 3.0 + 0.01 * k) for k in range(6, 13)]
    (root / "eth" / "obsmat.txt").write_text(obsmat(rows))
    data = collect_people(["eth"], dt=0.1, root=root)
    assert len(data) == 1 and data.scenario[0] == "eth-1", "only person 1 walked 3 m in 4 s"
    assert data.samples == 49 and np.allclose(data.times[:3], [0.0, 0.1, 0.2])
    assert np.allclose(data.robot[:, :2], np.c_[np.arange(49) * 0.1, np.zeros(49)], atol=1e-9)
    assert np.allclose(data.commands[:, :2], [1.0, 0.0]) and np.all(data.commands[:, 2] == 0.0)
    present = data.pedestrians[..., 2] > 0
    assert present[:, 0].all() and np.allclose(data.pedestrians[0, 0, :2], [2.0, 1.0])
    late = present.sum(axis=1)
    assert late[0] == 1 and late[-1] == 2, "the third person is there from 2.4 s"
    assert np.allclose(data.start, [[0.0, 0.0]]) and np.allclose(data.goal, [[4.8, 0.0]])


def test_keep_clear_gives_vo_the_samples_where_the_person_would_bring_the_robot_too_close(tmp_path):
    """Person 1 walks along x at 1 m/s past person 2, who stands 0.55 m off its line at x = 2.4 (the
    discs of a robot and a person touch at 0.525 m), and on to its goal 1 m from the room's wall:
    walking as the person did, the robot's disc would come within 0.05 m of person 2's in the next
    second from x = 1.3 until it is past, and of the wall at the end. Those samples, and only those,
    take ``vo``'s command, which slows and turns away from person 2; the rest keep the person's
    velocity."""
    from services.learning.from_people import KeepClear, collect_people
    from services.local_planner.fallback import collision_ahead
    from shared.planning import WorldView

    root = tmp_path / "data"
    (root / "eth").mkdir(parents=True)
    rows = [(6 * k, 1, 0.4 * k, 0.0) for k in range(13)] + [(6 * k, 2, 2.4, 0.55) for k in range(13)]
    (root / "eth" / "obsmat.txt").write_text(obsmat(rows))
    walked = collect_people(["eth"], dt=0.1, root=root)
    kept = collect_people(["eth"], dt=0.1, root=root, keep_clear=KeepClear(1.0, 0.05))

    def too_close(data, k):
        view = WorldView(time=float(data.times[k]), robot=data.robot[k], goal=data.goal[0], obstacles=np.zeros((0, 5)),
                         pedestrians=data.pedestrians[k], room=data.room[0])
        return collision_ahead(view, float(data.commands[k, 0]), float(data.commands[k, 1]), 1.0, 0.05) is not None

    unsafe = np.array([too_close(walked, k) for k in range(walked.samples)])
    changed = np.any(kept.commands != walked.commands, axis=1)
    assert 5 <= unsafe.sum() < walked.samples // 2 and np.array_equal(changed, unsafe), (unsafe, changed)
    assert kept.meta["keep_clear"] == {"horizon": 1.0, "margin": 0.05, "expert": "vo", "relabelled": int(unsafe.sum())}
    passing = np.flatnonzero(unsafe & (walked.robot[:, 0] < 2.2))
    speed = np.hypot(kept.commands[passing, 0], kept.commands[passing, 1])
    assert len(passing) >= 5 and np.all(kept.commands[passing, 1] < 0) and np.all(speed < 0.95), \
        "vo slows and turns away from person 2"
    assert np.array_equal(kept.robot, walked.robot) and np.array_equal(kept.pedestrians, walked.pedestrians)
    assert np.allclose(walked.commands[:, :2], [1.0, 0.0])


@pytest.mark.slow  # a whole scene; collection from a tiny track set is the default tier's
def test_collect_from_dataset_writes_every_person_of_the_scene(tmp_path):
    from shared.dataset import Demonstrations

    out = tmp_path / "zara01.npz"
    done = socnav("collect", "--from-dataset", "zara01", "--out", str(out))
    assert done.returncode == 0, done.stderr
    data = Demonstrations.load(out)
    assert len(data) == len(people.eligible(people.load_scene("zara01"), crowd=0))
    assert data.meta["source"] == "people" and data.meta["scenes"] == ["zara01"]


def test_collect_from_dataset_refuses_an_expert_s_options(tmp_path):
    refused = socnav("collect", "--from-dataset", "zara01", "--family", "paper", "--out", str(tmp_path / "x.npz"))
    assert refused.returncode == 2 and "--family: not with --from-dataset" in refused.stderr
    assert not (tmp_path / "x.npz").exists()


@pytest.mark.slow  # trains (tiny); the shipped cnp_human.pt is held to the planner contract in the default tier
def test_cnp_human_is_rebuilt_from_the_other_scenes_and_drives(tmp_path):
    from services.learning.from_people import rebuild_human
    from shared.checkpoint_file import read_checkpoint

    root = tmp_path / "data"
    for i, name in enumerate(people.SCENES):
        (root / name).mkdir(parents=True)
        rows = [(10 * k, 1, 0.5 * k, float(i)) for k in range(12)] + [(10 * k, 2, 2.0, i + 1.0) for k in range(12)]
        (root / name / "obsmat.txt").write_text(obsmat(rows))
    out = tmp_path / "cnp_human.pt"
    summary = rebuild_human(tmp_path / "work", out, "zara02", progress=False, root=root, steps=20)
    assert summary["scenes"] == ["eth", "hotel", "zara01", "univ"]
    meta = read_checkpoint(out).meta
    assert [d["meta"]["scenes"] for d in meta["data"]["datasets"]] == [["eth", "hotel", "zara01", "univ"]]
    kept = meta["data"]["datasets"][0]["meta"]["keep_clear"]
    assert (kept["horizon"], kept["margin"], kept["expert"]) == (1.0, 0.05, "vo"), "the recipe keeps the robot clear"
    scenario = people.scenarios_from_dataset("zara02", 1, 0)[0].model_copy(update={"time_limit": 2.0})
    for name in ("cnp-human", "cnp-human-fallback"):
        result = run_episode(scenario, make(name, checkpoint=str(out)))
        assert np.all(np.isfinite(result.commands[:-1])), name


def test_before_the_crowd_speaks_the_sim_shows_only_who_is_there_at_time_0():
    # realtime: the sim steps on its own rows until the first pedestrians message arrives
    late = [(1.0, -3.0, -3.0), (1.4, -3.0, -2.0)]   # comes at 1 s, at the robot's start
    scenario = replay_scenario([TRACKS[0], [(1.0, 4.0, 4.0), (1.4, 4.0, 3.6)]])
    scenario = scenario.model_copy(update={"pedestrians": [
        scenarios.PedestrianSpec(start=t[0][1:], goal=t[-1][1:], track=t) for t in (TRACKS[0], late)]})
    initial = scenarios.initial_pedestrian_states(scenario)
    assert np.array_equal(initial[:, 2], [0.3, 0.0]) and np.allclose(initial[1, :2], [-3.0, -3.0])
    sim = Simulator(scenario)
    assert len(sim.view().pedestrians) == 1
    for _ in range(10):
        sim.step((0.0, 0.0, 0.0))
    assert sim.outcome is None, "the one still to come touched nothing"


def test_evaluate_drives_a_planner_with_the_weights_it_is_given():
    """``socnav evaluate --weights``: a fold's checkpoint in place of the shipped one (here the
    shipped file named explicitly, then another model of the same kind), and bad pairs refused."""
    from services.tools.evaluate_cmd import evaluate, planner_weights
    from shared.errors import ConfigError

    suite = scenarios.generate("circle-crossing", 1, 5)
    shipped = str(REPO / "services/local_planner/weights/cnp_human.pt")
    other = str(REPO / "services/local_planner/weights/cnp_crowd.pt")
    runs = [evaluate(suite, ["cnp-human"], progress=False, weights=weights)["episodes"]
            for weights in ({}, {"cnp-human": shipped}, {"cnp-human": other})]
    assert runs[0] == runs[1] and runs[0] != runs[2]
    assert planner_weights([f"cnp-human={other}"], ["cnp-human"]) == {"cnp-human": other}
    for pairs, names, message in ([["cnp-human"], ["cnp-human"], "PLANNER=CHECKPOINT"],
                                  [[f"cnp={other}"], ["cnp-human"], "not one of the --planner names"],
                                  [["cnp-human=/nowhere.pt"], ["cnp-human"], "no checkpoint file"],
                                  [[f"sfm={other}"], ["sfm"], "no learned model"]):
        with pytest.raises(ConfigError, match=message):
            planner_weights(pairs, names)


def test_compare_draws_every_planner_on_one_figure(tmp_path, capsys):
    from PIL import Image

    from services.cli import main as cli

    suite = tmp_path / "hotel.json"
    scenarios.save(people.scenarios_from_dataset("hotel", 1, 3), suite)
    out = tmp_path / "compare.png"
    assert cli(["compare", "--scenario", str(suite), "--planner", "sfm", "--planner", "vo", "--out", str(out)]) == 0
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines() if line.startswith("{")]
    assert [r["planner"] for r in rows] == ["sfm", "vo"] and all(r["displacement_mean"] >= 0 for r in rows)
    with Image.open(out) as image:
        assert image.size[0] > 500 and image.size[1] > 400
