"""Time one paper-scale iteration of each RL script, component by component, on whatever device is here.

    python benchmarks/paper_scale.py                         # auto device; CPU: expect minutes
    python benchmarks/paper_scale.py --device cuda --compile # the compiled learner too
    python benchmarks/paper_scale.py --sim-seconds 2.9       # add a simulator time measured elsewhere

The paper's settings (8 envs, 16 candidates, batch 256, 20 updates, hidden 1024, 10 critics, base policy
with ResNet-18 width 64 and UNet base 128 on two 96 px cameras, DINOv2 ViT-S/14 at 224 px against 4096 +
128 + 128 references, GCR's ResNet-50 with batch 32) through the scripts' own classes, with random weights
and synthetic frames: the cost does not depend on the values, and no weights or simulator are needed (the
accelerator machines have neither). The simulator's share is measured with robosuite when it is installed
(8 envs stepping one 8-step chunk of `--task`, rendering once per chunk, and after every step for
every-step chunk starts), else taken from `--sim-seconds` (per-chunk; every-step then has no simulator row).
Prints one table: seconds per iteration for each component and script, and env steps per second, for
per-chunk starts and for every-step starts (the paper-scale default: the base encoder on every step's
frames, HiRE's and GCR's rewards on all 8 lanes, a render per step).
"""

import argparse
import dataclasses
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import gcr_dice_rl as gcr  # noqa: E402
import hire_dice_rl as hire  # noqa: E402
import sparse_dice_rl as rl  # noqa: E402

NUM_ENVS, CAMERAS, IMAGE = 8, ["agentview", "robot0_eye_in_hand"], 96


def timed(fn, device, repeats=1):
    """Mean wall seconds of fn() over `repeats` calls (CUDA work included: synchronised)."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    t = time.perf_counter()
    for _ in range(repeats):
        out = fn()
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    return (time.perf_counter() - t) / repeats, out


def simulator_seconds(task, iterations=3, step_obs=False):
    """Seconds for 8 spawned envs to execute one chunk each (physics + one render per chunk, or per step)."""
    envs = rl.make_vector_env(
        task, 0, NUM_ENVS, image_size=IMAGE, fast_render=False, chunk=rl.CHUNK, step_obs=step_obs
    )
    try:
        envs.reset(seed=list(range(NUM_ENVS)))
        rng = np.random.default_rng(0)
        times = []
        for _ in range(iterations + 1):  # +1 warm-up
            t = time.perf_counter()
            envs.step(rng.uniform(-1, 1, (NUM_ENVS, rl.CHUNK, rl.ACTION_DIM)).astype(np.float32))
            times.append(time.perf_counter() - t)
        return float(np.mean(times[1:]))
    finally:
        envs.close()


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--device", default="auto")
    p.add_argument("--compile", action="store_true", help="also time the torch.compile'd learner")
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: default)")
    p.add_argument("--task", default="stack_three", help="task of the simulator measurement")
    p.add_argument("--sim-seconds", type=float, default=None, help="simulator seconds per iteration")
    p.add_argument("--updates", type=int, default=20)
    a = p.parse_args()
    try:
        device = rl.resolve_device(a.device)
    except ValueError as e:
        sys.exit(f"error: {e}")
    rl.setup_torch(device, a.threads)
    name = (
        torch.cuda.get_device_name(device)
        if device.type == "cuda"
        else f"CPU, {torch.get_num_threads()} threads"
    )
    print(f"device: {device} ({name}), torch {torch.__version__}", flush=True)
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    warm = device.type == "cuda"  # first CUDA calls pay for initialisation and autotuning: one untimed run

    # ---------------------------------------------------------------- acting (shared by all scripts)
    cfg = dict(policy="diffusion", cameras=CAMERAS, image_size=IMAGE, crop=int(round(0.9 * IMAGE)), dropout=0.0, denoised_clip=1.0, resnet_width=64,
               unet_base=128, ddpm_steps=50, ddim_steps=10, flow_steps=20)  # fmt: skip
    base = rl.BasePolicy(cfg).eval().requires_grad_(False).to(device)
    args = rl.Args(device=str(device), compile=False, bc_weight=50.0, base_action_cache=False)  # the default
    learner = rl.Learner(args, base.state_dim)
    gen = torch.Generator().manual_seed(0)
    rgb = rng.integers(0, 256, (NUM_ENVS, len(CAMERAS), IMAGE, IMAGE, 3), dtype=np.uint8)
    proprio = rng.normal(size=(NUM_ENVS, rl.PROPRIO_DIM)).astype(np.float32)
    rows = {}

    def features():
        with torch.no_grad():
            return base.features(rgb, proprio)

    if warm:
        features()
    rows["policy: base encoder (8 x 2 frames)"], s = timed(features, device)
    rgb_steps = np.repeat(rgb, rl.CHUNK - 1, axis=0)  # every-step: the 7 frames inside each env's chunk
    proprio_steps = np.repeat(proprio, rl.CHUNK - 1, axis=0)

    def step_features():
        with torch.no_grad():
            return base.features(rgb_steps, proprio_steps)

    if warm:
        step_features()
    rows["every-step: base encoder on 8 x 7 more x 2 frames"], _ = timed(step_features, device)

    def acting():
        nid = torch.arange(NUM_ENVS, device=device)  # the chunks' noises are regenerated from their ids
        return rl.act(base, learner.actor, learner.critics, s, rl.chunk_noises(1, nid, args.num_candidates))

    if warm:
        acting()
    rows["policy: 16 candidates (DDIM 10) + max_q_min"], _ = timed(acting, device)

    # ---------------------------------------------------------------- replay and updates
    rep = rl.ChunkReplay(100_000, NUM_ENVS, base.state_dim, 16)
    for _ in range(200):
        rep.add(rng.normal(size=(NUM_ENVS, base.state_dim)), rng.uniform(-1, 1, (NUM_ENVS, rl.NOISE_DIM)),
                rng.random(NUM_ENVS), rng.random(NUM_ENVS) < 0.05, rep.next_nids(),
                rng.uniform(-1, 1, (NUM_ENVS, 16, rl.NOISE_DIM)))  # fmt: skip
    rows[f"replay: sample {a.updates} batches of 256"], batches = timed(
        lambda: [rl.sample_batch(rep, rep, 0.3, args, rng) for _ in range(a.updates)], device
    )

    def updates(lrn):
        for b, online in batches:
            lrn.update(b, online, base, gen)

    # the base-action cache (--base-action-cache, the CPU-scale default) against the paper scale's fresh
    # noises and base passes at every gradient step (16 per s for the actor, 4 per s' for the target)
    cached = rl.Learner(dataclasses.replace(args, base_action_cache=True), base.state_dim)
    if warm:
        updates(cached)
    rows[f"update: {a.updates} gradient steps (eager, base-action cache)"], _ = timed(
        lambda: updates(cached), device
    )
    if warm:
        updates(learner)
    rows[f"update: {a.updates} gradient steps (eager, fresh noises)"], _ = timed(
        lambda: updates(learner), device
    )
    if a.compile:
        compiled = rl.Learner(dataclasses.replace(args, compile=True), base.state_dim)
        t_first, _ = timed(lambda: updates(compiled), device)
        print(f"torch.compile: first {a.updates} steps (compilation) {t_first:.1f} s", flush=True)
        rows[f"update: {a.updates} gradient steps (compiled, fresh noises)"], _ = timed(
            lambda: updates(compiled), device
        )

    # ---------------------------------------------------------------- HiRE reward
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", hire.RandomEncoderWeightsWarning)
        encoder = hire.load_encoder("dinov2_vits14", "random").to(device)
    amp = device.type == "cuda"
    encode = lambda: hire.encode_states(encoder, torch.as_tensor(rgb), 64, amp)  # noqa: E731
    if warm:
        encode()
    rows["hire: DINOv2 224 px (8 x 2 frames)"], x = timed(encode, device)
    f = x.shape[1]
    refs = hire.flatten_features(torch.randn(4096 + 256, len(CAMERAS), 256, 384)).to(device)
    pos = hire.PositiveBuffer(refs[:4096], 128)
    pos.add_online(refs[4096:4224])
    neg = hire.FeatureFIFO(128, f, device=device)
    neg.add(refs[4224:])
    potential = hire.HirePotential(
        pos,
        neg,
        kappa_pos=10.0,
        contrast_weight=0.9,
        kappa_neg=9.0,
        pos_online_weight=0.5,
        reward_mode="hire",
        ref_samples=0,
        num_cameras=len(CAMERAS),
        goal=None,
        seed=0,
    )
    if warm:
        potential(x)
    rows["hire: Phi vs 4096 + 128 + 128 references"], _ = timed(lambda: potential(x), device)
    rgb_lanes = torch.as_tensor(np.repeat(rgb, rl.CHUNK, axis=0))  # every-step: all 8 lanes of each env
    lanes = lambda: potential(hire.encode_states(encoder, rgb_lanes, 64, amp))  # noqa: E731
    if warm:
        lanes()
    rows["every-step hire: DINOv2 + Phi on 8 x 8 lanes x 2 frames"], _ = timed(lanes, device)

    # ---------------------------------------------------------------- GCR reward
    model = gcr.reward_encoder_for(None, 50, 64)
    demos = [rng.integers(0, 256, (30, IMAGE, IMAGE, 3), dtype=np.uint8) for _ in range(4)]
    reward = gcr.GCRReward(model, demos, batch_size=32, device=device, seed=0)
    for _ in range(4):
        reward.add_failed_episode(demos[0][:4])
    frames = rgb[:, 0]
    goal = reward.sample_goals(NUM_ENVS)
    r_fn = lambda: reward.reward(frames, frames, np.zeros(NUM_ENVS, np.float32), goal)  # noqa: E731
    if warm:
        r_fn()
        reward.update(1)
    rows["gcr: ResNet-50 reward (s, s', g of 8 envs)"], _ = timed(r_fn, device)
    f64, g64 = np.repeat(frames, rl.CHUNK, axis=0), np.repeat(goal, rl.CHUNK, axis=0)
    r_lanes = lambda: reward.reward(f64, f64, np.zeros(len(f64), np.float32), g64)  # noqa: E731
    if warm:
        r_lanes()
    rows["every-step gcr: ResNet-50 reward on 8 x 8 lanes"], _ = timed(r_lanes, device)
    rows["gcr: 1 reward-model step (batch 32)"], _ = timed(lambda: reward.update(1), device)

    # ---------------------------------------------------------------- simulator
    sim, sim_steps = a.sim_seconds, None
    sim_note = "given with --sim-seconds"
    if sim is None:
        try:
            import robosuite  # noqa: F401

            sim, sim_note = simulator_seconds(a.task), f"measured here, {a.task}, 8 envs"
            sim_steps = simulator_seconds(a.task, step_obs=True)
        except ImportError:
            sim_note = "no simulator here and no --sim-seconds"

    # ---------------------------------------------------------------- table
    update_key = next(k for k in reversed(list(rows)) if k.startswith("update:"))
    shared = [k for k in rows if k.startswith(("policy", "replay"))] + [update_key]
    recipe = {
        "sparse": [],
        "hire": [k for k in rows if k.startswith("hire")],
        "gcr": [k for k in rows if k.startswith("gcr")],
    }
    # every-step: the extra base-encoder pass; a recipe's reward on all lanes instead of on one
    every = {
        "sparse": [],
        "hire": [k for k in rows if k.startswith("every-step hire")],
        "gcr": [k for k in rows if k.startswith(("every-step gcr", "gcr: 1"))],
    }
    every_shared = shared + ["every-step: base encoder on 8 x 7 more x 2 frames"]
    print(
        f"\none paper-scale iteration ({NUM_ENVS} envs x 1 chunk = {NUM_ENVS * rl.CHUNK} env steps) on {name}"
    )
    print(f"| component | seconds | {' | '.join(recipe)} |")
    print(f"|---|---|{'---|' * len(recipe)}")
    for k, v in rows.items():
        used = ["x" if (k in shared or k in keys) else "" for keys in recipe.values()]
        if k.startswith("every-step"):
            used = ["e" if (k in every_shared or k in keys) else "" for keys in every.values()]
        print(f"| {k} | {v:.4f} | {' | '.join(used)} |")
    print(f"| simulator ({sim_note}) | {'n/a' if sim is None else f'{sim:.4f}'} | x | x | x |")
    if sim_steps is not None:
        print(f"| every-step: simulator, a render per step | {sim_steps:.4f} | e | e | e |")
    for label, base_keys, keys_of, sim_s in (
        ("per-chunk starts", shared, recipe, sim),
        ("every-step starts (policy, replay, update + e rows)", every_shared, every, sim_steps),
    ):
        totals = {r: sum(rows[k] for k in base_keys + keys) for r, keys in keys_of.items()}
        line = " | ".join(f"{t:.3f}" for t in totals.values())
        print(f"| **learner + reward per iteration, {label}** | | {line} |")
        if sim_s is not None:
            seq = {r: t + sim_s for r, t in totals.items()}
            print(
                f"| **with the simulator, sequential, {label}** | | {' | '.join(f'{t:.3f}' for t in seq.values())} |"
            )
            sps = " | ".join(f"{NUM_ENVS * rl.CHUNK / t:.3g}" for t in seq.values())
            print(f"| env steps/s, sequential, {label} | | {sps} |")
    if device.type == "cuda":
        print(f"peak GPU memory: {torch.cuda.max_memory_allocated(device) / 2**30:.2f} GiB")


if __name__ == "__main__":
    main()
