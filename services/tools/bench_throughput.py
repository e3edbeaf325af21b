"""``socnav bench evaluate training``: the throughput of what users wait for in sweeps, training and
DAgger rounds, so that a sweep or a round can be planned from figures.

- ``evaluate``: episodes per second of ``socnav evaluate`` (:func:`services.tools.evaluate_cmd.evaluate`)
  per navigator on a crowd family (circle-crossing, 5 humans) and an obstacle family (``multi``),
  in one process (``evaluate_<family>_<navigator>_episodes_per_s``) and with ``--jobs 2``
  (``..._jobs2_episodes_per_s``, the worker pool's start included, as a user's run pays it).
- ``training``: samples per second of ``socnav train`` for each model kind at its default size
  (``train_<kind>_samples_per_s``: optimiser steps times the batch, over the whole call with its
  data loading), on datasets the group collects first; and episodes per second of ``socnav collect
  --expert vo`` with one worker and two (``collect_vo_episodes_per_s``, ``collect_vo_jobs2_episodes_per_s``).

None has a floor: they are figures to plan with, measured on the machine that runs the bench.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

from shared import scenarios

Figures = dict[str, dict]

NAVIGATORS = ("sfm", "orca", "vo", "ffnn", "cnp-nofallback", "cnp")
FAMILIES = {"crowd": ("circle-crossing", scenarios.FamilyOptions(humans=5)), "obstacles": ("multi", None)}
EPISODES = 6
"""Episodes per navigator and family in one process (twice as many with ``--jobs 2``)."""
PAPER_EPISODES = 40
"""The ``sfm`` paper demonstrations the paper's kinds train on (batch engine)."""
COLLECT_EPISODES = 8
"""Crowd episodes ``vo`` demonstrates per worker."""
TRAIN_STEPS = 20
"""Optimiser steps timed per model kind (after a 2-step warm-up run)."""
KINDS = ("global", "ffnn-global", "local", "ffnn-local", "path-local", "crowd-local", "crowd-candidates")
CROWD_KINDS = ("crowd-local", "crowd-candidates")
"""The kinds trained on ``vo``'s crowd demonstrations; the others on ``sfm``'s paper ones."""


def _suite(family: str, count: int, seed: int) -> list[scenarios.Scenario]:
    name, options = FAMILIES[family]
    return scenarios.generate(name, count, seed, options) if options else scenarios.generate(name, count, seed)


def bench_evaluate(repeat: int) -> Figures:
    from services.tools.bench_cmd import figure
    from services.tools.evaluate_cmd import evaluate

    figures: Figures = {}
    for family in FAMILIES:
        for navigator in NAVIGATORS:
            name = f"evaluate_{family}_{navigator.replace('-', '_')}"
            for jobs, count, label in ((1, EPISODES, ""), (2, 2 * EPISODES, "_jobs2")):
                best = 0.0
                for run in range(max(1, repeat)):
                    suite = _suite(family, count, 9100 + run)
                    began = time.perf_counter()
                    evaluate(suite, [navigator], progress=False, jobs=jobs)
                    best = max(best, count / (time.perf_counter() - began))
                figures[f"{name}{label}_episodes_per_s"] = figure(best, "episodes/s")
    return figures


def bench_training(repeat: int) -> Figures:
    from services.learning.collect import collect
    from services.learning.train import train
    from services.tools.bench_cmd import figure

    figures: Figures = {}
    with tempfile.TemporaryDirectory() as tmp:
        paper, crowd = Path(tmp) / "paper.npz", Path(tmp) / "crowd.npz"
        collect(scenarios.generate("paper", PAPER_EPISODES, 9200), engine="batch", progress=False).save(paper)
        for workers, label in ((1, ""), (2, "_jobs2")):
            best, data = 0.0, None
            for run in range(max(1, repeat)):
                suite = _suite("crowd", COLLECT_EPISODES * workers, 9300 + run)
                began = time.perf_counter()
                data = collect(suite, progress=False, workers=workers, expert="vo", keep_failures=True)
                best = max(best, len(suite) / (time.perf_counter() - began))
            figures[f"collect_vo{label}_episodes_per_s"] = figure(best, "episodes/s")
            if workers == 1:
                data.save(crowd)
        for kind in KINDS:
            source = crowd if kind in CROWD_KINDS else paper
            out = Path(tmp) / f"{kind}.pt"
            train(kind, str(source), out, seed=0, progress=False, steps=2, eval_every=10**6, val_fraction=0.0)
            best = 0.0
            for run in range(max(1, repeat)):
                began = time.perf_counter()
                meta = train(kind, str(source), out, seed=run, progress=False, steps=TRAIN_STEPS,
                             eval_every=10**6, val_fraction=0.0)
                best = max(best, TRAIN_STEPS * meta["train"]["batch"] / (time.perf_counter() - began))
            figures[f"train_{kind.replace('-', '_')}_samples_per_s"] = figure(best, "samples/s")
    return figures


GROUPS = {"evaluate": bench_evaluate, "training": bench_training}
