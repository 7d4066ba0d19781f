"""Results of a sweep (sweep.py): success at fixed env-step marks, and the paper-style figure.

    python report.py --root runs/sweep                      # = python sweep.py --report
    python report.py --root runs/sweep --marks 5000 10000 20000
    python report.py --root runs/sweep --metric A_on_B         # a stage: fraction of episodes reaching it
    python report.py --root runs/sweep --at evaluations        # the evaluations themselves, no interpolation

Reads every run directory `ROOT/{task}__{recipe}__{seed}` (its TensorBoard events: `charts/success_rate`
at each evaluation, `charts/base_success_rate` at step 0) and writes
- ROOT/report.md and ROOT/report.csv: per task and recipe, at each env-step mark, the mean success over
  seeds, its 95 % bootstrap interval over seeds and every seed's value;
- ROOT/success.png: success vs env steps, one panel per task, one line per recipe (mean over seeds) with
  the spread over seeds shaded (mean +- one standard deviation, clipped to [0, 1]).

A run's success at a mark is linearly interpolated between its two evaluations around the mark (evaluations
fall every N iterations, whose env steps vary with episode ends); a mark past a run's last evaluation has
no value for that run (never extrapolated), and the run is left out of that mark's mean. The bootstrap
resamples seeds with replacement: exactly (all n^n resamples) up to 6 seeds, else 20,000 draws with a
fixed seed; the interval is the 2.5 and 97.5 percentiles (numpy's linear interpolation) of the resampled
means. With 3 seeds it is coarse: the smallest and largest means of 27 resamples bound it.

`--at evaluations` tabulates the evaluations themselves instead of marks: row k is every seed's k-th
evaluation (k = 0 the base policy; the RL scripts evaluate every `--eval-every` iterations, so the k-th
evaluation is the same iteration in every run of a sweep), its values exactly as logged, and its env-step
column the mean over those seeds of where each evaluated (they differ a little with episode ends). A run
with fewer evaluations is left out of the later rows.

`--metric STAGE` reports a sub-goal instead of success (the fraction of evaluation episodes in which the
stage held at some step; the RL scripts log `stages/STAGE` and `stages_base/STAGE`, stack_three's are
grasp_A, A_on_B, grasp_C) into ROOT/report_STAGE.md, .csv and ROOT/STAGE.png.
"""

import contextlib
import csv
import itertools
import logging
import math
import os
import re
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import tyro

SUCCESS_TAG = "charts/success_rate"
BASE_TAG = "charts/base_success_rate"
RUN_NAME = re.compile(r"^(?P<task>.+)__(?P<recipe>[^_].*?)__(?P<seed>\d+)$")
LABELS = {"sparse": "sparse", "hire": "HiRE", "gcr": "GCR"}


@dataclass
class Args:
    root: str = "runs/sweep"
    """the sweep's directory (one subdirectory per run: TASK__RECIPE__SEED)"""
    marks: tuple[int, ...] = ()
    """env-step marks of the table (default: 0 and the quarters of the shortest run, rounded down)"""
    output: str = ""
    """prefix of the outputs (default: ROOT/report -> report.md, report.csv; ROOT/success.png)"""
    metric: str = "success"
    """success, or a stage the runs log (stages/NAME, e.g. stack_three's A_on_B)"""
    at: str = "marks"
    """marks (values at env-step marks, interpolated) or evaluations (each evaluation as logged, aligned by number)"""


class ReportError(ValueError):
    """Nothing to report: the message says where it looked."""


@contextlib.contextmanager
def atomic(path):
    """Yields a temporary name beside `path`, renamed onto it on success and removed on failure, so a
    stopped report never leaves a half-written table or figure over the last good one."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}{path.suffix}")
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def metric_tags(metric):
    """(tag of the evaluations, tag of the base policy's evaluation at step 0) of a metric."""
    if metric == "success":
        return SUCCESS_TAG, BASE_TAG
    return f"stages/{metric}", f"stages_base/{metric}"


def read_curve(run_dir, metric="success"):
    """[(env_steps, value)] of one run directory: the base policy at 0, then every evaluation, sorted."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    # A resumed run starts a new event file; TensorBoard then drops the old file's points past the resume
    # step (the iterations redone after the checkpoint) and warns about "a TensorFlow restart" for each. That
    # drop is what we want, so its warning is not shown.
    logging.getLogger("tensorboard").setLevel(logging.ERROR)
    acc = EventAccumulator(str(run_dir), size_guidance={"scalars": 0})
    acc.Reload()
    tags = acc.Tags()["scalars"]
    tag, base_tag = metric_tags(metric)
    points = {}
    if base_tag in tags:
        points.update({0: e.value for e in acc.Scalars(base_tag)})
    if tag in tags:
        points.update({e.step: e.value for e in acc.Scalars(tag)})  # a resumed run's purge keeps one
    return sorted(points.items())


def value_at(curve, mark):
    """The run's success at env step `mark`, interpolated between evaluations; NaN past its last one."""
    if not curve or mark > curve[-1][0] or mark < curve[0][0]:
        return math.nan
    steps, values = zip(*curve)
    return float(np.interp(mark, steps, values))


def bootstrap_interval(values, level=0.95, draws=20_000, seed=0):
    """Percentile bootstrap interval of the mean over seeds (exact enumeration up to 6 seeds)."""
    v = np.asarray(values, float)
    if len(v) == 0:
        return math.nan, math.nan
    if len(v) <= 6:
        means = np.array([np.mean(c) for c in itertools.product(v, repeat=len(v))])
    else:
        means = np.random.default_rng(seed).choice(v, (draws, len(v))).mean(1)
    tail = 100 * (1 - level) / 2
    return float(np.percentile(means, tail)), float(np.percentile(means, 100 - tail))


def find_runs(root, metric="success"):
    """{(task, recipe): {seed: curve}} of the run directories under root; runs without a curve are named."""
    root = Path(root)
    if not root.is_dir():
        raise ReportError(f"no sweep at {root}: run sweep.py first (or give --root)")
    runs, empty = {}, []
    for d in sorted(p for p in root.iterdir() if p.is_dir()):
        m = RUN_NAME.match(d.name)
        if not m:
            continue
        curve = read_curve(d, metric)
        if not curve:
            empty.append(d.name)
            continue
        runs.setdefault((m["task"], m["recipe"]), {})[int(m["seed"])] = curve
    tag = metric_tags(metric)[0]
    for name in empty:
        print(f"{name}: no {tag} yet (no evaluation logged), left out")
    if not runs:
        raise ReportError(f"no run under {root} has logged {tag} yet")
    return runs


def nice_floor(x):
    """x rounded down to two significant digits (9571 -> 9500), so marks read well."""
    if x <= 0:
        return 0
    scale = 10 ** max(0, int(math.floor(math.log10(x))) - 1)
    return int(x // scale * scale)


def default_marks(runs):
    horizon = min(curve[-1][0] for seeds in runs.values() for curve in seeds.values())
    return sorted({nice_floor(horizon * f) for f in (0, 0.25, 0.5, 0.75, 1.0)})


def table(runs, marks):
    """Rows (task, recipe, mark, n, mean, low, high, {seed: value}) for every task, recipe and mark."""
    rows = []
    for (task, recipe), seeds in sorted(runs.items()):
        for mark in marks:
            per_seed = {s: value_at(c, mark) for s, c in sorted(seeds.items())}
            have = [v for v in per_seed.values() if not math.isnan(v)]
            mean = float(np.mean(have)) if have else math.nan
            low, high = bootstrap_interval(have)
            rows.append((task, recipe, mark, len(have), mean, low, high, per_seed, None))
    return rows


def table_at_evaluations(runs):
    """Rows as table()'s, one per evaluation number k: every seed's k-th evaluation exactly, mean env steps."""
    rows = []
    for (task, recipe), seeds in sorted(runs.items()):
        for k in range(max(len(c) for c in seeds.values())):
            have = {s: c[k] for s, c in sorted(seeds.items()) if k < len(c)}
            per_seed = {s: have[s][1] if s in have else math.nan for s in sorted(seeds)}
            values = [v for _, v in have.values()]
            steps = int(round(np.mean([step for step, _ in have.values()])))
            low, high = bootstrap_interval(values)
            rows.append((task, recipe, steps, len(values), float(np.mean(values)), low, high, per_seed, k))
    return rows


def steps_label(x, _pos=None):
    """10k, 1.5k, 2M: readable env-step ticks (never `0k 0k 1k` for small ranges)."""
    for scale, suffix in ((1e6, "M"), (1e3, "k")):
        if abs(x) >= scale:
            return f"{x / scale:.4g}{suffix}"
    return f"{x:.4g}"


def fmt(v):
    return "—" if math.isnan(v) else f"{v:.2f}"


def write_markdown(rows, path, metric="success"):
    what = "success" if metric == "success" else f"{metric} reached"
    by_evaluation = any(row[8] is not None for row in rows)
    head = "evaluation | env steps (mean over seeds)" if by_evaluation else "env steps"
    lines = [
        f"| task | recipe | {head} | seeds | mean {what} | 95 % bootstrap interval | per seed |",
        "|---|---|---|---|---|---|---|" + ("---|" if by_evaluation else ""),
    ]
    for task, recipe, mark, n, mean, low, high, per_seed, k in rows:
        seeds = ", ".join(f"{s}: {fmt(v)}" for s, v in per_seed.items())
        where = (f"{k} (base policy)" if k == 0 else f"{k}") + " | " if by_evaluation else ""
        lines.append(
            f"| {task} | {LABELS.get(recipe, recipe)} | {where}{mark:,} | {n} | {fmt(mean)} | "
            f"[{fmt(low)}, {fmt(high)}] | {seeds} |"
        )
    with atomic(path) as tmp:
        tmp.write_text("\n".join(lines) + "\n")


def write_csv(rows, path):
    seeds = sorted({s for row in rows for s in row[7]})
    by_evaluation = any(row[8] is not None for row in rows)
    with atomic(path) as tmp, open(tmp, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(
            ["task", "recipe"]
            + (["evaluation"] if by_evaluation else [])
            + ["env_steps", "n_seeds", "mean", "ci95_low", "ci95_high"]
            + [f"seed_{s}" for s in seeds]
        )
        for task, recipe, mark, n, mean, low, high, per_seed, k in rows:
            cells = [per_seed.get(s, math.nan) for s in seeds]
            w.writerow(
                [task, recipe]
                + ([k] if by_evaluation else [])
                + [mark, n]
                + [("" if math.isnan(v) else f"{v:.6g}") for v in (mean, low, high, *cells)]
            )


def mean_curve(seeds):
    """(steps, mean, std, n) over the seeds, on the union of their evaluation steps up to the shortest seed's end.

    Every seed is interpolated at every step inside its own range, so each point is a mean over every seed
    (n, the seeds with a value there, is the seed count unless a seed's first evaluation comes later than 0).
    Seeds end a few env steps apart (episodes end at different times), and a run still going ends earlier:
    past the shortest seed's last evaluation the mean would be over fewer seeds and jump, so the curve stops
    there. The std is the population one (ddof 0), the band the figure shades around the mean.
    """
    end = min(c[-1][0] for c in seeds.values())
    steps = sorted({s for c in seeds.values() for s, _ in c if s <= end})
    vals = np.array([[value_at(c, s) for s in steps] for c in seeds.values()])
    # every step is some seed's own evaluation, so n >= 1 everywhere
    n = (~np.isnan(vals)).sum(0)
    return np.array(steps), np.nanmean(vals, 0), np.nanstd(vals, 0), n


def plot(runs, path, title="Success rate vs environment steps", ylabel="success rate"):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import FuncFormatter, MaxNLocator

    tasks = sorted({t for t, _ in runs})
    recipes = sorted({r for _, r in runs})
    fig, axes = plt.subplots(1, len(tasks), figsize=(5 * len(tasks), 3.8), squeeze=False, sharey=True)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for ax, task in zip(axes[0], tasks):
        for i, recipe in enumerate(recipes):
            if (task, recipe) not in runs:
                continue
            steps, mean, std, n = mean_curve(runs[(task, recipe)])
            c = colours[i % len(colours)]
            n_seeds = len(runs[(task, recipe)])
            label = f"{LABELS.get(recipe, recipe)} ({n_seeds} seed{'' if n_seeds == 1 else 's'})"
            ax.plot(steps, mean, color=c, lw=2, marker="o", ms=3, label=label)
            ax.fill_between(steps, np.clip(mean - std, 0, 1), np.clip(mean + std, 0, 1), color=c, alpha=0.2)
        ax.set_title(task.replace("_", " "))
        ax.set_xlabel("environment steps")
        ax.set_ylim(-0.02, 1.02)
        ax.grid(alpha=0.3)
        ax.xaxis.set_major_locator(MaxNLocator(nbins=6, steps=[1, 2, 2.5, 5, 10]))
        ax.xaxis.set_major_formatter(FuncFormatter(steps_label))
        ax.legend(loc="upper left", fontsize=8)
    axes[0][0].set_ylabel(f"{ylabel}\n(mean ± std over seeds)")
    fig.suptitle(title)
    fig.tight_layout()
    with atomic(path) as tmp:
        fig.savefig(tmp, dpi=150)
    plt.close(fig)


def main(args):
    if args.at not in ("marks", "evaluations"):
        raise ReportError(f"--at {args.at}: give --at marks or --at evaluations")
    if args.at == "evaluations" and args.marks:
        raise ReportError("--marks belongs to --at marks; --at evaluations tabulates every evaluation")
    runs = find_runs(args.root, args.metric)
    if args.at == "evaluations":
        rows = table_at_evaluations(runs)
    else:
        rows = table(runs, sorted(args.marks) if args.marks else default_marks(runs))
    stage = args.metric != "success"
    name = f"report_{args.metric}" if stage else "report"
    default = Path(args.root) / (name + ("_evaluations" if args.at == "evaluations" else ""))
    prefix = Path(args.output) if args.output else default
    prefix.parent.mkdir(parents=True, exist_ok=True)
    md, csv_path = prefix.with_suffix(".md"), prefix.with_suffix(".csv")
    png = prefix.with_name(f"{args.metric}.png") if not args.output else prefix.with_suffix(".png")
    write_markdown(rows, md, args.metric)
    write_csv(rows, csv_path)
    if stage:
        what = f"fraction of episodes reaching {args.metric}"
        plot(runs, png, f"Stage {args.metric} reached vs environment steps", what)
    else:
        plot(runs, png)
    print(md.read_text(), end="")
    print(f"wrote {md}, {csv_path}, {png}")
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main(tyro.cli(Args)))
    except ReportError as e:
        sys.exit(f"error: {e}")
