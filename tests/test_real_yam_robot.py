"""real_yam.py, robot side (safety, backends, watchdogs, episode storage, teleop, check) without hardware.

A small MJCF arm generated here (6 hinges + 1 slide, position actuators, cameras "base" and "wrist")
stands in for the YAM: forward kinematics, the MuJoCo sim backend and the numpy fake backend all use
it, with a virtual clock so that episodes run in milliseconds. Covered: every safety rule, the action
convention, the stale-data and operator-abort watchdogs, atomic episode storage under a simulated crash,
the robomimic export read the way bc_pretrain.DemoDataset reads it, leader-follower recording, the
read-only check, and that the fake backend never imports i2rt or pyrealsense2.
"""

import json
import os
import sys
import time

import h5py
import numpy as np
import pytest

import real_yam as yr
from conftest import fake_robot

TOY_ARM = yr.TOY_ARM_XML
HOME = np.array(yr.YAM_HOME)


@pytest.fixture(scope="module")
def toy_xml(tmp_path_factory):
    path = tmp_path_factory.mktemp("model") / "toy_yam.xml"
    path.write_text(TOY_ARM)
    return path


def small_policy(chunk=8, delta=0.2):
    """A policy that moves joint 1 by delta * max_joint_step every step and closes the gripper."""
    calls = []

    def policy(obs):
        calls.append(obs)
        a = np.zeros((chunk, 7), np.float32)
        a[:, 0] = delta
        a[:, 6] = 1.0
        return a, np.zeros((chunk, 7), np.float32)

    return policy, calls


# ---------------------------------------------------------------- safety rules
def test_clamp_joint_limits(limits):
    lo, hi = np.array(limits.joint_lo), np.array(limits.joint_hi)
    inside = (lo + hi) / 2
    np.testing.assert_array_equal(yr.clamp_joint_limits(inside, limits), inside)
    out = inside.copy()
    out[1], out[4] = lo[1] - 0.3, hi[4] + 1.0
    got = yr.clamp_joint_limits(out, limits)
    assert got[1] == lo[1] and got[4] == hi[4]
    np.testing.assert_array_equal(np.delete(got, [1, 4]), np.delete(inside, [1, 4]))
    # tighter than the driver, which clips at the model limits +- 0.15 rad
    assert np.all(lo > np.array(yr.YAM_JOINT_LO)) and np.all(hi < np.array(yr.YAM_JOINT_HI))


def test_cap_joint_step(limits):
    now = np.zeros(6)
    small = np.full(6, 0.5 * limits.max_joint_step)
    np.testing.assert_array_equal(yr.cap_joint_step(small, now, limits), small)
    big = np.array([1.0, -0.5, 0.0, 0.0, 0.25, 0.0])
    got = yr.cap_joint_step(big, now, limits)
    assert np.abs(got).max() == pytest.approx(limits.max_joint_step)
    np.testing.assert_allclose(got / np.abs(got).max(), big / np.abs(big).max())  # direction kept


def test_clip_gripper_workspace_and_staleness(limits, kin):
    assert yr.clip_gripper(1.7, limits) == 1.0 and yr.clip_gripper(-0.2, limits) == 0.0
    assert yr.clip_gripper(0.3, limits) == 0.3
    centre = (np.array(limits.workspace_lo) + np.array(limits.workspace_hi)) / 2
    assert yr.in_workspace(centre, limits)
    assert not yr.in_workspace(centre + [0, 0, 0.2], limits)
    assert not yr.in_workspace(centre - [0.2, 0, 0], limits)
    assert not yr.is_stale(10.0, 9.9, 0.25) and yr.is_stale(10.0, 9.7, 0.25)
    assert yr.is_stale(10.0, -np.inf, 0.25) and yr.is_stale(10.0, 11.0, 0.25)  # never / other clock


def test_safe_command_leaves_safe_command_unchanged(limits, kin):
    target = HOME + np.r_[0.5 * limits.max_joint_step, np.zeros(5), -0.5]
    q_cmd, events = yr.safe_command(target, HOME, limits, kin.ee_pos)
    np.testing.assert_array_equal(q_cmd, target)
    assert events == []


def test_safe_command_applies_rules_in_order(limits, kin):
    target = HOME.copy()
    target[1] = -1.0  # below the joint limit and far away
    target[6] = 2.0
    q_cmd, events = yr.safe_command(target, HOME, limits, kin.ee_pos)
    assert q_cmd[6] == 1.0
    assert q_cmd[1] == pytest.approx(HOME[1] - limits.max_joint_step)  # clamped, then capped
    assert any("clamp_joint_limits" in e for e in events) and any("cap_joint_step" in e for e in events)
    q_nan, ev = yr.safe_command(np.full(7, np.nan), HOME, limits, kin.ee_pos)
    np.testing.assert_array_equal(q_nan, HOME)
    assert ev == ["non_finite_target_hold"]


def test_safe_command_holds_when_fk_leaves_box(limits, kin):
    # a box that the home pose touches at its top: any step that raises the tool leaves it
    p = kin.ee_pos(HOME)
    box = yr.SafetyLimits(workspace_lo=tuple(p - 0.2), workspace_hi=tuple(p + [0.2, 0.2, 0.001]))
    up = HOME.copy()
    up[1] += box.max_joint_step  # joint2 lifts the arm
    up[6] = 0.0
    assert kin.ee_pos(up)[2] > p[2] + 0.001
    q_cmd, events = yr.safe_command(up, HOME, box, kin.ee_pos)
    np.testing.assert_array_equal(q_cmd[:6], HOME[:6])  # arm holds
    assert q_cmd[6] == 0.0  # the gripper command still applies
    assert any("workspace_hold" in e for e in events)
    down = HOME.copy()
    down[1] -= box.max_joint_step
    q_ok, ev = yr.safe_command(down, HOME, box, kin.ee_pos)
    np.testing.assert_array_equal(q_ok, down)
    assert ev == []


def test_safe_command_lets_an_arm_outside_the_box_return(limits, kin):
    p = kin.ee_pos(HOME)
    box = yr.SafetyLimits(
        workspace_lo=tuple(p - 0.3), workspace_hi=tuple(p + [0.3, 0.3, -0.05])
    )  # HOME above it
    assert yr.box_distance(p, box) == pytest.approx(0.05) and yr.box_distance(p - [0, 0, 0.1], box) == 0.0
    down, up = HOME.copy(), HOME.copy()
    down[1] -= box.max_joint_step  # lowers the tool: closer to the box, allowed although still outside
    up[1] += box.max_joint_step  # raises it: farther away, held
    q_down, ev_down = yr.safe_command(down, HOME, box, kin.ee_pos)
    q_up, ev_up = yr.safe_command(up, HOME, box, kin.ee_pos)
    np.testing.assert_array_equal(q_down, down)
    assert any("workspace_return" in e for e in ev_down)
    np.testing.assert_array_equal(q_up[:6], HOME[:6])
    assert any("workspace_hold" in e for e in ev_up)


def test_action_convention_and_gripper_sign(limits):
    a = np.array([1.0, -1.0, 0.5, 0, 0, 0, 1.0])
    q = yr.action_to_target(a, HOME, limits)
    np.testing.assert_allclose(q[:6] - HOME[:6], a[:6] * limits.max_joint_step)
    assert q[6] == 0.0  # +1 closes (robosuite's sign) -> driver 0 = closed
    assert yr.action_to_target(np.r_[np.zeros(6), -1.0], HOME, limits)[6] == 1.0  # -1 opens
    assert yr.action_to_target(np.r_[np.zeros(6), 0.0], HOME, limits)[6] == 0.5
    np.testing.assert_allclose(yr.action_to_target(np.full(7, 5.0), HOME, limits)[0], HOME[0] + 0.05)
    np.testing.assert_allclose(yr.target_to_action(q, HOME, limits), a)


def test_kinematics_pose_and_proprio(kin):
    pos, quat = kin.ee_pose(HOME)
    assert pos.shape == (3,) and quat.shape == (4,)
    assert np.linalg.norm(quat) == pytest.approx(1.0) and quat[3] >= 0  # xyzw, w >= 0
    p2 = kin.ee_pos(HOME + np.r_[0.3, np.zeros(6)])  # joint1 turns the arm about z
    assert np.linalg.norm(p2[:2]) == pytest.approx(np.linalg.norm(pos[:2]), abs=1e-9) and p2[1] > pos[1]
    prop = kin.proprio(np.r_[HOME[:6], 0.25])
    assert prop.dtype == np.float32 and prop.shape == (9,)
    np.testing.assert_allclose(prop[7:], [0.25, -0.25])


def test_center_crop_resize():
    img = np.zeros((48, 64, 3), np.uint8)
    img[:, 8:56] = 200  # the centre square
    out = yr.center_crop_resize(img, 16)
    assert out.shape == (16, 16, 3) and out.dtype == np.uint8
    assert np.all(out == 200)  # the crop dropped the black side bands
    grad = np.tile(np.arange(32, dtype=np.uint8)[None, :, None] * 8, (32, 1, 3))
    small = yr.center_crop_resize(grad, 8)
    np.testing.assert_allclose(small[0, :, 0], [12, 44, 76, 108, 140, 172, 204, 236])  # area means
    assert yr.center_crop_resize(small, 16).shape == (16, 16, 3)  # bilinear up


# ---------------------------------------------------------------- fake backend
def test_fake_arm_lag_converges():
    clock = yr.FakeClock()
    arm = yr.FakeArm(home=np.zeros(7), tau_steps=2.0, dt=0.1, clock=clock)
    target = np.r_[np.full(6, 0.4), 1.0]
    arm.command(target)
    clock.sleep(0.1)
    q1, t1 = arm.read()
    np.testing.assert_allclose(q1, target * (1 - np.exp(-0.5)))  # one step of a tau = 2-step lag
    for _ in range(30):
        clock.sleep(0.1)
    q, t = arm.read()
    np.testing.assert_allclose(q, target, atol=1e-5)
    assert t == pytest.approx(t1 + 3.0)
    arm.freeze()
    clock.sleep(1.0)
    assert arm.read()[1] == t  # frozen: the stamp stops


def test_fake_camera_follows_arm_and_is_deterministic():
    clock = yr.FakeClock()
    arm = yr.FakeArm(clock=clock)
    cam = yr.FakeCamera("base", arm, 32, seed=3, clock=clock)
    img0, t0 = cam.read()
    assert img0.shape == (32, 32, 3) and img0.dtype == np.uint8
    np.testing.assert_array_equal(img0, yr.FakeCamera("base", arm, 32, seed=3, clock=clock).read()[0])
    assert not np.array_equal(img0, yr.FakeCamera("base", arm, 32, seed=4, clock=clock).read()[0])
    arm.q[0] += 0.5
    assert not np.array_equal(img0, cam.read()[0])
    cam.freeze()
    clock.sleep(2.0)
    assert cam.read()[1] == pytest.approx(cam.frozen_at[1])


def test_run_episode_shapes_and_motion(toy_xml, limits):
    robot = fake_robot(toy_xml)
    policy, calls = small_policy()
    start = time.perf_counter()
    ep = yr.run_episode(robot, policy, limits, hz=10, max_chunks=3)
    assert time.perf_counter() - start < 5.0  # the virtual clock never really sleeps
    assert ep["status"] == "ok"
    assert ep["rgb"].shape == (4, 2, 32, 32, 3) and ep["rgb"].dtype == np.uint8
    assert ep["proprio"].shape == (4, 9) and ep["joints"].shape == (4, 7) and ep["timestamps"].shape == (4,)
    assert ep["actions"].shape == ep["base_actions"].shape == (3, 8, 7)
    assert ep["commands"].shape == (24, 7)
    assert len(calls) == 3 and calls[0]["rgb"].shape == (2, 32, 32, 3) and calls[0]["proprio"].shape == (9,)
    np.testing.assert_allclose(ep["timestamps"][1:] - ep["timestamps"][:-1], 0.8)  # 8 steps at 10 Hz
    assert ep["joints"][-1, 0] > ep["joints"][0, 0] + 0.05  # joint 1 followed the policy
    assert np.all(ep["actions"][..., 6] == 1.0)  # executed "close" action units
    assert ep["joints"][-1, 6] < 0.1  # the gripper closed
    np.testing.assert_allclose(ep["actions"][0, :, 0], 0.2, atol=1e-6)


def test_stale_camera_before_acting_holds_and_sends_nothing(toy_xml, limits):
    robot = fake_robot(toy_xml)
    robot.cameras["wrist"].freeze()
    robot.clock.sleep(1.0)
    policy, calls = small_policy()
    ep = yr.run_episode(robot, policy, limits, hz=10, max_chunks=3)
    assert ep["status"] == "aborted_stale"
    assert robot.arm.commands == [] and robot.arm.holds >= 1 and calls == []
    assert ep["rgb"].shape[0] == 0 and ep["actions"].shape == (0, 8, 7)
    assert any("wrist" in e for e in ep["safety_events"])


def test_camera_stalling_mid_episode_stops_after_the_chunk(toy_xml, limits):
    robot = fake_robot(toy_xml)
    policy, calls = small_policy()

    def freezing_policy(obs):
        robot.cameras["base"].freeze()  # the camera dies while the first chunk executes
        return policy(obs)

    ep = yr.run_episode(robot, freezing_policy, limits, hz=10, max_chunks=3, stale_retries=3)
    assert ep["status"] == "aborted_stale"
    assert len(robot.arm.commands) == 8  # the first chunk only; nothing after the stale frame
    assert robot.arm.holds == 4  # one hold per try
    assert len(calls) == 1
    # the chunk got no after-frame: no transition, its commands are kept as partial
    assert ep["actions"].shape[0] == 0 and ep["rgb"].shape[0] == 1 and ep["partial_commands"].shape == (8, 7)


def test_stale_joint_state_holds(toy_xml, limits):
    robot = fake_robot(toy_xml)
    policy, _ = small_policy()
    n = {"calls": 0}

    def policy_then_freeze(obs):
        n["calls"] += 1
        if n["calls"] == 2:
            robot.arm.freeze()  # the CAN loop dies at the start of the second chunk
        return policy(obs)

    ep = yr.run_episode(robot, policy_then_freeze, limits, hz=10, max_chunks=3)
    assert ep["status"] == "aborted_stale"
    # the freeze comes right after a fresh read: the stamp ages one step before it is refused
    assert 8 <= len(robot.arm.commands) <= 10 and robot.arm.holds == 1
    assert ep["actions"].shape == (1, 8, 7) and ep["rgb"].shape[0] == 2
    assert any("stale joints" in e for e in ep["safety_events"])


def test_operator_abort_stops_episode(toy_xml, limits):
    robot = fake_robot(toy_xml, abort_at=11)  # 12th poll = step 3 of the second chunk
    policy, calls = small_policy()
    ep = yr.run_episode(robot, policy, limits, hz=10, max_chunks=5)
    assert ep["status"] == "aborted"
    assert len(robot.arm.commands) == 11 and robot.arm.holds == 1 and len(calls) == 2
    assert ep["actions"].shape == (1, 8, 7) and ep["partial_commands"].shape == (3, 7)


def test_run_episode_keeps_arm_in_box(toy_xml, kin):
    p = kin.ee_pos(HOME)
    tight = yr.SafetyLimits(workspace_lo=tuple(p - 0.5), workspace_hi=tuple(p + [0.5, 0.5, 0.01]))
    robot = fake_robot(toy_xml)

    def lift(obs):  # joint2 up at full speed: leaves the box within a few steps
        a = np.zeros((8, 7), np.float32)
        a[:, 1] = 1.0
        return a, a

    ep = yr.run_episode(robot, lift, tight, hz=10, max_chunks=2)
    assert any("workspace_hold" in e for e in ep["safety_events"])
    for q in ep["commands"]:
        assert kin.ee_pos(q)[2] <= p[2] + 0.01 + 1e-9
    assert np.any(ep["actions"][..., 1] == 0.0)  # held steps are recorded as zero motion


def test_move_to_start_refuses_unsafe_pose(toy_xml, limits):
    robot = fake_robot(toy_xml)
    with pytest.raises(ValueError, match="outside the safety limits"):
        yr.move_to_start(robot, yr.YAM_REST, limits)  # folded rest: joints 2, 3 on the model limits
    assert robot.arm.commands == []
    start = HOME + np.r_[0.1, np.zeros(5), -0.5]
    yr.move_to_start(robot, start, limits, duration_s=2.0)
    robot.clock.sleep(2.0)
    np.testing.assert_allclose(robot.arm.read()[0], start, atol=1e-3)


def test_fake_backend_never_imports_hardware_drivers(toy_xml, limits):
    attempted = []

    class Recorder:
        def find_spec(self, name, path=None, target=None):
            if name.split(".")[0] in ("i2rt", "pyrealsense2"):
                attempted.append(name)
            return None

    finder = Recorder()
    sys.meta_path.insert(0, finder)
    try:
        robot = fake_robot(toy_xml, labels=["success"])
        policy, _ = small_policy()
        yr.run_episode(robot, policy, limits, hz=10, max_chunks=1)
        yr.check(robot, limits, duration_s=0.1)
        robot.disconnect()
    finally:
        sys.meta_path.remove(finder)
    assert attempted == []
    assert "i2rt" not in sys.modules and "pyrealsense2" not in sys.modules


def test_check_sends_no_command(toy_xml, limits, capsys):
    robot = fake_robot(toy_xml)
    report = yr.check(robot, limits, duration_s=0.5)
    assert robot.arm.commands == [] and robot.arm.holds == 0
    assert report["ok"] and report["ee"]["in_workspace"] and report["joints"]["fresh"]
    assert report["cameras"]["base"]["shape"] == (32, 32, 3)
    assert 25 <= report["cameras"]["wrist"]["fps"] <= 35  # the fake camera's 30 fps stamps
    assert "tool centre" in capsys.readouterr().out
    robot.arm.freeze()
    robot.clock.sleep(1.0)
    bad = yr.check(robot, limits, duration_s=0.1)
    assert not bad["ok"] and not bad["joints"]["fresh"] and robot.arm.commands == []


# ---------------------------------------------------------------- episodes on disk
def test_episode_store_atomic_save_crash_and_restart(toy_xml, limits, tmp_path, monkeypatch):
    robot = fake_robot(toy_xml)
    policy, _ = small_policy()
    eps = [yr.run_episode(robot, policy, limits, hz=10, max_chunks=2) for _ in range(2)]
    store = yr.EpisodeStore(tmp_path / "episodes")
    p0 = store.save(eps[0], "success", {"task": "bottle_pick_place"})
    p1 = store.save(eps[1], "failure", {"task": "bottle_pick_place"})
    assert [p0.name, p1.name] == ["episode_00000.npz", "episode_00001.npz"] and store.next_index == 2
    before = p1.read_bytes()

    def crash(src, dst):
        raise OSError("power cut")

    monkeypatch.setattr(os, "replace", crash)
    with pytest.raises(OSError, match="power cut"):
        store.save(eps[0], "success", {})
    monkeypatch.undo()
    assert not (store.root / "episode_00002.npz").exists()
    assert p1.read_bytes() == before
    (store.root / ".episode_00002.npz.tmp-999").write_bytes(b"half a file")  # a kill -9 leftover

    restarted = yr.EpisodeStore(tmp_path / "episodes")
    loaded = restarted.load_all()
    assert [e["label"] for e in loaded] == ["success", "failure"]
    assert [p.name for p in restarted.skipped] == [".episode_00002.npz.tmp-999"]
    assert loaded[0]["meta"] == {"task": "bottle_pick_place", "index": 0}
    for ep, got in zip(eps, loaded):
        for k in ("rgb", "proprio", "joints", "actions", "base_actions", "commands", "timestamps"):
            np.testing.assert_array_equal(got[k], ep[k])
        assert got["safety_events"] == ep["safety_events"] and got["status"] == "ok"
    assert restarted.next_index == 2
    assert restarted.save(eps[0], "discard", {}).name == "episode_00002.npz"


@pytest.fixture(scope="module")
def wide(kin):
    """Default limits with a box of +- 0.3 m around home, wide enough for the leader's sweep."""
    p = kin.ee_pos(HOME)
    return yr.SafetyLimits(workspace_lo=tuple(p - 0.3), workspace_hi=tuple(p + 0.3))


def teleop_trajectory(limits, n=12):
    """Leader: sweep joint 1 at 60 % of the step cap, then close the gripper."""
    traj = np.tile(HOME, (n, 1))
    traj[:, 0] += np.arange(n) * 0.6 * limits.max_joint_step
    traj[n // 2 :, 6] = 0.0
    return traj


def test_teleop_record_keeps_success_drops_discard_and_exports(toy_xml, wide, tmp_path):
    limits = wide
    robot = fake_robot(toy_xml, labels=["success", "discard"])
    leader = yr.FakeLeader(teleop_trajectory(limits), clock=robot.clock)
    store = yr.EpisodeStore(tmp_path / "teleop")
    out = tmp_path / "yam_demos.hdf5"
    res = yr.teleop_record(robot, leader, limits, 10, store, num_demos=2, max_steps=10, export_path=out)
    assert res["kept"] == 1 and res["dropped"] == 1 and len(res["saved"]) == 1
    assert len(store.load_all()) == 1
    ep = store.load_all()[0]
    assert ep["actions"].shape == (10, 7) and ep["rgb"].shape == (11, 2, 32, 32, 3)
    assert np.abs(ep["actions"]).max() <= 1.0
    # recorded actions reproduce the sent commands from the measured follower joints (action convention)
    for a, q_cmd, q_now in zip(ep["actions"], ep["commands"], ep["joints"][:-1]):
        np.testing.assert_allclose(yr.action_to_target(a, q_now, limits), q_cmd, atol=1e-6)
    assert np.all(ep["actions"][1:, 0] > 0.3) and ep["joints"][-1, 0] > ep["joints"][0, 0] + 0.1
    assert np.all(ep["actions"][6:, 6] == 1.0)  # leader closed the gripper: +1 = close
    with h5py.File(out, "r") as f:
        assert list(f["data"].keys()) == ["demo_0"]


def test_export_robomimic_layout_matches_demo_dataset(toy_xml, wide, tmp_path):
    limits = wide
    robot = fake_robot(toy_xml, labels=["success", "success"])
    leader = yr.FakeLeader(teleop_trajectory(limits), clock=robot.clock)
    store = yr.EpisodeStore(tmp_path / "teleop")
    yr.teleop_record(robot, leader, limits, 10, store, num_demos=2, max_steps=6)
    demos = store.load_all()
    path = yr.export_robomimic(demos, tmp_path / "d.hdf5", ["base", "wrist"], "bottle_pick_place")
    assert not [p for p in path.parent.iterdir() if p.name.startswith(".")]  # no temp file left
    # read it the way bc_pretrain.DemoDataset does
    with h5py.File(path, "r") as f:
        meta = json.loads(f["data"].attrs["env_args"])
        assert meta["env_name"] == "YAM"
        cams = list(meta.get("render", {}).get("cameras") or meta["env_kwargs"]["camera_names"])
        assert cams == ["base", "wrist"] and meta["render"]["image_size"] == 32
        names = sorted(f["data"].keys(), key=lambda n: int(n.split("_")[-1]))
        train = {x.decode() for x in f["mask/train"][:]}
        assert names == ["demo_0", "demo_1"] and train | {x.decode() for x in f["mask/valid"][:]} == set(
            names
        )
        assert f["data"].attrs["total"] == sum(len(d["actions"]) for d in demos)
        for n, d in zip(names, demos):
            g = f["data"][n]
            actions = np.array(g["actions"], np.float32)
            assert actions.shape == (6, 7) and np.abs(actions).max() <= 1.0
            assert g.attrs["num_samples"] == 6
            proprio = np.concatenate([np.array(g["obs"][k], np.float32) for k in yr_proprio_keys()], axis=1)
            np.testing.assert_allclose(proprio, d["proprio"][:-1])
            for ci, c in enumerate(cams):
                img = np.array(g["obs"][f"{c}_image"])
                assert img.shape == (6, 32, 32, 3) and img.dtype == np.uint8
                np.testing.assert_array_equal(img, d["rgb"][:-1, ci])
                np.testing.assert_array_equal(np.array(g["next_obs"][f"{c}_image"]), d["rgb"][1:, ci])
            assert list(g["dones"][:]) == [0] * 5 + [1] and g["rewards"][-1] == 1.0


def yr_proprio_keys():
    """bc_pretrain / collect_demos PROPRIO_KEYS (not imported: bc_pretrain needs a registered task)."""
    return ("robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos")


# ---------------------------------------------------------------- operator at a terminal
def test_terminal_labeller_over_a_pipe():
    r, w = os.pipe()
    os.write(w, b"x\nd\na\n")
    os.close(w)
    with os.fdopen(r) as stdin:
        lab = yr.TerminalLabeller(stdin=stdin, stdout=open(os.devnull, "w"))
        assert lab.label({"steps": 3}) == "discard"  # the unknown key is skipped
        assert lab.poll_abort() is True
        assert lab.poll_abort() is False and lab.label({}) == "abort"  # end of input: stop


# ---------------------------------------------------------------- MuJoCo sim backend
def test_sim_arm_and_cameras(toy_xml, limits):
    clock = yr.FakeClock()
    robot = yr.make_backend("sim", image_size=32, robot_xml=toy_xml, labels=[], clock=clock)
    q0, _ = robot.arm.read()
    np.testing.assert_allclose(q0, HOME, atol=1e-9)
    frames = {c: cam.read()[0] for c, cam in robot.cameras.items()}
    assert all(f.shape == (32, 32, 3) and f.dtype == np.uint8 for f in frames.values())
    assert frames["base"].std() > 0 and not np.array_equal(frames["base"], frames["wrist"])
    target = HOME + np.r_[0.04, -0.04, 0.03, 0.0, 0.0, 0.0, -1.0]
    target[6] = 0.0
    for _ in range(10):
        robot.arm.command(target)
    q, _ = robot.arm.read()
    assert np.abs(q - target).max() < 0.4 * np.abs(q0 - target).max()  # moved most of the way
    assert q[6] < 0.3  # gripper closing
    assert not np.array_equal(robot.cameras["wrist"].read()[0], frames["wrist"])
    policy, _ = small_policy()
    ep = yr.run_episode(robot, policy, limits, hz=10, max_chunks=1)
    assert ep["status"] == "ok" and ep["rgb"].shape == (2, 2, 32, 32, 3)
    robot.disconnect()


class RunawayLeader:
    """A leader that waits 4 step caps away from the follower (syncing must take capped steps) and, once the
    follower has reached it, runs away at 3 step caps per read until the tool is far outside the box."""

    def __init__(self, limits, clock, arm):
        self.cap, self.clock, self.arm, self.runaway = limits.max_joint_step, clock, arm, 0

    def connect(self):
        pass

    def read(self):
        q = HOME.copy()
        q[0] += 4 * self.cap
        if self.runaway or abs(self.arm.q[0] - q[0]) < 0.02:
            self.runaway += 1
            q[0] += 3 * self.cap * self.runaway
        return q, self.clock.time()


def test_teleop_sends_only_filtered_commands(toy_xml, limits, kin, tmp_path):
    """Whatever the leader does, every command the arm receives (syncing and recording) is step-capped,
    inside the joint limits, and inside the box or a hold."""
    robot = fake_robot(toy_xml, labels=["success"])
    sent, command = [], robot.arm.command

    def spy(q7):  # what the arm is sent, with the pose it measures when it is sent
        sent.append((robot.arm.read()[0], np.array(q7, np.float64)))
        command(q7)

    robot.arm.command = spy
    leader = RunawayLeader(limits, robot.clock, robot.arm)
    res = yr.teleop_record(
        robot, leader, limits, 10, yr.EpisodeStore(tmp_path / "t"), num_demos=1, max_steps=25
    )
    assert res["kept"] == 1 and leader.runaway >= 20  # synced, then recorded the runaway
    lo, hi = np.array(limits.joint_lo), np.array(limits.joint_hi)
    holds = 0
    for q_now, q_cmd in sent:
        assert np.abs(q_cmd[:6] - q_now[:6]).max() <= limits.max_joint_step + 1e-9
        assert np.all(q_cmd[:6] >= lo - 1e-12) and np.all(q_cmd[:6] <= hi + 1e-12)
        hold = np.array_equal(q_cmd[:6], q_now[:6])
        assert hold or yr.in_workspace(kin.ee_pos(q_cmd), limits)
        holds += hold
    assert holds > 0, "the leader never drove the tool out of the box: the test shows nothing"
