"""A short PPO run on ``socnav/Navigate-v0`` with stable-baselines3 (the ``rl`` extra), and its
learning curve: ``python -m services.gym.ppo --steps 100000 --out out/ppo``.

PPO (``MultiInputPolicy``, stable-baselines3's defaults otherwise) on circle-crossing scenes with
``--humans`` people, at ``--dt`` s a step, in ``--envs`` environments (a sync vector env), with
the progress term on (``Reward(progress=1.0)``: without shaping a short run never finds the goal).
Writes to ``--out``: ``curve.json`` (each finished episode: its end step, return, length,
outcome), ``curve.png`` (success and collision rates and the mean return over a sliding window
of episodes, against training steps), ``evaluation.json`` (the trained policy, deterministic, on
``--eval`` fresh scenes of another seed) and ``ppo.zip`` (the model).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

WINDOW = 100
"""Episodes per point of the curve's sliding window."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m services.gym.ppo", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=100_000, help="training steps, all environments together")
    parser.add_argument("--envs", type=int, default=4, help="environments (default 4)")
    parser.add_argument("--humans", type=int, default=5, help="people per scene (default 5)")
    parser.add_argument("--dt", type=float, default=0.25, help="control period, s (default 0.25, CrowdNav's)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--eval", type=int, default=100, help="evaluation scenes (default 100)")
    parser.add_argument("--out", default="out/ppo")
    return parser


def main(argv: list[str] | None = None) -> dict:
    args = build_parser().parse_args(argv)
    import gymnasium
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.vec_env import DummyVecEnv

    import services.gym  # noqa: F401  registers socnav/Navigate-v0
    from services.gym.env import Reward

    torch.set_num_threads(1)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    options = {"family": "circle-crossing", "humans": args.humans, "dt": args.dt, "reward": Reward(progress=1.0)}
    envs = DummyVecEnv([lambda: gymnasium.make("socnav/Navigate-v0", **options) for _ in range(args.envs)])
    envs.seed(args.seed)
    episodes: list[dict] = []

    class Episodes(BaseCallback):
        """Each finished episode's return, length and outcome, at the step it ended."""

        def __init__(self):
            super().__init__()
            self.returns, self.lengths = np.zeros(args.envs), np.zeros(args.envs, dtype=int)

        def _on_step(self) -> bool:
            self.returns += self.locals["rewards"]
            self.lengths += 1
            for i in np.flatnonzero(self.locals["dones"]):
                episodes.append({"step": int(self.num_timesteps), "return": float(self.returns[i]),
                                 "length": int(self.lengths[i]), "outcome": self.locals["infos"][i]["outcome"]})
                self.returns[i], self.lengths[i] = 0.0, 0
            return True

    model = PPO("MultiInputPolicy", envs, seed=args.seed, device="cpu", verbose=0)
    began = time.perf_counter()
    model.learn(total_timesteps=args.steps, callback=Episodes())
    seconds = time.perf_counter() - began
    model.save(out / "ppo.zip")
    (out / "curve.json").write_text(json.dumps({"options": vars(args), "train_seconds": round(seconds, 1),
                                                "episodes": episodes}, indent=1) + "\n")
    evaluation = evaluate(model, options, args.eval, args.seed + 10_000)
    evaluation |= {"train_steps": args.steps, "train_seconds": round(seconds, 1), "episodes": len(episodes)}
    (out / "evaluation.json").write_text(json.dumps(evaluation, indent=1) + "\n")
    plot(episodes, out / "curve.png", f"PPO on socnav/Navigate-v0: circle-crossing, {args.humans} humans, dt {args.dt:g} s")
    print(json.dumps(evaluation))
    return evaluation


def evaluate(model, options: dict, count: int, seed: int) -> dict:
    """The policy, deterministic, on ``count`` scenes drawn from ``seed``: outcome rates."""
    import gymnasium

    env = gymnasium.make("socnav/Navigate-v0", **options)
    outcomes = []
    observation, _ = env.reset(seed=seed)
    while len(outcomes) < count:
        action, _ = model.predict(observation, deterministic=True)
        observation, _, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            outcomes.append(info["outcome"])
            observation, _ = env.reset()
    return {"scenes": count, "seed": seed, **{f"{name}_rate": outcomes.count(name) / count
                                              for name in ("success", "collision", "timeout")}}


def plot(episodes: list[dict], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = np.array([e["step"] for e in episodes])
    fig, (rates, returns) = plt.subplots(2, 1, figsize=(7, 5.5), sharex=True)
    if len(episodes) >= 1:
        window = min(WINDOW, len(episodes))
        kernel = np.ones(window) / window
        smooth = lambda values: np.convolve(values, kernel, mode="valid")  # noqa: E731
        at = steps[window - 1:]
        for name, colour in (("success", "tab:green"), ("collision", "tab:red"), ("timeout", "tab:grey")):
            rates.plot(at, smooth(np.array([e["outcome"] == name for e in episodes], dtype=float)), colour, label=name)
        returns.plot(at, smooth(np.array([e["return"] for e in episodes])), "tab:blue")
        rates.set_title(f"{title}\n(each point the last {window} episodes)", fontsize=9)
    rates.set_ylabel("rate")
    rates.set_ylim(0, 1)
    rates.legend(loc="upper left", fontsize=8)
    returns.set_ylabel("episode return")
    returns.set_xlabel("training steps")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    main()
