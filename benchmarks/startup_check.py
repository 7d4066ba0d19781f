"""The RL scripts' start-up path on this machine's device, on synthetic inputs (no simulator, no weights):

    python benchmarks/startup_check.py --device auto

For sparse_dice_rl.py and hire_dice_rl.py: the command line parsed and resolved as `train` does it
(finalize_args, check_args), setup_torch, a base policy of the paper's size with random weights on the
device, the Learner and one gradient step of each loss on a random batch, one action selection, and for HiRE
the reward encoder and Phi (Eq. 5) against a small reference store. It is the first step of
benchmarks/gpu_check.sh, so a start-up crash on a GPU is the first thing that check shows. Prints one line
per script and exits 1 if one failed.
"""

import argparse
import sys
import traceback
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import hire_dice_rl as hire  # noqa: E402
import sparse_dice_rl as rl  # noqa: E402

BASE_CONFIG = dict(
    policy="diffusion",
    cameras=["agentview", "robot0_eye_in_hand"],
    image_size=96,
    crop=84,
    dropout=0.0,
    denoised_clip=1.0,
    resnet_width=64,
    unet_base=128,
    ddpm_steps=50,
    ddim_steps=10,
    flow_steps=20,
)


def random_batch(state_dim, b, k, device, gen):
    """A replay batch as sample_batch returns it (states, chunks, n-step returns, cached noises)."""
    batch = {
        "s": torch.randn(b, state_dim, generator=gen),
        "s_next": torch.randn(b, state_dim, generator=gen),
        "a": torch.rand(b, rl.NOISE_DIM, generator=gen) * 2 - 1,
        "ret": torch.rand(b, generator=gen),
        "disc": torch.full((b,), 0.99**5),
        "done": torch.rand(b, generator=gen) < 0.1,
        "base": torch.rand(b, k, rl.NOISE_DIM, generator=gen) * 2 - 1,
        "base_next": torch.rand(b, k, rl.NOISE_DIM, generator=gen) * 2 - 1,
        "nid": torch.randint(0, 2**40, (b,), generator=gen),
        "nid_next": torch.randint(0, 2**40, (b,), generator=gen),
    }
    return rl.to_torch({key: v.numpy() for key, v in batch.items()}, device)


def start(mod, device_name):
    """The start-up path of `mod` (an RL script module) -> a one-line summary; raises what it hits."""
    args = mod.parse_args(["--task", "stack_three", "--device", device_name])
    mod.finalize_args(args)
    mod.check_args(args)
    device = torch.device(args.device)
    mod.setup_torch(device, args.threads)
    base = mod.BasePolicy(BASE_CONFIG).eval().requires_grad_(False).to(device)
    learner = mod.Learner(args, base.state_dim)
    gen = torch.Generator().manual_seed(0)
    batch = random_batch(base.state_dim, 8, args.num_candidates, device, gen)
    online = torch.arange(8, device=device) < 4
    args.actor_every = 1  # this one step runs the actor loss too
    stats = learner.update(batch, online, base, gen)
    z = torch.randn(4, args.num_candidates, rl.NOISE_DIM, generator=gen).to(device)
    chunk = rl.act(base, learner.actor, learner.critics, batch["s"][:4], z)[0]
    line = f"{mod.__name__}: args.device {args.device}, critic loss {float(stats['losses/critic_loss']):.3f}"
    line += f", action chunk {tuple(chunk.shape)} on {chunk.device}"
    if mod is hire:
        encoder = hire.load_encoder("pixel_patches", None).to(device)
        dtype, why = hire.feature_dtype(device)
        frames = torch.randint(0, 256, (6, 2, 96, 96, 3), dtype=torch.uint8, generator=gen)
        x = hire.encode_states(encoder, frames, 64, device.type == "cuda", dtype)
        phi = hire.hire_potential(
            x[:2],
            x[2:4],
            x[4:5],
            x[5:],
            kappa_pos=10.0,
            contrast_weight=0.9,
            kappa_neg=9.0,
            pos_online_weight=0.5,
        )
        line += f", Phi {phi.tolist()} ({str(dtype)[6:]} store: {why})"
    return line


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--device", default="auto")
    a = p.parse_args()
    failed = 0
    for mod in (rl, hire):
        try:
            print("ok  " + start(mod, a.device), flush=True)
        except Exception:
            failed += 1
            print(f"FAIL {mod.__name__}: start-up path on --device {a.device}:", flush=True)
            traceback.print_exc()
    sys.exit(1 if failed else 0)


if __name__ == "__main__":
    main()
