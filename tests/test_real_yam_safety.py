"""real_yam.py hardening, without hardware.

No non-finite or unbounded number reaches a robot command, whether it comes from a target (policy, leader)
or from a measurement; a faulty measurement holds the arm and ends the episode "aborted_<reason>"; every
bad command-line value is refused at the door with one line (`error: ...`, no traceback); --backend fake
touches no hardware driver, teleop included; SIGTERM / SIGINT end a run through its cleanup.
"""

import os
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

import real_yam as yr
from conftest import assert_one_line_error, default_sigint, fake_robot

ROOT = Path(yr.__file__).resolve().parent
HOME = np.array(yr.YAM_HOME)
SPECIAL = (np.nan, np.inf, -np.inf, 1e300, -1e300, 1e9, -7.0)


@pytest.fixture(scope="module")
def toy_xml():
    return yr.toy_arm_xml_path()


def corrupt_reads(arm, calls, value, joint=0):
    """arm.read() returns `value` in `joint` on the given (0-based) calls: a faulty encoder / CAN frame."""
    real, n = arm.read, [0]

    def read():
        q, t = real()
        if n[0] in calls:
            q = q.copy()
            q[joint] = value
        n[0] += 1
        return q, t

    arm.read = read


def steady_policy(chunk=8):
    calls = []

    def policy(obs):
        calls.append(obs)
        a = np.zeros((chunk, 7), np.float32)
        a[:, 0] = 0.5
        return a, a

    return policy, calls


def assert_finite_commands(arm):
    assert all(c.shape == (7,) and np.all(np.isfinite(c)) for c in arm.commands), (
        "a non-finite command was sent"
    )


# ---------------------------------------------------------------- properties of the safety filter
def random_joint_vectors(rng, limits, n):
    """Joint vectors [7]: around home (inside the box), anywhere near the limits, or with NaN / inf / huge
    entries in one or several places."""
    lo, hi = np.r_[limits.joint_lo, 0.0], np.r_[limits.joint_hi, 1.0]
    for _ in range(n):
        q = HOME + rng.normal(0, 0.05, 7) if rng.random() < 0.5 else rng.uniform(lo - 0.6, hi + 0.6)
        kind = rng.integers(3)
        if kind == 1:
            q[rng.integers(7)] = SPECIAL[rng.integers(len(SPECIAL))]
        elif kind == 2:
            q[rng.random(7) < 0.4] = SPECIAL[rng.integers(len(SPECIAL))]
        yield q


def distance_outside(q6, limits):
    lo, hi = np.array(limits.joint_lo), np.array(limits.joint_hi)
    return np.maximum(lo - q6, 0.0) + np.maximum(q6 - hi, 0.0)


def assert_safe(q_cmd, events, q_now, limits, fk):
    """The contract of safe_command for any (target, measurement)."""
    problem = yr.measurement_problem(q_now, limits)
    if problem is not None:  # no command at all: the caller holds and aborts
        assert q_cmd is None and events == [problem]
        return
    assert q_cmd.shape == (7,) and np.all(np.isfinite(q_cmd))
    assert limits.gripper_lo <= q_cmd[6] <= limits.gripper_hi
    assert np.abs(q_cmd[:6] - q_now[:6]).max() <= limits.max_joint_step + 1e-9
    assert np.all(distance_outside(q_cmd[:6], limits) <= distance_outside(q_now[:6], limits) + 1e-12)
    if np.all(distance_outside(q_now[:6], limits) == 0):
        assert np.all(distance_outside(q_cmd[:6], limits) == 0)
    held = np.array_equal(q_cmd[:6], q_now[:6])
    pos = fk(q_cmd)
    here = yr.box_distance(fk(np.r_[q_now[:6], q_cmd[6]]), limits)
    assert held or yr.in_workspace(pos, limits) or yr.box_distance(pos, limits) < here


def test_safe_command_output_is_finite_and_bounded_for_any_input(limits, kin):
    rng = np.random.default_rng(0)
    targets = list(random_joint_vectors(rng, limits, 1500))
    nows = list(random_joint_vectors(rng, limits, 1500))
    aborted = 0
    for target, q_now in zip(targets, nows):
        q_cmd, events = yr.safe_command(target, q_now, limits, kin.ee_pos)
        assert_safe(q_cmd, events, q_now, limits, kin.ee_pos)
        aborted += q_cmd is None
    assert 200 < aborted < 1300  # both branches were exercised


def test_safe_command_through_the_action_convention(limits, kin):
    """What run_episode does: policy action (any value) -> target -> filter, from measurements near home."""
    rng = np.random.default_rng(1)
    for _ in range(500):
        a = rng.normal(0, 3, 7)
        a[rng.random(7) < 0.2] = SPECIAL[rng.integers(len(SPECIAL))]
        q_now = HOME + rng.normal(0, 0.05, 7)
        q_cmd, events = yr.safe_command(yr.action_to_target(a, q_now, limits), q_now, limits, kin.ee_pos)
        assert_safe(q_cmd, events, q_now, limits, kin.ee_pos)


@pytest.mark.parametrize(
    "bad, reason",
    [
        (np.nan, "nonfinite_measurement"),
        (np.inf, "nonfinite_measurement"),
        (-np.inf, "nonfinite_measurement"),
        (1e9, "implausible_measurement"),
        (-1e300, "implausible_measurement"),
    ],
)
def test_bad_measurement_gives_no_command(limits, kin, bad, reason):
    for joint in (0, 3, 6):
        q_now = HOME.copy()
        q_now[joint] = bad
        assert yr.measurement_problem(q_now, limits) == reason
        assert yr.safe_command(HOME, q_now, limits, kin.ee_pos) == (None, [reason])
    assert yr.measurement_problem(HOME[:6], limits) == "bad_measurement"
    assert yr.measurement_problem(HOME, limits) is None
    assert (
        yr.measurement_problem(np.r_[0, 0, 0, 0, 0, 0, 1.0], limits) is None
    )  # the folded rest pose is real


def test_failing_forward_kinematics_holds(limits):
    q_cmd, events = yr.safe_command(HOME + 0.01, HOME, limits, lambda q: np.full(3, np.nan))
    np.testing.assert_array_equal(q_cmd[:6], HOME[:6])
    assert any("workspace_hold" in e for e in events)


def test_check_command_is_the_last_line_before_every_arm(toy_xml):
    with pytest.raises(yr.SafetyError, match="not 7 finite numbers"):
        yr.check_command([np.nan] * 7)
    with pytest.raises(yr.SafetyError):
        yr.check_command(HOME[:6])
    robot = fake_robot(toy_xml)
    with pytest.raises(yr.SafetyError):
        robot.arm.command(np.r_[HOME[:6], np.inf])
    assert np.all(np.isfinite(robot.arm.q_cmd))  # the fake arm's target never became non-finite
    sim = yr.make_backend("sim", image_size=32, robot_xml=toy_xml, labels=[], clock=yr.FakeClock())
    ctrl = sim.arm.data.ctrl.copy()
    with pytest.raises(yr.SafetyError):
        sim.arm.command(np.full(7, np.nan))
    np.testing.assert_array_equal(sim.arm.data.ctrl, ctrl)
    sim.disconnect()


def test_safety_limits_refuse_what_they_cannot_enforce():
    cases = [
        (dict(max_joint_step=-1.0), "--max-joint-step"),
        (dict(max_joint_step=float("nan")), "--max-joint-step"),
        (dict(max_joint_step=0.0), "--max-joint-step"),
        (dict(max_joint_step=10.0), "--max-joint-step"),
        (dict(workspace_lo=(0.6, 0.35, 0.5), workspace_hi=(0.15, -0.35, 0.01)), "empty on x, y, z"),
        (dict(workspace_lo=(0.3, 0.0, 0.1), workspace_hi=(0.3, 0.2, 0.4)), "empty on x"),
        (dict(workspace_lo=(float("nan"), 0, 0)), "finite"),
        (dict(workspace_lo=(150.0, -350.0, 10.0), workspace_hi=(600.0, 350.0, 500.0)), "in metres"),
    ]
    for kw, match in cases:
        with pytest.raises(yr.ArgumentError, match=match):
            yr.SafetyLimits(**kw)


# ---------------------------------------------------------------- episodes with faulty measurements
@pytest.mark.parametrize(
    "value, status",
    [(np.nan, "nonfinite_measurement"), (np.inf, "nonfinite_measurement"), (1e9, "implausible_measurement")],
)
def test_faulty_joint_reads_abort_the_episode_with_only_finite_commands(toy_xml, limits, value, status):
    # the review's case: 3 bad reads in a 3-chunk (24-command) episode. Read 0 is chunk 0's observation,
    # reads 1-8 its steps: reads 3-5 are steps 2-4, so steps 0-1 were sent and nothing after
    robot = fake_robot(toy_xml)
    corrupt_reads(robot.arm, {3, 4, 5}, value)
    policy, calls = steady_policy()
    ep = yr.run_episode(robot, policy, limits, hz=10, max_chunks=3)
    assert ep["status"] == f"aborted_{status}"
    assert_finite_commands(robot.arm)
    assert len(robot.arm.commands) == 2 and robot.arm.holds == 1 and len(calls) == 1
    assert ep["actions"].shape == (0, 8, 7) and ep["partial_commands"].shape == (2, 7)
    assert np.all(np.isfinite(robot.arm.q)) and any(status in e for e in ep["safety_events"])


def test_faulty_read_at_a_chunk_boundary(toy_xml, limits):
    robot = fake_robot(toy_xml)
    corrupt_reads(robot.arm, {0, 1, 2}, np.nan, joint=2)  # the very first observation
    policy, calls = steady_policy()
    ep = yr.run_episode(robot, policy, limits, hz=10, max_chunks=3)
    assert ep["status"] == "aborted_nonfinite_measurement"
    assert robot.arm.commands == [] and calls == [] and robot.arm.holds == 1
    robot = fake_robot(toy_xml)
    corrupt_reads(robot.arm, {9}, np.nan)  # chunk 1's observation: chunk 0 gets no after-frame
    ep = yr.run_episode(robot, steady_policy()[0], limits, hz=10, max_chunks=3)
    assert ep["status"] == "aborted_nonfinite_measurement" and len(robot.arm.commands) == 8
    assert ep["actions"].shape == (0, 8, 7) and ep["partial_commands"].shape == (8, 7)
    assert_finite_commands(robot.arm)


def test_non_finite_policy_action_sends_nothing_of_its_chunk(toy_xml, limits):
    robot = fake_robot(toy_xml)
    n = [0]

    def policy(obs):
        n[0] += 1
        a = np.zeros((8, 7), np.float32)
        if n[0] == 2:
            a[5, 3] = np.nan
        return a, a

    ep = yr.run_episode(robot, policy, limits, hz=10, max_chunks=3)
    assert ep["status"] == "aborted_nonfinite_action" and len(robot.arm.commands) == 8
    assert ep["actions"].shape == (1, 8, 7) and ep["rgb"].shape[0] == 2
    assert_finite_commands(robot.arm)


def test_labelled_episode_of_a_faulty_arm_is_stored_aborted_and_streaks_stop(toy_xml, limits, tmp_path):
    robot = fake_robot(toy_xml, labels=["success"])
    corrupt_reads(robot.arm, set(range(40, 10_000)), np.nan)  # the start ramp reads once, then 39 good reads
    store = yr.EpisodeStore(tmp_path / "episodes")
    args = yr.Args(task="yam_bottle_pick_place", horizon=64, control_hz=10.0, base_action_cache=False)
    agent = lambda mode, record, k: steady_policy()[0]  # noqa: E731
    streak = []
    ep, label = yr.labelled_episode(robot, limits, agent, "base", store, {"position": 1}, args, streak)
    assert label == "aborted" and ep["status"] == "aborted_nonfinite_measurement" and len(streak) == 1
    assert robot.labeller.labelled == []  # the operator is never asked to label an aborted episode
    with pytest.raises(yr.SafetyError, match="unusable"):  # the next start ramp refuses the NaN state
        yr.move_to_start(robot, HOME, limits)
    assert_finite_commands(robot.arm)
    # a NaN policy: every episode ends aborted; a good one resets the count, the third in a row stops
    robot = fake_robot(toy_xml, labels=["success"])
    nan_chunk = (np.full((8, 7), np.nan, np.float32),) * 2
    nan_agent = lambda mode, record, k: lambda obs: nan_chunk  # noqa: E731
    streak = []
    for who in (nan_agent, nan_agent, agent, nan_agent, nan_agent):
        ep, label = yr.labelled_episode(robot, limits, who, "base", store, {"position": 1}, args, streak)
        assert label == ("success" if who is agent else "aborted")
    assert [ep["status"] for ep in store.load_all()[-5:]] == ["aborted_nonfinite_action"] * 2 + ["ok"] + [
        "aborted_nonfinite_action"
    ] * 2
    with pytest.raises(yr.HardwareError, match="3 episodes in a row ended aborted_nonfinite_action"):
        yr.labelled_episode(robot, limits, nan_agent, "base", store, {"position": 1}, args, streak)
    assert_finite_commands(robot.arm)


def test_move_to_start_checks_the_measurement_and_caps_the_ramp_speed(toy_xml, kin):
    robot = fake_robot(toy_xml)
    p = kin.ee_pos(HOME)
    wide = yr.SafetyLimits(workspace_lo=tuple(p - 0.6), workspace_hi=tuple(p + 0.6))
    corrupt_reads(robot.arm, {0}, np.nan)
    with pytest.raises(yr.SafetyError, match="nonfinite_measurement"):
        yr.move_to_start(robot, HOME, wide)
    assert robot.arm.commands == []
    with pytest.raises(yr.SafetyError, match="outside the safety limits"):
        yr.move_to_start(robot, np.r_[HOME[:6], np.nan], wide)
    far = HOME.copy()
    far[0] += 1.0  # 1 rad asked in 1 s: stretched to 2 s, 20 commands of one step cap each
    yr.move_to_start(robot, far, wide, duration_s=1.0, hz=10.0)
    cmds = np.array(robot.arm.commands)
    steps = np.abs(np.diff(np.vstack([HOME, cmds]), axis=0))[:, :6].max(1)
    assert len(cmds) == 20 and steps.max() <= wide.max_joint_step + 1e-9
    assert_finite_commands(robot.arm)


# ---------------------------------------------------------------- teleop with faulty leader / follower
def leader_sweep(n=12, cap=0.05):
    traj = np.tile(HOME, (n, 1))
    traj[:, 0] += np.arange(n) * 0.6 * cap
    return traj


def test_teleop_faults_drop_the_demo_and_send_only_finite_commands(toy_xml, limits, tmp_path):
    # a NaN leader reading mid-demo (read 0 syncs, reads 1.. are the demo's steps)
    robot = fake_robot(toy_xml, labels=["success"])
    traj = leader_sweep()
    traj[4, 1] = np.nan
    res = yr.teleop_record(
        robot, yr.FakeLeader(traj, robot.clock), limits, 10, yr.EpisodeStore(tmp_path / "a"), 1, 10
    )
    assert res["saved"] == [] and res["dropped"] >= 1
    assert robot.labeller.labelled[0]["status"] == "aborted_nonfinite_leader"
    assert_finite_commands(robot.arm)
    # the follower's joints going NaN while recording
    robot = fake_robot(toy_xml, labels=["success"])
    corrupt_reads(robot.arm, {3}, np.inf, joint=4)
    res = yr.teleop_record(
        robot, yr.FakeLeader(leader_sweep(), robot.clock), limits, 10, yr.EpisodeStore(tmp_path / "b"), 1, 10
    )
    assert res["saved"] == [] and robot.labeller.labelled[0]["status"] == "aborted_nonfinite_measurement"
    assert_finite_commands(robot.arm)
    # ... or while syncing: no sync, nothing sent
    robot = fake_robot(toy_xml, labels=["abort"])
    corrupt_reads(robot.arm, {0}, np.nan)
    leader = yr.FakeLeader(leader_sweep() + [0.2, 0, 0, 0, 0, 0, 0], robot.clock)  # 0.2 rad away: sync moves
    assert not yr._sync_follower(robot, leader, limits, 10, 0.05, 50)
    assert robot.arm.commands == []


# ---------------------------------------------------------------- the real arm's interface, with a stub driver
class StubDriver:
    """What I2RTArm uses of i2rt's MotorChainRobot, recording every call."""

    def __init__(self, q):
        self._joint_state = SimpleNamespace(pos=np.array(q, np.float64), timestamp=time.time())
        self.sent, self.moves, self.closed = [], [], False

    def command_joint_pos(self, q):
        self.sent.append(np.array(q))

    def move_joints(self, q, time_interval_s):
        self.moves.append((np.array(q), time_interval_s))

    def close(self):
        self.closed = True


def test_real_arm_never_forwards_non_finite_values():
    arm = yr.I2RTArm()
    arm.robot = driver = StubDriver(np.r_[np.nan, HOME[1:]])
    arm.read()
    arm.hold()  # no finite pose to aim at: nothing is sent, the driver keeps its last (filtered) target
    with pytest.raises(yr.SafetyError):
        arm.command(np.full(7, np.nan))
    with pytest.raises(yr.SafetyError):
        arm.move_to(HOME)
    arm.disconnect()  # no ramp from a NaN state, but the driver (its non-daemon thread) is closed
    assert driver.sent == [] and driver.moves == [] and driver.closed and arm.robot is None
    arm.robot = driver = StubDriver(HOME)
    arm.read()
    arm.hold()
    np.testing.assert_array_equal(driver.sent[0], HOME)
    arm.disconnect()  # ramp to rest no faster than 0.5 rad/s: 0.8 rad -> at least 4 s (the default)
    assert driver.closed and len(driver.moves) == 1 and driver.moves[0][1] >= 4.0


def test_robot_connect_failure_disconnects_what_was_connected(toy_xml):
    robot = yr.make_backend("fake", image_size=32, robot_xml=toy_xml, labels=[], clock=yr.FakeClock())
    calls = []
    robot.arm.disconnect = lambda: calls.append("arm")

    def broken():
        raise yr.HardwareError("RealSense 123: no device")

    robot.cameras["wrist"].connect = broken
    with pytest.raises(yr.HardwareError):
        robot.connect()
    assert calls == ["arm"]


# ---------------------------------------------------------------- the door: every Args field
def test_validate_args_refuses_each_bad_value(tmp_path):
    base = dict(mode="check", backend="fake")
    cases = [
        (dict(seed=-1), "--seed"),
        (dict(exp_name=""), "--exp-name"),
        (dict(track=True, wandb_project_name=""), "--wandb-project-name"),
        (dict(can_channel="can 0"), "--can-channel"),
        (dict(leader_channel=""), "--leader-channel"),
        (dict(mode="teleop-record", backend="real", camera_serials=("1", "2"), leader_channel="can0"),
         "--leader-channel"),
        (dict(camera_serials=("12;3", "4")), "--camera-serials"),
        (dict(camera_serials=("1", "1")), "different serials"),
        (dict(backend="real"), "the real backend needs"),
        (dict(robot_xml=str(tmp_path / "none.xml")), "--robot-xml"),
        (dict(control_hz=0.0), "--control-hz"),
        (dict(control_hz=float("inf")), "--control-hz"),
        (dict(control_hz=1000.0), "--control-hz"),
        (dict(horizon=0), "--horizon"),
        (dict(horizon=10**9), "--horizon"),
        (dict(image_size=0), "--image-size"),
        (dict(max_joint_step=float("nan")), "--max-joint-step"),
        (dict(max_joint_step=0.1, control_hz=20.0), "rad/s"),
        (dict(workspace_lo=(0.6, 0.35, 0.5), workspace_hi=(0.15, -0.35, 0.01)), "empty"),
        (dict(workspace_hi=(float("nan"), 0.0, 0.0)), "--workspace-hi"),
        (dict(workspace_lo=(150.0, 0.0, 0.0)), "metres"),
        (dict(scripted_labels="success,sucess"), "--scripted-labels"),
        (dict(num_demos=0), "--num-demos"),
        (dict(num_positions=0), "--num-positions"),
        (dict(warmup_episodes=-1), "--warmup-episodes"),
        (dict(train_steps=-1), "--train-steps"),
        (dict(episodes_every=0), "--episodes-every"),
        (dict(new_episodes=-1), "--new-episodes"),
        (dict(eval_trials_per_position=0), "--eval-trials-per-position"),
        (dict(gamma=1.5), "--gamma"),
        (dict(n_step=0), "--n-step"),
        (dict(tau=0.0), "--tau"),
        (dict(num_critics=0), "--num-critics"),
        (dict(num_candidates=0), "--num-candidates"),
        (dict(num_target_samples=32), "--num-target-samples"),
        (dict(batch_size=0), "--batch-size"),
        (dict(actor_every=0), "--actor-every"),
        (dict(lr=float("nan")), "--lr"),
        (dict(min_lr=1.0), "--min-lr"),
        (dict(weight_decay=-1.0), "--weight-decay"),
        (dict(lr_warmup=1000), "--lr-warmup"),
        (dict(lr_period=0), "--lr-period"),
        (dict(max_grad_norm=0.0), "--max-grad-norm"),
        (dict(hidden_dim=0), "--hidden-dim"),
        (dict(bc_weight=float("inf")), "--bc-weight"),
        (dict(buffer_size=0), "--buffer-size"),
        (dict(expert_share_start=-0.1), "--expert-share-start"),
        (dict(expert_share_end=2.0), "--expert-share-end"),
        (dict(expert_share_iterations=-1), "--expert-share-iterations"),
        (dict(save_every=0), "--save-every"),
        (dict(log_every=0), "--log-every"),
        (dict(threads=-1), "--threads"),
        (dict(device="tpu"), "--device"),
        (dict(encoder="pixel_patches", encoder_weights="w.pt"), "--encoder-weights"),
        (dict(kappa_pos=0.0), "--kappa-pos"),
        (dict(kappa_neg=float("nan")), "--kappa-neg"),
        (dict(contrast_weight=-1.0), "--contrast-weight"),
        (dict(pos_capacity=0), "--pos-capacity"),
        (dict(neg_capacity=0), "--neg-capacity"),
        (dict(neg_frames_per_failure=0), "--neg-frames-per-failure"),
        (dict(encoder_batch=0), "--encoder-batch"),
        (dict(mode="teleop-record", session=str(tmp_path / "f" / "s")), "--session"),
        (dict(mode="teleop-record", session=str(tmp_path / "s"), dataset=str(tmp_path)), "--dataset"),
        (dict(mode="finetune", base_policy=str(tmp_path / "none.pt")), "no base policy at"),
        (dict(mode="finetune", base_policy=str(tmp_path / "f"), dataset=str(tmp_path / "none.hdf5")),
         "--dataset"),
        (dict(mode="finetune", base_policy=str(tmp_path / "f"), encoder_weights=str(tmp_path / "none")),
         "--encoder-weights"),
        (dict(mode="evaluate", base_policy=str(tmp_path / "f"), session=str(tmp_path / "s")),
         "no finetuned policy"),
    ]  # fmt: skip
    (tmp_path / "f").write_text("a file where a directory is expected")
    fields = {k for kw, _ in cases for k in kw}
    assert fields >= set(yr.Args.__dataclass_fields__) - {"mode", "task", "backend", "session", "dataset",
        "base_policy", "eval_policy", "base_action_cache", "compile", "encoder"}  # fmt: skip
    for kw, match in cases:
        with pytest.raises(yr.ArgumentError, match=match):
            yr.validate_args(yr.Args(**(base | kw)))
    yr.validate_args(yr.Args(**base))  # the defaults pass
    assert not (tmp_path / "s").exists()  # the writability probe leaves nothing behind


# ---------------------------------------------------------------- the command line, as a user runs it
def run_cli(flags, env=None, timeout=120):
    cmd = [sys.executable, "real_yam.py", *flags]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, cwd=ROOT, env=env)


def test_command_line_bad_inputs_are_one_line(tmp_path):
    """The review's inputs and one of each error path (tyro's parser, the door, a backend, a loader); the
    other fields are covered in-process by test_validate_args_refuses_each_bad_value."""
    (tmp_path / "bad.xml").write_text("<mujoco><worldbody>")
    (tmp_path / "not_a_checkpoint.pt").write_text("hello")
    fake = ["--mode", "check", "--backend", "fake"]
    cases = [
        (fake + ["--max-joint-step", "-1"], "--max-joint-step"),
        (fake + ["--max-joint-step", "nan"], "--max-joint-step"),
        (fake + ["--max-joint-step", "0"], "--max-joint-step"),
        (fake + ["--max-joint-step", "10"], "--max-joint-step"),
        (fake + ["--workspace-lo", "0.6", "0.35", "0.5", "--workspace-hi", "0.15", "-0.35", "0.01"], "empty"),
        (fake + ["--control-hz", "0"], "--control-hz"),
        (fake + ["--robot-xml", str(tmp_path / "bad.xml")], "--robot-xml"),
        (fake + ["--workspace-lo", "0.9", "-0.1", "0.1", "--workspace-hi", "1.0", "0.1", "0.4"], "check found"),
        (["--mode", "bogus"], "--mode"),
        (["--mode", "finetune", "--backend", "fake", "--session", str(tmp_path / "s"),
          "--base-policy", str(tmp_path / "not_a_checkpoint.pt")], "not a bc_pretrain.py checkpoint"),
        (["--mode", "check", "--backend", "real", "--camera-serials", "1", "2"], "--backend real needs"),
    ]  # fmt: skip
    with ThreadPoolExecutor(3) as pool:  # ~2 s of imports each; 3 at a time on a small machine
        results = list(pool.map(lambda c: run_cli(c[0]), cases))
    for (flags, match), r in zip(cases, results):
        assert_one_line_error(r, match)
        assert len(r.stderr.strip().splitlines()) == 1, (flags, r.stderr)


def poisoned_env(tmp_path):
    """PYTHONPATH with an `i2rt` and a `pyrealsense2` that leave a marker and exit when imported."""
    for name in ("i2rt", "pyrealsense2"):
        pkg = tmp_path / "poison" / name
        pkg.mkdir(parents=True)
        (pkg / "__init__.py").write_text(
            f"import os\nopen(os.environ['POISON_MARKER'], 'a').write('{name}\\n')\nraise SystemExit(99)\n"
        )
    env = dict(os.environ, PYTHONPATH=str(tmp_path / "poison"), POISON_MARKER=str(tmp_path / "imported"))
    return env


def test_fake_teleop_from_the_command_line_touches_no_hardware(tmp_path):
    env = poisoned_env(tmp_path)
    flags = ["--mode", "teleop-record", "--backend", "fake", "--session", str(tmp_path / "s"),
             "--dataset", str(tmp_path / "d.hdf5"), "--scripted-labels", "success", "--num-demos", "1",
             "--horizon", "16"]  # fmt: skip
    r = run_cli(flags, env=env)
    assert r.returncode == 0, r.stderr
    assert "scripted leader" in r.stdout and (tmp_path / "d.hdf5").is_file()
    assert not (tmp_path / "imported").exists()


def test_sigterm_and_sigint_end_a_run_through_its_cleanup(tmp_path):
    """A long fake teleop-record is stopped mid-demo: exit 130, one line, no traceback."""
    procs = {}
    for sig in ("SIGTERM", "SIGINT"):
        flags = ["--mode", "teleop-record", "--backend", "fake", "--session", str(tmp_path / sig),
                 "--dataset", str(tmp_path / f"{sig}.hdf5"), "--scripted-labels", "success",
                 "--horizon", "5000"]  # fmt: skip
        procs[sig] = subprocess.Popen(
            [sys.executable, "-u", "real_yam.py", *flags], cwd=ROOT, text=True, preexec_fn=default_sigint,
            stdout=subprocess.PIPE, stderr=subprocess.PIPE,
        )  # fmt: skip
    try:
        for sig, p in procs.items():
            for line in p.stdout:  # wait until the demo is being recorded (the arm moving)
                if line.startswith("recording"):
                    break
            p.send_signal(getattr(__import__("signal"), sig))
            out, err = p.communicate(timeout=180)  # generous: a loaded CI machine
            assert p.returncode == 130, (sig, err)
            assert "Traceback" not in err and err.strip().splitlines() == [f"interrupted ({sig}): stopped after "
                                                                           "disconnecting the robot"]  # fmt: skip
            assert not (tmp_path / f"{sig}.hdf5").exists()  # the interrupted demo was not exported
    finally:
        for p in procs.values():  # a failed test leaves no long teleop run behind
            if p.poll() is None:
                p.kill()
