"""``socnav bench gym``: the Gymnasium environment's steps per second (``socnav/Navigate-v0``,
:mod:`services.gym`), single and vectorised, against the in-process episode loop that ``socnav
evaluate`` runs, on the same scenes (circle-crossing, 5 humans, seed 4242).

- ``gym_env_steps_per_s``: one environment driven by ``sfm``'s commands (the planner's cost in
  it, as in the loop); its floor 0.75x ``gym_inprocess_ticks_per_s``, the same episodes by
  :func:`services.stack.inprocess.run_episode` (the environment's observation and reward cost
  at most a third of a tick).
- ``gym_evaluate_episodes_per_s``: those episodes per second, what ``socnav evaluate --jobs 1``
  does per episode.
- ``gym_vector_sync_steps_per_s`` (4 environments) and ``gym_vector_async_steps_per_s`` (2
  processes): environment steps per second summed over the copies, an agent heading for the
  goal (a policy that costs nothing, so the figure is the environments').
"""

from __future__ import annotations

import time

import numpy as np

from shared import scenarios

Figures = dict[str, dict]
SCENES = 6
VECTOR_STEPS = 400
ENV_FLOOR = 0.75
"""The environment's steps per second at least this share of the loop's ticks per second."""


def bench_gym(repeat: int) -> Figures:
    import gymnasium

    import services.gym  # noqa: F401  registers socnav/Navigate-v0
    from services.gym.env import NavigateEnv
    from services.planners import make_local_planner
    from services.stack.inprocess import run_episode
    from services.tools.bench_cmd import figure

    suite = scenarios.generate("circle-crossing", SCENES * max(1, repeat), 4242, scenarios.FamilyOptions(humans=5))
    run_episode(suite[0], make_local_planner("sfm"))   # warm-up: imports, first allocations
    start, ticks = time.perf_counter(), 0
    for scenario in suite:
        ticks += len(run_episode(scenario, make_local_planner("sfm")).times) - 1
    loop_s = time.perf_counter() - start
    env = NavigateEnv(scenarios=suite)
    start, steps = time.perf_counter(), 0
    for scenario in suite:
        env.reset(seed=0, options={"scenario": scenario})
        planner = make_local_planner("sfm")
        planner.reset()
        done = False
        while not done:
            twist = planner.step(env.view)
            _, _, terminated, truncated, _ = env.step(np.array([twist.vx, twist.vy, twist.omega]))
            steps, done = steps + 1, terminated or truncated
    env_s = time.perf_counter() - start
    loop_rate = ticks / loop_s
    figures = {"gym_env_steps_per_s": figure(steps / env_s, "steps/s", ENV_FLOOR * loop_rate),
               "gym_inprocess_ticks_per_s": figure(loop_rate, "ticks/s"),
               "gym_evaluate_episodes_per_s": figure(len(suite) / loop_s, "episodes/s")}
    for mode, count in (("sync", 4), ("async", 2)):
        envs = gymnasium.make_vec("socnav/Navigate-v0", num_envs=count, vectorization_mode=mode, scenarios=suite)
        try:
            observation, _ = envs.reset(seed=0)
            start = time.perf_counter()
            for _ in range(VECTOR_STEPS):
                heading = observation["goal"] - observation["robot"][:, :2]
                speed = np.maximum(np.linalg.norm(heading, axis=1, keepdims=True), 1e-6)
                action = np.hstack([0.8 * heading / speed, np.zeros((count, 1))]).astype(np.float32)
                observation, *_ = envs.step(action)
            elapsed = time.perf_counter() - start
        finally:
            envs.close()
        figures[f"gym_vector_{mode}_steps_per_s"] = figure(count * VECTOR_STEPS / elapsed, "steps/s")
    return figures


GROUPS = {"gym": bench_gym}
