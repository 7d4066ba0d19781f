import os
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


import numpy as np  # noqa: E402
import pytest  # noqa: E402


@pytest.fixture(scope="session", autouse=True)
def _work_in_a_temp_dir(tmp_path_factory):
    """The whole session runs in a temporary working directory (set first, and not through monkeypatch,
    which a test may undo): what a script writes relative to it (runs/, videos/, cache/) never lands in
    the repository."""
    previous = os.getcwd()
    os.chdir(tmp_path_factory.mktemp("cwd"))
    yield
    os.chdir(previous)


@pytest.fixture(scope="session")
def lift_file(tmp_path_factory):
    """Two scripted lift demos at 32 px with fast rendering (one in mask/train, one in mask/valid)."""
    from collect_demos import Args, collect

    out = tmp_path_factory.mktemp("data") / "lift.hdf5"
    collect(
        Args(task="lift", num_demos=2, image_size=32, fast_render=True, output=str(out), valid_fraction=0.5)
    )
    return out


@pytest.fixture(scope="session")
def trained(lift_file, tmp_path_factory):
    """A tiny lift base policy (3 BC steps on lift_file, evaluated for one episode): (path, bc Args)."""
    import bc_pretrain as bc

    out = tmp_path_factory.mktemp("ckpt") / "lift_bc.pt"
    args = bc.Args(
        task="lift",
        dataset=str(lift_file),
        output=str(out),
        train_steps=3,
        batch_size=8,
        resnet_width=8,
        unet_base=16,
        warmup_steps=1,
        log_every=1,
        eval_episodes=1,
        num_eval_envs=1,
        save_every=2,
    )
    bc.train(args)
    return out, args


def read_rows(checkpoint_path):
    """A checkpoint's replay rows, oldest first (benchmarks/training_signals.py's `read_rows`)."""
    from benchmarks.training_signals import read_rows

    return read_rows(checkpoint_path)


def assert_timeouts_are_done(path, horizon_chunks):
    """A run's checkpoint (path): every stored episode ends in a done within the task's horizon (a timeout is a
    done: no n-step window runs into the next episode), at least one episode timed out, and the run's
    record of episode outcomes (`recent`, which sets HiRE's w_dense) counts a timeout as a failure."""
    import torch

    ckpt = torch.load(path, weights_only=False)
    dones = read_rows(path)["dones"]
    assert dones.shape[1] == 1, "one env: episodes complete in row order"
    outcomes, run = [], 0
    for t in range(dones.shape[0]):
        run += 1
        assert run <= horizon_chunks, f"{run} chunks in one episode; a timeout was not stored as done"
        if dones[t, 0]:
            # an episode that ends early succeeded; one that reaches the horizon timed out (the shaped
            # rewards cannot tell a success in the very last chunk apart: an untrained policy has none)
            outcomes.append(float(run < horizon_chunks))
            run = 0
    assert 0.0 in outcomes, "no episode timed out: the test shows nothing"
    assert list(ckpt["recent"]) == outcomes


@pytest.fixture
def short_lift(monkeypatch):
    """lift with a 40-step horizon (5 chunks), so that a tiny in-process run sees timeouts (every script
    carries its own TASKS; the env workers get the patched table with the script's code, pickled by value)."""
    import dataclasses
    import importlib

    for script in sorted(ROOT.glob("*_dice_rl.py")):
        tasks = importlib.import_module(script.stem).TASKS
        monkeypatch.setitem(tasks, "lift", dataclasses.replace(tasks["lift"], horizon=40))
    return 5


# ---------------------------------------------------------------- simulator helpers shared by the task tests
def set_free_body(env, obj_name, pos, rot=None):
    """Place a free-jointed object (by robosuite object name) at pos with rotation matrix rot."""
    import robosuite.utils.transform_utils as T

    raw = env.env
    obj = next(o for o in raw.model.mujoco_objects if o.name == obj_name)
    quat_xyzw = T.mat2quat(np.eye(3) if rot is None else rot)
    raw.sim.data.set_joint_qpos(obj.joints[0], np.concatenate([pos, T.convert_quat(quat_xyzw, to="wxyz")]))
    raw.sim.forward()


def body_pose(env, name):
    """World position (3,) and rotation (3, 3) of a body, by name."""
    sim = env.env.sim
    i = sim.model.body_name2id(name)
    return np.array(sim.data.body_xpos[i]), np.array(sim.data.body_xmat[i]).reshape(3, 3)


def park_gripper(env):
    """Open the gripper and move it out of the way by stepping (so nothing is grasped)."""
    for _ in range(15):
        env.env.step(np.array([0, 0, 1.0, 0, 0, 0, -1.0]))


# ---------------------------------------------------------------- the real-robot tests' toy arm
@pytest.fixture(scope="module")
def kin(toy_xml):
    """Forward kinematics of the module's toy arm (each real-robot test module defines `toy_xml`)."""
    import real_yam

    return real_yam.Kinematics(toy_xml, "grasp_site")


@pytest.fixture(scope="module")
def limits(kin):
    """The default joint limits and step, with a box of +- 0.15 m around the toy arm's home tool centre."""
    import real_yam

    p = kin.ee_pos(np.array(real_yam.YAM_HOME))
    return real_yam.SafetyLimits(workspace_lo=tuple(p - 0.15), workspace_hi=tuple(p + 0.15))


def default_sigint():
    """preexec_fn for a child that must see Ctrl-C: a shell without job control starts background jobs
    with SIGINT ignored, and Python then never raises KeyboardInterrupt; a test must not depend on that."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_DFL)


# ---------------------------------------------------------------- bad-input cases run as subprocesses
def assert_one_line_error(result, *expected):
    """A failed CLI run: rc != 0, no traceback, the last stderr line `error: ...` holding every expected piece."""
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert result.returncode != 0, f"accepted:\n{result.stdout[-2000:]}"
    assert "Traceback" not in result.stderr and "Exception ignored" not in result.stderr, result.stderr[
        -3000:
    ]
    assert lines and lines[-1].startswith("error: "), result.stderr[-2000:]
    for piece in expected:
        assert piece in lines[-1], lines[-1]
    return lines[-1]


def tree_snapshot(*roots):
    """Every path under the roots with its content hash ("dir" for directories): a refused run leaves it equal."""
    import hashlib

    return {
        str(p): "dir" if p.is_dir() else hashlib.sha256(p.read_bytes()).hexdigest()
        for root in roots
        for p in sorted(Path(root).rglob("*"))
    }


def fake_robot(toy_xml, labels=(), abort_at=None, image_size=32):
    """A connected fake-backend YAM on the toy arm, with a fake clock and scripted labels."""
    import real_yam

    robot = real_yam.make_backend(
        "fake", image_size=image_size, robot_xml=toy_xml, labels=list(labels), clock=real_yam.FakeClock()
    )
    robot.labeller.abort_at = abort_at
    robot.connect()
    return robot
