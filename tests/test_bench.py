"""``socnav bench GROUP --out FILE``: every group writes the contract format with sane values.

Speeds are not asserted here (they depend on the machine); each figure must be present, finite,
positive where it is a measurement and consistent with its floor.
"""

from __future__ import annotations

import json
import math

import pytest

from helpers import socnav

FIELDS = {"value", "unit", "floor", "ratio"}


def _bench(tmp_path, group: str) -> dict:
    out = tmp_path / f"{group}.json"
    result = socnav("bench", group, "--repeat", "1", "--out", str(out), timeout=600)
    assert result.returncode == 0, result.stderr[-3000:]
    figures = json.loads(out.read_text())
    for name, entry in figures.items():
        assert set(entry) == FIELDS, name
        assert isinstance(entry["value"], (int, float)) and math.isfinite(entry["value"]), name
        assert entry["unit"], name
        if entry["floor"] is None:
            assert entry["ratio"] is None, name
        else:
            assert entry["ratio"] == pytest.approx(entry["value"] / entry["floor"]), name
    return figures


def _positive(figures: dict, *names: str) -> None:
    for name in names:
        assert figures[name]["value"] > 0, name


def test_bench_sim(tmp_path):
    figures = _bench(tmp_path, "sim")
    assert figures["sim_realtime_factor_10ped"]["floor"] == 200.0
    _positive(figures, "sim_realtime_factor_10ped", "replay_crowd_step_us", "sim_tick_replay_us")
    assert figures["replay_crowd_step_us"]["floor"] == pytest.approx(0.1 * figures["sim_tick_replay_us"]["value"])


def test_bench_planners(tmp_path):
    figures = _bench(tmp_path, "planners")
    for name, unit in (("local_step_median_us", "us"), ("local_step_sfm_median_us", "us"),
                       ("global_path_ms", "ms"), ("global_path_plain_ms", "ms")):
        assert figures[name]["unit"] == unit and figures[name]["floor"] is None
        _positive(figures, name)
    # mode selection decodes and scores several candidates, so it costs more than one plain plan
    assert figures["global_path_ms"]["value"] > figures["global_path_plain_ms"]["value"]


def test_bench_collect(tmp_path):
    figures = _bench(tmp_path, "collect")
    _positive(figures, "collect_1000_s")
    assert figures["collect_1000_s"]["unit"] == "s"
    assert 0.9 <= figures["collect_1000_success_rate"]["value"] <= 1.0


@pytest.mark.slow
def test_bench_recorder(tmp_path):
    """Slow (10 s: the recorder fed through Zenoh, paced and flooded)."""
    figures = _bench(tmp_path, "recorder")
    assert figures["recorder_msgs_per_s"]["floor"] == 100_000.0
    _positive(figures, "recorder_msgs_per_s", "recorder_stock_chunk_builder_msgs_per_s",
              "recorder_bare_mcap_writer_msgs_per_s", "recorder_mean_payload_bytes",
              "recorder_zenoh_offered_msgs_per_s", "recorder_zenoh_flood_offered_msgs_per_s")
    # the paced feed is well inside a recorder's capacity: nothing may be lost
    assert figures["recorder_zenoh_dropped"]["value"] == 0
    assert figures["recorder_zenoh_lost_fraction"]["value"] == 0
    assert 0.0 <= figures["recorder_zenoh_flood_lost_fraction"]["value"] <= 1.0


@pytest.mark.slow
def test_bench_lockstep(tmp_path):
    """Slow (20 s: five stacks of processes, one episode each)."""
    figures = _bench(tmp_path, "lockstep")
    for name in ("lockstep_ticks_per_s", "lockstep_cnp_ticks_per_s"):
        assert figures[name]["unit"] == "ticks/s" and figures[name]["floor"] == 2000.0, name
    _positive(figures, "lockstep_ticks_per_s", "lockstep_cnp_ticks_per_s", "lockstep_inprocess_ticks_per_s",
              "lockstep_cnp_inprocess_ticks_per_s", "lockstep_composed_ticks_per_s",
              "lockstep_zenoh_ticks_per_s", "lockstep_zenoh_peer_ticks_per_s")


@pytest.mark.slow
def test_bench_control(tmp_path):
    figures = _bench(tmp_path, "control")
    _positive(figures, "zenoh_rtt_median_ms", "zenoh_rtt_p99_ms", "control_latency_median_ms",
              "control_latency_p99_ms", "control_latency_sfm_median_ms")
    assert figures["zenoh_rtt_median_ms"]["value"] <= figures["zenoh_rtt_p99_ms"]["value"]
    rtt = figures["zenoh_rtt_median_ms"]["value"]
    for base in ("control_latency", "control_latency_sfm", "control_latency_cnp"):
        for name in (base, f"{base}_composed", f"{base}_composed_rt"):
            assert figures[f"{name}_median_ms"]["value"] <= figures[f"{name}_p99_ms"]["value"], name
            # the median's floor is the transport plus the model measured in the same run, capped
            step = figures[f"{base}_step_ms"]["value"]
            assert figures[f"{name}_median_ms"]["floor"] == pytest.approx(min(3 * (rtt + step), 0.5)), name
            assert figures[f"{name}_p99_ms"]["floor"] == 2.0, name


@pytest.mark.slow  # 9 s; test_bench_collect checks a group's figures in the default tier
def test_bench_evaluate_and_training_name_every_navigator_and_kind(monkeypatch):
    """The throughput groups, in this process with fewer episodes and steps: a figure per navigator,
    family and job count, per model kind, and for ``vo``'s collection, each a positive rate."""
    from services.tools import bench_throughput

    monkeypatch.setattr(bench_throughput, "EPISODES", 1)
    monkeypatch.setattr(bench_throughput, "NAVIGATORS", ("sfm", "cnp"))
    monkeypatch.setattr(bench_throughput, "TRAIN_STEPS", 1)
    monkeypatch.setattr(bench_throughput, "COLLECT_EPISODES", 2)
    monkeypatch.setattr(bench_throughput, "PAPER_EPISODES", 6)
    monkeypatch.setattr(bench_throughput, "KINDS", ("local", "crowd-local"))
    figures = {**bench_throughput.bench_evaluate(1), **bench_throughput.bench_training(1)}
    expected = {f"evaluate_{family}_{name}{jobs}_episodes_per_s" for family in ("crowd", "obstacles")
                for name in ("sfm", "cnp") for jobs in ("", "_jobs2")}
    expected |= {"collect_vo_episodes_per_s", "collect_vo_jobs2_episodes_per_s",
                 "train_local_samples_per_s", "train_crowd_local_samples_per_s"}
    assert set(figures) == expected
    for name, entry in figures.items():
        assert entry["value"] > 0 and math.isfinite(entry["value"]) and entry["floor"] is None, name
    assert figures["train_local_samples_per_s"]["unit"] == "samples/s"


def test_bench_table_says_which_figures_meet_their_floor():
    from services.tools.bench_cmd import figure, table

    rows = table({"fast_ms": figure(0.4, "ms", 0.5), "slow_ms": figure(0.6, "ms", 0.5),
                  "rate_ticks_per_s": figure(2500.0, "ticks/s", 2000.0), "low_rate": figure(100.0, "msgs/s", 200.0),
                  "info_us": figure(7.0, "us")}).splitlines()
    assert rows[0].startswith("| figure | value | unit | floor | ratio | meets |")
    cells = {row.split("|")[1].strip(): [c.strip() for c in row.split("|")[2:-1]] for row in rows[2:]}
    assert cells["fast_ms"] == ["0.4", "ms", "0.5", "0.80", "yes"]
    assert cells["slow_ms"][-1] == "NO" and cells["rate_ticks_per_s"][-1] == "yes" and cells["low_rate"][-1] == "NO"
    assert cells["info_us"] == ["7", "us", "", "", ""]


def test_bench_refuses_an_unknown_group():
    result = socnav("bench", "nonsense")
    assert result.returncode == 2 and "nonsense" in result.stderr
