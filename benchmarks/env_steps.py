"""Env steps per second with images rendered every step vs. only at chunk boundaries (every 8th step).

    python benchmarks/env_steps.py --tasks lift stack_three --steps 400

Prints one row per (task, render setting, images every k steps). Random actions; two cameras at the
task's policy image size. Numbers depend on the machine: run it alone (rendering is CPU-bound).
"""

import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import tyro

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from collect_demos import RobosuiteEnv  # noqa: E402


@dataclass
class Args:
    tasks: tuple[str, ...] = ("lift", "stack_three")
    """tasks to measure"""
    steps: int = 400
    """env steps per measurement"""
    image_size: int = 96
    """square image size"""


def steps_per_second(env, steps, chunk, rng):
    env.reset(seed=0)
    start, done = time.perf_counter(), 0
    while done < steps:
        # chunk = 0: physics only, never render
        k = max(chunk, 1)
        actions = rng.uniform(-1, 1, (k, 7))
        for i, a in enumerate(actions):
            _, _, terminated, truncated, _ = env.step(a, render=chunk > 0 and i == k - 1)
            done += 1
            if terminated or truncated:
                env.reset()
                break
    return steps / (time.perf_counter() - start)


if __name__ == "__main__":
    args = tyro.cli(Args)
    rng = np.random.default_rng(0)
    print(f"{'task':<14}{'render':<10}{'images every':>14}{'steps/s':>10}")
    for task in args.tasks:
        for fast in (False, True):
            env = RobosuiteEnv(task, image_size=args.image_size, fast_render=fast)
            for chunk in (1, 8, 0):
                sps = steps_per_second(env, args.steps, chunk, rng)
                every = {0: "never", 1: "1 step", 8: "8 steps"}[chunk]
                print(f"{task:<14}{'fast' if fast else 'default':<10}{every:>14}{sps:>10.1f}", flush=True)
            env.close()
