"""Bad command-line input: each command exits with code 2 and a message naming the bad flag or file,
before doing any work (no Zenoh session is needed to refuse)."""

from __future__ import annotations

import hashlib
import shutil

import pytest

from helpers import REPO, socnav

SCENARIO = str(REPO / "deploy/scenarios/one-obstacle.json")
GOLDEN = REPO / "recordings/paper-11.mcap"
OFFLINE = ("--no-multicast",)


@pytest.mark.parametrize("args, message", [
    (["sim", "--scenario", SCENARIO, "--dt", "0", *OFFLINE], "--dt: must be a positive number of seconds, got 0.0"),
    (["sim", "--scenario", SCENARIO, "--dt", "nan", *OFFLINE], "--dt: must be a positive number of seconds, got nan"),
    (["sim", "--scenario", SCENARIO, "--participants", "a b", *OFFLINE], "--participants: 'a b' is not a valid key segment"),
    (["sim", "--scenario", SCENARIO, "--answers", "cmd_vel,path", *OFFLINE],
     "--answers: unknown input 'path' (known: cmd_vel, world/pedestrians)"),
    (["replay", str(GOLDEN), "--rate", "0", *OFFLINE], "--rate: must be positive, got 0.0"),
    (["replay", str(GOLDEN), "--rate", "-1", *OFFLINE], "--rate: must be positive, got -1.0"),
    (["bus", "ping", "--interval", "-1", *OFFLINE], "--interval: the probes' spacing must be in [0, 10] s, got -1.0"),
    (["bus", "ping", "--interval", "inf", *OFFLINE], "--interval: the probes' spacing must be in [0, 10] s, got inf"),
    (["collect", "--count", "3", "--seed", "1", "--out", "{tmp}/d.npz"], "--family"),
    (["collect", "--family", "paper", "--seed", "1", "--out", "{tmp}/d.npz"], "--count"),
    (["demo", "--scenario", "{tmp}/missing.json", "--out", "{tmp}/demo"], "{tmp}/missing.json: cannot read"),
    (["train", "local", "--data", "{tmp}/missing.npz", "--out", "{tmp}/m.pt"], "{tmp}/missing.npz: no such file"),
])
def test_bad_input_exits_2_naming_the_flag(tmp_path, args, message):
    args = [a.replace("{tmp}", str(tmp_path)) for a in args]
    result = socnav(*args, timeout=120)
    assert result.returncode == 2, result.stderr
    assert message.replace("{tmp}", str(tmp_path)) in result.stderr
    assert "Traceback" not in result.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == [], "a refused command must write nothing"


@pytest.mark.parametrize("same", ["{dir}/in.mcap", "{dir}/./in.mcap", "{dir}/link.mcap"])
def test_export_refuses_to_overwrite_its_input(tmp_path, same):
    source = tmp_path / "in.mcap"
    shutil.copy(GOLDEN, source)
    (tmp_path / "link.mcap").symlink_to(source)
    before = hashlib.sha256(source.read_bytes()).hexdigest()
    result = socnav("export", "--foxglove", str(source), same.replace("{dir}", str(tmp_path)), timeout=120)
    assert result.returncode == 2 and "OUT: must differ from IN" in result.stderr
    assert hashlib.sha256(source.read_bytes()).hexdigest() == before
