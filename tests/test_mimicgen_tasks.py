"""MimicGen's tasks as MimicGen builds them: objects, samplers, cameras, success checks, hooks, observables.

The reference numbers are MimicGen's (NVlabs/mimicgen @72bd767 with robosuite 1.4.1), measured on its
compiled classes and written down as facts; the seeded placements are checked against an independent
re-statement of robosuite 1.4.1's sampling rules (draw order, overlap test) with MimicGen's ranges.
"""

import numpy as np
import pytest
import robosuite.utils.transform_utils as T

import robosuite_tasks
from collect_demos import RobosuiteEnv, down_rot, eef_pose, pose_action, rot_z
from conftest import body_pose, park_gripper, set_free_body

TABLE_Z = 0.8
# compiled subtree mass (kg) of each object and its reset height
MASS = {
    "base": 8.77952,
    "piece_1": 0.058956,
    "piece_2": 0.1408,
    "needle_obj": 0.0076,
    "tripod_obj": 0.0180915,
}
RESET_Z = {"base": 0.82, "piece_1": 0.852, "piece_2": 0.881, "needle_obj": 0.82, "tripod_obj": 0.901}
# geom: (half size, centre in the body frame)
GEOMS = {
    "base_0_0_0": ((0.019, 0.019, 0.019), (-0.076, -0.076, 0.0)),
    "base_0_2_4": ((0.019, 0.019, 0.019), (0.0, 0.076, 0.0)),
    "piece_1_0_1_1": ((0.017, 0.017, 0.017), (0.0, 0.0, -0.034)),
    "piece_1_2_1_2": ((0.017, 0.017, 0.017), (0.0, 0.034, 0.034)),
    "piece_2_1_0_0": ((0.02, 0.02, 0.02), (-0.04, -0.04, -0.02)),
    "piece_2_3_1_1": ((0.02, 0.02, 0.02), (0.0, 0.0, 0.06)),
    "needle_obj_needle": ((0.005, 0.06, 0.005), (0.0, -0.02, 0.0)),
    "needle_obj_handle": ((0.02, 0.02, 0.02), (0.0, 0.06, 0.0)),
    "tripod_obj_ring_0": ((0.005, 0.002, 0.002), (0.0, -0.010, 0.078)),
    "tripod_obj_ring_7": ((0.005, 0.002, 0.002), (0.0, 0.010, 0.082)),
    "tripod_obj_ring_19": ((0.005, 0.002, 0.002), (0.0, 0.010, 0.098)),
    "tripod_obj_post_0": ((0.05, 0.05, 0.005), (0.0, 0.0, -0.015)),
    "tripod_obj_post_1": ((0.005, 0.005, 0.043), (0.0, 0.0, 0.033)),
}
N_GEOMS = {"base": 16, "piece_1": 15, "piece_2": 22, "needle_obj": 2, "tripod_obj": 25}
FRICTION = {
    "needle_obj_needle": 0.3,
    "needle_obj_handle": 1.0,
    "tripod_obj_ring_3": 0.3,
    "tripod_obj_post_1": 1.0,
}

# MimicGen's samplers, in order: (object, horizontal radius, x range, y range, yaw range or None, z)
PI = np.pi
SAMPLERS = {
    "three_piece_assembly": [
        ("base", 0.13435, (0, 0), (0, 0), (0.0, 0.0), 0.82),
        ("piece_1", 0.07212, (-0.22, 0.22), (-0.22, 0.22), (1.5708, 1.5708), 0.852),
        ("piece_2", 0.08485, (-0.22, 0.22), (-0.22, 0.22), (1.5708, 1.5708), 0.881),
    ],
    "three_piece_assembly_d1": [
        ("base", 0.13435, (-0.22, 0.22), (-0.22, 0.22), (0.0, 0.0), 0.82),
        ("piece_1", 0.07212, (-0.22, 0.22), (-0.22, 0.22), (1.5708, 1.5708), 0.852),
        ("piece_2", 0.08485, (-0.22, 0.22), (-0.22, 0.22), (1.5708, 1.5708), 0.881),
    ],
    "threading": [
        ("needle_obj", np.hypot(0.02, 0.08), (-0.2, -0.05), (0.15, 0.25), (-2 * PI / 3, -PI / 3), 0.82),
        ("tripod_obj", np.hypot(0.05, 0.05), (0, 0), (-0.15, -0.15), (PI / 2, PI / 2), 0.901),
    ],
    "threading_d1": [
        ("needle_obj", np.hypot(0.02, 0.08), (-0.2, 0.05), (0.15, 0.25), (-7 * PI / 6, PI / 6), 0.82),
        ("tripod_obj", np.hypot(0.05, 0.05), (-0.1, 0.15), (-0.2, -0.1), (PI / 6, 5 * PI / 6), 0.901),
    ],
}
MIMICGEN = list(SAMPLERS)


def reference_placements(task, seed):
    """robosuite 1.4.1's placement draws: 7 joint-noise normals, then per object tries of (x, y) until no
    overlap (horizontal radii) with any object placed before, then the yaw of the valid try."""
    rng = np.random.RandomState(seed)
    rng.randn(7)  # the Panda's initialization noise comes first
    placed, out = [], {}
    for name, radius, xr, yr, yaw_range, z in SAMPLERS[task]:
        while True:
            x, y = rng.uniform(low=xr[0], high=xr[1]), rng.uniform(low=yr[0], high=yr[1])
            if all(np.hypot(x - px, y - py) > radius + pr for px, py, pr in placed):
                break
        yaw = rng.uniform(low=min(yaw_range), high=max(yaw_range))
        placed.append((x, y, radius))
        out[name] = np.array([x, y, z, np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])
    return out


@pytest.fixture(scope="module", params=MIMICGEN)
def env(request):
    env = RobosuiteEnv(request.param, cameras=())
    yield env
    env.close()


def geom(env, name):
    m = env.env.sim.model
    return m.geom_name2id(name)


def test_objects_are_mimicgens(env):
    raw, m = env.env, env.env.sim.model
    for obj in raw.model.mujoco_objects:
        body = m.body_name2id(obj.root_body)
        assert obj.root_body == f"{obj.name}_root" and m.joint_name2id(f"{obj.name}_joint0") >= 0
        assert m.body_subtreemass[body] == pytest.approx(MASS[obj.name], rel=1e-5)
        names = [n for n in (m.geom_id2name(i) for i in range(m.ngeom)) if n and n.startswith(obj.name + "_")]
        assert len(names) == 2 * N_GEOMS[obj.name], obj.name  # a collision and a visual geom per part
        for n in names:
            vis = n.endswith("_vis")
            assert m.geom_group[geom(env, n)] == int(vis) and (m.geom_contype[geom(env, n)] == 0) == vis
    own = [name for name in GEOMS if any(name.startswith(o.name + "_") for o in raw.objects)]
    assert own, "no reference geoms for this task"
    for name in own:
        half, centre = GEOMS[name]
        for n in (name, name + "_vis"):
            np.testing.assert_allclose(m.geom_size[geom(env, n)], half, atol=1e-9)
            np.testing.assert_allclose(m.geom_pos[geom(env, n)], centre, atol=1e-9)
    for name, mu in FRICTION.items():
        if any(name.startswith(o.name + "_") for o in raw.objects):
            assert m.geom_friction[geom(env, name)][0] == pytest.approx(mu)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_seeded_placements_follow_mimicgens_samplers(env, seed):
    env.reset(seed=seed, options={"render": False})
    raw = env.env
    for name, qpos in reference_placements(env.task, seed).items():
        np.testing.assert_allclose(raw.sim.data.get_joint_qpos(f"{name}_joint0"), qpos, atol=1e-12)
        assert qpos[2] == pytest.approx(RESET_Z[name])


def test_ring_centre_is_0189_above_the_table():
    env = RobosuiteEnv("threading", cameras=())
    env.reset(seed=0, options={"render": False})
    d = env.env.sim.data
    ring = np.mean([d.geom_xpos[geom(env, f"tripod_obj_ring_{k}")] for k in range(20)], axis=0)
    assert ring[2] - TABLE_Z == pytest.approx(0.189, abs=1e-9)
    np.testing.assert_allclose(env.env.tripod.ring_size, (0.005, 0.012, 0.012))
    env.close()


@pytest.mark.parametrize(
    "task,swapped",
    [("stack_three", False), ("stack_three_d1", True), ("three_piece_assembly", True)]
    + [("three_piece_assembly_d1", True), ("threading", False), ("threading_d1", False)],
)
def test_cameras_are_swapped_where_mimicgen_swaps_them(task, swapped):
    env = RobosuiteEnv(task, cameras=())
    m = env.env.sim.model
    near, full = (robosuite_tasks.AGENTVIEW, robosuite_tasks.AGENTVIEW_FULL)[:: -1 if swapped else 1]
    for cam, pose in (("agentview", near), ("agentview_full", full)):
        np.testing.assert_allclose(m.cam_pos[m.camera_name2id(cam)], pose[0], atol=1e-6)
        np.testing.assert_allclose(m.cam_quat[m.camera_name2id(cam)], pose[1], atol=1e-3)
    env.close()


# ---------------------------------------------------------------- success verdicts on constructed states
@pytest.mark.parametrize("task", ["three_piece_assembly", "three_piece_assembly_d1"])
def test_three_piece_success_needs_piece_2_seated_and_released(task):
    env = RobosuiteEnv(task, cameras=())
    env.reset(seed=1, options={"render": False})
    park_gripper(env)
    raw = env.env
    base, _ = body_pose(env, "base_root")
    yaw = 0.3  # any yaw shared by the pieces; the base's own yaw is 0
    set_free_body(
        env, "piece_1", np.r_[base[:2], TABLE_Z + 0.051], rot_z(yaw)
    )  # plate on the table in the hole
    assert raw._check_first_piece_is_assembled() and not raw._check_success()
    set_free_body(
        env, "piece_2", np.r_[base[:2], base[2] + 0.099], rot_z(yaw)
    )  # straddling the bar, on the base
    assert raw._get_partial_task_metrics() == {"first_piece_assembled": True, "task": True}
    seated = raw.sim.get_state().flatten()
    for _ in range(10):  # it is a resting state: physics keeps it seated
        raw.step(np.array([0, 0, 0, 0, 0, 0, -1.0]))
    assert raw._check_success()
    set_free_body(env, "piece_2", np.r_[base[:2], base[2] + 0.099 + 0.02], rot_z(yaw))  # hovering 2 cm
    assert raw._check_first_piece_is_assembled() and not raw._check_success()
    # seated but grasped: bring the open gripper down onto the knob and close it
    raw.sim.set_state_from_flattened(seated)
    raw.sim.forward()
    knob = lambda: body_pose(env, "piece_2_root")[0] + np.array([0, 0, 0.062])  # noqa: E731
    grip_rot = down_rot(yaw)
    for target, steps, grip in ((knob() + [0, 0, 0.08], 60, -1.0), (knob(), 50, -1.0), (knob(), 15, 1.0)):
        for _ in range(steps):
            raw.step(pose_action(raw, target, grip_rot, grip))
    assert raw._check_grasp(gripper=raw.robots[0].gripper, object_geoms=raw.piece_2), "test setup: no grasp"
    assert np.linalg.norm(eef_pose(raw)[0] - knob()) < 0.02
    assert raw._get_partial_task_metrics()["first_piece_assembled"] and not raw._check_success()
    env.close()


@pytest.mark.parametrize("task", ["threading", "threading_d1"])
def test_threading_success_is_the_needle_centre_in_the_ring(task):
    env = RobosuiteEnv(task, cameras=())
    env.reset(seed=2, options={"render": False})
    park_gripper(env)
    raw = env.env
    p_t, R_t = body_pose(env, "tripod_obj_root")
    ring = p_t + R_t @ np.array([0.0, 0.0, 0.088])
    # needle body -y (its pointing direction) along the ring axis, tripod body +x
    R_n = R_t @ rot_z(np.pi / 2)
    np.testing.assert_allclose(R_n @ [0, -1.0, 0], R_t[:, 0], atol=1e-12)
    set_free_body(
        env, "needle_obj", ring - R_n @ np.array([0.0, -0.02, 0.0]), R_n
    )  # needle centre at the ring
    assert raw._check_success()
    set_free_body(env, "needle_obj", ring - R_n @ np.array([0.0, -0.08, 0.0]), R_n)  # tip at the ring only
    assert not raw._check_success()
    set_free_body(env, "needle_obj", ring - R_n @ np.array([0.0, -0.02 + 0.011, 0.0]), R_n)  # 1.1 cm short
    assert raw._check_success()
    set_free_body(env, "needle_obj", ring - R_n @ np.array([0.0, -0.02 + 0.013, 0.0]), R_n)  # 1.3 cm short
    assert not raw._check_success()
    env.close()


# ---------------------------------------------------------------- hooks and observables
def in_frame(pa, Ra, pb, Rb):
    return np.r_[Ra.T @ (pb - pa), T.mat2quat(Ra.T @ Rb)]


def test_object_state_layouts_and_values():
    """object-state is 39 / 42 / 28-D in MimicGen's order; every block recomputed from the simulator."""
    expected = {
        "stack_three": 39,
        "three_piece_assembly": 42,
        "threading": 28,
    }
    for task, dim in expected.items():
        env = RobosuiteEnv(task, cameras=())
        env.reset(seed=4, options={"render": False})
        for _ in range(3):
            env.step(np.array([0.3, -0.2, 0.1, 0.1, 0.0, 0.2, -1.0]), render=False)
        raw, obs = env.env, env.robot_obs()
        e_p, e_R = eef_pose(raw)  # the grip site: object_centric-state's frame
        # the frame of the `_to_robot0_eef` observables: the eef observations' own (robot0_eef_quat is the
        # hand body's orientation, 90 degrees about z from the grip site)
        g_p, g_R = obs["robot0_eef_pos"], T.quat2mat(obs["robot0_eef_quat"])
        assert np.abs(g_R - e_R).max() > 0.5
        assert obs["object-state"].shape == (dim,)
        if task == "stack_three":
            A, B, C = (body_pose(env, f"cube{k}_main") for k in "ABC")
            q = [T.mat2quat(X[1]) for X in (A, B, C)]
            want = np.concatenate(
                [A[0], q[0], B[0], q[1], A[0] - e_p, B[0] - e_p, B[0] - A[0], C[0], q[2], C[0] - e_p]
                + [C[0] - A[0], B[0] - C[0]]
            )
        else:
            names = (
                ("base", "piece_1", "piece_2") if task.startswith("three") else ("needle_obj", "tripod_obj")
            )
            parts = []
            for n in names:
                p, R = body_pose(env, f"{n}_root")
                parts += [p, T.mat2quat(R), in_frame(g_p, g_R, p, R)]
            want = np.concatenate(parts)
            keys = ("base", "piece_1", "piece_2") if task.startswith("three") else ("needle", "tripod")
            for k in keys:  # MimicGen's observable names, from obj_body_id's keys
                assert {f"{k}_pos", f"{k}_quat", f"{k}_to_robot0_eef_pos", f"{k}_to_robot0_eef_quat"} <= set(
                    obs
                )
        np.testing.assert_allclose(np.abs(obs["object-state"]), np.abs(want), atol=1e-6)  # quats: sign-free
        if task == "three_piece_assembly":
            (pb, Rb), (p1, R1), (p2, R2) = (
                body_pose(env, f"{n}_root") for n in ("base", "piece_1", "piece_2")
            )
            want = np.concatenate(
                [in_frame(pb, Rb, e_p, e_R), in_frame(p1, R1, e_p, e_R), in_frame(p2, R2, e_p, e_R)]
                + [in_frame(pb, Rb, p1, R1), in_frame(p1, R1, p2, R2)]
            )
            assert obs["object_centric-state"].shape == (35,)
            np.testing.assert_allclose(np.abs(obs["object_centric-state"]), np.abs(want), atol=1e-6)
            assert "world_pose_in_gripper" not in obs and "eef_control_frame_pose" in raw._observables
        # inactive helpers, registered where MimicGen's classes have them
        helpers = {"stack_three": set(), "threading": {"world_pose_in_gripper"}}
        want = helpers.get(task, {"world_pose_in_gripper", "eef_control_frame_pose"})
        have = {k for k in ("world_pose_in_gripper", "eef_control_frame_pose") if k in raw._observables}
        assert have == want and not have & set(obs)
        if "world_pose_in_gripper" in have:
            world = raw._observables["world_pose_in_gripper"]._sensor(None)
            gripper = np.eye(4)
            gripper[:3, :3], gripper[:3, 3] = g_R, g_p
            np.testing.assert_allclose(world @ gripper, np.eye(4), atol=1e-6)
        env.close()


def test_stack_three_hooks():
    env = RobosuiteEnv("stack_three", cameras=())
    env.reset(seed=0, options={"render": False})
    park_gripper(env)
    raw = env.env
    assert {raw.cubeA_body_id, raw.cubeB_body_id, raw.cubeC_body_id} == set(raw.obj_body_id.values())
    set_free_body(env, "cubeB", np.array([0.1, 0.1, TABLE_Z + 0.025]), rot_z(0.0))
    set_free_body(env, "cubeA", np.array([0.1, 0.1, TABLE_Z + 0.0699]), rot_z(0.0))
    assert raw._check_cubeA_lifted() and not raw._check_cubeC_lifted() and raw._check_cubeA_stacked()
    assert raw.staged_rewards() == (0.0, 0.0, 0.0) and not raw._check_success()
    set_free_body(env, "cubeC", np.array([0.1, 0.1, TABLE_Z + 0.1098]), rot_z(0.0))
    assert raw._check_cubeC_stacked() and raw.staged_rewards() == (0.0, 0.0, 1.0) and raw._check_success()
    set_free_body(
        env, "cubeA", np.array([0.3, -0.3, TABLE_Z + 0.0699]), rot_z(0.0)
    )  # floating away from cubeB
    assert not raw._check_cubeA_stacked() and not raw._check_success()
    env.close()


def test_threading_expert_geometry_is_the_tasks():
    """The expert's body-frame constants agree with the compiled needle and tripod."""
    import collect_demos as cd

    env = RobosuiteEnv("threading", cameras=())
    m = env.env.sim.model
    needle, handle = geom(env, "needle_obj_needle"), geom(env, "needle_obj_handle")
    np.testing.assert_allclose(cd.NEEDLE_CENTER, m.geom_pos[needle], atol=1e-12)
    np.testing.assert_allclose(cd.HANDLE_CENTER, m.geom_pos[handle], atol=1e-12)
    np.testing.assert_allclose(cd.TIP, m.geom_pos[needle] - [0, m.geom_size[needle][1], 0], atol=1e-12)
    ring = [geom(env, name) for name in cd.RING_GEOMS]
    assert len(ring) == env.env.tripod.num_ring_geoms
    assert cd.TRIPOD_TOP == pytest.approx(max(m.geom_pos[i][2] + m.geom_size[i][2] for i in ring))
    env.close()


def test_three_piece_expert_geometry_is_the_tasks():
    """The expert's sizes, tops, bottoms and seat heights agree with the compiled objects."""
    import collect_demos as cd

    env = RobosuiteEnv("three_piece_assembly", cameras=())
    raw, m = env.env, env.env.sim.model
    assert (cd.BASE_U, cd.P1_U, cd.P2_U) == (raw.base_size, raw.piece_1_size, raw.piece_2_size)
    for key, obj in (("base", raw.base), ("piece_1", raw.piece_1), ("piece_2", raw.piece_2)):
        ids = [i for i in range(m.ngeom) if (m.geom_id2name(i) or "").startswith(obj.name + "_")]
        top = max(m.geom_pos[i][2] + m.geom_size[i][2] for i in ids)
        assert cd.TOP[key] == pytest.approx(top) and cd.BODY[key] == obj.root_body
        assert cd.RADIUS[key] == pytest.approx(obj.horizontal_radius, abs=1e-5)
        if key in cd.BOTTOM:
            assert cd.BOTTOM[key] == pytest.approx(-min(m.geom_pos[i][2] - m.geom_size[i][2] for i in ids))
    # seats: piece_1's plate on the table inside the hole, piece_2 on the base's top
    assert cd.SEAT_DZ["piece_1"] == pytest.approx(-raw.base_size + cd.BOTTOM["piece_1"])
    assert cd.SEAT_DZ["piece_2"] == pytest.approx(cd.TOP["base"] + cd.BOTTOM["piece_2"])
    env.close()
