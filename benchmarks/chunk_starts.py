"""What every-step chunk starts cost on this machine: the simulator alone, then the whole training loop.

    python benchmarks/chunk_starts.py --base-policy checkpoints/lift_diffusion_bc.pt --dataset data/lift.hdf5

1. env steps/s of the training envs (`--num-envs` spawned workers, `--task`, the base policy's cameras and
   image size) stepping random chunks, rendering once per chunk (per-chunk) or after every step
   (`step_obs`, every-step), both in this process, alternating, `--chunks` chunks each.
2. loop env steps/s of `--script`'s train() at --cpu-scale (no evaluation), measured from its log line at
   iteration `--warmup` (every setting updates by then) to its last, `--iterations`; three settings one
   after the other in this process: per-chunk with the base-action cache (the CPU-scale
   default), per-chunk with fresh noises, every-step (fresh noises: it has no cache). The last two differ
   only in the chunk starts; the first two only in the noises.
Prints one table. Run it with nothing else on the machine: the numbers are wall-clock rates.
"""

import argparse
import dataclasses
import importlib
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import sparse_dice_rl as rl  # noqa: E402


def env_rate(render, num_envs, step_obs, chunks, task):
    """Env steps per second of num_envs workers stepping `chunks` random chunks (after one warm-up chunk)."""
    envs = rl.make_vector_env(task, 0, num_envs, chunk=rl.CHUNK, step_obs=step_obs, **render)
    try:
        envs.reset(seed=list(range(num_envs)))
        rng, steps, t = np.random.default_rng(0), 0, 0.0
        for i in range(chunks + 1):
            actions = rng.uniform(-0.3, 0.3, (num_envs, rl.CHUNK, rl.ACTION_DIM)).astype(np.float32)
            t0 = time.perf_counter()
            _, _, terminated, truncated, info = envs.step(actions)
            if i:  # the first chunk is a warm-up
                t, steps = t + time.perf_counter() - t0, steps + int(info["steps"].sum())
            done = terminated | truncated
            if done.any():
                envs.reset(seed=list(range(num_envs)), options={"reset_mask": done})
        return steps / t
    finally:
        envs.close()


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--base-policy", required=True)
    p.add_argument("--dataset", default=None)
    p.add_argument("--task", default="lift")
    p.add_argument("--script", default="sparse_dice_rl.py", help="the RL script whose loop is timed")
    p.add_argument("--num-envs", type=int, default=4, help="the CPU-scale env count")
    p.add_argument("--chunks", type=int, default=40)
    p.add_argument("--iterations", type=int, default=35)
    p.add_argument("--warmup", type=int, default=25, help="iterations before the loop's rate is measured")
    p.add_argument("--extra", default="", help="more flags for the script, e.g. '--encoder pixel_patches'")
    a = p.parse_args()
    mod = importlib.import_module(Path(a.script).stem)
    if not Path(a.base_policy).is_file():
        sys.exit(f"error: no base policy at {a.base_policy}: the README's CPU-scale lift commands make one")
    _, ckpt = rl.load_base_policy(a.base_policy)
    render = {k: ckpt["meta"]["render"][k] for k in ("cameras", "image_size", "fast_render")}
    cpu = open("/proc/cpuinfo").read().split("model name")[1].split("\n")[0].strip(" :\t")
    print(
        f"machine: {cpu}, torch {torch.__version__}, {a.num_envs} envs, {a.task} at {render['image_size']} px"
    )

    rates = {False: [], True: []}
    for _ in range(2):  # alternating, so that a drifting machine load affects both alike
        for step_obs in (False, True):
            rates[step_obs].append(env_rate(render, a.num_envs, step_obs, a.chunks // 2, a.task))
    rows = [
        ("simulator only, per-chunk (1 render per chunk)", np.mean(rates[False])),
        ("simulator only, every-step (a render per step)", np.mean(rates[True])),
    ]
    settings = [
        ("loop, per-chunk, base-action cache (CPU-scale default)", dict(chunk_starts="per-chunk")),
        ("loop, per-chunk, fresh noises", dict(chunk_starts="per-chunk", base_action_cache=False)),
        ("loop, every-step, fresh noises", dict(chunk_starts="every-step", base_action_cache=False)),
    ]
    for name, kw in settings:
        with tempfile.TemporaryDirectory() as tmp:
            argv = ["--task", a.task, "--cpu-scale", "--base-policy", a.base_policy, "--no-prepare"]
            argv += ["--dataset", a.dataset] if a.dataset else []
            argv += ["--total-iterations", str(a.iterations), "--eval-episodes", "0", "--log-every", "5"]
            argv += ["--output", f"{tmp}/c.pt", "--log-dir", f"{tmp}/tb"] + a.extra.split()
            args = dataclasses.replace(mod.parse_args(argv), **kw)
            marks, print_row = [], mod.print_row

            def mark(it, env_steps, *rest):  # the wall time of each log line
                marks.append((it, env_steps, time.perf_counter()))
                print_row(it, env_steps, *rest)

            mod.print_row = mark
            try:
                mod.train(args)
            finally:
                mod.print_row = print_row
            (_, s0, t0), (_, s1, t1) = next(m for m in marks if m[0] >= a.warmup), marks[-1]
            rows.append((name, (s1 - s0) / (t1 - t0)))
    print(f"\n| {a.script} on {a.task}, {a.num_envs} envs | env steps/s |\n|---|---|")
    for name, rate in rows:
        print(f"| {name} | {rate:.1f} |")


if __name__ == "__main__":
    main()
