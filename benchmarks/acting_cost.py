"""Cost of acting at CPU scale: the base policy's features and DDIM for 4 envs x 16 candidates, eager and
compiled, at 1 and 2 torch threads.

    python benchmarks/acting_cost.py            # the README's CPU-scale networks (random weights)

One acting step = encode 4 x 2 camera frames (64 px) + 10 DDIM steps of the UNet (base 64) for 64 noise
chunks + the critics' max_q_min over the candidates. Random weights: the cost does not depend on the values.
Prints seconds per call (mean of --repeats after one warm-up call).
"""

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import sparse_dice_rl as rl  # noqa: E402


def mean_seconds(fn, repeats):
    fn()
    t = time.perf_counter()
    for _ in range(repeats):
        fn()
    return (time.perf_counter() - t) / repeats


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=10)
    p.add_argument("--no-compile", action="store_true", help="skip the torch.compile'd UNet (~40 s to build)")
    a = p.parse_args()
    torch.manual_seed(0)
    cfg = dict(policy="diffusion", cameras=["agentview", "robot0_eye_in_hand"], image_size=64, crop=58, dropout=0.0, denoised_clip=1.0,
               resnet_width=16, unet_base=64, ddpm_steps=50, ddim_steps=10, flow_steps=20)  # fmt: skip
    base = rl.BasePolicy(cfg).eval().requires_grad_(False)
    learner = rl.Learner(rl.Args(hidden_dim=128, device="cpu"), base.state_dim)
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (4, 2, 64, 64, 3), dtype=np.uint8)
    proprio = np.zeros((4, rl.PROPRIO_DIM), np.float32)
    with torch.no_grad():
        s = base.features(rgb, proprio)
        z = torch.randn(4, 16, rl.NOISE_DIM)
        calls = {
            "features (4 x 2 frames)": lambda: base.features(rgb, proprio),
            "DDIM, 64 candidates": lambda: rl.base_chunks(base, s, z),
            "act (noises, DDIM, max_q_min)": lambda: rl.act(
                base, learner.actor, learner.critics, s, rl.chunk_noises(1, torch.arange(4), 16)
            ),
        }
        for threads in (1, 2):
            torch.set_num_threads(threads)
            for name, fn in calls.items():
                print(f"{threads} thread(s) | {name}: {mean_seconds(fn, a.repeats):.4f} s", flush=True)
        if not a.no_compile:
            torch.set_num_threads(1)
            eager = mean_seconds(calls["DDIM, 64 candidates"], a.repeats)
            base.unet.compile()
            t = time.perf_counter()
            calls["DDIM, 64 candidates"]()
            print(f"torch.compile of the UNet: first call {time.perf_counter() - t:.1f} s")
            compiled = mean_seconds(calls["DDIM, 64 candidates"], a.repeats)
            print(f"1 thread | DDIM, 64 candidates: eager {eager:.4f} s, compiled {compiled:.4f} s")


if __name__ == "__main__":
    main()
