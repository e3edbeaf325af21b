"""The crowd model's recipe (``socnav models rebuild --only crowd``), run small: demonstrations,
a base model, DAgger rounds each driven by the model before it, every step seeded."""

from __future__ import annotations

import pytest

from helpers import REPO
from services.learning.crowd_recipe import CANDIDATE_RECIPE, RECIPE, SHIPPED_DIGEST, CrowdData, Recipe, rebuild_crowd
from services.local_planner.candidates import HEAD
from services.tools import models_cmd
from shared.checkpoint_file import read_checkpoint, weights_digest
from shared.dataset import Demonstrations

TINY = Recipe(demonstrations=(CrowdData("circle-crossing", 2, 11), CrowdData("crowd", 1, 12)),
              dagger=(CrowdData("circle-crossing", 2, 13, humans=3),), rounds=2,
              model={"agent_token": "approach", "components": 2}, base={"steps": 4}, tune={"steps": 3, "lr": 3e-4},
              validation=(CrowdData("circle-crossing", 2, 3030),))
SMALL = {"hidden": (8, 8), "latent": 8, "batch": 16, "eval_every": 2}


def test_the_recipe_runs_its_rounds_each_driven_by_the_model_before(tmp_path):
    lines: list[str] = []
    stages = rebuild_crowd(tmp_path / "work", tmp_path / "cnp_crowd.pt", TINY, progress=False, jobs=1,
                           report=lines.append, **SMALL)
    assert [line.split(" validation ")[0] for line in lines if " validation " in line] == ["base", "round 1", "round 2"]
    assert list(stages) == ["base", "round1", "round2", "out"]
    final = read_checkpoint(tmp_path / "cnp_crowd.pt")
    assert final.meta["init"]["path"] == stages["round1"]["model"]
    assert read_checkpoint(stages["round1"]["model"]).meta["init"]["path"] == stages["base"]["model"]
    assert weights_digest(final.arrays) == weights_digest(read_checkpoint(stages["round2"]["model"]).arrays)
    datasets = [d["path"] for d in final.meta["data"]["datasets"]]
    assert [p.rsplit("/", 1)[1] for p in datasets] == [
        "vo-circle-crossing-2-s11.npz", "vo-crowd-1-s12.npz",
        "crowd-local-dagger1-circle-crossing-2-s13-h3.npz", "crowd-local-dagger2-circle-crossing-2-s13-h3.npz"]
    second = Demonstrations.load(datasets[3])
    assert second.meta["seed"] == 13 + 2000 and second.meta["source"] == "dagger"
    assert second.meta["driver_weights"] == stages["round1"]["model"]
    assert 0.0 <= stages["round2"]["driver_success_rate"]["crowd-local-dagger2-circle-crossing-2-s13-h3.npz"] <= 1.0
    for stage in ("base", "round1", "round2"):
        rates = stages[stage]["validation"]["circle-crossing-2-s3030"]
        assert rates["success_rate"] + rates["collision_rate"] <= 1.0


def test_the_same_recipe_gives_the_same_weights(tmp_path):
    """Seeded throughout, so the rebuilt model's weights hash is the recipe's (another seed: others)."""
    hashes = []
    for name, seed in (("a", 0), ("b", 0), ("c", 1)):
        recipe = Recipe(**{**TINY.__dict__, "seed": seed})
        rebuild_crowd(tmp_path / name, tmp_path / f"{name}.pt", recipe, progress=False, jobs=1,
                      report=lambda _line: None, **SMALL)
        hashes.append(weights_digest(read_checkpoint(tmp_path / f"{name}.pt").arrays))
    assert hashes[0] == hashes[1] != hashes[2]


def test_models_rebuild_only_crowd_runs_the_recipe(tmp_path, monkeypatch):
    monkeypatch.setattr("services.learning.crowd_recipe.RECIPE", TINY)  # the shipped recipe runs an hour
    parser = models_cmd.build_parser("socnav models")
    args = parser.parse_args(["rebuild", "--only", "crowd", "--work", str(tmp_path / "work"), "--weights-root",
                              str(tmp_path / "root"), "--no-progress", "--set", "hidden=(8, 8)", "--set", "latent=8",
                              "--set", "batch=16"])
    assert models_cmd.run(args) == 0
    model = read_checkpoint(tmp_path / "root" / models_cmd.CROWD)
    assert model.meta["kind"] == "crowd-local" and model.meta["agents"] is True and model.config["components"] == 2
    assert RECIPE.rounds >= 1 and RECIPE.demonstrations


@pytest.mark.slow  # 9 s; test_the_recipe_runs_its_rounds_each_driven_by_the_model_before is the default tier's
def test_a_recipe_given_another_round_trains_only_the_new_one(tmp_path):
    """Stage models made from the same datasets, seed and options are kept; anything else retrains,
    and a DAgger round's states are kept only while the model that drove them is the one before it."""
    one = Recipe(**{**TINY.__dict__, "rounds": 1})
    rebuild_crowd(tmp_path / "work", tmp_path / "one.pt", one, progress=False, jobs=1, report=lambda _line: None, **SMALL)
    lines: list[str] = []
    rebuild_crowd(tmp_path / "work", tmp_path / "two.pt", TINY, progress=False, jobs=1, report=lines.append, **SMALL)
    kept = [line.split(":")[0] for line in lines if "up to date" in line]
    assert kept == ["crowd-local-base.pt", "crowd-local-round1.pt"]
    assert [line for line in lines if line.startswith("DAgger")] == [
        "DAgger round 2: crowd-local-dagger2-circle-crossing-2-s13-h3.npz"]  # round 1's states kept
    fresh = tmp_path / "fresh.pt"
    rebuild_crowd(tmp_path / "other", fresh, TINY, progress=False, jobs=1, report=lambda _line: None, **SMALL)
    assert weights_digest(read_checkpoint(tmp_path / "two.pt").arrays) == weights_digest(read_checkpoint(fresh).arrays)
    lines.clear()
    rebuild_crowd(tmp_path / "work", tmp_path / "wider.pt", TINY, progress=False, jobs=1, report=lines.append,
                  **{**SMALL, "latent": 12})
    assert not [line for line in lines if "up to date" in line]
    assert [line for line in lines if line.startswith("DAgger")] == [
        f"DAgger round {r}: crowd-local-dagger{r}-circle-crossing-2-s13-h3.npz (driven by another model: again)"
        for r in (1, 2)]


def test_the_candidate_scorers_recipe_runs_small_and_names_its_stages_by_kind(tmp_path):
    """The candidate scorer's recipe, run small: its DAgger rounds are driven by candidate scorers, and
    its datasets and stage models are named after the kind, so a Gaussian recipe's are never reused."""
    recipe = Recipe(**{**TINY.__dict__, "kind": CANDIDATE_RECIPE.kind, "model": {}, "rounds": 1})
    stages = rebuild_crowd(tmp_path / "work", tmp_path / "cnp_crowd.pt", recipe, progress=False, jobs=1,
                           report=lambda _line: None, **SMALL)
    final = read_checkpoint(tmp_path / "cnp_crowd.pt")
    assert final.meta["kind"] == "crowd-candidates" and final.meta["head"] == HEAD
    assert stages["base"]["model"].endswith("crowd-candidates-base.pt")
    driven = Demonstrations.load(tmp_path / "work" / "crowd-candidates-dagger1-circle-crossing-2-s13-h3.npz")
    assert driven.meta["driver_weights"] == stages["base"]["model"]


def test_the_shipped_crowd_model_is_the_recipes_last_stage():
    """The shipped ``cnp_crowd.pt`` was made by :data:`RECIPE`: its kind, its last stage's seed and
    training options, the recipe's datasets in the recipe's order, fine-tuned from the round before
    (or, with a final stage, from scratch), and the weights whose digest the recipe records."""
    shipped = read_checkpoint(REPO / models_cmd.CROWD)
    train = shipped.meta["train"]
    assert shipped.meta["kind"] == train["kind"] == RECIPE.kind
    if RECIPE.final is None:
        assert train["seed"] == RECIPE.seed + RECIPE.rounds
        assert {k: train[k] for k in RECIPE.tune} == RECIPE.tune
        assert shipped.meta["init"]["path"].endswith(f"-round{RECIPE.rounds - 1}.pt")
    else:
        assert train["seed"] == RECIPE.seed and {k: train[k] for k in RECIPE.final} == RECIPE.final
        assert shipped.meta.get("init") is None
    names = [d["path"].rsplit("/", 1)[1] for d in shipped.meta["data"]["datasets"]]
    stages = ([("vo", spec) for spec in RECIPE.demonstrations]
              + [(f"dagger{r}", spec) for r in range(1, RECIPE.rounds + 1) for spec in RECIPE.dagger]
              + [("vo", spec) for spec in (RECIPE.final_demonstrations if RECIPE.final else ())])
    assert len(names) == len(stages) == len(RECIPE.final_datasets())
    for name, (stage, spec) in zip(names, stages):  # each stage's file, by scene set and round
        assert name.endswith(f"{stage}-{spec.name}.npz"), (name, stage, spec.name)
    assert weights_digest(shipped.arrays) == SHIPPED_DIGEST


def test_a_recipe_with_a_final_stage_trains_a_fresh_model_on_everything_collected(tmp_path):
    recipe = Recipe(**{**TINY.__dict__, "rounds": 0, "final": {"steps": 5},
                       "final_demonstrations": (CrowdData("paper", 1, 14),)})
    lines: list[str] = []
    stages = rebuild_crowd(tmp_path / "work", tmp_path / "cnp_crowd.pt", recipe, progress=False, jobs=1,
                           report=lines.append, **SMALL)
    assert list(stages) == ["base", "final", "out"] and any(line.startswith("final validation") for line in lines)
    final = read_checkpoint(tmp_path / "cnp_crowd.pt")
    assert final.meta.get("init") is None and final.meta["train"]["steps"] == 5, "from scratch, with the final options"
    assert final.meta["train"]["seed"] == recipe.seed
    names = [d["path"].rsplit("/", 1)[1] for d in final.meta["data"]["datasets"]]
    assert names == recipe.final_datasets() and names[-1] == "vo-paper-1-s14.npz", "the final stage's own demonstrations last"
    base = [d["path"].rsplit("/", 1)[1] for d in read_checkpoint(stages["base"]["model"]).meta["data"]["datasets"]]
    assert "vo-paper-1-s14.npz" not in base, "only the final stage learns them"
    assert weights_digest(final.arrays) == weights_digest(read_checkpoint(stages["final"]["model"]).arrays)
