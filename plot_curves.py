"""Eval success rate vs environment steps from the RL scripts' TensorBoard logs, as a PNG (matplotlib).

    python plot_curves.py --runs sparse=runs/lift__sparse_dice_rl__1__* hire=runs/lift__hire_dice_rl__1__* \
        --output docs/lift_cpu_scale.png

Each `label=DIR[,DIR...]` is one curve: the mean over its runs of `charts/success_rate` (the base policy's
`charts/base_success_rate` is the point at step 0), each run's own points faint. A run directory that has
logged no evaluation yet is named in one line and left out. Also prints the numbers it plots. For a whole
sweep (tasks x recipes x seeds, with a table) use `python sweep.py --report`.
"""

import glob
import sys
from dataclasses import dataclass

import tyro

import report


@dataclass
class Args:
    runs: tuple[str, ...]
    """curves as label=DIR[,DIR...] (shell globs allowed inside DIR)"""
    output: str = "curves.png"
    """PNG path"""
    title: str = "Eval success rate vs env steps"
    """title above the plot"""


def read_curve(run_dir):
    """[(env_steps, success_rate)] of one run: the base policy at step 0, then every evaluation; [] if none."""
    return report.read_curve(run_dir)


def main(args):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import FuncFormatter, MaxNLocator

    curves = []
    for spec in args.runs:
        label, sep, dirs = spec.partition("=")
        if not sep or not dirs:
            sys.exit(f"error: --runs {spec!r}: give LABEL=DIR[,DIR...]")
        paths = sorted(p for d in dirs.split(",") for p in glob.glob(d))
        if not paths:
            sys.exit(f"error: no run directory matches {dirs!r}")
        runs = []
        for path in paths:
            run = read_curve(path)
            if run:
                runs.append((path, run))
            else:
                print(f"{path}: no {report.SUCCESS_TAG} yet (no evaluation logged), left out")
        if not runs:
            sys.exit(f"error: {label}: no run in {dirs!r} has logged {report.SUCCESS_TAG} yet")
        steps, mean, _, _ = report.mean_curve({i: run for i, (_, run) in enumerate(runs)})
        curves.append((label, runs, steps, mean))
        print(f"{label} ({len(runs)} runs): " + ", ".join(f"{s}: {m:.2f}" for s, m in zip(steps, mean)))
        for path, run in runs:
            print(f"  {path}: " + ", ".join(f"{s}: {v:.2f}" for s, v in run))
    fig, ax = plt.subplots(figsize=(7.2, 4.2))
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, (label, runs, steps, mean) in enumerate(curves):
        c = colours[i % len(colours)]
        for _, run in runs:
            ax.plot(*zip(*run), color=c, alpha=0.3, lw=1)
        ax.plot(steps, mean, color=c, lw=2.5, marker="o", ms=3, label=f"{label} ({len(runs)} runs)")
    ax.set_xlabel("environment steps")
    ax.set_ylabel("eval success rate")
    ax.set_ylim(-0.02, 1.02)
    ax.grid(alpha=0.3)
    ax.xaxis.set_major_locator(MaxNLocator(nbins=6, steps=[1, 2, 2.5, 5, 10]))
    ax.xaxis.set_major_formatter(FuncFormatter(report.steps_label))
    ax.set_title(args.title)
    ax.legend(loc="upper left")
    fig.tight_layout()
    with report.atomic(args.output) as tmp:  # a stopped run never leaves half a figure
        fig.savefig(tmp, dpi=150)
    plt.close(fig)
    print(f"wrote {args.output}")


if __name__ == "__main__":
    main(tyro.cli(Args))
