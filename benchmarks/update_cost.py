"""Time of one DICE-RL gradient step (critic + actor on alternate steps) with and without the base-action cache.

    python benchmarks/update_cost.py                       # paper scale: batch 256, hidden 1024, UNet 128
    python benchmarks/update_cost.py --cpu-scale           # the README's CPU-scale networks
    python benchmarks/update_cost.py --cpu-scale --allocator glibc   # without setup_torch's mallopt

Without the cache every critic step runs the frozen base policy (10 DDIM steps of the UNet) on 4 x batch
next-state samples and every actor step on 16 x batch samples; with it those chunks come from the replay.
Random weights and random replay rows: the cost does not depend on the values. Prints seconds per gradient
step (mean over --repeats steps, after one warm-up step), the ratio, and the process's minor page faults
per second (the allocator churn `setup_torch` removes on the CPU; run both --allocator settings, each in
its own process, since mallopt cannot be undone).
"""

import resource
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import tyro

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import sparse_dice_rl as rl  # noqa: E402


@dataclass
class Args:
    cpu_scale: bool = False
    """CPU-scale sizes (batch 64, hidden 128, ResNet width 16, UNet base 64) instead of the paper's"""
    repeats: int = 4
    """timed gradient steps per mode"""
    threads: int = 1
    """torch threads"""
    allocator: str = "keep"
    """keep: the scripts' start-up setting (rl.keep_freed_memory); glibc: glibc's defaults"""


def main(a):
    torch.set_num_threads(a.threads)
    if a.allocator == "keep":
        print(f"mallopt accepted: {rl.keep_freed_memory()}")
    batch, hidden, unet = (64, 128, 64) if a.cpu_scale else (256, 1024, 128)
    cfg = dict(policy="diffusion", cameras=["agentview", "robot0_eye_in_hand"], image_size=84, crop=76, dropout=0.0, denoised_clip=1.0,
               resnet_width=16 if a.cpu_scale else 64, unet_base=unet, ddpm_steps=50, ddim_steps=10, flow_steps=20)  # fmt: skip
    torch.manual_seed(0)
    base = rl.BasePolicy(cfg).eval().requires_grad_(False)
    rng = np.random.default_rng(0)
    rep = rl.ChunkReplay(4000, 8, base.state_dim, 16)
    for _ in range(400):
        rep.add(rng.normal(size=(8, base.state_dim)), rng.uniform(-1, 1, (8, rl.NOISE_DIM)), rng.random(8),
                rng.random(8) < 0.05, rep.next_nids(), rng.uniform(-1, 1, (8, 16, rl.NOISE_DIM)))  # fmt: skip
    print(f"batch {batch}, hidden {hidden}, 10 critics, UNet base {unet}, {a.threads} thread(s)")
    times = {}
    for cache in (True, False):
        args = rl.Args(
            batch_size=batch, hidden_dim=hidden, base_action_cache=cache, bc_weight=50.0, device="cpu"
        )
        learner, gen = rl.Learner(args, base.state_dim), torch.Generator().manual_seed(0)
        steps, faults = [], 0
        for i in range(a.repeats + 2):  # +2: one warm-up pair (critic-only and critic + actor)
            b, online = rl.sample_batch(rep, rep, 0.3, args, rng)
            f0, t = resource.getrusage(resource.RUSAGE_SELF).ru_minflt, time.perf_counter()
            learner.update(b, online, base, gen)
            steps.append(time.perf_counter() - t)
            faults += (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0) if i >= 2 else 0
        times[cache] = float(np.mean(steps[2:]))
        print(
            f"base-action cache {'on ' if cache else 'off'}: {times[cache]:.3f} s per gradient step, "
            f"{faults / sum(steps[2:]):.0f} minor page faults/s",
            flush=True,
        )
    print(f"cache speed-up: {times[False] / times[True]:.1f}x")


if __name__ == "__main__":
    main(tyro.cli(Args))
