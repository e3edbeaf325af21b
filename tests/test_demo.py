"""`socnav demo`: the whole stack as processes, recorded, with a summary of who drove."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
from mcap.reader import make_reader
from PIL import Image

from helpers import REPO
from services.recorder.core import read_recording
from services.tools.export_cmd import FOXGLOVE_TOPICS
from shared.episode import frame_ticks


def test_demo_runs_the_stack_and_writes_the_recording_and_summary(tmp_path):
    """The default demo (one-obstacle, the ``cnp`` navigator: global CNP, the switch of local CNPs
    guarded by ``vo``): the crowd CNP drives every tick (a person is in view all episode) and the
    robot reaches the goal; the pictures are drawn from the recording."""
    out = tmp_path / "demo"
    done = subprocess.run([sys.executable, "-m", "services.cli", "--log-level", "WARNING", "demo",
                           "--scenario", str(REPO / "deploy" / "scenarios" / "one-obstacle.json"), "--out", "demo"],
                          cwd=tmp_path, capture_output=True, text=True, timeout=240)  # --out relative to the caller
    assert done.returncode == 0, done.stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    metrics = summary["metrics"]
    assert summary["planner"] == metrics["planner"] == "cnp"
    assert summary["local_planner"] == "cnp-switch-fallback" and summary["global_planner"] == "cnp"
    assert summary["outcome"] == metrics["outcome"] == "success"
    assert metrics["time"] == pytest.approx(14.0, abs=1e-9) and metrics["collided_with"] is None
    assert summary["drivers"] == {"cnp-crowd": 280}  # trained among people and obstacles: all in its support
    assert sum(summary["drivers"].values()) == metrics["ticks"]
    topics = {record.topic for record in read_recording(out / "session.mcap")}
    assert {"socnav/robotino/path", "socnav/robotino/cmd_vel", "socnav/world/pedestrians"} <= topics
    with open(out / "session.foxglove.mcap", "rb") as stream:
        fox_topics = {channel.topic for channel in make_reader(stream).get_summary().channels.values()}
    assert set(FOXGLOVE_TOPICS) <= fox_topics  # the path channels too: the global planner ran
    assert summary["foxglove"]["foxglove"] > 0 and summary["recorder"]["dropped"] == 0
    for name in ("trajectory.png", "metrics.json", "trajectory.npz"):
        assert (out / name).stat().st_size > 0
    assert "ticks driven by" in done.stdout
    assert summary["gif"] == "trajectory.gif"
    with Image.open(out / summary["gif"]) as gif:  # every 4th tick and the last, from the recording
        assert gif.n_frames == len(frame_ticks(metrics["ticks"] + 1, 4)) and gif.size == (320, 448)
