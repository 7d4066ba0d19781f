"""Eval success rate vs environment steps from the RL scripts' TensorBoard logs, as a PNG.

    python plot_curves.py --runs sparse=runs/lift__sparse_dice_rl__1__* hire=runs/lift__hire_dice_rl__1__* \
        --output docs/lift_cpu_scale.png

Each `label=DIR[,DIR...]` is one curve: the mean over its runs of `charts/success_rate` (the base policy's
`charts/base_success_rate` is the point at step 0), each run's own points faint. Drawn with Pillow (a
robosuite dependency), so no plotting package is needed. Also prints the numbers it plots.
"""

import glob
import sys
from dataclasses import dataclass

import numpy as np
import tyro
from PIL import Image, ImageDraw

COLOURS = [(31, 119, 180), (214, 39, 40), (44, 160, 44), (148, 103, 189)]


@dataclass
class Args:
    runs: tuple[str, ...]
    """curves as label=DIR[,DIR...] (shell globs allowed inside DIR)"""
    output: str = "curves.png"
    """PNG path"""
    title: str = "eval success rate vs env steps"
    """title above the plot"""


def read_curve(run_dir):
    """[(env_steps, success_rate)] of one run: the base policy at step 0, then every evaluation."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(run_dir, size_guidance={"scalars": 0})
    acc.Reload()
    tags = acc.Tags()["scalars"]
    points = (
        [(0, e.value) for e in acc.Scalars("charts/base_success_rate")]
        if "charts/base_success_rate" in tags
        else []
    )
    if "charts/success_rate" in tags:
        points += [(e.step, e.value) for e in acc.Scalars("charts/success_rate")]
    if not points:
        sys.exit(f"error: {run_dir} has no charts/success_rate (is it a run directory of an RL script?)")
    return points


def main(args):
    curves = []
    for spec in args.runs:
        label, _, dirs = spec.partition("=")
        paths = sorted(p for d in dirs.split(",") for p in glob.glob(d))
        if not paths:
            sys.exit(f"error: no run directory matches {dirs!r}")
        runs = [read_curve(p) for p in paths]
        steps = sorted({s for run in runs for s, _ in run})
        mean = [np.mean([np.interp(s, *zip(*run)) for run in runs]) for s in steps]
        curves.append((label, runs, steps, mean))
        print(f"{label} ({len(runs)} runs): " + ", ".join(f"{s}: {m:.2f}" for s, m in zip(steps, mean)))
        for path, run in zip(paths, runs):
            print(f"  {path}: " + ", ".join(f"{s}: {v:.2f}" for s, v in run))
    w, h, pad = 720, 420, 60
    img = Image.new("RGB", (w, h), "white")
    d = ImageDraw.Draw(img)
    x_max = max(max(c[2]) for c in curves) or 1
    px = lambda s: pad + (w - 2 * pad) * s / x_max  # noqa: E731
    py = lambda v: h - pad - (h - 2 * pad) * v  # noqa: E731
    d.rectangle([pad, pad, w - pad, h - pad], outline="black")
    for v in np.linspace(0, 1, 6):
        d.line([pad - 4, py(v), pad, py(v)], fill="black")
        d.text((pad - 34, py(v) - 6), f"{v:.1f}", fill="black")
    for s in np.linspace(0, x_max, 5):
        d.line([px(s), h - pad, px(s), h - pad + 4], fill="black")
        d.text((px(s) - 14, h - pad + 8), f"{s / 1000:.0f}k", fill="black")
    d.text((w / 2 - 40, h - 24), "env steps", fill="black")
    d.text((pad, 20), args.title, fill="black")
    for i, (label, runs, steps, mean) in enumerate(curves):
        colour = COLOURS[i % len(COLOURS)]
        faint = tuple(int(c + (255 - c) * 0.6) for c in colour)
        for run in runs:
            d.line([(px(s), py(v)) for s, v in run], fill=faint, width=1)
        d.line([(px(s), py(v)) for s, v in zip(steps, mean)], fill=colour, width=3)
        d.text((w - pad - 150, pad + 10 + 16 * i), f"{label} ({len(runs)} runs)", fill=colour)
    img.save(args.output)
    print(f"wrote {args.output}")


if __name__ == "__main__":
    main(tyro.cli(Args))
