"""collect_demos.py refuses bad input in one line and loses no work: arguments are checked at the door (before
the simulator is built or anything is collected), --convert inputs before anything is written, and a failed
write stops the run at once, removes its temp file and keeps the previous file."""

import errno
import json
import os
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

import collect_demos
from collect_demos import Args, ArgumentError, DatasetError, OutputError, collect, convert
from conftest import assert_one_line_error, tree_snapshot

ROOT = Path(__file__).resolve().parents[1]
LIFT_STATE_DIM = 32


def run_cli(cwd, *argv, timeout=120):
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"), PYTHONPATH=str(ROOT))
    return subprocess.run(
        [sys.executable, str(ROOT / "collect_demos.py"), *argv],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def demo_file(path, edit=None, n=2, steps=5):
    """A states-only Lift file (robomimic layout) with n demos; edit(group, k) spoils demo k in place."""
    with h5py.File(path, "w") as f:
        f.create_group("data").attrs["env_args"] = json.dumps({"env_name": "Lift", "type": 1})
        for k in range(n):
            g = f.create_group(f"data/demo_{k}")
            g.attrs["model_file"] = "<mujoco model='lift'><worldbody/></mujoco>"
            g.create_dataset("states", data=np.zeros((steps, LIFT_STATE_DIM)))
            g.create_dataset("actions", data=np.zeros((steps, 7)))
            if edit is not None:
                edit(g, k)
    return path


def spoil(k_bad, fn):
    return lambda g, k: fn(g) if k == k_bad else None


def set_entry(key, index, value):
    def fn(g):
        a = g[key][()]
        a[index] = value
        del g[key]
        g.create_dataset(key, data=a)

    return fn


def replace(key, data):
    def fn(g):
        del g[key]
        if data is not None:
            g.create_dataset(key, data=data)

    return fn


def drop_attr(name):
    def fn(g):
        del g.attrs[name]

    return fn


def empty(g):
    replace("states", np.zeros((0, LIFT_STATE_DIM)))(g)
    replace("actions", np.zeros((0, 7)))(g)


INPUTS = {
    "nan_action": spoil(1, set_entry("actions", (3, 2), np.nan)),
    "inf_state": spoil(0, set_entry("states", (0, 5), np.inf)),
    "no_actions": spoil(1, replace("actions", None)),
    "no_states": spoil(0, replace("states", None)),
    "no_model_file": spoil(1, drop_attr("model_file")),
    "action_shape": spoil(0, replace("actions", np.zeros((5, 6)))),
    "state_shape": spoil(0, replace("states", np.zeros((5, 31)))),
    "text_actions": spoil(0, replace("actions", np.array([b"a"] * 5))),
    "empty_demo": spoil(0, empty),
}

# case -> (files to make, argv, pieces the error line must contain); `--output out.hdf5` is added unless the
# case names its output (default_output: data/lift.hdf5, whose parent `data` is a file)
CASES = {
    "unknown_task": ([], ["--task", "nope"], ["unknown --task 'nope'", "lift"]),
    "real_task": ([], ["--task", "yam_bottle_pick_place"], ["real-robot task", "real_yam.py"]),
    "num_demos_0": ([], ["--num-demos", "0"], ["--num-demos 0: must be >= 1"]),
    "num_demos_negative": ([], ["--num-demos", "-4"], ["--num-demos -4"]),
    "attempts_factor_0": ([], ["--max-attempts-factor", "0"], ["--max-attempts-factor 0"]),
    "image_size_0": ([], ["--image-size", "0"], ["--image-size 0: must lie in [1, 1024]"]),
    "image_size_negative": ([], ["--image-size", "-32"], ["--image-size -32"]),
    "image_size_huge": ([], ["--image-size", "20000"], ["--image-size 20000"]),
    "cameras_empty": ([], ["--cameras"], ["--cameras is empty"]),
    "cameras_repeated": ([], ["--cameras", "agentview", "agentview"], ["agentview twice"]),
    "noise_nan": ([], ["--action-noise", "nan"], ["--action-noise nan"]),
    "noise_negative": ([], ["--action-noise", "-0.1"], ["--action-noise -0.1"]),
    "valid_fraction_nan": ([], ["--valid-fraction", "nan"], ["--valid-fraction nan: must lie in [0, 1]"]),
    "valid_fraction_big": ([], ["--valid-fraction", "1.5"], ["--valid-fraction 1.5"]),
    "seed_negative": ([], ["--seed", "-1"], ["--seed -1"]),
    "seed_overflow": ([], ["--seed", str(2**32 - 5)], ["[0, 4294967295]"]),
    "evaluate_negative": ([], ["--evaluate-expert", "-2"], ["--evaluate-expert -2"]),
    "evaluate_and_convert": (["in.hdf5"], ["--evaluate-expert", "2", "--convert", "in.hdf5"], ["exclude"]),
    "output_is_dir": ([], ["--output", "adir"], ["--output adir is a directory"]),
    "output_slash": ([], ["--output", "newdir/"], ["is a directory"]),
    "output_empty": ([], ["--output", ""], ["--output is empty"]),
    "output_under_file": (
        [],
        ["--output", "afile/sub/x.hdf5"],
        ["cannot write afile/sub/x.hdf5", "afile is a file"],
    ),
    "default_output_under_file": ([], ["--task", "lift"], ["cannot write data/lift.hdf5: data is a file"]),
    "output_name_too_long": ([], ["--output", "x" * 250 + ".hdf5"], ["longer than"]),
    "convert_missing": ([], ["--convert", "missing.hdf5"], ["missing.hdf5: no such file"]),
    "convert_dir": ([], ["--convert", "adir"], ["adir is not a file"]),
    "convert_garbage": (["garbage.hdf5"], ["--convert", "garbage.hdf5"], ["not a readable HDF5 file"]),
    "convert_onto_itself": (
        ["in.hdf5"],
        ["--convert", "in.hdf5", "--output", "in.hdf5"],
        ["is the --convert input"],
    ),
    "convert_no_data": (["nodata.hdf5"], ["--convert", "nodata.hdf5"], ["no 'data' group"]),
    "convert_nan_action": (
        ["nan_action"],
        [],
        ["demo_1/actions has 1 NaN or infinite entries (first at step 3)"],
    ),
    "convert_inf_state": (
        ["inf_state"],
        [],
        ["demo_0/states has 1 NaN or infinite entries (first at step 0)"],
    ),
    "convert_no_actions": (["no_actions"], [], ["demo_1 has no 'actions' dataset"]),
    "convert_no_states": (["no_states"], [], ["demo_0 has no 'states' dataset"]),
    "convert_no_model_file": (["no_model_file"], [], ["demo_1 has no model_file attribute"]),
    "convert_action_shape": (["action_shape"], [], ["demo_0 has states (5, 32) and actions (5, 6)"]),
    "convert_state_shape": (["state_shape"], [], ["demo_0 has states (5, 31)"]),
    "convert_text_actions": (["text_actions"], [], ["demo_0/actions holds |S1 values, not numbers"]),
    "convert_empty_demo": (["empty_demo"], [], ["demo_0 has states (0, 32) and actions (0, 7)"]),
}


def make_inputs(tmp, names):
    (tmp / "adir").mkdir()
    (tmp / "afile").write_bytes(b"a file")
    (tmp / "data").write_bytes(b"not a directory")
    (tmp / "out.hdf5").write_bytes(b"previous output")  # every failing run must leave it as it was
    argv = []
    for name in names:
        if name == "in.hdf5":
            demo_file(tmp / name)
        elif name == "garbage.hdf5":
            (tmp / name).write_bytes(b"not an hdf5 file" * 64)
        elif name == "nodata.hdf5":
            with h5py.File(tmp / name, "w") as f:
                f.create_group("other")
        else:  # a spoiled demo file, converted into out.hdf5
            demo_file(tmp / f"{name}.hdf5", INPUTS[name])
            argv = ["--task", "lift", "--convert", f"{name}.hdf5", "--output", "out.hdf5"]
    return argv


@pytest.fixture(scope="module")
def door_runs(tmp_path_factory):
    """Every case of CASES run once, a few at a time (each run is mostly its imports, ~1 s of CPU), each in
    its own directory: case -> (result, snapshot before, snapshot after)."""
    from concurrent.futures import ThreadPoolExecutor

    def run(case):
        files, argv, _ = CASES[case]
        tmp = tmp_path_factory.mktemp(case)
        argv = make_inputs(tmp, files) + argv
        if "--output" not in argv and not case.startswith("default_output"):
            argv += ["--output", "out.hdf5"]
        before = tree_snapshot(tmp)
        result = run_cli(tmp, *argv)
        return case, (result, before, tree_snapshot(tmp))

    with ThreadPoolExecutor(max_workers=4) as pool:
        return dict(pool.map(run, CASES))


@pytest.mark.parametrize("case", list(CASES))
def test_bad_input_is_one_line_and_touches_nothing(door_runs, case):
    result, before, after = door_runs[case]
    assert_one_line_error(result, *CASES[case][2])
    assert after == before


def unwritable_dir(tmp_path):
    """A directory in which this user cannot create files: a read-only one, or sysfs for root (who passes
    every permission bit)."""
    if os.geteuid() != 0:
        d = tmp_path / "readonly"
        d.mkdir()
        d.chmod(0o555)
        return d
    try:
        open("/sys/collect_demos_probe", "w").close()
    except OSError:
        return Path("/sys")
    os.unlink("/sys/collect_demos_probe")
    pytest.skip("no directory refuses root here")


def test_unwritable_output_is_refused_before_the_simulator(tmp_path, monkeypatch):
    d = unwritable_dir(tmp_path)
    before = tree_snapshot(tmp_path)
    result = run_cli(tmp_path, "--task", "lift", "--output", str(d / "sub" / "lift.hdf5"))
    assert_one_line_error(result, f"cannot write {d / 'sub' / 'lift.hdf5'}: Permission denied")
    assert tree_snapshot(tmp_path) == before

    def no_simulator(*a, **k):
        raise AssertionError("the simulator was built before the arguments were checked")

    monkeypatch.setattr(collect_demos, "DemoEnv", no_simulator)
    with pytest.raises(OutputError, match="Permission denied"):
        collect(Args(task="lift", output=str(d / "lift.hdf5")))
    with pytest.raises(ArgumentError, match="--image-size 0"):
        collect(Args(task="lift", image_size=0, output=str(tmp_path / "o.hdf5")))
    bad = demo_file(tmp_path / "nan.hdf5", INPUTS["nan_action"])
    with pytest.raises(DatasetError, match="demo_1/actions has 1 NaN"):
        convert(Args(task="lift", convert=str(bad), output=str(tmp_path / "o.hdf5")))
    assert not (tmp_path / "o.hdf5").exists()


def test_model_checks_refuse_before_writing(tmp_path):
    """What needs the task's model (camera names, the file's model XML) is refused once it is built, still
    before any rollout or write."""
    (tmp_path / "out.hdf5").write_bytes(b"previous output")
    broken = demo_file(
        tmp_path / "broken_xml.hdf5", lambda g, k: g.attrs.__setitem__("model_file", "<mujoco><a>")
    )
    before = tree_snapshot(tmp_path)
    args = ["--task", "lift", "--image-size", "16", "--output", "out.hdf5"]
    result = run_cli(tmp_path, *args, "--convert", broken.name, "--cameras", "agentview", "nocam")
    assert_one_line_error(result, "--cameras: no camera nocam in Lift; it has", "robot0_eye_in_hand")
    result = run_cli(tmp_path, *args, "--convert", broken.name)
    assert_one_line_error(result, "the model_file of demo_0 is not a readable MuJoCo XML")
    assert tree_snapshot(tmp_path) == before


def redirect_writes(f, target):
    """Make every later write of an open h5py file (sec2 driver) go to `target` (an fd opened elsewhere)."""
    os.dup2(target, f.id.get_vfd_handle())
    os.close(target)


# h5py reports writes that fail while it frees an object as unraisable exceptions: there must be none
@pytest.mark.filterwarnings("error::pytest.PytestUnraisableExceptionWarning")
@pytest.mark.parametrize(
    "target, message",
    [
        (lambda tmp: os.open("/dev/full", os.O_RDWR), "disk full at {out}: free space there"),  # ENOSPC
        (lambda tmp: os.open(tmp / "previous.hdf5", os.O_RDONLY), "cannot write {out}: Bad file descriptor"),
    ],
    ids=["disk_full", "other_os_error"],
)
def test_a_failed_write_stops_at_once_and_keeps_the_previous_file(
    tmp_path, monkeypatch, capsys, target, message
):
    """The disk fills while demo 2 is written: the run stops there (no further attempt), in one line, with the
    temp file gone and the previous file at the output path unchanged."""
    out = tmp_path / "lift.hdf5"
    out.write_bytes(b"previous demos")
    (tmp_path / "previous.hdf5").write_bytes(b"")
    files, rollouts = [], []
    create = collect_demos.create_hdf5

    def create_and_keep(path):
        files.append(create(path))
        return files[-1]

    def short_success(env, expert, seed, action_noise=0.0, rng=None):
        rollouts.append(seed)
        if len(rollouts) == 2:  # the disk is full from now on
            redirect_writes(files[0], target(tmp_path))
        env.reset(seed=seed, options={"render": False})
        return True, np.stack([env.get_state()] * 3), np.zeros((2, 7))

    monkeypatch.setattr(collect_demos, "create_hdf5", create_and_keep)
    monkeypatch.setattr(collect_demos, "rollout_expert", short_success)
    with pytest.raises(OutputError) as e:
        collect(Args(task="lift", num_demos=5, image_size=16, output=str(out)))
    assert str(e.value).startswith(message.format(out=out)) and "\n" not in str(e.value)
    assert rollouts == [0, 1]  # stopped at the first failed write
    printed = capsys.readouterr().out
    assert "[1/5 demos] attempt 1 ok" in printed and "attempt 2" not in printed
    assert out.read_bytes() == b"previous demos"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["lift.hdf5", "previous.hdf5"]  # temp file removed


def test_a_full_disk_on_the_command_line_is_one_line(tmp_path):
    """The same through the command line, the temp file's writes going to /dev/full once it is created: one
    line (no HDF5 tracebacks), temp file removed, previous file intact."""
    (tmp_path / "lift.hdf5").write_bytes(b"previous demos")
    wrapper = (
        "import os, runpy, sys, h5py\n"
        "create = h5py.File\n"
        "def full_after_create(path, mode='r', **kw):\n"
        "    f = create(path, mode, **kw)\n"
        "    if mode == 'w':\n"
        "        fd = os.open('/dev/full', os.O_RDWR)\n"
        "        os.dup2(fd, f.id.get_vfd_handle())\n"
        "        os.close(fd)\n"
        "    return f\n"
        "h5py.File = full_after_create\n"
        "sys.argv = ['collect_demos.py'] + sys.argv[1:]\n"
        f"runpy.run_path({str(ROOT / 'collect_demos.py')!r}, run_name='__main__')\n"
    )
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"), PYTHONPATH=str(ROOT))
    argv = ["--task", "lift", "--num-demos", "3", "--image-size", "16", "--output", "lift.hdf5"]
    result = subprocess.run(
        [sys.executable, "-c", wrapper, *argv],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert_one_line_error(result, "disk full at lift.hdf5")
    assert "attempt 1 ok" not in result.stdout  # the first demo's write failed: the run stopped there
    assert sorted(p.name for p in tmp_path.iterdir()) == ["lift.hdf5"]
    assert (tmp_path / "lift.hdf5").read_bytes() == b"previous demos"


def test_write_error_reads_errno_from_hdf5_messages():
    hdf5 = OSError(
        errno.EIO,
        "Can't write data (file write failed: errno = 28, error message = 'No space left on device')",
    )
    assert str(collect_demos.write_error(hdf5, "x.hdf5")).startswith("disk full at x.hdf5")
    quota = RuntimeError("Can't decrement id ref count (errno = 122, error message = 'Disk quota exceeded')")
    assert str(collect_demos.write_error(quota, "x.hdf5")).startswith("disk full at x.hdf5")
    assert str(collect_demos.write_error(OSError(errno.EROFS, "ro"), "x")) == (
        "cannot write x: Read-only file system (errno 30)"
    )
