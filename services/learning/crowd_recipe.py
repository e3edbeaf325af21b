"""The recipe of the shipped crowd model ``cnp_crowd.pt``: ``vo``'s demonstrations, then DAgger.

1. **Demonstrations**: the velocity-obstacle expert ``vo`` drives the families the crowd model
   meets (:data:`DEMONSTRATIONS`: the shipped recipe's the crowd families, its final stage also
   the obstacle rooms); successful episodes are kept.
2. **Base model**: the recipe's model kind trained on them from scratch (:attr:`Recipe.base`).
3. **DAgger rounds** (Ross, Gordon & Bagnell 2011; :mod:`services.learning.dagger`): each round the
   current model drives ``cnp-nofallback`` (the global CNP's path, the crowd model wherever people
   are in view) on fresh scenes of the crowd families (:data:`DAGGER`, each round its own seeds),
   ``vo`` labels every state it visits, and the model is fine-tuned (``init``) on everything
   collected so far (:attr:`Recipe.tune`). Its own mistakes are what it learns from: the states
   just before a collision are ones the expert never visited.
4. **Final model** (when the recipe has :attr:`Recipe.final`): a fresh model trained from scratch on
   everything collected (the demonstrations and every round's states), which DAgger's analysis
   allows (any policy trained on the aggregate) and which learns the aggregate better than the
   last round's short fine-tuning; it is the recipe's output, validated like every stage.

After each stage the model drives ``cnp-nofallback`` on the validation scenes (:attr:`Recipe.validation`,
seeds disjoint from training and from the reported suites) and its success and collision rates are
reported as the recipe goes, beside the training loss.

Every step is seeded (scenes by their suites' seeds, collection deterministic for any worker count,
training by its seed), so the same recipe gives the same weights on the same machine, torch build
and thread count.
Datasets go to a work directory and are reused when there, as ``socnav models rebuild`` does; the
DAgger rounds' datasets and the stage models are named after the recipe's model kind (each was
driven by a model of that kind).
"""

from __future__ import annotations

import hashlib
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

from shared import scenarios
from shared.dataset import Demonstrations
from shared.episode import DEFAULT_DT
from shared.outcomes import Outcome


@dataclass(frozen=True)
class CrowdData:
    """One dataset of the recipe: ``count`` scenes of ``family`` from ``seed`` (``humans`` and
    ``visible`` as ``socnav scenarios generate``), at control period ``dt``."""

    family: str
    count: int
    seed: int
    humans: int | None = None
    visible: bool | None = None
    dt: float = DEFAULT_DT

    def suite(self, round_index: int = 0) -> list[scenarios.Scenario]:
        """The scenes; DAgger round ``round_index`` (from 1) draws its own from ``seed + 1000 round``."""
        options = scenarios.FamilyOptions(self.humans, self.visible)
        return scenarios.generate(self.family, self.count, self.seed + 1000 * round_index, options)

    @property
    def name(self) -> str:
        """E.g. ``circle-crossing-800-s208-h20``: family, count, seed, and the options that differ."""
        parts = [self.family, str(self.count), f"s{self.seed}"]
        parts += [f"h{self.humans}"] if self.humans is not None else []
        parts += ["visible"] if self.visible else []
        parts += [f"dt{self.dt:g}"] if self.dt != DEFAULT_DT else []
        return "-".join(parts)

    def file_name(self, stage: str) -> str:
        return f"{stage}-{self.name}.npz"


DEMONSTRATIONS = (CrowdData("paper", 1000, 201), CrowdData("multi", 1500, 202), CrowdData("multi-static", 1000, 203),
                  CrowdData("crowd", 1000, 204), CrowdData("crowd-blind", 1000, 205),
                  CrowdData("circle-crossing", 1500, 206), CrowdData("circle-crossing", 800, 207, visible=True),
                  CrowdData("circle-crossing", 800, 208, humans=20), CrowdData("square-crossing", 800, 209))
"""``vo``'s demonstrations (seeds 201-209; the evaluation suites use 2026, validation 3030-5050)."""

DAGGER = (CrowdData("circle-crossing", 600, 301), CrowdData("circle-crossing", 200, 302, visible=True),
          CrowdData("circle-crossing", 300, 303, humans=20), CrowdData("square-crossing", 300, 304),
          CrowdData("crowd", 200, 305))
"""The scenes each DAgger round drives (round r: seeds + 1000 r)."""


@dataclass(frozen=True)
class Recipe:
    """What ``socnav models rebuild --only crowd`` runs: the model ``kind`` and its network (its
    ``socnav train --set`` options, for every stage), the training options of the base model and
    of each round's fine-tuning, and the round count."""

    kind: str = "crowd-local"
    demonstrations: tuple[CrowdData, ...] = DEMONSTRATIONS
    dagger: tuple[CrowdData, ...] = DAGGER
    rounds: int = 3
    model: dict[str, Any] = field(default_factory=lambda: {"agent_token": "approach", "components": 3})
    base: dict[str, Any] = field(default_factory=lambda: {"steps": 8000, "threads": 2})
    tune: dict[str, Any] = field(default_factory=lambda: {"steps": 3000, "lr": 3e-4, "warmup": 100, "threads": 2})
    seed: int = 0
    validation: tuple[CrowdData, ...] = (CrowdData("circle-crossing", 100, 3030),
                                         CrowdData("circle-crossing", 50, 3030, humans=20))
    final: dict[str, Any] | None = None
    """Training options of a final model from scratch on the aggregate (None: the last round's model is the output)."""
    final_demonstrations: tuple[CrowdData, ...] = ()
    """``vo``'s demonstrations that only the final stage adds (families the rounds do not drive,
    e.g. the obstacle rooms, so that the model knows obstacles and people in view at once)."""

    def demonstration_file(self, spec: CrowdData) -> str:
        """The file name of ``vo``'s demonstrations of ``spec``."""
        return spec.file_name("vo")

    def dagger_file(self, spec: CrowdData, round_index: int) -> str:
        """The file name of DAgger round ``round_index``'s states of ``spec``, labelled by ``vo``."""
        return spec.file_name(f"{self.kind}-dagger{round_index}")

    def final_datasets(self) -> list[str]:
        """The file names the last stage trains on, in order: the demonstrations, every round's
        states, then the final stage's own demonstrations."""
        return ([self.demonstration_file(spec) for spec in self.demonstrations]
                + [self.dagger_file(spec, r) for r in range(1, self.rounds + 1) for spec in self.dagger]
                + ([self.demonstration_file(spec) for spec in self.final_demonstrations] if self.final else []))


GAUSSIAN_RECIPE = Recipe()
"""The recipe of the Gaussian-mixture crowd model (approach tokens, three components, three rounds)."""

CANDIDATE_RECIPE = Recipe(kind="crowd-candidates", demonstrations=DEMONSTRATIONS[3:], rounds=2, model={},
                          base={"steps": 4000, "threads": 2},
                          tune={"steps": 2000, "lr": 3e-4, "warmup": 100, "threads": 2})
"""The candidate scorer's recipe: ``vo``'s demonstrations of the families with people (the crowd
model drives only where people are in view), then two DAgger rounds."""

CANDIDATE_FINAL_RECIPE = replace(CANDIDATE_RECIPE, final={"steps": 12000, "threads": 2})
"""The candidate scorer's recipe with a final model of 12000 steps from scratch on the aggregate
(seed 0, two threads), chosen on the validation suites (docs/crowds.md)."""

CANDIDATE_ROOMS_RECIPE = replace(CANDIDATE_FINAL_RECIPE, final_demonstrations=DEMONSTRATIONS[:3])
""":data:`CANDIDATE_FINAL_RECIPE` whose final model also learns ``vo``'s demonstrations in the
obstacle rooms (``paper``, ``multi``, ``multi-static``), where the crowd model meets an obstacle
and a person at once."""

RECIPE = CANDIDATE_ROOMS_RECIPE
"""The shipped model's recipe: the candidate scorer, two DAgger rounds on the crowd families, and a
final model from scratch on everything collected and ``vo``'s obstacle rooms (docs/crowds.md)."""

SHIPPED_DIGEST = "a0efe060f534202df6a98b6f0e20ae3c996dcccef31786e800d84841842bbf88"
""":func:`shared.checkpoint_file.weights_digest` of the shipped ``cnp_crowd.pt``, the weights
:data:`RECIPE` gave when the model was made (``socnav models rebuild --only crowd``, two x86-64
cores, the CPU build of torch 2.13.0; docs/crowds.md). Another machine, torch build or thread count
may give other weights."""


def rebuild_crowd(work: str | Path, out: str | Path, recipe: Recipe | None = None, progress: bool = True,
                  jobs: int | None = None, report: Callable[[str], object] = print, **overrides: Any) -> dict:
    """Run ``recipe`` (default :data:`RECIPE`) with datasets in ``work`` (reused when there; a DAgger
    round's only when its ``meta.driver_sha256`` is the driving model's, so a changed model before
    it is driven again) and write the model to ``out``; ``overrides`` replace training options of
    every step. Returns each stage's summary (model, seconds, training metrics, validation, the
    driver's success rate in each DAgger round)."""
    from services.learning.collect import collect
    from services.learning.dagger import collect_dagger

    recipe = recipe or RECIPE
    work, out = Path(work), Path(out)
    work.mkdir(parents=True, exist_ok=True)

    def demonstrations(specs: tuple[CrowdData, ...]) -> list[str]:
        paths = []
        for spec in specs:
            path = work / recipe.demonstration_file(spec)
            if not path.exists():
                report(f"collecting {path.name}")
                collect(spec.suite(), workers=jobs, progress=progress, expert="vo", dt=spec.dt,
                        meta={"family": spec.family, "count": spec.count, "seed": spec.seed}).save(path)
            paths.append(str(path))
        return paths

    data = demonstrations(recipe.demonstrations)
    stages: dict[str, dict] = {}
    model = work / f"{recipe.kind}-base.pt"
    began = time.perf_counter()
    meta = trained(model, data, recipe.seed, progress, report, recipe.kind,
                   **{**recipe.model, **recipe.base, **overrides})
    stages["base"] = {"model": str(model), "seconds": round(time.perf_counter() - began, 1), "metrics": meta["metrics"],
                      "validation": validate(model, recipe.validation, jobs, progress, report, "base")}
    for round_index in range(1, recipe.rounds + 1):
        began, driven, driver = time.perf_counter(), {}, _sha256(model)
        for spec in recipe.dagger:
            path = work / recipe.dagger_file(spec, round_index)
            kept = Demonstrations.load(path).meta if path.exists() else {}
            if kept.get("driver_sha256") != driver:
                report(f"DAgger round {round_index}: {path.name}" + (" (driven by another model: again)" if kept else ""))
                kept = collect_dagger(spec.suite(round_index), "cnp-nofallback", driver_weights=model,
                                      workers=jobs, progress=progress, expert="vo", dt=spec.dt,
                                      meta={"family": spec.family, "count": spec.count, "driver_sha256": driver,
                                            "seed": spec.seed + 1000 * round_index, "round": round_index})
                kept.save(path)
                kept = kept.meta
            driven[path.name] = kept["driver_success_rate"]
            data.append(str(path))
        tuned = work / f"{recipe.kind}-round{round_index}.pt"
        meta = trained(tuned, data, recipe.seed + round_index, progress, report, recipe.kind,
                       **{**recipe.model, **recipe.tune, **overrides, "init": str(model)})
        model = tuned
        stages[f"round{round_index}"] = {"model": str(model), "seconds": round(time.perf_counter() - began, 1),
                                         "driver_success_rate": driven, "metrics": meta["metrics"],
                                         "validation": validate(model, recipe.validation, jobs, progress, report,
                                                                f"round {round_index}")}
    if recipe.final is not None:
        began = time.perf_counter()
        data += demonstrations(recipe.final_demonstrations)
        model = work / f"{recipe.kind}-final.pt"
        meta = trained(model, data, recipe.seed, progress, report, recipe.kind,
                       **{**recipe.model, **recipe.final, **overrides})
        stages["final"] = {"model": str(model), "seconds": round(time.perf_counter() - began, 1),
                           "metrics": meta["metrics"],
                           "validation": validate(model, recipe.validation, jobs, progress, report, "final")}
    out.parent.mkdir(parents=True, exist_ok=True)
    partial = out.with_name(f".{out.name}.{os.getpid()}.tmp")
    partial.write_bytes(model.read_bytes())
    os.replace(partial, out)
    stages["out"] = str(out)
    return stages


def trained(out: Path, data: list[str], seed: int, progress: bool, report: Callable[[str], object],
            kind: str = "crowd-local", **options: Any) -> dict:
    """``out``, a ``kind`` model, trained on ``data`` with ``options``, or kept if it already is: a checkpoint there
    made from the same datasets (by SHA-256), seed and options is reused, so a recipe given more
    rounds trains only the new ones. Returns the checkpoint's meta."""
    from services.learning.train import configure, task_type, train
    from shared.checkpoint_file import CheckpointError, read_checkpoint

    if out.exists():
        try:
            meta = read_checkpoint(out).meta
        except CheckpointError:
            meta = {}
        wanted = asdict(configure(task_type(kind)[1][kind], seed=seed, **options))
        same = ([d.get("sha256") for d in meta.get("data", {}).get("datasets", [])] == [_sha256(p) for p in data]
                and {k: v for k, v in meta.get("train", {}).items() if k != "kind"} == _listed(wanted))
        if same:
            report(f"{out.name}: up to date, kept")
            return meta
    return train(kind, data, out, seed=seed, progress=progress, **options)


def _sha256(path: str | Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as file:
        for block in iter(lambda: file.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _listed(config: dict) -> dict:
    """A config as a checkpoint's meta holds it after a round trip (tuples read back as lists or tuples)."""
    return {k: tuple(v) if isinstance(v, list) else v for k, v in config.items()}


def validate(model: str | Path, suites: tuple[CrowdData, ...], jobs: int | None = None, progress: bool = True,
             report: Callable[[str], object] = print, label: str = "") -> dict[str, dict[str, float]]:
    """``cnp-nofallback`` with ``model`` as its crowd model on each validation suite: success and
    collision rates by suite name (reported as a line each)."""
    from services.learning.collect import run_episodes

    rates = {}
    for spec in suites:
        jobs_list = [(scenario, str(model), spec.dt) for scenario in spec.suite()]
        outcomes = run_episodes(_outcome, jobs_list, jobs, f"validate {spec.name}", progress)
        rates[spec.name] = {"success_rate": outcomes.count(Outcome.SUCCESS) / len(outcomes),
                            "collision_rate": outcomes.count(Outcome.COLLISION) / len(outcomes)}
        report(f"{label} validation {spec.name}: success {rates[spec.name]['success_rate']:.3f}, "
               f"collision {rates[spec.name]['collision_rate']:.3f}")
    return rates


def _outcome(job: tuple[scenarios.Scenario, str, float]) -> str:
    """The outcome of one validation episode of ``cnp-nofallback`` driven by a crowd model."""
    from services.learning.dagger import build_driver
    from services.stack.inprocess import run_episode

    scenario, model, dt = job
    planner, replanner = build_driver("cnp-nofallback", driver_weights=model)
    return run_episode(scenario, planner, global_planner=replanner, dt=dt).outcome.value
