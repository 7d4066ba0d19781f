"""Replay memory and checkpoint cost against replay fill: the single-file pickle before, segments now.

    python benchmarks/replay_scale.py                          # fills 10^3 .. 10^6 chunks (needs ~10 GB RAM)
    python benchmarks/replay_scale.py --fills 1000 10000       # smaller
    python benchmarks/replay_scale.py --budget                 # + the paper-scale budget table's inputs

The paper's layout (8 envs, 137-D states, 16 cached candidates). "before" is the earlier checkpoint: every
kept row in one torch.save pickle, noises stored (float16) beside the base chunks, 4,361 bytes per chunk.
"after" is ChunkReplay's segment files: a first save writes all rows, a later save only the rows added since
(here one save interval of the paper's defaults: 1,000 iterations x 8 envs = 8,000 chunks), and a resume
reads them back memory-mapped. Rows hold constant values (the cost does not depend on them); files go to
a temporary directory on --dir's disk and are removed. Prints one table; times are wall seconds here.
"""

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import sparse_dice_rl as rl  # noqa: E402

NUM_ENVS, STATE_DIM, K = 8, 137, 16
SAVE_INTERVAL_CHUNKS = 1000 * NUM_ENVS  # --save-every 1000 iterations, 8 chunks each


def legacy_rows(rows):
    """The earlier layout's arrays for `rows` rows of 8 chunks (what its state_dict pickled)."""
    shapes = dict(states=((STATE_DIM,), np.float32), actions=((rl.NOISE_DIM,), np.float32),
                  rewards=((), np.float32), dones=((), bool), z=((K, rl.NOISE_DIM), np.float16),
                  base=((K, rl.NOISE_DIM), np.float16))  # fmt: skip
    return {k: np.ones((rows, NUM_ENVS, *s), dt) for k, (s, dt) in shapes.items()}


def filled(rows, capacity_rows):
    rep = rl.ChunkReplay(capacity_rows * NUM_ENVS, NUM_ENVS, STATE_DIM, K)
    for k in rep.record.names:
        getattr(rep, k)[:rows] = 1  # touch the pages: a real replay's rows are resident
    rep.total = rows
    return rep


def timed(fn):
    t = time.perf_counter()
    out = fn()
    return time.perf_counter() - t, out


def size(path):
    path = Path(path)
    return sum(p.stat().st_size for p in path.rglob("*")) if path.is_dir() else path.stat().st_size


def measure_before(rows, root):
    """The earlier single-file save of `rows` rows -> (bytes per chunk, seconds, file bytes)."""
    legacy = legacy_rows(rows)
    per_chunk = sum(a.nbytes for a in legacy.values()) / (rows * NUM_ENVS)
    seconds, _ = timed(lambda: rl.save_atomic({"replay": dict(legacy, total=rows)}, root / "before.pt"))
    file_bytes = size(root / "before.pt")
    (root / "before.pt").unlink()
    return per_chunk, seconds, file_bytes


def measure(fill, root):
    rows = fill // NUM_ENVS
    before_bytes, t_before, s_before = measure_before(rows, root)
    extra = SAVE_INTERVAL_CHUNKS // NUM_ENVS
    rep = filled(rows, rows + extra)
    after_bytes = sum(getattr(rep, k)[:rows].nbytes for k in rep.record.names) / fill
    seg_dir = root / "replay"
    t_full, segments = timed(lambda: rep.write_segment(seg_dir, []))
    s_full = size(seg_dir)
    for k in rep.record.names:
        getattr(rep, k)[rows:] = 1
    rep.total = rows + extra
    t_inc, segments = timed(lambda: rep.write_segment(seg_dir, segments))
    s_inc = size(seg_dir) - s_full
    fresh = rl.ChunkReplay((rows + extra) * NUM_ENVS, NUM_ENVS, STATE_DIM, K)
    t_load, _ = timed(lambda: fresh.load_segments(seg_dir, segments, rep.total))
    shutil.rmtree(seg_dir)
    return dict(fill=fill, before_bytes=before_bytes, after_bytes=after_bytes, t_before=t_before,
                s_before=s_before, t_full=t_full, s_full=s_full, t_inc=t_inc, s_inc=s_inc, t_load=t_load)  # fmt: skip


def budget_inputs(root):
    """Measured sizes of what the paper-scale small checkpoint and the GPU hold, besides the replay."""
    import hire_dice_rl as hire

    args = rl.Args(task="stack_three", device="cpu")
    rl.finalize_args(args)
    learner = rl.Learner(args, STATE_DIM)
    g, b = torch.Generator().manual_seed(0), args.batch_size
    batch = dict(s=torch.randn(b, STATE_DIM, generator=g), s_next=torch.randn(b, STATE_DIM, generator=g),
                 a=torch.rand(b, rl.NOISE_DIM, generator=g), ret=torch.rand(b, generator=g),
                 disc=torch.full((b,), 0.9), done=torch.zeros(b, dtype=torch.bool),
                 base=torch.rand(b, K, rl.NOISE_DIM, generator=g), base_next=torch.rand(b, K, rl.NOISE_DIM, generator=g),
                 nid=torch.arange(b), nid_next=torch.arange(b) + b)  # fmt: skip
    for _ in range(args.actor_every):  # one critic and one actor step: Adam's moments exist, as in a run
        learner.update(batch, torch.ones(b, dtype=torch.bool), None, g)
    t, _ = timed(lambda: rl.save_atomic({"learner": learner.state_dict()}, root / "learner.pt"))
    learner_file = size(root / "learner.pt")
    params = sum(p.numel() * p.element_size() for m in (learner.actor, learner.critics, learner.target)
                 for p in m.parameters())  # fmt: skip
    hargs = hire.Args()
    feat = 2 * (224 // 14) ** 2 * 384 * 2  # two cameras x 256 patches x 384 (ViT-S/14) in bfloat16
    refs = (hargs.pos_offline_max + hargs.pos_online_capacity + hargs.neg_capacity) * feat
    fifo = (hargs.pos_online_capacity + hargs.neg_capacity) * feat
    print(f"learner (actor, 10 critics, target, Adam moments): file {learner_file / 2**20:.0f} MiB written in "
          f"{t:.1f} s; parameters {params / 2**20:.0f} MiB")  # fmt: skip
    print(f"HiRE reference store (DINOv2 ViT-S/14, 2 cameras, bf16): {refs / 2**30:.2f} GiB on the GPU; "
          f"its online FIFOs in the checkpoint: {fifo / 2**20:.0f} MiB")  # fmt: skip


def worker_rss(task, cameras, image_size):
    """Resident memory of spawned env workers (two, stepping one chunk) -> MiB each."""
    envs = rl.make_vector_env(
        task, 0, 2, cameras=cameras, image_size=image_size, fast_render=False, chunk=rl.CHUNK
    )
    try:
        envs.reset(seed=[0, 1])
        envs.step(np.zeros((2, rl.CHUNK, rl.ACTION_DIM), np.float32))
        rss = []
        for proc in envs.processes:
            status = Path(f"/proc/{proc.pid}/status").read_text()
            rss.append(
                int(next(line.split()[1] for line in status.splitlines() if line.startswith("VmRSS"))) / 1024
            )
        return rss
    finally:
        envs.close()


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--fills", type=int, nargs="+", default=[1000, 10_000, 100_000, 1_000_000])
    ap.add_argument("--dir", default=".", help="where the temporary files go (its disk is measured)")
    ap.add_argument("--budget", action="store_true", help="also the learner / reference-store sizes")
    a = ap.parse_args()
    root = Path(tempfile.mkdtemp(prefix="replay_scale_", dir=a.dir))
    try:
        print(
            f"{'chunks':>9} | {'B/chunk before':>14} {'after':>6} | {'before: save s':>14} {'GiB':>6} | "
            f"{'after: first save s':>19} {'GiB':>6} | {'+8000 chunks s':>14} {'MiB':>6} | {'resume s':>8}"
        )
        for fill in a.fills:
            m = measure(fill, root)
            print(f"{m['fill']:>9} | {m['before_bytes']:>14.0f} {m['after_bytes']:>6.0f} | {m['t_before']:>14.2f} "
                  f"{m['s_before'] / 2**30:>6.3f} | {m['t_full']:>19.2f} {m['s_full'] / 2**30:>6.3f} | "
                  f"{m['t_inc']:>14.3f} {m['s_inc'] / 2**20:>6.1f} | {m['t_load']:>8.2f}", flush=True)  # fmt: skip
        if a.budget:
            budget_inputs(root)
            rss = worker_rss("stack_three", ["agentview", "robot0_eye_in_hand"], 96)
            print(
                f"env worker (stack_three, 2 cameras at 96 px): {np.mean(rss):.0f} MiB resident each ({len(rss)} measured)"
            )
    finally:
        shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    torch.set_num_threads(1)
    main()
