"""Offline quality of each reward recipe's signal on held-out episodes of a task (no RL).

    python benchmarks/reward_quality.py --task lift --encoder pixel_patches
    python benchmarks/reward_quality.py --task lift --encoder base_resnet
    python benchmarks/reward_quality.py --task stack_three --encoder dinov2_vits14 --encoder-weights dinov2_vits14_pretrain.pth

Before hours of RL, this asks whether a recipe's potential Phi orders states the way task progress does. The
held-out data, made once and saved under --data-dir (default data/reward_quality/{task}/):
- `successes.hdf5`: successful scripted-expert demos (collect_demos.py's `collect`, at the base policy's
  cameras, image size and render setting, episode seeds from --success-seed on, far from the seeds of
  collect_demos.py's default collections);
- `rollouts.npz`: rollouts of the frozen base policy (bc_pretrain.py checkpoint) in the RL scripts' own
  env code (sparse_dice_rl.py's make_vector_env, chunks of T_a = 8, one random noise z per chunk, seeds from
  --rollout-seed on): the chunk-boundary frames of each, its seed and outcome. Until --failures failed
  episodes are kept for evaluation and --neg-failures more for HiRE's B- buffer (or --max-rollouts).
The recipes' own references come from elsewhere: B+_off (HiRE) and GCR's training demos are the first
--num-demos training demos of the base policy's dataset (default: the base policy's demo count), exactly
what the RL scripts would use; B- holds the last frame of each of the --neg-failures failures, which are not
evaluated. Every episode is scored at its chunk-boundary frames (t = 0, 8, ..., the last frame), the
frames the RL scripts compute rewards on.

Recipes (--recipes):
- `hire`: Phi_HiRE (Eq. 5), hire_dice_rl.py's HirePotential over its PositiveBuffer / FeatureFIFO with the
  paper's defaults (kappa+ 10, lambda 0.9 (tool_hang 0.3), kappa- = lambda kappa+, rho 0.5, every 5th demo
  frame in B+_off), B- after it has seen --neg-failures failures. B+_on stays empty (no RL has run).
- `positive-only`: the same without the B- term (the ablation), i.e. Phi_HiRE before any failure.
- `raw-similarity`: Phi_raw = sim(s, g*), g* the first B+_off demo's last frame.
- `gcr`: gcr_dice_rl.py's GCRReward after its offline pretraining on the same demos (VIP + goal contrast; at
  CPU scale: ResNet-18 at width 16 from scratch, batch 16, --gcr-pretrain-steps), Phi(s; g) averaged over
  the goals g of all its demos (the expectation over the recipe's per-episode goal draw).
- `topreward`, `robometer`: only with --vlm-model (a local Qwen3-VL directory; l = log p(True | video so far))
  or --robometer-url (a running RoboMeter server; the progress of the last frame of the episode so far);
  otherwise a line says they were skipped.

Encoders of the HiRE rows (--encoder): `pixel_patches` (normalised raw 14 x 14 patches, no weights),
`dinov2_vits14` / `siglip_vitb16` / `siglip2_vitb16` where their weights are present (--encoder-weights, as
hire_dice_rl.py), and `base_resnet`: the frozen base policy's OWN ResNet-18 feature maps, the trunk's output
before the spatial softmax, each spatial cell one patch token, for every camera (at 64 px with the 0.9
centre crop that is 2 x 2 cells of 128 channels per camera). It needs no training for the reward, but it
is NOT a foundation model: it is a small network trained by behaviour cloning on the task's own demos, and
neither pixel_patches nor base_resnet is the paper's DINOv2.

Metrics per recipe:
- rho: Spearman's rank correlation between Phi and time along each successful episode, mean (and standard
  deviation) over episodes; 1 = Phi rises monotonically towards success. Episodes whose Phi is constant
  have no rho and are counted apart.
- AUC: ROC AUC of Phi at the terminal frames, successes (positives) against failures; 0.5 = no separation.
  Once against the held-out demos, and once against the base policy's own successful rollouts (up to
  --successes of them, where there are any): scripted demos move unlike the policy, so the second is the
  fairer test of "success vs failure" and not of "expert vs policy".
- traps: failure frames (every chunk-boundary frame of every evaluated failure) scored strictly above the
  median Phi of all success frames; a policy that climbs such a Phi is lured away from success.
Spearman and AUC are computed here (average ranks for ties, no scipy).

Choices and departures (ours; the paper has no such offline benchmark):
- B+_on stays empty and B- holds one frame per failure (hire_dice_rl.py's --neg-frames-per-failure 1): no
  RL has run, so there are no online successes; the N failures that fill B- are never evaluated.
- GCR is scored with Phi(s; g) averaged over its demos' final frames instead of one goal drawn per episode,
  and trained at CPU scale (ResNet-18 width 16 from scratch, lr 1e-4, --gcr-pretrain-steps 300 rather than
  the RL script's 500 at --cpu-scale); its VIP training sees the base camera only, as the recipe.
- The held-out successes are the scripted expert's, the expert that also made B+_off, so a similarity
  recipe is favoured on them; hence the second AUC against the base policy's own successes.
- Failures run to the horizon, successes stop at success: terminal frames also differ in time.
- The topreward / robometer code paths reuse those scripts' scorer and client; they have not been run here
  (no model or server on the project's machines).

Output (--output-dir, default runs/reward_quality/{task}__{encoder}): table.md, table.csv, curves.png (Phi
along every evaluated episode, one panel per recipe; demos blue, failures red, policy successes green, the
trap threshold dashed)
and curves.npz (the values).
"""

import csv
import dataclasses
import io
import json
import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Optional

import numpy as np
import torch
import torch.nn.functional as F
import tyro

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import sparse_dice_rl as backbone  # noqa: E402  (env code and base-policy loading of the RL scripts)
from hire_dice_rl import (  # noqa: E402
    EncoderWeightsError,
    FeatureFIFO,
    HirePotential,
    PositiveBuffer,
    encode_states,
    load_encoder,
    offline_frame_indices,
)

RECIPES = ("hire", "positive-only", "raw-similarity", "gcr", "topreward", "robometer")
ENCODERS = ("pixel_patches", "dinov2_vits14", "siglip_vitb16", "siglip2_vitb16", "base_resnet")


@dataclass
class Args:
    task: str = "lift"
    """task id (TASKS)"""
    base_policy: Optional[str] = None
    """frozen base policy from bc_pretrain.py (default: checkpoints/{task}_diffusion_bc.pt)"""
    dataset: Optional[str] = None
    """demos the recipes' references come from (default: the base policy's dataset)"""
    num_demos: Optional[int] = None
    """the first N training demos of --dataset form B+_off and GCR's demos (default: the base policy's count)"""
    data_dir: Optional[str] = None
    """where the held-out episodes are made once and read again (default: data/reward_quality/{task})"""
    output_dir: Optional[str] = None
    """table, CSV and figure (default: runs/reward_quality/{task}__{encoder})"""
    successes: int = 10
    """held-out successful scripted demos to evaluate"""
    failures: int = 10
    """failed base-policy rollouts to evaluate"""
    neg_failures: int = 5
    """N: further failed rollouts whose last frame enters HiRE's B- before it is evaluated (not evaluated)"""
    max_rollouts: Optional[int] = None
    """stop rolling out after this many episodes (default: 5 x (failures + neg_failures))"""
    num_envs: int = 2
    """env workers for the rollouts (1: in-process)"""
    success_seed: int = 500_000
    """first episode seed of the held-out demos (collect_demos.py uses seed + attempt)"""
    rollout_seed: int = 600_000
    """first episode seed of the base-policy rollouts (and the seed of their noises)"""
    recipes: tuple[str, ...] = ("hire", "positive-only", "raw-similarity", "gcr", "topreward", "robometer")
    """recipes to score (topreward / robometer only run with --vlm-model / --robometer-url)"""
    encoder: Literal["pixel_patches", "dinov2_vits14", "siglip_vitb16", "siglip2_vitb16", "base_resnet"] = (
        "pixel_patches"
    )
    """frozen patch encoder of the HiRE rows (base_resnet: the base policy's own ResNet, not a foundation model)"""
    encoder_weights: Optional[str] = None
    """encoder weights: a transformers model folder (DINOv2 / SigLIP); default: the Hugging Face cache"""
    encoder_batch: int = 32
    """frames per encoder forward pass"""
    gcr_pretrain_steps: int = 300
    """GCR reward-model steps on the demos (the RL script's --cpu-scale runs 500)"""
    gcr_batch_size: int = 16
    """GCR VIP tuples per step (--cpu-scale's 16)"""
    gcr_width: int = 16
    """GCR ResNet-18 base width (--cpu-scale's 16)"""
    vlm_model: Optional[str] = None
    """TOPReward's Qwen3-VL (local directory or cached Hugging Face id); without it the row is skipped"""
    robometer_url: Optional[str] = None
    """a running RoboMeter server (http://HOST:PORT); without it the row is skipped"""
    device: str = "cpu"
    """where the encoders and reward models run: cpu, cuda, auto"""
    threads: int = 1
    """torch CPU threads"""
    seed: int = 0
    """seed of GCR's training"""


class BenchmarkError(ValueError):
    """Bad input to the benchmark: one line that says what to do."""


# ---------------------------------------------------------------- metrics (numpy only)
def average_ranks(values):
    """Ranks 1..n of values [n], ties sharing the mean of the ranks they span (float64 [n])."""
    a = np.asarray(values, np.float64).ravel()
    order = np.argsort(a, kind="mergesort")
    s = a[order]
    starts = np.flatnonzero(np.r_[True, s[1:] != s[:-1]])
    counts = np.diff(np.r_[starts, len(a)])
    ranks = np.empty(len(a))
    ranks[order] = np.repeat(starts + (counts + 1) / 2.0, counts)  # first rank of a group is start + 1
    return ranks


def spearman(x, y):
    """Spearman's rho of two equally long sequences (Pearson correlation of their average ranks); nan when
    either is constant or shorter than 2 (no ordering to compare)."""
    x, y = np.asarray(x, np.float64).ravel(), np.asarray(y, np.float64).ravel()
    assert len(x) == len(y), (len(x), len(y))
    if len(x) < 2:
        return float("nan")
    rx, ry = average_ranks(x), average_ranks(y)
    rx, ry = rx - rx.mean(), ry - ry.mean()
    den = math.sqrt(float(rx @ rx) * float(ry @ ry))
    return float(rx @ ry / den) if den > 0 else float("nan")


def roc_auc(positives, negatives):
    """ROC AUC of scores: P(positive > negative) + P(tie) / 2 over all pairs (Mann-Whitney U / n_pos n_neg)."""
    pos, neg = np.asarray(positives, np.float64).ravel(), np.asarray(negatives, np.float64).ravel()
    if not len(pos) or not len(neg):
        return float("nan")
    ranks = average_ranks(np.concatenate([pos, neg]))
    u = ranks[: len(pos)].sum() - len(pos) * (len(pos) + 1) / 2.0
    return float(u / (len(pos) * len(neg)))


def trap_count(success_curves, failure_curves):
    """(traps, failure frames, threshold): failure frames scored strictly above the median of all success
    frames' scores."""
    threshold = float(np.median(np.concatenate([np.ravel(c) for c in success_curves])))
    fail = np.concatenate([np.ravel(c) for c in failure_curves])
    return int((fail > threshold).sum()), int(fail.size), threshold


def score_recipe(success_curves, failure_curves, policy_success_curves=()):
    """Metrics of one recipe from its Phi along each success and failure episode (lists of [T_i] arrays);
    auc_policy: the terminal AUC of the base policy's own successes against the same failures (nan if none)."""
    rhos = np.array([spearman(c, np.arange(len(c))) for c in success_curves])
    ok = np.isfinite(rhos)
    auc = roc_auc([c[-1] for c in success_curves], [c[-1] for c in failure_curves])
    auc_policy = roc_auc([c[-1] for c in policy_success_curves], [c[-1] for c in failure_curves])
    traps, frames, threshold = trap_count(success_curves, failure_curves)
    return dict(
        rho=float(rhos[ok].mean()) if ok.any() else float("nan"),
        rho_sd=float(rhos[ok].std()) if ok.any() else float("nan"),
        rho_undefined=int((~ok).sum()),
        auc=auc,
        auc_policy=auc_policy,
        policy_successes=len(policy_success_curves),
        traps=traps,
        failure_frames=frames,
        trap_fraction=traps / max(1, frames),
        threshold=threshold,
    )


class StateEncoder:
    """Camera frames [N, C, H, W, 3] uint8 -> flattened state features [N, F] (flatten_features), any encoder
    (hire_dice_rl.load_encoder; base_resnet: the base policy's own trunks, one per camera)."""

    def __init__(self, name, weights, policy, num_cameras, batch, device):
        self.name, self.batch, self.device = name, batch, device
        try:
            self.encoder = load_encoder(name, weights, base=policy).to(device)
        except EncoderWeightsError as e:
            raise BenchmarkError(str(e)) from None
        self.source = self.encoder.weights_source
        if hasattr(self.encoder, "per_camera"):
            first = self.encoder.per_camera[0]
            side = math.isqrt(first.num_patches)  # the trunk's square feature map
            tokens = f"{side}x{side} cells"
        else:
            first, tokens = self.encoder, f"{self.encoder.num_patches} patches"
        self.layout = f"{num_cameras} cameras x {tokens} x {first.embed_dim}"

    def __call__(self, rgb):
        amp = self.device.type == "cuda"
        return encode_states(self.encoder, torch.as_tensor(np.asarray(rgb)), self.batch, amp).cpu()


# ---------------------------------------------------------------- held-out data (made once)
class Progress:
    """Prints `label done/total | elapsed | ETA` lines (at most every `every` seconds, and at the end)."""

    def __init__(self, label, total, every=10.0):
        self.label, self.total, self.every = label, total, every
        self.start = self.last = time.time()

    def __call__(self, done, extra=""):
        now = time.time()
        if now - self.last < self.every and done < self.total:
            return
        self.last = now
        spent = now - self.start
        eta = spent / done * (self.total - done) if done else float("nan")
        print(
            f"{self.label} {done}/{self.total} | {spent:.0f} s | ETA {eta:.0f} s{' | ' + extra if extra else ''}",
            flush=True,
        )


def chunk_boundaries(length):
    """Frame indices t = 0, 8, 16, ... and the last frame of an episode of `length` recorded frames."""
    return np.unique(np.append(np.arange(0, length, backbone.CHUNK), length - 1))


def demo_names(path, num_demos=None):
    """The demos an RL script reads from a dataset: sorted, those in mask/train (if any), the first N."""
    import h5py

    with h5py.File(path, "r") as f:
        if "data" not in f or not len(f["data"]):
            raise BenchmarkError(f"{path}: no demos (not a collect_demos.py dataset)")
        names = sorted(f["data"].keys(), key=lambda n: int(n.split("_")[-1]))
        if "mask/train" in f:
            train = {x.decode() for x in f["mask/train"][:]}
            names = [n for n in names if n in train]
    if num_demos and num_demos > len(names):
        raise BenchmarkError(f"{path} has {len(names)} training demos, fewer than --num-demos {num_demos}")
    return names[:num_demos] if num_demos else names


def read_episodes(path, names, cameras):
    """Chunk-boundary frames of each demo: list of uint8 [T_i, C, H, W, 3]."""
    import h5py

    out = []
    with h5py.File(path, "r") as f:
        for n in names:
            obs = f["data"][n]["obs"]
            t = chunk_boundaries(len(obs[f"{cameras[0]}_image"]))
            out.append(np.stack([np.array(obs[f"{c}_image"][t]) for c in cameras], axis=1))
    return out


def make_successes(args, render, path):
    """Held-out scripted-expert demos at the base policy's render settings (collect_demos.py's `collect`)."""
    import collect_demos

    print(
        f"held-out successes: {args.successes} scripted demos of {args.task} (seeds {args.success_seed}+) -> {path}"
    )
    collect_demos.collect(
        collect_demos.Args(
            task=args.task,
            seed=args.success_seed,
            num_demos=args.successes,
            output=str(path),
            image_size=render["image_size"],
            cameras=tuple(render["cameras"]),
            fast_render=render["fast_render"],
            valid_fraction=0.0,
        )
    )


def make_rollouts(args, policy, render, path):
    """Base-policy rollouts until enough failures (or --max-rollouts): saved to `path` (npz, atomic)."""
    need = args.failures + args.neg_failures
    limit = args.max_rollouts or 5 * need
    n = min(args.num_envs, limit)
    envs = backbone.make_vector_env(
        args.task,
        args.rollout_seed,
        n,
        cameras=render["cameras"],
        image_size=render["image_size"],
        fast_render=render["fast_render"],
        chunk=backbone.CHUNK,
        policy_env=policy.env_side(),
    )
    gen = torch.Generator().manual_seed(args.rollout_seed)
    episodes, started = [], 0  # (seed, success, frames [T, C, H, W, 3])
    progress = Progress(f"rollouts of the base policy (until {need} failures, at most {limit})", need)

    def failures():
        return sum(not e[1] for e in episodes)

    def next_seed():
        nonlocal started
        in_flight = sum(c is not None for c in current)
        if started >= limit or failures() + in_flight >= need:
            return None
        started += 1
        return args.rollout_seed + started - 1

    current = [None] * n
    for i in range(n):
        current[i] = next_seed()
    try:
        obs, _ = envs.reset(seed=[0 if c is None else c for c in current])
        frames = [[np.array(obs["rgb"][i])] for i in range(n)]
        while any(c is not None for c in current):
            z = torch.randn((n, backbone.CHUNK, backbone.ACTION_DIM), generator=gen)
            chunks = policy.act(obs["rgb"], obs["proprio"], z)
            obs, _, terminated, truncated, _ = envs.step(chunks)
            obs = {k: np.array(v) for k, v in obs.items()}
            done = np.zeros(n, bool)
            for i in range(n):
                if current[i] is None:
                    continue
                frames[i].append(np.array(obs["rgb"][i]))
                if terminated[i] or truncated[i]:
                    episodes.append((current[i], bool(terminated[i]), np.stack(frames[i])))
                    wins = sum(e[1] for e in episodes)
                    progress(min(failures(), need), f"{len(episodes)} episodes, {wins} successes")
                    current[i] = None
            for i in range(n):  # refill after every finished episode is counted (next_seed sees them all)
                if current[i] is None and (terminated[i] or truncated[i]):
                    current[i] = next_seed()
                    done[i] = current[i] is not None
            if done.any():
                fresh, _ = envs.reset(
                    seed=[0 if c is None else c for c in current], options={"reset_mask": done}
                )
                for k in obs:
                    obs[k][done] = fresh[k][done]
                for i in np.flatnonzero(done):
                    frames[i] = [np.array(obs["rgb"][i])]
    finally:
        envs.close(timeout=backbone.CLOSE_TIMEOUT)
    episodes.sort(key=lambda e: e[0])
    lengths = np.array([len(e[2]) for e in episodes])
    backbone.write_atomic(
        path,
        lambda f: np.savez_compressed(
            f,
            rgb=np.concatenate([e[2] for e in episodes]),
            lengths=lengths,
            seeds=np.array([e[0] for e in episodes]),
            success=np.array([e[1] for e in episodes]),
            cameras=np.array(render["cameras"]),
        ),
    )
    print(
        f"wrote {path}: {len(episodes)} rollouts, {sum(e[1] for e in episodes)} successes, {failures()} failures"
    )


def read_rollouts(path):
    """(seeds, success flags, list of frames [T_i, C, H, W, 3]) of rollouts.npz."""
    with np.load(path) as z:
        rgb, lengths = z["rgb"], z["lengths"]
        seeds, success = z["seeds"], z["success"]
    bounds = np.r_[0, np.cumsum(lengths)]
    return seeds, success, [rgb[bounds[i] : bounds[i + 1]] for i in range(len(lengths))]


# ---------------------------------------------------------------- recipes
def hire_defaults(task):
    """The paper's HiRE constants for `task` (hire_dice_rl.py's Args with its task DEFAULTS filled)."""
    import hire_dice_rl

    a = hire_dice_rl.fill_task_defaults(hire_dice_rl.Args(task=task))
    return dict(
        kappa_pos=a.kappa_pos,
        contrast_weight=a.contrast_weight,
        kappa_neg=a.kappa_neg,
        pos_online_weight=a.pos_online_weight,
        stride=a.pos_offline_stride,
        max_refs=a.pos_offline_max,
        neg_capacity=a.neg_capacity,
        pos_online_capacity=a.pos_online_capacity,
    )


def offline_reference_frames(path, names, cameras, stride, max_refs):
    """B+_off frames (every stride-th demo frame, first and last included) and g* (first demo's last frame)."""
    import h5py

    with h5py.File(path, "r") as f:
        lengths = [len(f["data"][n]["actions"]) for n in names]
        pairs = offline_frame_indices(lengths, stride, max_refs) + [(0, lengths[0] - 1)]
        rgb = np.stack(
            [np.stack([f["data"][names[d]]["obs"][f"{c}_image"][t] for c in cameras]) for d, t in pairs]
        )
    return rgb[:-1], rgb[-1:]


def encode_all(encode, episodes, label, batch=64):
    """Encode a list of episodes [T_i, C, H, W, 3] with progress lines -> list of features [T_i, F]."""
    total, done, out = sum(len(e) for e in episodes), 0, []
    progress = Progress(f"encoding {label} frames", total)
    for e in episodes:
        parts = []
        for i in range(0, len(e), batch):
            parts.append(encode(e[i : i + batch]))
            done += min(batch, len(e) - i)
            progress(done)
        out.append(torch.cat(parts))
    return out


def hire_curves(args, encode, ref_rgb, goal_rgb, neg_rgb, episodes, num_cameras, modes):
    """Phi of every HiRE mode along every episode: {mode: [curve [T_i]]}."""
    hp = hire_defaults(args.task)
    offline = encode_all(encode, [ref_rgb], "B+_off reference")[0]
    goal = encode(goal_rgb)[0]
    pos = PositiveBuffer(offline, hp["pos_online_capacity"])
    neg = FeatureFIFO(hp["neg_capacity"], offline.shape[1])
    if len(neg_rgb):
        neg.add(encode(neg_rgb))  # the last frame of each of the N failures B- has seen (Eq. 5's B-)
    feats = encode_all(encode, episodes, "evaluated episode")
    out, done, bar = {}, 0, Progress("Phi of the HiRE modes (episodes)", len(modes) * len(feats))
    for mode in modes:
        potential = HirePotential(
            pos,
            neg,
            kappa_pos=hp["kappa_pos"],
            contrast_weight=hp["contrast_weight"],
            kappa_neg=hp["kappa_neg"],
            pos_online_weight=hp["pos_online_weight"],
            reward_mode="hire" if mode == "hire" else mode,
            ref_samples=0,
            num_cameras=num_cameras,
            goal=goal,
            seed=args.seed,
        )
        out[mode] = []
        for x in feats:
            out[mode].append(potential(x).numpy().astype(np.float64))
            done += 1
            bar(done, mode)
    info = dict(offline=len(offline), neg=len(neg), **hp)
    return out, info


def gcr_curves(args, dataset, names, camera, episodes, device):
    """GCR's Phi(s; g) after offline pretraining, averaged over its demos' goal frames: [curve [T_i]]."""
    import gcr_dice_rl as gcr

    torch.manual_seed(args.seed)
    demos = gcr.demo_frames(dataset, names, camera)
    model = gcr.ResNetEncoder(18, layout="torchvision", width=args.gcr_width)
    reward = gcr.GCRReward(
        model, demos, lr=1e-4, batch_size=args.gcr_batch_size, seed=args.seed, device=device
    )  # lr 1e-4: the recipe's from-scratch rate (VIP's)
    progress = Progress(
        f"GCR pretraining ({len(demos)} demos, ResNet-18 width {args.gcr_width})", args.gcr_pretrain_steps
    )
    losses = {}
    for step in range(1, args.gcr_pretrain_steps + 1):
        losses = reward.pretrain(1)
        progress(step, f"loss {losses['loss']:.4f}")
    goals = np.stack([d[-1] for d in demos])
    (e_g,) = reward._embed_snapshot(goals)
    curves = []
    for e in episodes:
        (e_s,) = reward._embed_snapshot(e[:, 0])  # the base camera, as the recipe
        phi = (F.cosine_similarity(e_s[:, None], e_g[None], dim=-1) + 1) / 2  # [T, goals]
        curves.append(phi.mean(dim=1).cpu().numpy().astype(np.float64))
    return curves, dict(steps=args.gcr_pretrain_steps, final_loss=losses.get("loss", float("nan")))


def topreward_curves(args, episodes, device):
    """TOPReward's l = log p(True | base-camera video so far, instruction) at every chunk boundary."""
    import topreward_dice_rl as tr

    model, tokenizer, path = tr.load_vlm(args.vlm_model, device)
    layout = tr.video_layout(path, model.config.vision_config, 224, 2.0)
    scorer = tr.TopRewardScorer(model, tokenizer, layout, tr.TASK_INSTRUCTIONS[args.task])
    progress, done, out = Progress("TOPReward prefixes", sum(len(e) for e in episodes)), 0, []
    for e in episodes:
        frames = e[:, 0]
        out.append(scorer.score([frames[: k + 1] for k in range(len(frames))]).astype(np.float64))
        done += len(frames)
        progress(done)
    return out


def robometer_curves(args, episodes):
    """RoboMeter's progress of the last frame of the episode so far, at every chunk boundary."""
    import robometer_dice_rl as rm

    client = rm.RoboMeterClient(args.robometer_url)
    client.health()
    task = rm.TASK_INSTRUCTIONS[args.task]
    progress, done, out = Progress("RoboMeter prefixes", sum(len(e) for e in episodes)), 0, []
    for j, e in enumerate(episodes):
        frames = e[:, 0]
        samples = [
            (frames[: k + 1][rm.query_indices(k + 1, 16)], task, f"rq_{j}_{k}") for k in range(len(frames))
        ]
        replies = client.progress(samples)
        out.append(np.array([np.nan if r is None else r[0][-1] for r in replies], np.float64))
        done += len(frames)
        progress(done)
    return out


# ---------------------------------------------------------------- output
COLUMNS = (
    "recipe",
    "encoder",
    "rho",
    "rho_sd",
    "rho_undefined",
    "auc",
    "auc_policy",
    "policy_successes",
    "traps",
    "failure_frames",
    "trap_fraction",
)


def markdown_table(rows, header):
    columns = (
        "recipe",
        "encoder",
        "Spearman rho (mean ± sd over demo successes)",
        "terminal AUC, demos vs failures",
        "terminal AUC, policy successes vs failures",
        "traps (failure frames > median demo frame)",
    )
    lines = [header, "", "| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    for r in rows:
        rho = f"{r['rho']:.3f} ± {r['rho_sd']:.3f}" + (
            f" ({r['rho_undefined']} constant)" if r["rho_undefined"] else ""
        )
        policy = f"{r['auc_policy']:.3f} ({r['policy_successes']})" if r["policy_successes"] else "– (none)"
        lines.append(
            f"| {r['recipe']} | {r['encoder']} | {rho} | {r['auc']:.3f} | {policy} | "
            f"{r['traps']} / {r['failure_frames']} ({r['trap_fraction']:.2f}) |"
        )
    return "\n".join(lines) + "\n"


KIND_STYLE = {
    "demo": ("tab:blue", "success (held-out scripted demo)"),
    "failure": ("tab:red", "failure (base-policy rollout)"),
    "policy": ("tab:green", "success (base-policy rollout)"),
}


def plot_curves(path, curves, kinds, title):
    """One panel per recipe: Phi along each episode against its chunk index, coloured by episode kind."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D

    names = list(curves)
    cols = min(3, len(names))
    rows = math.ceil(len(names) / cols)
    fig = Figure(figsize=(4.6 * cols, 3.4 * rows + 0.6))
    FigureCanvasAgg(fig)
    order = sorted(range(len(kinds)), key=lambda i: ["failure", "policy", "demo"].index(kinds[i]))
    for k, name in enumerate(names):
        ax = fig.add_subplot(rows, cols, k + 1)
        for i in order:  # failures first, so the fewer successes stay visible on top
            c = curves[name][i]
            ax.plot(np.arange(len(c)), c, color=KIND_STYLE[kinds[i]][0], alpha=0.55, lw=1.2)
        demos = [c for c, kind in zip(curves[name], kinds) if kind == "demo"]
        ax.axhline(np.median(np.concatenate(demos)), color="k", ls="--", lw=0.9)
        ax.set_title(name, fontsize=10)
        ax.set_xlabel("chunk boundary (8 env steps)")
        ax.set_ylabel("potential Phi")
        ax.grid(alpha=0.3)
    handles = [
        Line2D([], [], color=KIND_STYLE[k][0], label=KIND_STYLE[k][1]) for k in KIND_STYLE if k in kinds
    ]
    handles.append(Line2D([], [], color="k", ls="--", label="median demo frame (trap threshold)"))
    fig.legend(handles=handles, loc="lower center", ncol=len(handles), fontsize=9, frameon=False)
    fig.suptitle(title, fontsize=11)
    fig.tight_layout(rect=(0, 0.06, 1, 0.95))
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=72)
    backbone.write_atomic(path, lambda f: f.write(buf.getvalue()))


# ---------------------------------------------------------------- main
def check_args(args):
    problems = []
    for name in (
        "successes",
        "failures",
        "num_envs",
        "encoder_batch",
        "gcr_batch_size",
        "gcr_width",
        "threads",
    ):
        if getattr(args, name) < 1:
            problems.append(f"--{name.replace('_', '-')} must be >= 1")
    for name in ("neg_failures", "gcr_pretrain_steps"):
        if getattr(args, name) < 0:
            problems.append(f"--{name.replace('_', '-')} must be >= 0")
    unknown = [r for r in args.recipes if r not in RECIPES]
    if unknown:
        problems.append(f"--recipes {' '.join(unknown)}: choose from {', '.join(RECIPES)}")
    if args.task not in backbone.TASKS:
        problems.append(f"--task {args.task}: choose one of {', '.join(backbone.TASKS)}")
    if args.encoder_weights is not None and not Path(args.encoder_weights).expanduser().exists():
        problems.append(f"--encoder-weights {args.encoder_weights}: no such folder (a transformers model)")
    if problems:
        raise BenchmarkError("; ".join(problems))


def run(args):
    """The whole benchmark; returns (rows, curves, success flags, output directory)."""
    check_args(args)
    torch.set_num_threads(args.threads)
    device = backbone.resolve_device(args.device)
    policy_path = Path(args.base_policy or f"checkpoints/{args.task}_diffusion_bc.pt")
    if not policy_path.is_file():
        raise BenchmarkError(
            f"no base policy at {policy_path}: train one with bc_pretrain.py --task {args.task} or pass --base-policy"
        )
    policy, ckpt = backbone.load_base_policy(str(policy_path), task=args.task)
    meta = ckpt["meta"]
    render = meta["render"]
    cameras = list(render["cameras"])
    dataset = Path(args.dataset or meta["dataset"])
    if not dataset.is_file():
        raise BenchmarkError(f"no dataset at {dataset}: pass --dataset (the base policy's demos)")
    names = demo_names(dataset, args.num_demos or meta.get("num_demos"))
    data_dir = Path(args.data_dir or f"data/reward_quality/{args.task}")
    out_dir = Path(args.output_dir or f"runs/reward_quality/{args.task}__{args.encoder}")
    data_dir.mkdir(parents=True, exist_ok=True)
    out_dir.mkdir(parents=True, exist_ok=True)

    # held-out episodes, made once
    succ_path, roll_path = data_dir / "successes.hdf5", data_dir / "rollouts.npz"
    if succ_path.is_file():
        print(f"reusing {succ_path}")
    else:
        make_successes(args, render, succ_path)
    if roll_path.is_file():
        print(f"reusing {roll_path}")
    else:
        make_rollouts(args, policy, render, roll_path)
    if Path(dataset).resolve() == succ_path.resolve():
        raise BenchmarkError(
            "--dataset is the held-out success file: the references must come from other demos"
        )
    succ_names = demo_names(succ_path)[: args.successes]
    successes = read_episodes(succ_path, succ_names, cameras)
    seeds, flags, rollouts = read_rollouts(roll_path)
    failed = [r for r, ok in zip(rollouts, flags) if not ok]
    if failed and successes[0].shape[1:] != failed[0].shape[1:]:
        raise BenchmarkError(
            f"{succ_path} and {roll_path} hold frames of different sizes: delete {data_dir} to remake"
        )
    neg_eps, failures = failed[: args.neg_failures], failed[args.neg_failures :][: args.failures]
    if len(failures) < 2 or len(successes) < 2:
        raise BenchmarkError(
            f"{len(successes)} held-out successes and {len(failures)} failures to evaluate (need >= 2 each; "
            f"{roll_path} has {len(failed)} failures of {len(rollouts)} rollouts): raise --max-rollouts or delete {data_dir}"
        )
    policy_wins = [r for r, ok in zip(rollouts, flags) if ok][: args.successes]
    episodes = successes + failures + policy_wins
    kinds = ["demo"] * len(successes) + ["failure"] * len(failures) + ["policy"] * len(policy_wins)

    def score(c):  # the curves of one recipe, in the order of `episodes`
        s, f = len(successes), len(successes) + len(failures)
        return score_recipe(c[:s], c[s:f], c[f:])

    print(
        f"evaluating {len(successes)} held-out successes and {len(failures)} failures of the base policy "
        f"({len(neg_eps)} more failures feed B-) and {len(policy_wins)} successes of the base policy; "
        f"references: {len(names)} demos of {dataset}"
    )

    curves, rows, notes = {}, [], {}
    hire_modes = [m for m in ("hire", "positive-only", "raw-similarity") if m in args.recipes]
    if hire_modes:
        encode = StateEncoder(
            args.encoder, args.encoder_weights, policy, len(cameras), args.encoder_batch, device
        )
        print(f"encoder {args.encoder}: {encode.layout}; weights: {encode.source}")
        ref_rgb, goal_rgb = offline_reference_frames(
            dataset, names, cameras, hire_defaults(args.task)["stride"], hire_defaults(args.task)["max_refs"]
        )
        neg_rgb = (
            np.stack([e[-1] for e in neg_eps]) if neg_eps else np.zeros((0, *episodes[0].shape[1:]), np.uint8)
        )
        hc, info = hire_curves(args, encode, ref_rgb, goal_rgb, neg_rgb, episodes, len(cameras), hire_modes)
        notes["hire"] = info
        label = {
            "hire": f"hire (B- {info['neg']} failures)",
            "positive-only": "positive-only",
            "raw-similarity": "raw-similarity",
        }
        for m in hire_modes:
            curves[label[m]] = hc[m]
            rows.append(
                dict(
                    recipe=label[m],
                    encoder=args.encoder,
                    **score(hc[m]),
                )
            )
    if "gcr" in args.recipes:
        gc, info = gcr_curves(args, dataset, names, cameras[0], episodes, device)
        notes["gcr"] = info
        curves["gcr"] = gc
        enc = f"own ResNet-18 w{args.gcr_width}, {args.gcr_pretrain_steps} steps"
        rows.append(dict(recipe="gcr", encoder=enc, **score(gc)))
    for recipe, flag_value, fn, flag in (
        ("topreward", args.vlm_model, lambda: topreward_curves(args, episodes, device), "--vlm-model"),
        ("robometer", args.robometer_url, lambda: robometer_curves(args, episodes), "--robometer-url"),
    ):
        if recipe not in args.recipes:
            continue
        if not flag_value:
            print(f"skipping {recipe}: no {flag} given")
            continue
        c = fn()
        curves[recipe] = c
        rows.append(dict(recipe=recipe, encoder=flag_value, **score(c)))

    header = (
        f"reward quality on {args.task}: {len(successes)} held-out scripted successes, {len(failures)} failed rollouts "
        f"of {policy_path} ({render['image_size']} px, {'+'.join(cameras)}); B+_off: {len(names)} demos of {dataset}"
    )
    if args.encoder == "base_resnet":
        header += "; base_resnet = the base policy's own BC-trained ResNet, NOT a foundation model"
    elif args.encoder == "pixel_patches":
        header += "; pixel_patches = raw pixel patches, NOT DINOv2"
    table = markdown_table(rows, header)
    print(table)
    backbone.write_atomic(out_dir / "table.md", lambda f: f.write(table.encode()))
    text = io.StringIO()
    w = csv.DictWriter(text, fieldnames=[*COLUMNS, "threshold"], extrasaction="ignore")
    w.writeheader()
    w.writerows(rows)
    backbone.write_atomic(out_dir / "table.csv", lambda f: f.write(text.getvalue().encode()))
    if curves:
        plot_curves(out_dir / "curves.png", curves, kinds, header.split(";")[0])
        arrays = {f"{name}/{i}": c for name, cs in curves.items() for i, c in enumerate(cs)}
        backbone.write_atomic(out_dir / "curves.npz", lambda f: np.savez(f, kinds=np.array(kinds), **arrays))
    info = dict(
        args=dataclasses.asdict(args),
        notes=notes,
        rows=rows,
        base_policy=str(policy_path),
        dataset=str(dataset),
    )
    backbone.write_atomic(
        out_dir / "info.json", lambda f: f.write(json.dumps(info, indent=1, default=str).encode())
    )
    print(f"wrote {out_dir}/table.md, table.csv, curves.png, info.json")
    return rows, curves, kinds, out_dir


def main(argv=None):
    args = tyro.cli(Args, args=argv)
    try:
        run(args)
    except (BenchmarkError, backbone.CheckpointError, backbone.DatasetError, ValueError, OSError) as e:
        print(f"error: {str(e).splitlines()[0] if str(e) else type(e).__name__}", file=sys.stderr)
        sys.exit(1)


if __name__ == "__main__":
    os.environ.setdefault("MUJOCO_GL", "egl")
    main()
