"""Whether finetuning moved the residual and whether the shaping could matter, per run of a sweep root:

    python benchmarks/training_signals.py --root runs/lift_after [--horizon-chunks 25]

For each run directory (sweep names TASK__RECIPE__SEED) it prints the residual's per-element RMS (in action
units; `losses/residual_rms`, or sqrt(`losses/residual_sq_norm` / 56) for runs made before that tag existed)
averaged over each third of training, and for a shaping recipe the gate: mean |shaping summed over an
episode| of its last 100 completed episodes, read from the replay rows of its checkpoint (a chunk's shaping
is its reward minus its sparse reward; an episode that ended before `--horizon-chunks` is a success), over
the mean |Q| of the last logged batches (`losses/q_abs`, or |`losses/q_mean`|). Then the mean over seeds of
each recipe with its 95 % bootstrap interval (report.py's). Reads only what the runs wrote.
"""

import argparse
import logging
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from report import RUN_NAME, bootstrap_interval  # noqa: E402


def scalars(run_dir):
    """{tag: (steps, values)} of a run directory's TensorBoard events."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    logging.getLogger("tensorboard").setLevel(logging.ERROR)
    acc = EventAccumulator(str(run_dir), size_guidance={"scalars": 0})
    acc.Reload()
    out = {}
    for tag in acc.Tags()["scalars"]:
        events = acc.Scalars(tag)
        out[tag] = (np.array([e.step for e in events]), np.array([e.value for e in events]))
    return out


def residual_thirds(tags):
    """The residual's per-element RMS averaged over the first, second and last third of the logged steps."""
    if "losses/residual_rms" in tags:
        steps, rms = tags["losses/residual_rms"]
    elif "losses/residual_sq_norm" in tags:
        steps, sq = tags["losses/residual_sq_norm"]
        rms = np.sqrt(sq / 56)  # the old tag summed mu^2 over the 8 x 7 chunk
    else:
        return [float("nan")] * 3
    return [float(part.mean()) for part in np.array_split(rms, 3)]


def read_rows(checkpoint):
    """The replay rows of a checkpoint (its segment files), oldest first -> dict of arrays [rows, num_envs,
    ...]; {} before the first row. The tests read runs' replays with it too."""
    import torch

    state = torch.load(checkpoint, map_location="cpu", weights_only=False)["replay"]
    folder, segments = Path(checkpoint).parent / state["dir"], state["segments"]
    if not segments:
        return {}
    rec = np.concatenate([np.load(folder / name) for name, _, _ in segments])
    rec = rec[max(0, state["total"] - state["capacity"]) - segments[0][1] :]
    return {k: np.ascontiguousarray(rec[k]) for k in rec.dtype.names}


def episode_shaping(checkpoint, horizon_chunks, last=100):
    """Mean |shaping summed over an episode| of the last `last` episodes in the checkpoint's replay rows."""
    rows = read_rows(checkpoint)
    rewards, dones = rows["rewards"], rows["dones"]
    sums = []
    for env in range(rewards.shape[1]):
        total, length = 0.0, 0
        for r, d in zip(rewards[:, env], dones[:, env]):
            total, length = total + float(r), length + 1
            if d:
                sparse = 1.0 if length < horizon_chunks else 0.0  # lift ends at success
                sums.append((total - sparse, length))
                total, length = 0.0, 0
    return float(np.mean([abs(s) for s, _ in sums[-last:]])) if sums else float("nan")


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--root", required=True)
    p.add_argument("--horizon-chunks", type=int, default=25, help="the task's horizon in chunks (lift: 25)")
    a = p.parse_args()
    root = Path(a.root)
    if not root.is_dir():
        sys.exit(f"error: no sweep at {root}: run sweep.py first")
    per_recipe = {}
    print(
        "| run | residual RMS, 1st / 2nd / 3rd third | mean abs(Q), last 10 logs | episode shaping | gate |"
    )
    print("|---|---|---|---|---|")
    for d in sorted(x for x in root.iterdir() if x.is_dir() and RUN_NAME.match(x.name)):
        tags = scalars(d)
        thirds = residual_thirds(tags)
        q_tag = "losses/q_abs" if "losses/q_abs" in tags else "losses/q_mean"
        q = float(np.abs(tags[q_tag][1][-10:]).mean()) if q_tag in tags else float("nan")
        recipe = RUN_NAME.match(d.name)["recipe"]
        shaping = episode_shaping(d / "checkpoint.pt", a.horizon_chunks) if recipe != "sparse" else 0.0
        gate = shaping / q if q > 0 else float("nan")
        if np.isfinite(thirds[-1]):  # a run still before its first actor update has nothing to add
            per_recipe.setdefault(recipe, []).append((thirds[-1], gate))
        print(
            f"| {d.name} | {' / '.join(f'{t:.4f}' for t in thirds)} | {q:.3f} | {shaping:.4f} | {gate:.4f} |"
        )
    for recipe, rows in per_recipe.items():
        rms, gates = zip(*rows)
        lo, hi = bootstrap_interval(rms)
        glo, ghi = bootstrap_interval(gates)
        print(
            f"{recipe}: residual RMS (last third) {np.mean(rms):.4f} [{lo:.4f}, {hi:.4f}], "
            f"gate {np.mean(gates):.4f} [{glo:.4f}, {ghi:.4f}] over {len(rows)} seed(s)"
        )


if __name__ == "__main__":
    main()
