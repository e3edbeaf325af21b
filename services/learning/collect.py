"""SFM expert demonstrations of a suite, as a dataset (the format of ``shared.dataset``).

The expert's desired direction gets small seeded noise (``--noise-std``, rad) so the side it
takes round an obstacle near the start-goal line is genuinely two-modal. Only successful
episodes are kept unless ``--keep-failures``. Output: the format of ``shared.dataset``.

Two engines (``--engine``) drive the expert through the same world rules:

- ``batch`` (the default for suites without pedestrians): every episode at once in numpy
  (``services.local_planner.expert.batch.BatchSFMExpert`` in ``services.sim.batch``),
  the expert's and the simulator's maths vectorised over episodes, with each episode's noise
  drawn from its own generator seeded by the scenario, as the scalar expert draws it. Outcomes
  and sample counts are the simulator's and the trajectories match it to rounding (the parity
  tests in ``tests/test_batch_collect.py``), many times faster. The dataset's meta records
  ``"engine": "batch"``. Pedestrians are not modelled, so a suite with any is refused.
- ``sim``: each scenario in the pymunk simulator with the scalar expert and the pedestrian crowd
  (all cores in one process, as in ``socnav run``), episodes in parallel worker processes
  (``--jobs``). The reference, and what ``socnav models rebuild`` uses, so the shipped
  weights stay reproducible; the default for suites with pedestrians.

Either engine spreads its episodes over ``workers`` local processes or a Ray cluster (``ray``,
``services.stack.jobs``; the batch engine as one contiguous slice of the suite per worker); the
dataset is the same for any split, in suite order.
"""

from __future__ import annotations

import functools
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from tqdm import tqdm

from services.stack.jobs import each, run_jobs
from shared import scenarios
from shared.dataset import Demonstrations, from_episode
from shared.episode import DEFAULT_DT
from shared.errors import ConfigError
from shared.outcomes import Outcome

DEFAULT_NOISE_STD = 0.15
ENGINES = ("batch", "sim")


@dataclass(frozen=True)
class DataSpec:
    """A generated suite's demonstrations: ``count`` ``family`` scenes from ``seed``, expert noise ``noise_std``."""

    family: str
    count: int
    seed: int
    noise_std: float = DEFAULT_NOISE_STD

    @property
    def file_name(self) -> str:
        return f"{self.family}-{self.count}-s{self.seed}-n{self.noise_std}.npz"


PAPER = DataSpec("paper", 1000, 1)
MULTI_STATIC = DataSpec("multi-static", 1000, 2)
DEFAULT_DATA: dict[str, tuple[DataSpec, ...]] = {"local": (PAPER,), "global": (PAPER, MULTI_STATIC)}
"""The datasets the shipped weights are trained on, per planner (``socnav models rebuild``)."""


def room_of(scenario: scenarios.Scenario) -> tuple[float, float, float, float]:
    """x_min, x_max, y_min, y_max of a scenario's room."""
    room = scenario.room
    return (room.x_min, room.x_max, room.y_min, room.y_max)


EXPERTS = ("sfm", "vo", "vo-privileged")
"""Demonstrators: the paper's SFM expert (with heading noise), the velocity-obstacle crowd expert,
and that expert told the crowd's future tracks (services.local_planner.vo_privileged)."""


def make_expert(name: str, scenario: scenarios.Scenario, noise_std: float = 0.0):
    """A demonstrator for ``scenario``: ``sfm`` seeded by it with ``noise_std``, or ``vo`` or
    ``vo-privileged`` (deterministic)."""
    if name == "sfm":
        from services.local_planner.expert.scalar import SFMExpert
        return SFMExpert(seed=scenario.seed, noise_std=noise_std)
    if name == "vo":
        from services.local_planner.vo import VOPlanner
        return VOPlanner()
    if name == "vo-privileged":
        from services.local_planner.vo_privileged import PrivilegedVO
        return PrivilegedVO()
    raise ConfigError(f"--expert: unknown expert {name!r} (known: {', '.join(EXPERTS)})")


def demonstrate(scenario: scenarios.Scenario, noise_std: float = DEFAULT_NOISE_STD,
                expert: str = "sfm", dt: float = DEFAULT_DT) -> Demonstrations:
    """One expert episode of a scenario as a one-episode dataset (seeded by the scenario), the
    expert commanding every ``dt`` s (the control period and sim step)."""
    from services.stack.inprocess import run_episode

    result = run_episode(scenario, make_expert(expert, scenario, noise_std), dt=dt)
    return from_episode(result.times, result.robot, result.twists, result.obstacles,
                        result.pedestrians, scenario.robot.start, scenario.robot.goal,
                        result.outcome.value, scenario.name, room=room_of(scenario))


def _demonstrate(job: tuple[scenarios.Scenario, float, str, float]) -> Demonstrations:
    return demonstrate(*job)


def collect(suite: list[scenarios.Scenario], noise_std: float = DEFAULT_NOISE_STD,
            workers: int | None = None, keep_failures: bool = False, progress: bool = True,
            meta: dict | None = None, engine: str = "sim", expert: str = "sfm",
            ray: str | None = None, dt: float = DEFAULT_DT) -> Demonstrations:
    """Demonstrations of every scenario, in suite order (deterministic for any worker count).

    ``engine`` "sim" runs each episode in the simulator (``workers`` processes, default CPUs);
    "batch" runs them in numpy (``workers`` slices of the suite, default 1) and refuses a suite
    with pedestrians (ConfigError naming ``--engine``). ``ray``: on that Ray cluster instead.
    ``expert`` (:data:`EXPERTS`) demonstrates; the batch engine has only the SFM expert. ``dt``:
    the control period and sim step (the batch engine steps at the default only).
    """
    if expert not in EXPERTS:
        raise ConfigError(f"--expert: unknown expert {expert!r} (known: {', '.join(EXPERTS)})")
    if engine == "batch":
        if expert != "sfm":
            raise ConfigError(f"--engine batch: only the sfm expert runs in the batch engine, not {expert!r}")
        if dt != DEFAULT_DT:
            raise ConfigError(f"--dt: the batch engine steps at {DEFAULT_DT:g} s only; use --engine sim")
        parts = _collect_batch(suite, noise_std, progress, workers or 1, ray)
        engine_meta = {"engine": "batch"}
    elif engine == "sim":
        parts = _collect_sim(suite, noise_std, workers, progress, expert, ray, dt)
        engine_meta = {} if dt == DEFAULT_DT else {"dt": dt}
    else:
        raise ConfigError(f"--engine: unknown engine {engine!r} (known: {', '.join(ENGINES)})")
    kept = [p for p in parts if keep_failures or p.outcome[0] == Outcome.SUCCESS]
    info = {"source": "collect", "expert": expert, **engine_meta, "noise_std": noise_std,
            "episodes_run": len(parts), "episodes_kept": len(kept), **(meta or {})}
    return Demonstrations.concatenate(kept, meta=info)


def _collect_sim(suite: list[scenarios.Scenario], noise_std: float, workers: int | None,
                 progress: bool, expert: str = "sfm", ray: str | None = None,
                 dt: float = DEFAULT_DT) -> list[Demonstrations]:
    """One simulator episode per scenario, in worker processes."""
    return run_episodes(_demonstrate, [(scenario, noise_std, expert, dt) for scenario in suite], workers,
                        "demonstrations", progress, chunksize=8, ray=ray,
                        warm=lambda: (make_expert(expert, suite[0]), _warm_sim()) if suite else None)


def _warm_sim() -> None:
    """The simulator's, the crowd's and the in-process runner's modules, imported before workers fork."""
    import services.pedestrians.core  # noqa: F401
    import services.sim.core  # noqa: F401
    import services.stack.inprocess  # noqa: F401


def run_episodes(episode: Callable[[Any], Demonstrations], jobs: list, workers: int | None, desc: str,
                 progress: bool, chunksize: int = 8, ray: str | None = None,
                 warm: Callable[[], object] | None = None) -> list[Demonstrations]:
    """``episode(job)`` for every job, in job order, in ``workers`` processes (default: CPUs; 1:
    in this process) or on the Ray cluster at ``ray``, ``chunksize`` jobs per task, with a
    progress bar; ``warm()`` before local workers fork (:func:`services.stack.jobs.run_jobs`).
    ``episode`` must be a module-level function."""
    workers = workers or min(len(jobs), os.cpu_count() or 1)
    per_worker = max(1, math.ceil(len(jobs) / (chunksize * max(1, workers))))
    with tqdm(total=len(jobs), desc=desc, unit="ep", disable=not progress) as bar:
        return run_jobs(each(episode), jobs, jobs=max(1, workers), ray=ray, done=lambda _part: bar.update(1),
                        chunks_per_worker=per_worker, warm=warm)


def _collect_batch(suite: list[scenarios.Scenario], noise_std: float, progress: bool, workers: int = 1,
                   ray: str | None = None) -> list[Demonstrations]:
    """Every scenario's episode in numpy batch rollouts (no pedestrians), one slice of the suite
    per worker."""
    crowded = next((s for s in suite if s.pedestrians), None)
    if crowded is not None:
        raise ConfigError(f"--engine batch: scenario {crowded.name!r} has pedestrians, which the batch "
                          "engine does not simulate; use --engine sim")
    with tqdm(total=len(suite), desc="demonstrations", unit="ep", disable=not progress) as bar:
        return run_jobs(functools.partial(batch_chunk, noise_std=noise_std), suite, jobs=workers, ray=ray,
                        done=lambda _part: bar.update(1), chunks_per_worker=1, warm=_warm_batch)


def _warm_batch() -> None:
    """The batch engine's modules, imported before workers fork."""
    import services.local_planner.expert.batch  # noqa: F401
    import services.sim.batch  # noqa: F401


def batch_chunk(chunk: list[scenarios.Scenario], noise_std: float = DEFAULT_NOISE_STD,
                done: Callable[[Any], object] | None = None) -> list[Demonstrations]:
    """One numpy batch rollout of ``chunk`` as one-episode datasets, in order (``done(None)`` as
    each episode ends)."""
    from services.local_planner.expert.batch import BatchSFMExpert
    from services.sim.batch import rollout

    ended = None if done is None else (lambda n: [done(None) for _ in range(n)])
    episodes = rollout(chunk, BatchSFMExpert(noise_std=noise_std), progress=ended)
    return [from_episode(e.times, e.robot, e.commands, e.obstacles, e.pedestrians, s.robot.start,
                         s.robot.goal, e.outcome.value, s.name, room=room_of(s)) for s, e in zip(chunk, episodes)]


def collect_spec(spec: DataSpec, out: str | Path, progress: bool = True, workers: int | None = None,
                 engine: str = "sim") -> Path:
    """Collect a spec's demonstrations into ``out`` (the simulator engine by default, as the shipped weights)."""
    suite = scenarios.generate(spec.family, spec.count, spec.seed)
    meta = {"family": spec.family, "count": spec.count, "seed": spec.seed}
    collect(suite, spec.noise_std, workers, progress=progress, meta=meta, engine=engine).save(out)
    return Path(out)


def default_datasets(planner: str, work: str | Path, progress: bool = True) -> list[Path]:
    """The ``planner``'s (``local`` or ``global``) default datasets in ``work``, each collected once."""
    if planner not in DEFAULT_DATA:
        raise ConfigError(f"planner: {planner!r} has no default datasets (known: {', '.join(DEFAULT_DATA)})")
    paths = []
    for spec in DEFAULT_DATA[planner]:
        path = Path(work) / spec.file_name
        if not path.exists():
            collect_spec(spec, path, progress)
        paths.append(path)
    return paths
