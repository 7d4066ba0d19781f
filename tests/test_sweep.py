"""Prerequisites on demand (RL scripts), sweep.py's grid, backends and resumption, --track offline."""

import os
import shlex
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
import torch

import bc_pretrain as bc
import sweep
from conftest import ROOT, assert_one_line_error

PY = sys.executable
TINY = (
    "--num-envs 1 --num-eval-envs 1 --batch-size 8 --updates-per-iteration 2 --hidden-dim 32 --num-critics 3 "
    "--random-z-iterations 2 --eval-every 0 --eval-episodes 0 --log-every 3 --buffer-size 1000 "
    "--expert-share-iterations 5 --threads 1"
).split()
COLLECT = "--num-demos 2 --image-size 32 --fast-render --valid-fraction 0.5"
BC = "--train-steps 3 --batch-size 8 --resnet-width 8 --unet-base 16 --warmup-steps 1 --eval-episodes 0 --threads 1"


def env(**kw):
    return dict(os.environ, MUJOCO_GL="egl", PYTHONUNBUFFERED="1", **kw)


# ---------------------------------------------------------------- prerequisites on demand
@pytest.fixture(scope="module")
def prepared(tmp_path_factory):
    """An empty directory in which lift runs first with --no-prepare (refused), then by default: the RL
    script makes data/lift.hdf5 and checkpoints/lift_diffusion_bc.pt (tiny, through --collect-args and
    --bc-args) and trains 3 iterations, tracked to W&B offline. -> (dir, refused result, default result)."""
    work = tmp_path_factory.mktemp("fresh")
    cmd = [PY, str(ROOT / "sparse_dice_rl.py"), "--task", "lift", *TINY, "--total-iterations", "3"]
    refused = subprocess.run([*cmd, "--no-prepare"], cwd=work, env=env(), capture_output=True, text=True)
    made = subprocess.run(
        [*cmd, "--collect-args", COLLECT, "--bc-args", BC, "--track", "--wandb-project", "hire-test"],
        cwd=work,
        env=env(WANDB_MODE="offline", WANDB_DIR=str(work), WANDB_SILENT="true"),
        capture_output=True,
        text=True,
        timeout=300,
    )
    return work, refused, made


def test_no_prepare_keeps_the_one_line_error_and_makes_nothing(prepared):
    _, refused, _ = prepared
    assert_one_line_error(refused, "no base policy at checkpoints/lift_diffusion_bc.pt", "bc_pretrain.py")
    assert "prepare:" not in refused.stdout


def test_default_run_makes_its_dataset_and_base_policy_then_trains(prepared):
    work, _, made = prepared
    assert made.returncode == 0, made.stdout[-3000:] + made.stderr[-3000:]
    out = made.stdout
    # one line says what is made and how, before each maker runs; the base policy trains on the new dataset
    assert "prepare: no dataset at data/lift.hdf5: making it with `python collect_demos.py --task lift" in out
    assert (
        "prepare: no base policy at checkpoints/lift_diffusion_bc.pt: making it with `python bc_pretrain.py"
        in out
    )
    assert out.index("prepare: made the dataset") < out.index("prepare: no base policy")
    assert "--dataset data/lift.hdf5" in out and "3 iterations" in out
    base = torch.load(work / "checkpoints/lift_diffusion_bc.pt", weights_only=False)
    assert base["meta"]["dataset"] == "data/lift.hdf5" and base["step"] == 3  # --bc-args reached bc_pretrain
    assert base["meta"]["render"]["image_size"] == 32  # --collect-args reached collect_demos
    leftovers = [p.name for d in ("data", "checkpoints") for p in (work / d).iterdir()]
    assert sorted(leftovers) == ["lift.hdf5", "lift_diffusion_bc.pt"]  # no temp or lock files
    assert "iter 3 / 3 | ETA" in out  # the RL rows carry the total and an ETA


def test_explicit_missing_paths_stay_errors(tmp_path):
    cmd = [PY, str(ROOT / "sparse_dice_rl.py"), "--task", "lift", *TINY]
    r = subprocess.run(
        [*cmd, "--base-policy", "mine.pt"], cwd=tmp_path, env=env(), capture_output=True, text=True
    )
    assert_one_line_error(r, "no base policy at mine.pt")
    assert list(tmp_path.iterdir()) == []  # nothing made, nothing created


def test_track_logs_to_wandb_offline(prepared):
    pytest.importorskip("wandb")  # a test-only dependency (requirements-dev.txt); the scripts run without it
    work, _, made = prepared
    runs = list((work / "wandb").glob("offline-run-*"))
    assert len(runs) == 1, made.stdout[-2000:]
    record = next(runs[0].glob("*.wandb")).read_bytes()  # the run's record, for `wandb sync` later
    assert b"total_iterations" in record and b"hire-test" in record  # config=vars(args), --wandb-project
    assert b"charts/train_success_rate" in record  # sync_tensorboard mirrored the scalars
    assert list(runs[0].glob("files/runs/lift__sparse_dice_rl__1__*/events.out.tfevents.*"))


FAKE_MAKER = textwrap.dedent("""
    import sys, time
    from pathlib import Path
    out, log = Path(sys.argv[sys.argv.index("--output") + 1]), Path(sys.argv[1])
    with open(log, "a") as f:
        f.write("made\\n")
    with open(out, "w") as f:  # slowly, in two halves: a reader must never see the first half alone
        f.write("first half ")
        f.flush()
        time.sleep(1.5)
        f.write("second half")
    sys.exit(int(sys.argv[2]))
""")


def make_in_subprocess(target, log, rc=0):
    code = (
        f"import bc_pretrain as bc; bc.make_prerequisite({str(target)!r}, 'dataset', "
        f"[{PY!r}, {str(log.parent / 'maker.py')!r}, {str(log)!r}, '{rc}'])"
    )
    return subprocess.Popen([PY, "-c", code], cwd=ROOT, env=env(), stdout=subprocess.PIPE, text=True)


def test_concurrent_runs_make_a_prerequisite_once_and_never_half(tmp_path):
    (tmp_path / "maker.py").write_text(FAKE_MAKER)
    target, log = tmp_path / "data" / "lift.hdf5", tmp_path / "calls.txt"
    procs = [make_in_subprocess(target, log)]
    time.sleep(0.3)
    procs.append(make_in_subprocess(target, log))
    outs = [p.communicate(timeout=60)[0] for p in procs]
    assert [p.returncode for p in procs] == [0, 0], outs
    assert log.read_text() == "made\n"  # one maker ran
    assert target.read_text() == "first half second half"
    assert sum("prepare: waiting for another run" in o for o in outs) == 1, outs
    assert sorted(p.name for p in target.parent.iterdir()) == ["lift.hdf5"]  # lock and temp gone


def test_a_failed_maker_leaves_nothing_and_says_so(tmp_path):
    (tmp_path / "maker.py").write_text(FAKE_MAKER)
    target = tmp_path / "data" / "lift.hdf5"
    with pytest.raises(
        bc.PrepareError, match=r"making the dataset .*lift.hdf5 failed \(maker.py exit status 3"
    ):
        bc.make_prerequisite(target, "dataset", [PY, str(tmp_path / "maker.py"), str(tmp_path / "log"), "3"])
    assert [p.name for p in target.parent.iterdir()] == []  # no target, no temp file, no lock file


# ---------------------------------------------------------------- the grid
def test_grid_expands_tasks_recipes_seeds_with_stable_names():
    args = sweep.Args(
        tasks=("lift", "stack_three"),
        recipes=("sparse", "hire"),
        seeds=(1, 2, 3),
        root="R",
        recipe_args=("hire=--encoder pixel_patches",),
    )
    runs = sweep.expand(args, ["--cpu-scale"])
    names = [r.name for r in runs]
    assert names == [
        f"{t}__{r}__{s}" for t in ("lift", "stack_three") for r in ("sparse", "hire") for s in (1, 2, 3)
    ]
    assert all(r.dir == Path("R") / r.name and r.checkpoint == r.dir / "checkpoint.pt" for r in runs)
    hire = next(r for r in runs if r.recipe == "hire")
    assert hire.argv == ["--cpu-scale", "--encoder", "pixel_patches"] and runs[0].argv == ["--cpu-scale"]
    assert sweep.run_command(runs[0], "new")[2:] == [
        "--task",
        "lift",
        "--seed",
        "1",
        "--output",
        str(Path("R/lift__sparse__1/checkpoint.pt")),
        "--log-dir",
        str(Path("R/lift__sparse__1")),
        "--cpu-scale",
    ]
    assert sweep.run_command(runs[0], "resume")[2:] == ["--resume", str(runs[0].checkpoint), "--cpu-scale"]
    every = {p.name[: -len("_dice_rl.py")] for p in ROOT.glob("*_dice_rl.py")}
    default = sweep.expand(sweep.Args(tasks=("lift",), seeds=(1,)), [])
    assert {r.recipe for r in default} == every >= {"sparse", "hire", "gcr"} and default[0].recipe == "sparse"
    for bad, message in [
        (dict(recipes=("nope",)), "unknown recipe 'nope'"),
        (dict(recipe_args=("hire",)), "give RECIPE=ARGS"),
        (dict(seeds=(1, 1)), "given twice"),
    ]:
        with pytest.raises(sweep.SweepError, match=message):
            sweep.expand(sweep.Args(**dict(dict(tasks=("lift",), recipes=("sparse", "hire")), **bad)), [])


def test_flag_value_reads_both_spellings():
    assert sweep.flag_value(["--total-iterations", "7"], "total-iterations") == "7"
    assert sweep.flag_value(["--total_iterations=9", "--seed", "1"], "total-iterations") == "9"
    assert sweep.flag_value(["--seed", "1"], "total-iterations") is None


def test_sbatch_script_matches_its_template(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    root = tmp_path / "sw"
    argv = [
        "--backend",
        "sbatch-script",
        "--root",
        str(root),
        "--tasks",
        "lift",
        "stack_three",
        "--recipes",
        "sparse",
        "hire",
        "--seeds",
        "1",
        "2",
        "--partition",
        "gpu",
        "--time-min",
        "600",
        "--max-parallel",
        "4",
        "--recipe-args",
        "hire=--encoder pixel_patches",
        "--",
        "--cpu-scale",
    ]
    assert sweep.main(argv) == 0
    names = [f"{t}__{r}__{s}" for t in ("lift", "stack_three") for r in ("sparse", "hire") for s in (1, 2)]
    flags = shlex.join(
        [
            "--root",
            str(root),
            "--tasks",
            "lift",
            "stack_three",
            "--seeds",
            "1",
            "2",
            "--recipes",
            "sparse",
            "hire",
            "--recipe-args",
            "hire=--encoder pixel_patches",
        ]
    )
    common = dict(
        sbatch="#SBATCH --time=600\n#SBATCH --cpus-per-task=10\n#SBATCH --mem=64G\n#SBATCH --gres=gpu:1\n"
        "#SBATCH --partition=gpu",
        logs=str(root / "slurm"),
        cwd=str(tmp_path),
        python=PY,
        sweep=str(ROOT / "sweep.py"),
        flags=flags,
        extra=" -- --cpu-scale",
    )
    rl_text = (root / "rl.sbatch").read_text()
    assert rl_text == sweep.RUNS_TEMPLATE.format(last=7, parallel="%4", runs=" ".join(names), **common)
    assert (root / "prepare.sbatch").read_text() == sweep.PREPARE_TEMPLATE.format(
        last=1, tasks="lift stack_three", **common
    )
    for name in ("rl.sbatch", "prepare.sbatch", "submit.sh"):
        assert subprocess.run(["bash", "-n", str(root / name)]).returncode == 0  # valid bash
    pick = 'eval "$(grep ^RUNS= rl.sbatch)"; echo "${RUNS[5]}"'
    assert (
        subprocess.run(["bash", "-c", pick], cwd=root, capture_output=True, text=True).stdout.strip()
        == names[5]
    )
    assert "--dependency=afterok:" in (root / "submit.sh").read_text()


# ---------------------------------------------------------------- end to end on lift
@pytest.fixture
def lift_dir(prepared, tmp_path):
    """A working directory holding the default lift dataset and base policy (made by `prepared`)."""
    for d in ("data", "checkpoints"):
        (tmp_path / d).mkdir()
        for p in (prepared[0] / d).iterdir():
            (tmp_path / d / p.name).symlink_to(p)
    return tmp_path


def sweep_cmd(*argv, seeds=("1",), total="12"):
    return [
        PY,
        str(ROOT / "sweep.py"),
        "--root",
        "sw",
        "--tasks",
        "lift",
        "--recipes",
        "sparse",
        "--seeds",
        *seeds,
        *argv,
        "--",
        *TINY,
        "--total-iterations",
        total,
        "--save-every",
        "3",
    ]


def test_local_sweep_resumes_a_killed_run_and_skips_a_finished_one(lift_dir):
    ckpt = lift_dir / "sw" / "lift__sparse__1" / "checkpoint.pt"
    first = subprocess.Popen(
        sweep_cmd(),
        cwd=lift_dir,
        env=env(),
        start_new_session=True,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    deadline = time.time() + 240
    while not ckpt.exists() and first.poll() is None and time.time() < deadline:
        time.sleep(0.1)
    os.killpg(first.pid, signal.SIGKILL)  # the whole sweep dies mid-run, as a lost node does
    first.wait()
    assert ckpt.exists(), first.stdout.read()[-3000:]
    killed_at = torch.load(ckpt, weights_only=False)["iteration"]
    assert 3 <= killed_at < 12  # the test shows a resume only if the run was cut short
    second = subprocess.run(sweep_cmd(), cwd=lift_dir, env=env(), capture_output=True, text=True, timeout=300)
    assert second.returncode == 0, second.stdout[-3000:] + second.stderr[-2000:]
    assert f"lift__sparse__1: resuming at iteration {killed_at}" in second.stdout
    log = (ckpt.parent / "log.txt").read_text()
    assert f"--resume {ckpt.relative_to(lift_dir)}" in log and f"resumed {ckpt.relative_to(lift_dir)}" in log
    done = torch.load(ckpt, weights_only=False)
    assert done["iteration"] == 12 and done["meta"]["args"]["log_dir"] == "sw/lift__sparse__1"
    assert list(ckpt.parent.glob("events.out.tfevents.*"))  # the TensorBoard run lives in the run directory
    third = subprocess.run(sweep_cmd(), cwd=lift_dir, env=env(), capture_output=True, text=True, timeout=120)
    assert third.returncode == 0 and "lift__sparse__1: finished (iteration 12), skipped" in third.stdout
    assert "resuming" not in third.stdout and "starting" not in third.stdout
    # a longer total through the pass-through flags resumes the finished run instead
    dry = subprocess.run(
        sweep_cmd("--dry-run", total="13"), cwd=lift_dir, env=env(), capture_output=True, text=True
    )
    assert "lift__sparse__1: resume at iteration 12" in dry.stdout, dry.stdout + dry.stderr


def test_submitit_local_executor_runs_prepare_then_rl(lift_dir):
    pytest.importorskip("submitit")
    (lift_dir / "checkpoints" / "lift_diffusion_bc.pt").unlink()  # the prerequisites stage makes it again
    r = subprocess.run(
        [*sweep_cmd("--backend", "slurm", "--cluster", "local", seeds=("2",), total="3"), "--bc-args", BC],
        cwd=lift_dir,
        env=env(),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    assert "lift: prerequisites job" in r.stdout and "lift__sparse__2: finished" in r.stdout
    assert (lift_dir / "checkpoints" / "lift_diffusion_bc.pt").is_file()
    ckpt = torch.load(lift_dir / "sw" / "lift__sparse__2" / "checkpoint.pt", weights_only=False)
    assert ckpt["iteration"] == 3
    # the job's checkpoint hook (SLURM preemption / time limit) resubmits the same run, without its process
    job = sweep.RLRun(sweep.expand(sweep.Args(tasks=("lift",), recipes=("sparse",), seeds=(2,)), [])[0], "/x")
    again = job.checkpoint()
    assert isinstance(again.function, sweep.RLRun) and again.function.run.name == "lift__sparse__2"
    assert again.function.procs == [] and again.function is not job


def test_slurm_backend_without_sbatch_is_one_clear_error(monkeypatch, tmp_path):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("PATH", str(tmp_path))  # no sbatch on it
    with pytest.raises(sweep.SweepError, match="no sbatch here .* --backend sbatch-script"):
        sweep.main(["--backend", "slurm", "--tasks", "lift", "--recipes", "sparse", "--seeds", "1"])
    assert list(tmp_path.iterdir()) == []  # nothing submitted, nothing written


def test_sbatch_array_task_stops_and_requeues_on_the_time_limit_signal(lift_dir, monkeypatch):
    """rl.sbatch as SLURM runs it: USR1 (sent 5 min before the limit) stops the run, whose last checkpoint
    stays, and requeues the array task (a fake scontrol records the call); the requeued task resumes."""
    monkeypatch.chdir(lift_dir)
    assert sweep.main(sweep_cmd("--backend", "sbatch-script", total="60")[2:]) == 0  # without python sweep.py
    fake = lift_dir / "bin"
    fake.mkdir()
    (fake / "scontrol").write_text(f'#!/bin/sh\necho "$@" >> {lift_dir / "scontrol.txt"}\n')
    (fake / "scontrol").chmod(0o755)
    job = subprocess.Popen(
        ["bash", "sw/rl.sbatch"],
        cwd=lift_dir,
        env=env(SLURM_ARRAY_TASK_ID="0", SLURM_ARRAY_JOB_ID="77", PATH=f"{fake}:{os.environ['PATH']}"),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    ckpt = lift_dir / "sw" / "lift__sparse__1" / "checkpoint.pt"
    deadline = time.time() + 240
    while not ckpt.exists() and job.poll() is None and time.time() < deadline:
        time.sleep(0.1)
    job.send_signal(signal.SIGUSR1)  # what --signal=B:USR1@300 delivers to the batch shell
    out = job.communicate(timeout=180)[0]
    assert (lift_dir / "scontrol.txt").read_text() == "requeue 77_0\n", out[-3000:]
    log = (ckpt.parent / "log.txt").read_text()
    assert "interrupted: the run stopped" in log  # the RL script was stopped, not orphaned
    assert 3 <= torch.load(ckpt, weights_only=False)["iteration"] < 60
    requeued = subprocess.run(
        sweep_cmd("--backend", "sbatch-script", "--dry-run", total="60"),
        cwd=lift_dir,
        env=env(),
        capture_output=True,
        text=True,
    )
    assert "lift__sparse__1: resume at iteration" in requeued.stdout  # what the requeued task will do


def test_a_flag_that_does_not_parse_is_one_line():
    from conftest import assert_one_line_error

    out = subprocess.run(
        [sys.executable, str(ROOT / "sweep.py"), "--workers", "two"], capture_output=True, text=True
    )
    assert out.returncode == 2
    assert_one_line_error(out, "--workers", "sweep.py --help")
