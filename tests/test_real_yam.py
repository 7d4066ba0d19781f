"""real_yam.py, learning side, on the fake backend with scripted labels (no hardware, virtual clock).

A whole session: teleop demos -> bc_pretrain.py base policy -> finetune (warm-up, training rounds, new
episodes) -> evaluation table; HiRE's episode editing against its formula; discarded and aborted episodes
entering no buffer; a crash right after an episode is written and a restart losing nothing.
"""

import sys
import time

import numpy as np
import pytest
import torch

import bc_pretrain
import real_yam as ry

torch.set_num_threads(1)
TASK = "yam_bottle_pick_place"
TINY = dict(
    warmup_episodes=2, train_steps=4, episodes_every=2, new_episodes=1, batch_size=8, hidden_dim=32,
    num_critics=3, num_candidates=4, num_target_samples=2, encoder="pixel_patches", save_every=2, log_every=2,
    num_positions=2, eval_trials_per_position=1,
)  # fmt: skip


def test_yam_tasks_match_the_registry_bc_pretrain_reads():
    for task, (env_name, horizon, cameras, size) in ry.YAM_TASKS.items():
        spec = bc_pretrain.get_task(task)
        assert (spec.env_name, spec.horizon, spec.cameras, spec.image_size) == (
            env_name,
            horizon,
            cameras,
            size,
        )


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    """Two teleop demos on the fake backend and a 2-step base policy trained on them by bc_pretrain.py."""
    root = tmp_path_factory.mktemp("yam")
    common = dict(task=TASK, backend="fake", dataset=str(root / "demos.hdf5"), image_size=32, horizon=16,
                  base_policy=str(root / "base.pt"))  # fmt: skip
    args = ry.Args(mode="teleop-record", num_demos=2, scripted_labels="success,success", session=str(root / "t"),
                   **common)  # fmt: skip
    robot, limits = ry.make_robot(args, clock=ry.FakeClock())
    traj = np.tile(np.array(ry.YAM_HOME), (16, 1))
    traj[:, 0] += np.arange(16) * 0.03  # sweep joint 1, then close the gripper
    traj[8:, 6] = 0.0
    ry.teleop(args, robot, limits, ry.FakeLeader(traj, clock=robot.clock))
    bc_pretrain.train(bc_pretrain.Args(
        task=TASK, dataset=common["dataset"], output=common["base_policy"], resnet_width=8, unet_base=16,
        batch_size=8, train_steps=2, save_every=100, log_every=1, threads=1,
    ))  # fmt: skip
    return root, common


def session(setup, name, labels, **kw):
    root, common = setup
    args = ry.Args(mode="finetune", scripted_labels=",".join(labels), session=str(root / name), **common,
                   **(TINY | kw))  # fmt: skip
    robot, limits = ry.make_robot(args, clock=ry.FakeClock())
    return args, robot, limits


def stored(args):
    return ry.EpisodeStore(ry.session_dir(args) / "episodes").load_all()


def test_whole_session_then_evaluation(setup, capsys):
    args, robot, limits = session(setup, "whole", ["success", "failure", "discard", "failure", "success"])
    sess = ry.finetune(args, robot, limits)
    assert sess.steps == 4 and sess.train_episodes == 4  # 2 warm-up + 1 after step 2 + 1 after step 4
    eps = stored(args)
    assert [e["label"] for e in eps] == ["success", "failure", "discard", "failure", "success"]
    assert [e["meta"]["policy"] for e in eps] == ["random_z"] * 2 + ["max_q_min"] * 3
    assert [e["meta"]["position"] for e in eps] == [1, 2, 1, 1, 2]  # a discarded episode is redone in place
    used = [e for e in eps if e["label"] != "discard"]
    assert sess.replay.rows == sum(len(e["actions"]) for e in used)  # the discard entered no replay ...
    assert len(sess.hire.pos_buffer) == sum(len(e["rgb"]) for e in used if e["label"] == "success")
    assert len(sess.hire.neg_buffer) == 2 * min(16, 3)  # ... and no buffer: 2 failures, their last frames
    assert (ry.session_dir(args) / "checkpoint.pt").is_file()
    ev = ry.Args(mode="evaluate", scripted_labels="success,discard,failure", session=args.session,
                 **setup[1], **TINY)  # fmt: skip
    robot, limits = ry.make_robot(ev, clock=ry.FakeClock())
    table = ry.evaluate(ev, robot, limits)
    assert table == {1: [True], 2: [False]} and "success rate: 0.50" in capsys.readouterr().out
    assert "i2rt" not in sys.modules and "pyrealsense2" not in sys.modules


def test_abort_and_crash_lose_no_labelled_episode(setup, monkeypatch):
    labels = ["success", "failure", "abort"]
    args, robot, limits = session(setup, "crash", labels)
    sess = ry.finetune(args, robot, limits)  # warm-up, one round, then the operator aborts
    assert sess.train_episodes == 2 and sess.steps == 2
    assert [e["label"] for e in stored(args)] == ["success", "failure", "abort"]

    real_ingest, t_start = ry.Session.ingest, time.time()

    def crash(self, ep):  # the process dies right after a new episode's file was written
        if ep["meta"]["time"] > t_start:
            raise RuntimeError("power cut")
        return real_ingest(self, ep)

    args, robot, limits = session(setup, "crash", ["failure"])
    monkeypatch.setattr(ry.Session, "ingest", crash)
    with pytest.raises(RuntimeError, match="power cut"):
        ry.finetune(args, robot, limits)
    monkeypatch.undo()
    assert [e["label"] for e in stored(args)] == ["success", "failure", "abort", "failure"]

    args, robot, limits = session(setup, "crash", ["success"])
    sess = ry.finetune(args, robot, limits)  # restart: every labelled episode comes back from disk
    assert sess.steps == 4 and sess.train_episodes == 4
    eps = [e for e in stored(args) if e["label"] in ("success", "failure")]
    assert len(eps) == 4 and sess.replay.rows == sum(len(e["actions"]) for e in eps)
    fresh = ry.Session(args, sess.base, torch.load(args.base_policy, weights_only=False))  # rebuilt twice
    np.testing.assert_array_equal(
        fresh.replay.rewards[: fresh.replay.rows], sess.replay.rewards[: sess.replay.rows]
    )
    torch.testing.assert_close(fresh.hire.neg_buffer.ordered(), sess.hire.neg_buffer.ordered())


def test_episode_editing_follows_the_formula(setup):
    args = ry.Args(task=TASK, encoder="pixel_patches", neg_frames_per_failure=2, image_size=32)
    hire = ry.EpisodeHiRE(args, 2, 32)
    rng = np.random.default_rng(0)
    frames = lambda n: rng.integers(0, 256, (n, 2, 32, 32, 3), dtype=np.uint8)  # noqa: E731
    ok = frames(4)
    r, phi, w = hire.edit(ok, success=True)
    assert w == 1.0 and np.all(phi == 0) and len(hire.pos_buffer) == 4  # empty buffers: Phi = 0
    np.testing.assert_allclose(r, [0, 0, 1], atol=1e-7)
    bad = frames(5)
    x = hire.encode(bad)
    phi_before = hire.potential(x)  # the buffers before the episode edits them
    r, phi, w = hire.edit(bad, success=False)
    end = torch.tensor([0.0, 0.0, 0.0, 1.0])  # the episode's last chunk: potential 0 at its end
    want = ry.shaped_reward(torch.zeros(4), phi_before[:-1], phi_before[1:], end, 0.0, args.gamma, "hire")
    np.testing.assert_allclose(r, want.numpy(), atol=1e-6)  # w_dense = 1 - 1/1 = 0 after one success
    assert w == 0.0 and len(hire.neg_buffer) == 2 and hire.w_dense == 0.5
    torch.testing.assert_close(hire.neg_buffer.ordered(), x[-2:])
    r, phi, w = hire.edit(frames(3), success=False)  # w_dense 0.5: the last chunk ends the episode
    assert w == 0.5 and abs(phi[-1]) > 1e-3  # Phi(s_T) != 0, yet it does not enter: potential 0 at the end
    assert r[-1] == pytest.approx(-w / 8 * phi[-2], abs=1e-6)
    assert r[0] == pytest.approx(w / 8 * (args.gamma * phi[1] - phi[0]), abs=1e-6)


def test_command_line_check_and_clear_errors():
    import subprocess

    def run(*flags):
        cmd = [sys.executable, "real_yam.py", *flags]
        return subprocess.run(
            cmd, capture_output=True, text=True, timeout=300, cwd=ry.Path(ry.__file__).parent
        )

    ok = run("--mode", "check", "--backend", "fake")
    assert ok.returncode == 0 and "check: all ok" in ok.stdout
    bad = run("--mode", "check", "--backend", "real")
    assert bad.returncode == 1 and bad.stderr.strip().splitlines()[-1].startswith(
        "error: the real backend needs"
    )
    missing = run("--mode", "finetune", "--backend", "fake", "--base-policy", "nowhere.pt")
    assert "error: no base policy at nowhere.pt: train one with `python bc_pretrain.py" in missing.stderr
