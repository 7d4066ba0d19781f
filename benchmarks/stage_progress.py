"""How far a base policy gets on a multi-stage task: the fraction of episodes that reach each sub-goal.

    python benchmarks/stage_progress.py --checkpoint checkpoints/stack_three_diffusion_bc.pt --episodes 20

A success rate of 0 does not tell a policy that never reaches the first cube from one that stacks it and
fumbles the second: RL needs the second kind. For every episode (fixed seeds seed + 10000 + i, the seeds
of bc_pretrain.py's evaluation; one env, so the noise draws differ from its two-worker evaluation) this
records which of the task's stages (`task_stages` of the scripts' ENV SETUP, built from the hooks MimicGen's classes
have too: grasp_A, A_on_B, grasp_C, success for stack_three) held at any control step, through the same
`RobosuiteEnv(track_stages=True)` that the RL scripts evaluate with, and prints one line per
episode and the fractions at the end. The base policy acts in 8-step chunks exactly as in evaluation.
"""

import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import tyro

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from bc_pretrain import ACTION_DIM, CHUNK, RobosuiteEnv, load_base_policy  # noqa: E402


@dataclass
class Args:
    checkpoint: str
    """bc_pretrain.py checkpoint"""
    episodes: int = 20
    """episodes (seeds seed + 10000 + i)"""
    seed: int = 1
    """seed of the episodes and of the policy's noise"""
    threads: int = 1
    """torch CPU threads"""


def stage_progress(policy, task, fast_render, episodes, seed):
    """Yields (seed, {stage: held at any step}, success) per episode of the policy."""
    cfg = policy.cfg
    # the evaluation env of the RL scripts: whole chunks per step, stages ORed over every control step
    env = RobosuiteEnv(
        task, cfg["cameras"], cfg["image_size"], fast_render=fast_render, chunk=CHUNK, track_stages=True
    )
    gen = torch.Generator().manual_seed(seed)
    try:
        for i in range(episodes):
            obs, _ = env.reset(seed=seed + 10000 + i)
            success = truncated = False
            while not (success or truncated):
                z = torch.randn((1, CHUNK, ACTION_DIM), generator=gen)
                chunk = policy.act(obs["rgb"][None], obs["proprio"][None], z)[0]
                obs, _, success, truncated, info = env.step(chunk)
            yield seed + 10000 + i, info["stages"], success
    finally:
        env.close()


if __name__ == "__main__":
    args = tyro.cli(Args)
    torch.set_num_threads(args.threads)
    policy, ckpt = load_base_policy(args.checkpoint)
    meta = ckpt["meta"]
    start, results = time.time(), []
    for seed_i, reached, success in stage_progress(
        policy, meta["task"], meta["render"]["fast_render"], args.episodes, args.seed
    ):
        results.append((reached, success))
        flags = " ".join(f"{k}={int(v)}" for k, v in reached.items())
        print(
            f"episode {len(results)}/{args.episodes} seed {seed_i}: {flags} | {time.time() - start:.0f} s",
            flush=True,
        )
    print(f"{args.checkpoint}: fraction of {len(results)} episodes reaching each stage")
    for name in results[0][0]:
        print(f"  {name:<8} {np.mean([r[0][name] for r in results]):.2f}")
