"""Bad input and faults, as a user meets them: every case runs the script as a subprocess.

Each case must end with return code != 0, no traceback, a last stderr line "error: ..." that names the
problem, and no file created or changed. `python tests/test_bad_input.py` prints the table of docs/faults.md
(section "Bad input and faults") from the same cases. Also: a run stopped by Ctrl-C or SIGKILL leaves no
env worker behind.
"""

import os
import shutil
import signal
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
from conftest import assert_one_line_error, default_sigint, tree_snapshot

ROOT = Path(__file__).resolve().parents[1]

# (script, arguments, text the error line must contain); {name} is a file made by make_inputs
TINY = "--task lift --base-policy {base} --num-envs 1 --batch-size 8 --hidden-dim 32 --num-critics 3"
CASES = [
    ("sparse_dice_rl.py", "--num-envs 0", "--num-envs 0: must be a finite number >= 1"),
    ("sparse_dice_rl.py", "--num-envs abc", "Error parsing --num-envs"),
    ("gcr_dice_rl.py", "--no-such-flag 1", "Unrecognized options: --no-such-flag"),
    ("sparse_dice_rl.py", "--batch-size 0 --gamma 1.5", "--batch-size 0: must be"),
    ("sparse_dice_rl.py", "--eval-episodes -1", "--eval-episodes -1: must be a finite number >= 0"),
    ("sparse_dice_rl.py", "--num-demos 0", "--num-demos 0: must be"),
    ("sparse_dice_rl.py", "--expert-share-start 1.5", "--expert-share-start 1.5: must be"),
    ("sparse_dice_rl.py", "--num-target-samples 20", "at most --num-candidates (16)"),
    ("sparse_dice_rl.py", "--device cuda:7", "--device cuda:7"),
    ("sparse_dice_rl.py", "--task nope", "unknown task 'nope'"),
    ("sparse_dice_rl.py", f"{TINY} --num-demos 50", "fewer than --num-demos 50"),
    ("sparse_dice_rl.py", "--resume {missing}", "no checkpoint to resume at"),
    ("sparse_dice_rl.py", "--resume {truncated}", "is not a readable checkpoint"),
    ("sparse_dice_rl.py", "--resume {empty}", "is not a readable checkpoint"),
    ("sparse_dice_rl.py", "--task threading --resume {rl_run}", "a run with --task lift, not threading"),
    (
        "sparse_dice_rl.py",
        "--task lift --resume {rl_run} --batch-size 64",
        "a run with --batch-size 256, not 64",
    ),
    ("sparse_dice_rl.py", "--task lift --resume {rl_run} --total-iterations 5", "at iteration 10 already"),
    ("sparse_dice_rl.py", "--task lift --resume {base}", "is not a sparse_dice_rl.py checkpoint"),
    ("sparse_dice_rl.py", "--task lift --base-policy {rl_run}", "is not a bc_pretrain.py checkpoint"),
    ("sparse_dice_rl.py", "--task lift --base-policy {missing}", "train one with `python bc_pretrain.py"),
    ("sparse_dice_rl.py", f"{TINY} --dataset {{no_data}}", "has no 'data' group"),
    ("sparse_dice_rl.py", f"{TINY} --dataset {{no_proprio}}", "has no obs/robot0_eef_pos"),
    (
        "sparse_dice_rl.py",
        f"{TINY} --dataset {{nan_actions}}",
        "actions are not finite 7-D values in [-1, 1]",
    ),
    (
        "sparse_dice_rl.py",
        f"{TINY} --dataset {{big_actions}}",
        "actions are not finite 7-D values in [-1, 1]",
    ),
    ("sparse_dice_rl.py", f"{TINY} --dataset {{no_cameras}}", "names no cameras"),
    ("sparse_dice_rl.py", f"{TINY} --dataset {{random}}", "not a readable HDF5 file"),
    ("sparse_dice_rl.py", f"{TINY} --output {{a_file}}/run/checkpoint.pt", "cannot write"),
    ("sparse_dice_rl.py", "--task lift --evaluate", "--evaluate needs --checkpoint PATH"),
    (
        "hire_dice_rl.py",
        "--kappa-pos nan --contrast-weight 1.5",
        "--kappa-pos nan: must be a finite number > 0",
    ),
    ("hire_dice_rl.py", "--kappa-pos 0", "--kappa-pos 0.0: must be a finite number > 0"),
    ("hire_dice_rl.py", "--neg-capacity 0", "--neg-capacity 0: must be a finite number >= 1"),
    ("hire_dice_rl.py", "--pos-online-weight -0.1", "--pos-online-weight -0.1: must be"),
    ("hire_dice_rl.py", "--encoder-weights {missing}", "--encoder-weights"),
    ("hire_dice_rl.py", f"{TINY} --encoder-weights {{empty}}", "not a readable dinov2_vits14 model folder"),
    ("hire_dice_rl.py", f"{TINY} --encoder-weights {{random}}", "not a readable dinov2_vits14 model folder"),
    (
        "hire_dice_rl.py",
        f"{TINY} --encoder-weights {{foreign_weights}}",
        "does not hold dinov2_vits14's weights",
    ),
    (
        "hire_dice_rl.py",
        f"{TINY} --encoder-weights {{damaged_weights}}",
        "missing or mismatched weights ['layernorm.bias']",
    ),
    ("hire_dice_rl.py", f"{TINY} --encoder pixel_patches --encoder-weights {{empty}}", "has no weights"),
    ("gcr_dice_rl.py", "--vip-gamma 1", "--vip-gamma 1.0: must be a finite number in (0, 1)"),
    ("gcr_dice_rl.py", "--reward-scale 0 --fail-capacity 0", "--reward-scale 0.0: must be"),
    ("gcr_dice_rl.py", "--reward-init {missing}", "--reward-init"),
    # read before anything is made: in a fresh folder, without these checks, the default base policy's
    # demos and BC would be prepared first (28 minutes at paper scale)
    ("hire_dice_rl.py", "--task lift --encoder-weights {empty}", "not a readable dinov2_vits14 model folder"),
    ("gcr_dice_rl.py", "--task lift --reward-init {empty}", "not a torch tensor checkpoint"),
    # a run whose replay segments are lost or damaged: refused before any env or log exists
    ("sparse_dice_rl.py", "--resume {no_segments}", "is missing or unreadable"),
    ("sparse_dice_rl.py", "--resume {bad_segments}", "is missing or unreadable"),
    ("bc_pretrain.py", "--task lift --train-steps 0 --lr 0", "--train-steps 0: must be a finite number >= 1"),
    ("bc_pretrain.py", "--batch-size 1.5", "Error parsing --batch-size"),
    ("bc_pretrain.py", "--task lift --crop-ratio 1.5", "--crop-ratio 1.5: must be"),
    ("bc_pretrain.py", "--task lift --dataset {no_proprio} --output {out}", "has no obs/robot0_eef_pos"),
    ("bc_pretrain.py", "--task lift --dataset {nan_actions} --output {out}", "actions are not finite"),
    (
        "bc_pretrain.py",
        "--task lift --dataset {lift} --num-demos 999 --output {out}",
        "fewer than --num-demos 999",
    ),
    ("bc_pretrain.py", "--task lift --dataset {lift} --output {a_file}/x.pt", "cannot write"),
    (
        "bc_pretrain.py",
        "--task lift --dataset {lift} --batch-size 8 --output {out} --resume {truncated}",
        "is not a bc_pretrain",
    ),
    ("bc_pretrain.py", "--task lift --evaluate --checkpoint {rl_run}", "is not a bc_pretrain.py checkpoint"),
]


def make_inputs(root, base, lift):
    """The files the cases point at, in `root`: broken checkpoints, datasets and encoder weights."""
    import hire_dice_rl as hire
    import sparse_dice_rl as rl

    root.mkdir(parents=True, exist_ok=True)
    files = {"base": base, "lift": lift, "missing": root / "missing.pt", "out": root / "new" / "policy.pt"}
    files.update(truncated=root / "truncated.pt", empty=root / "empty.pt", random=root / "random.bin")
    files["truncated"].write_bytes(Path(base).read_bytes()[:4096])
    files["empty"].write_bytes(b"")
    files["random"].write_bytes(np.random.default_rng(0).bytes(4096))
    files["a_file"] = root / "a_file"
    files["a_file"].write_text("not a directory")
    files["rl_run"] = root / "rl_run.pt"
    meta = dict(
        script="sparse_dice_rl.py", task="lift", args=vars(rl.Args(task="lift", total_iterations=100))
    )
    torch.save(dict(meta=meta, iteration=10), files["rl_run"])

    def dataset(name, edit):
        files[name] = root / f"{name}.hdf5"
        shutil.copy(lift, files[name])
        with h5py.File(files[name], "r+") as f:
            edit(f)

    def no_proprio(f):
        for g in f["data"].values():
            del g["obs/robot0_eef_pos"]

    def set_action(value):
        def edit(f):
            for g in f["data"].values():
                a = g["actions"][:]
                a[0, 0] = value
                g["actions"][...] = a

        return edit

    def no_cameras(f):
        f["data"].attrs["env_args"] = '{"env_name": "Lift", "env_kwargs": {}}'

    def no_data(f):
        f.move("data", "other")

    dataset("no_data", no_data)
    dataset("no_proprio", no_proprio)
    dataset("nan_actions", set_action(np.nan))
    dataset("big_actions", set_action(3.0))
    dataset("no_cameras", no_cameras)
    import safetensors.torch
    import transformers

    files["foreign_weights"] = root / "foreign"  # a transformers folder of another model
    small = transformers.SiglipVisionConfig(hidden_size=32, intermediate_size=64, num_hidden_layers=1,
                                            num_attention_heads=2, patch_size=16, image_size=32)  # fmt: skip
    transformers.SiglipVisionModel(small).save_pretrained(files["foreign_weights"])
    files["damaged_weights"] = root / "damaged"  # DINOv2's folder with one tensor missing
    dino = transformers.Dinov2Config(**hire.HUB_ENCODERS["dinov2_vits14"][2])
    transformers.Dinov2Model(dino).save_pretrained(files["damaged_weights"])
    weights = files["damaged_weights"] / "model.safetensors"
    state = safetensors.torch.load_file(weights)
    del state["layernorm.bias"]
    safetensors.torch.save_file(state, weights, metadata={"format": "pt"})
    from test_sparse_dice_rl import tiny_args

    for name in ("no_segments", "bad_segments"):  # a real run's checkpoint, then its replay segments broken
        files[name] = root / name / "checkpoint.pt"
        rl.train(tiny_args(base, total_iterations=2, save_every=2, output=str(files[name])))
    shutil.rmtree(root / "no_segments" / "checkpoint_replay")
    for segment in (root / "bad_segments" / "checkpoint_replay").iterdir():
        segment.write_bytes(b"garbled")
    return files


def run_case(case, files, cwd):
    script, argv, _ = case
    args = [a.format(**files) for a in argv.split()]
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    out = subprocess.run([sys.executable, str(ROOT / script), *args], cwd=cwd, capture_output=True, text=True,
                         timeout=300, env=env)  # fmt: skip
    return out


@pytest.fixture(scope="module")
def outcomes(trained, lift_file, tmp_path_factory):
    """Every case run once (two at a time), in a working directory of its own: -> {case: (result, before,
    after)} with snapshots of the inputs and the working directory."""
    root = tmp_path_factory.mktemp("bad_inputs")
    files = make_inputs(root / "inputs", trained[0], lift_file)

    def one(i):
        cwd = root / f"work_{i}"
        cwd.mkdir()
        before = tree_snapshot(root / "inputs", cwd)
        result = run_case(CASES[i], files, cwd)
        return CASES[i], (result, before, tree_snapshot(root / "inputs", cwd))

    with ThreadPoolExecutor(2) as pool:
        return dict(pool.map(one, range(len(CASES))))


@pytest.mark.parametrize("case", CASES, ids=[f"{c[0].split('_')[0]}:{c[1][-40:]}" for c in CASES])
def test_bad_input_is_one_line_and_changes_nothing(outcomes, case):
    result, before, after = outcomes[case]
    assert_one_line_error(result, case[2])
    assert after == before, "files were created or changed"


# ---------------------------------------------------------------- a stopped run leaves no worker behind
def children(pid):
    """Live (not zombie) processes whose parent is `pid`."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid and fields[0] != "Z":
            out.append(int(stat.parent.name))
    return out


def alive(pid):
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def start_run(trained, tmp_path):
    """A tiny sparse run with two spawned env workers, long enough to be stopped -> (process, log, workers)."""
    log = tmp_path / "log.txt"
    argv = [sys.executable, str(ROOT / "sparse_dice_rl.py"), *TINY.format(base=trained[0]).split(),
            "--num-envs", "2", "--updates-per-iteration", "1", "--random-z-iterations", "2", "--eval-every", "0",
            "--eval-episodes", "0", "--log-every", "1", "--save-every", "2", "--buffer-size", "1000",
            "--expert-share-iterations", "5", "--total-iterations", "100000", "--output", str(tmp_path / "c.pt")]  # fmt: skip
    with open(log, "w") as f:
        proc = subprocess.Popen(argv, cwd=tmp_path, stdout=f, stderr=subprocess.STDOUT, start_new_session=True, preexec_fn=default_sigint,
                                env=dict(os.environ, PYTHONPATH=str(ROOT)))  # fmt: skip
    deadline = time.time() + 180
    while "iter 3 " not in log.read_text():
        assert proc.poll() is None and time.time() < deadline, log.read_text()[-3000:]
        time.sleep(0.5)
    workers = [
        p for p in children(proc.pid) if "spawn_main" in Path(f"/proc/{p}/cmdline").read_bytes().decode()
    ]
    assert len(workers) == 2, children(proc.pid)
    return proc, log, workers


@pytest.fixture
def stopped(trained, tmp_path):
    """start_run's run; whatever the test's outcome, its process group is killed at the end."""
    proc, log, workers = start_run(trained, tmp_path)
    yield proc, log, workers
    for pid in [proc.pid, *workers]:
        if alive(pid):
            os.kill(pid, signal.SIGKILL)


def test_ctrl_c_stops_the_run_and_closes_its_workers(stopped, tmp_path):
    proc, log, workers = stopped
    os.killpg(proc.pid, signal.SIGINT)  # a terminal's Ctrl-C reaches the whole process group
    assert proc.wait(timeout=120) != 0
    text = log.read_text()
    assert "interrupted: the run stopped" in text and "Traceback" not in text, text[-3000:]
    deadline = time.time() + 10
    while any(alive(w) for w in workers) and time.time() < deadline:
        time.sleep(0.2)
    assert not any(alive(w) for w in workers)
    assert torch.load(tmp_path / "c.pt", weights_only=False)["iteration"] >= 2  # the last checkpoint is whole


def test_workers_end_with_a_killed_parent(stopped):
    proc, _, workers = stopped
    proc.kill()  # SIGKILL: no handler, no finally, no atexit runs in the parent
    proc.wait(timeout=30)
    deadline = time.time() + 15
    while any(alive(w) for w in workers) and time.time() < deadline:
        time.sleep(0.2)
    assert not any(alive(w) for w in workers), "orphaned env workers"


def test_ctrl_c_while_preparing_says_there_is_nothing_to_resume_and_leaves_no_lock(tmp_path):
    """A fresh folder: the run starts making its demos (collect_demos.py); Ctrl-C there ends it with a line
    that points at no checkpoint (none exists), and the dataset's lock and temp files are gone."""
    log = tmp_path / "log.txt"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    with open(log, "w") as out:
        proc = subprocess.Popen([sys.executable, str(ROOT / "sparse_dice_rl.py"), "--task", "lift", "--num-envs", "1"],
                                cwd=tmp_path, stdout=out, stderr=subprocess.STDOUT, env=env,
                                start_new_session=True)  # fmt: skip
    try:
        deadline = time.time() + 120
        while "prepare: no dataset" not in log.read_text() and time.time() < deadline:
            time.sleep(0.2)
        assert "prepare: no dataset" in log.read_text(), log.read_text()[-2000:]
        time.sleep(3)  # collect_demos.py is running
        os.killpg(proc.pid, signal.SIGINT)  # a terminal's Ctrl-C reaches the whole process group
        assert proc.wait(timeout=120) != 0
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    lines = [line for line in log.read_text().splitlines() if line.strip()]
    assert (
        lines[-1] == "interrupted before the run's first checkpoint: nothing to resume; run the command again"
    )
    assert "Traceback" not in log.read_text()
    assert sorted(p.name for p in (tmp_path / "data").iterdir()) == [], "a lock or temp file stayed"


if __name__ == "__main__":  # the table of docs/faults.md: python tests/test_bad_input.py
    import tempfile

    sys.path.insert(0, str(ROOT))
    base, lift = (
        sys.argv[1:3] if len(sys.argv) > 2 else ("checkpoints/lift_diffusion_bc.pt", "data/lift.hdf5")
    )
    with tempfile.TemporaryDirectory() as tmp:
        files = make_inputs(Path(tmp) / "inputs", Path(base).resolve(), Path(lift).resolve())
        print(f"TINY = `{TINY}`\n\n| script | arguments | message (stderr's last line) |\n|---|---|---|")
        cwd = Path(tmp) / "work"
        cwd.mkdir()
        for name in ("data", "checkpoints"):  # the README's default paths, read-only use
            (cwd / name).symlink_to(ROOT / name)
        for case in CASES:
            result = run_case(case, files, cwd)
            last = (result.stderr.strip().splitlines() or ["(nothing)"])[-1]
            for name, path in files.items():
                last = last.replace(str(path), f"{{{name}}}")
            shown = case[1].replace(TINY, "TINY")
            print(
                f"| {case[0]} | `{shown}` | {last.replace('|', '/')} (rc {result.returncode}) |", flush=True
            )
