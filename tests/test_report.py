"""report.py / sweep.py --report and plot_curves.py on synthetic TensorBoard event files (known numbers)."""

import csv
import itertools
import subprocess
import sys

import numpy as np
import pytest
from torch.utils.tensorboard import SummaryWriter

import report
import sweep
from conftest import ROOT, assert_one_line_error

# (task, recipe, seed) -> [(env steps, success)]: the base policy at 0, evaluations after
CURVES = {
    ("lift", "sparse", 1): [(0, 0.0), (1000, 0.2), (2000, 0.4)],
    ("lift", "sparse", 2): [(0, 0.2), (1000, 0.4), (2000, 0.6)],
    ("lift", "sparse", 3): [(0, 0.1), (1000, 0.3), (2000, 0.8)],
    ("lift", "hire", 1): [(0, 0.0), (1000, 0.5), (2000, 1.0)],
    ("lift", "hire", 2): [(0, 0.0), (1000, 0.5)],  # stopped early: no value at 2000
    ("stack_three", "sparse", 1): [(0, 0.0), (1500, 0.3), (3000, 0.6)],
}


def write_run(path, curve):
    """Success as logged; the stage A_on_B as logged by a stack_three run: success + 0.25 (known values)."""
    w = SummaryWriter(str(path))
    w.add_scalar("charts/base_success_rate", curve[0][1], 0)
    w.add_scalar("stages_base/A_on_B", curve[0][1] + 0.25, 0)
    for step, value in curve[1:]:
        w.add_scalar("charts/success_rate", value, step)
        w.add_scalar("stages/A_on_B", value + 0.25, step)
    w.add_scalar("charts/SPS", 10.0, 5)  # another tag: ignored
    w.close()


@pytest.fixture
def root(tmp_path):
    for (task, recipe, seed), curve in CURVES.items():
        write_run(tmp_path / f"{task}__{recipe}__{seed}", curve)
    (tmp_path / "lift__gcr__1").mkdir()  # a run that has logged nothing yet
    SummaryWriter(str(tmp_path / "lift__gcr__1")).close()
    return tmp_path


def exact_bootstrap(values):
    means = sorted(np.mean(c) for c in itertools.product(values, repeat=len(values)))
    return np.percentile(means, 2.5), np.percentile(means, 97.5)


def test_table_has_the_known_means_intervals_and_seeds(root, capsys):
    assert report.main(report.Args(root=str(root), marks=(0, 500, 2000))) == 0
    printed = capsys.readouterr().out
    assert "lift__gcr__1: no charts/success_rate yet (no evaluation logged), left out" in printed
    rows = {
        (r["task"], r["recipe"], int(r["env_steps"])): r for r in csv.DictReader(open(root / "report.csv"))
    }
    assert len(rows) == 3 * 3  # (lift sparse, lift hire, stack_three sparse) x 3 marks
    r = rows[("lift", "sparse", 2000)]
    assert float(r["mean"]) == pytest.approx(0.6) and r["n_seeds"] == "3"
    lo, hi = exact_bootstrap([0.4, 0.6, 0.8])
    assert (float(r["ci95_low"]), float(r["ci95_high"])) == pytest.approx((lo, hi))
    assert [float(r[f"seed_{s}"]) for s in (1, 2, 3)] == pytest.approx([0.4, 0.6, 0.8])
    r = rows[("lift", "sparse", 500)]  # halfway between two evaluations: interpolated
    assert [float(r[f"seed_{s}"]) for s in (1, 2, 3)] == pytest.approx([0.1, 0.3, 0.2])
    r = rows[("lift", "hire", 2000)]  # seed 2 ended before 2000: left out, never extrapolated
    assert r["n_seeds"] == "1" and float(r["mean"]) == 1.0 and r["seed_2"] == "" and r["seed_3"] == ""
    assert float(r["ci95_low"]) == float(r["ci95_high"]) == 1.0
    md = (root / "report.md").read_text()
    assert "| lift | sparse | 2,000 | 3 | 0.60 | " in md and "1: 0.40, 2: 0.60, 3: 0.80 |" in md
    assert "| lift | HiRE | 2,000 | 1 | 1.00 | [1.00, 1.00] | 1: 1.00, 2: — |" in md
    assert (root / "success.png").stat().st_size > 10_000


def test_a_stage_metric_reads_its_own_tags_into_its_own_files(root, capsys):
    assert report.main(report.Args(root=str(root), marks=(0, 2000), metric="A_on_B")) == 0
    assert "lift__gcr__1: no stages/A_on_B yet" in capsys.readouterr().out
    rows = {
        (r["task"], r["recipe"], int(r["env_steps"])): r
        for r in csv.DictReader(open(root / "report_A_on_B.csv"))
    }
    assert float(rows[("lift", "sparse", 0)]["mean"]) == pytest.approx(0.1 + 0.25)  # stages_base at 0
    assert float(rows[("lift", "sparse", 2000)]["mean"]) == pytest.approx(0.6 + 0.25)
    assert "mean A_on_B reached" in (root / "report_A_on_B.md").read_text()
    assert (root / "A_on_B.png").stat().st_size > 10_000 and not (root / "report.csv").exists()
    with pytest.raises(report.ReportError, match="has logged stages/grasp_C"):
        report.find_runs(root, "grasp_C")


def test_at_evaluations_tabulates_each_evaluation_exactly_where_marks_interpolate(tmp_path):
    # three seeds that evaluated a little apart (episode ends differ); seed 3 stopped after one evaluation
    curves = {
        1: [(0, 0.1), (1010, 0.3), (2030, 0.5)],
        2: [(0, 0.1), (990, 0.5), (1990, 0.9)],
        3: [(0, 0.1), (1000, 0.2)],
    }
    for seed, curve in curves.items():
        write_run(tmp_path / f"stack_three__hire__{seed}", curve)
    assert report.main(report.Args(root=str(tmp_path), at="evaluations")) == 0
    rows = {int(r["evaluation"]): r for r in csv.DictReader(open(tmp_path / "report_evaluations.csv"))}
    assert sorted(rows) == [0, 1, 2]
    assert [float(rows[1][f"seed_{s}"]) for s in (1, 2, 3)] == pytest.approx([0.3, 0.5, 0.2])  # as logged
    assert int(rows[1]["env_steps"]) == 1000 and float(rows[1]["mean"]) == pytest.approx(1.0 / 3)
    assert rows[2]["n_seeds"] == "2" and rows[2]["seed_3"] == "" and int(rows[2]["env_steps"]) == 2010
    assert float(rows[2]["mean"]) == pytest.approx(0.7)
    md = (tmp_path / "report_evaluations.md").read_text()
    assert "| evaluation | env steps (mean over seeds) |" in md
    assert "| stack_three | HiRE | 0 (base policy) | 0 | 3 | 0.10 |" in md
    # the same runs at the mark 1000: seeds 1 and 2 interpolated between their evaluations, not as logged
    report.main(report.Args(root=str(tmp_path), marks=(1000,)))
    (row,) = csv.DictReader(open(tmp_path / "report.csv"))
    assert float(row["seed_1"]) == pytest.approx(0.1 + 0.2 * 1000 / 1010)
    assert float(row["seed_2"]) == pytest.approx(0.5 + 0.4 * 10 / 1000)
    assert not list(tmp_path.glob(".*tmp*")), "temporary files left beside the outputs"
    with pytest.raises(report.ReportError, match="give --at marks or --at evaluations"):
        report.main(report.Args(root=str(tmp_path), at="evaluation"))
    with pytest.raises(report.ReportError, match="--marks belongs to --at marks"):
        report.main(report.Args(root=str(tmp_path), at="evaluations", marks=(1000,)))


def test_a_failed_write_keeps_the_last_good_file_and_leaves_no_temporary(tmp_path):
    good = tmp_path / "report.md"
    good.write_text("last good table\n")
    with pytest.raises(RuntimeError):
        with report.atomic(good) as tmp:
            tmp.write_text("half a tab")
            raise RuntimeError("stopped mid-write")
    assert good.read_text() == "last good table\n" and sorted(p.name for p in tmp_path.iterdir()) == [
        "report.md"
    ]


def test_the_figure_band_is_the_mean_and_std_over_every_seed_up_to_the_shortest():
    # hire seeds 1 and 2 of CURVES: both reached 0 and 1000, only seed 1 reached 2000: the curve stops at 1000
    seeds = {s: CURVES[("lift", "hire", s)] for s in (1, 2)}
    steps, mean, std, n = report.mean_curve(seeds)
    assert steps.tolist() == [0, 1000]
    assert n.tolist() == [2, 2]
    np.testing.assert_allclose(mean, [0.0, 0.5])
    np.testing.assert_allclose(std, [0.0, 0.0])
    # seeds ending a few steps apart (as real runs do): the last point is the shorter one's, both seeds in it
    steps, mean, _, n = report.mean_curve({1: [(0, 0.0), (1010, 0.2)], 2: [(0, 0.0), (990, 0.4)]})
    assert steps.tolist() == [0, 990] and n.tolist() == [2, 2]
    np.testing.assert_allclose(mean, [0.0, (0.2 * 990 / 1010 + 0.4) / 2])
    # sparse's three seeds: population std (ddof 0) of known values at every step
    seeds = {s: CURVES[("lift", "sparse", s)] for s in (1, 2, 3)}
    steps, mean, std, n = report.mean_curve(seeds)
    np.testing.assert_allclose(mean, [0.1, 0.3, 0.6])
    np.testing.assert_allclose(
        std, [np.std([0.0, 0.2, 0.1]), np.std([0.2, 0.4, 0.3]), np.std([0.4, 0.6, 0.8])]
    )
    # a step between evaluations is interpolated in each seed before averaging
    steps, mean, _, _ = report.mean_curve({1: [(0, 0.0), (1000, 0.2)], 2: [(500, 0.4), (1000, 0.6)]})
    assert steps.tolist() == [0, 500, 1000]
    np.testing.assert_allclose(mean, [0.0, 0.25, 0.4])


def test_a_resumed_run_drops_the_points_logged_after_its_checkpoint_quietly(tmp_path, caplog):
    # first sitting: evaluations at 1000 and 2000, the 2000 one after the last checkpoint (1500); the
    # resumed sitting redoes 1500.. in a new event file and stops before evaluating at 2000 again
    run = tmp_path / "lift__sparse__1"
    w = SummaryWriter(str(run))
    w.add_scalar("charts/base_success_rate", 0.1, 0)
    w.add_scalar("charts/success_rate", 0.2, 1000)
    w.add_scalar("charts/success_rate", 0.9, 2000)
    w.close()
    w = SummaryWriter(str(run), purge_step=1500)  # as the RL scripts resume
    w.add_scalar("charts/SPS", 10.0, 1500)
    w.close()
    assert len(list(run.glob("events.out.tfevents.*"))) == 2
    with caplog.at_level("WARNING"):
        assert report.read_curve(run) == [(0, pytest.approx(0.1)), (1000, pytest.approx(0.2))]
    assert not [r for r in caplog.records if "restart" in r.getMessage()]


def test_default_marks_are_quarters_of_the_shortest_run(root):
    runs = report.find_runs(root)
    assert report.default_marks(runs) == [0, 250, 500, 750, 1000]  # lift hire seed 2 stops at 1000
    assert report.nice_floor(9571) == 9500 and report.nice_floor(1_234_567) == 1_200_000


def test_bootstrap_with_many_seeds_is_drawn_and_close_to_exact():
    v = np.linspace(0, 1, 8)
    lo, hi = report.bootstrap_interval(v)
    means = np.random.default_rng(1).choice(v, (200_000, 8)).mean(1)
    assert (lo, hi) == pytest.approx((np.percentile(means, 2.5), np.percentile(means, 97.5)), abs=0.01)
    assert report.bootstrap_interval([0.3]) == (0.3, 0.3)


def test_tick_labels_are_readable():
    assert [report.steps_label(x) for x in (0, 250, 500, 1500, 10_000, 2_500_000)] == [
        "0",
        "250",
        "500",
        "1.5k",
        "10k",
        "2.5M",
    ]


def test_sweep_report_writes_the_figure_and_an_empty_root_is_one_line(root, tmp_path_factory):
    assert sweep.main(["--report", "--root", str(root)]) == 0
    assert (root / "report.md").is_file() and (root / "success.png").is_file()
    empty = tmp_path_factory.mktemp("empty")
    r = subprocess.run(
        [sys.executable, str(ROOT / "sweep.py"), "--report", "--root", str(empty)],
        capture_output=True,
        text=True,
    )
    assert_one_line_error(r, f"no run under {empty} has logged charts/success_rate yet")


def test_plot_curves_names_a_run_without_a_curve_in_one_line(root, tmp_path):
    out = tmp_path / "c.png"
    cmd = [sys.executable, str(ROOT / "plot_curves.py"), "--output", str(out), "--runs"]
    ok = subprocess.run(
        [*cmd, f"sparse={root}/lift__sparse__*", f"gcr={root}/lift__hire__*,{root}/lift__gcr__1"],
        capture_output=True,
        text=True,
    )
    assert ok.returncode == 0, ok.stderr[-2000:]
    assert f"{root}/lift__gcr__1: no charts/success_rate yet (no evaluation logged), left out" in ok.stdout
    assert "sparse (3 runs): 0: 0.10, 1000: 0.30, 2000: 0.60" in ok.stdout and out.stat().st_size > 10_000
    none = subprocess.run([*cmd, f"gcr={root}/lift__gcr__1"], capture_output=True, text=True)
    assert_one_line_error(none, "gcr: no run in", "has logged charts/success_rate yet")
