"""The ENV SETUP block: chunked stepping, episode ends, seeding, render control, vector envs."""

import gymnasium as gym
import numpy as np
import pytest

from collect_demos import DemoEnv, fast_render_xml, make_env


@pytest.fixture(scope="module")
def lift():
    env = DemoEnv("lift", image_size=32, chunk=8)
    yield env
    env.close()


def lift_cube(env):
    obj = env.env.cube
    qpos = env.env.sim.data.get_joint_qpos(obj.joints[0]).copy()
    qpos[2] += 0.1
    env.env.sim.data.set_joint_qpos(obj.joints[0], qpos)
    env.env.sim.forward()


def test_a_chunk_runs_eight_steps_and_renders_once_at_its_end(lift):
    obs, info = lift.reset(seed=0)
    assert lift.action_space.shape == (8, 7)
    obs, reward, terminated, truncated, info = lift.step(np.zeros((8, 7)))
    assert info["steps"] == 8 and lift.t == 8 and info["rewards"].shape == (8,)
    assert obs["rgb"].shape == (2, 32, 32, 3)
    np.testing.assert_array_equal(obs["rgb"], lift.render_images())  # the frame of the chunk's last state


def test_success_ends_the_episode_inside_a_chunk(lift):
    lift.reset(seed=0)
    lift_cube(lift)
    _, reward, terminated, truncated, info = lift.step(np.zeros((8, 7)))
    assert terminated and not truncated and reward == 1.0 and info["success"] and info["steps"] == 1
    np.testing.assert_array_equal(info["rewards"], [1, 0, 0, 0, 0, 0, 0, 0])  # fixed size, padded


def test_vector_envs_stack_infos_of_chunks_that_end_early():
    envs = gym.vector.SyncVectorEnv(
        [lambda: DemoEnv("lift", cameras=(), chunk=8)] * 2,
        autoreset_mode=gym.vector.AutoresetMode.DISABLED,
    )
    envs.reset(seed=[0, 1])
    lift_cube(envs.envs[0])  # env 0 succeeds on its first step, env 1 runs the whole chunk
    _, rewards, terminated, _, info = envs.step(np.zeros((2, 8, 7)))
    assert (
        list(terminated) == [True, False]
        and list(info["steps"]) == [1, 8]
        and info["rewards"].shape == (2, 8)
    )
    envs.close()


def test_horizon_truncates_and_is_not_a_termination(lift):
    lift.reset(seed=0)
    horizon, lift.horizon = lift.horizon, 10
    try:
        _, _, terminated, truncated, info = lift.step(np.zeros((8, 7)))
        assert not terminated and not truncated and info["steps"] == 8
        _, _, terminated, truncated, info = lift.step(np.zeros((8, 7)))
        assert not terminated and truncated and info["steps"] == 2
    finally:
        lift.horizon = horizon


def test_seeded_resets_repeat_and_differ(lift):
    lift.reset(seed=3)
    a = lift.get_state()
    lift.step(np.full((8, 7), 0.5))
    lift.reset(seed=3)
    np.testing.assert_array_equal(lift.get_state(), a)
    lift.reset(seed=4)
    assert not np.allclose(lift.get_state()[1:], a[1:])


def test_render_false_skips_the_frame(lift):
    obs, _ = lift.reset(seed=0, options={"render": False})
    assert obs["rgb"] is None and obs["proprio"].shape == (9,)
    obs, *_ = lift.step(np.zeros((8, 7)), render=False)
    assert obs["rgb"] is None and obs["proprio"].shape == (9,)


def test_fast_render_changes_the_model_and_the_images():
    xml = '<mujoco><asset><material name="m" reflectance="0.8"/></asset><worldbody/></mujoco>'
    fast = fast_render_xml(xml)
    assert fast_render_xml(fast) == fast  # idempotent: safe on XMLs stored by fast-render datasets
    assert 'reflectance="0"' in fast and 'offsamples="0"' in fast and 'shadowsize="1024"' in fast
    default, quick = (
        DemoEnv("lift", image_size=64),
        DemoEnv("lift", image_size=64, fast_render=True),
    )
    a, b = default.reset(seed=0)[0]["rgb"], quick.reset(seed=0)[0]["rgb"]
    np.testing.assert_array_equal(default.get_state(), quick.get_state())  # same scene ...
    assert np.abs(a.astype(int) - b).mean() > 0.5  # ... rendered differently
    assert quick.render_settings()["fast_render"] and not default.render_settings()["fast_render"]
    default.close(), quick.close()


def test_async_vector_env_builds_simulators_in_workers():
    fns = [make_env("lift", seed=i, image_size=32, chunk=8) for i in range(2)]
    # spawn, not fork: this process already holds OpenGL contexts, and forked children inherit them broken
    envs = gym.vector.AsyncVectorEnv(fns, context="spawn")
    try:
        obs, _ = envs.reset(seed=[0, 1])
        assert obs["rgb"].shape == (2, 2, 32, 32, 3) and obs["proprio"].shape == (2, 9)
        assert not np.allclose(obs["proprio"][0], obs["proprio"][1])  # different seeds, different starts
        obs, rewards, terminated, truncated, infos = envs.step(np.zeros((2, 8, 7)))
        assert rewards.shape == (2,) and list(infos["steps"]) == [8, 8]
    finally:
        envs.close()


def test_run_episodes_gives_every_seed_one_full_episode_whatever_the_worker_count():
    from collect_demos import make_vector_env, run_episodes

    def act(obs):  # open the gripper and move up: never succeeds, so every episode runs to the horizon
        return np.tile(np.r_[0, 0, 0.3, 0, 0, 0, -1.0], (len(obs["proprio"]), 8, 1))

    for num_envs in (1, 2):
        envs = make_vector_env("lift", 0, num_envs, cameras=(), chunk=8)  # physics only: fast
        results = run_episodes(envs, act, [10, 11, 12])
        envs.close()
        assert [(seed, success, steps) for seed, success, steps, _ in results] == [
            (s, False, 200) for s in (10, 11, 12)
        ]


def test_closing_another_in_process_env_leaves_this_ones_frames_intact():
    """1 training + 1 evaluation env both live in the test process (SyncVectorEnv): closing one released
    the GL context the other renders into, and its frames turned to garbage until it made its own current."""
    from collect_demos import make_vector_env

    kw = dict(cameras=("agentview", "robot0_eye_in_hand"), image_size=32, fast_render=True, chunk=8)
    train = make_vector_env("lift", 1, 1, **kw)
    try:
        before = np.array(train.reset(seed=[3])[0]["rgb"])
        other = make_vector_env("lift", 2, 1, **kw)
        other.reset(seed=[5])
        other.close()
        np.testing.assert_array_equal(np.array(train.reset(seed=[3])[0]["rgb"]), before)
    finally:
        train.close()
