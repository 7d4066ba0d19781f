"""Scripted expert demonstrations of the HiRE tasks, written as robomimic-format HDF5.

HiRE (paper Sec. 5.1) pretrains its base policies on robomimic / MimicGen demonstrations, which cannot be
downloaded on the machines this project is built on. This script makes equivalent data: a privileged-state
waypoint expert per task (it reads object poses from the simulator; the policies trained on the data see
only images and proprio), rolled out without rendering; each successful episode is then replayed state by
state to render its observations, as robomimic's `dataset_states_to_obs` does. Failed attempts are
discarded before anything is rendered.

    python collect_demos.py --task stack_three --evaluate-expert 50
    python collect_demos.py --task stack_three --num-demos 100 --output data/stack_three.hdf5
    python collect_demos.py --task lift --convert robosuite_raw_demo.hdf5 --output data/lift_human.hdf5

`--convert` renders observations for a file that has simulator states but no images: robosuite's raw demo
format (`collect_human_demonstrations.py`) or robomimic / MimicGen files.
"""

import json
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import gymnasium as gym
import h5py
import numpy as np
import tyro


@dataclass
class Args:
    task: str = "stack_three"
    """task id (see robosuite_tasks.TASKS)"""
    seed: int = 0
    """first episode seed; attempt k uses seed + k"""
    num_demos: int = 100
    """number of successful demonstrations to write (with --convert: at most this many)"""
    output: Optional[str] = None
    """output HDF5 path (default: data/{task}.hdf5)"""
    image_size: Optional[int] = None
    """square image size (default: the task's policy image size)"""
    cameras: Optional[tuple[str, ...]] = None
    """cameras to render (default: the task's cameras)"""
    fast_render: bool = False
    """no anti-aliasing and no reflections: ~2.5x faster rendering, different images (recorded in the file)"""
    action_noise: float = 0.0
    """std of Gaussian noise added to the expert's arm actions (gripper untouched); recorded actions are noisy"""
    max_attempts_factor: int = 3
    """give up after num_demos * this many attempts"""
    valid_fraction: float = 0.1
    """fraction of demos in mask/valid (the rest in mask/train)"""
    evaluate_expert: int = 0
    """if > 0: only measure the expert's success rate over this many seeded episodes (no rendering)"""
    use_model_file: bool = True
    """with --convert: load each demo's stored model XML (robomimic's replay); off: replay the states in this
    robosuite's own model of the task (for files recorded with another robosuite version)"""
    convert: Optional[str] = None
    """render observations for this states-only HDF5 (robosuite raw demos or robomimic/MimicGen) instead"""


# ==== ENV SETUP ====
# Every script of this project builds its environments with this block (kept byte-identical by
# tests/test_shared_blocks.py). A robosuite task becomes a gymnasium env with 7-D OSC_POSE delta actions in
# [-1, 1] (robosuite's OSC_POSE: 0.05 m and 0.5 rad per step at full scale, world frame; gripper +1 closes)
# and observations {"rgb": (n_cam, H, W, 3) uint8 upright, "proprio": (9,) float32} with proprio =
# eef_pos (3) + eef_quat (4, xyzw) + gripper_qpos (2). Episodes end at the first success (terminated) or at
# the task's horizon (truncated: never bootstrap through it as if it were a terminal state).
#
# Rendering dominates the cost of everything on a CPU (~20-100 ms per two-camera frame vs ~6 ms of physics),
# so frames are rendered only when observed: `chunk=k` executes k actions per `step` (the policy acts in
# chunks of T_a = 8, paper Sec. 3) and renders once at the end; `step(action, render=False)` skips it.
PROPRIO_KEYS = ("robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos")
PROPRIO_DIM = 9


def fast_render_xml(xml: str) -> str:
    """Cheaper rendering of a MuJoCo model: no multisample anti-aliasing, no reflections, 1024 shadow maps.

    Images differ from default rendering, so the setting is stored with every image dataset and checkpoint.
    Idempotent, so it can be applied to model XMLs stored in datasets made either way.
    """
    import xml.etree.ElementTree as ET

    root = ET.fromstring(xml)
    visual = root.find("visual")
    if visual is None:
        visual = ET.SubElement(root, "visual")
    quality = visual.find("quality")
    if quality is None:
        quality = ET.SubElement(visual, "quality")
    quality.set("offsamples", "0")
    quality.set("shadowsize", "1024")
    for material in root.iter("material"):
        material.set("reflectance", "0")
    return ET.tostring(root, encoding="unicode")


class RobosuiteEnv(gym.Env):
    """A task of robosuite_tasks.TASKS as a gymnasium env (images + proprio, sparse success reward).

    The simulator is created here, so vector-env workers each build their own (an OpenGL context created
    before fork crashes the children). `cameras=()` gives a physics-only env (no render context).
    """

    def __init__(self, task, cameras=None, image_size=None, fast_render=False, chunk=1, video_camera=None):
        os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering on CPU (Mesa) and GPU machines
        import robosuite
        import robosuite_tasks

        self.spec_ = robosuite_tasks.get_task(task)
        self.task, self.fast_render, self.chunk = task, bool(fast_render), int(chunk)
        self.cameras = tuple(self.spec_.cameras if cameras is None else cameras)
        self.image_size = int(image_size or self.spec_.image_size)
        self.video_camera = video_camera
        self.horizon = self.spec_.horizon
        self.env_kwargs = dict(
            robots="Panda",
            controller_configs=robosuite.load_controller_config(default_controller="OSC_POSE"),
            has_renderer=False,
            has_offscreen_renderer=False,  # switched on below, so only one render context is ever made
            use_camera_obs=False,  # we render ourselves, only the frames that are observed
            use_object_obs=True,
            control_freq=20,
            horizon=self.horizon,
            ignore_done=True,  # the wrapper owns episode ends
            reward_shaping=False,
        )
        self.env = robosuite.make(self.spec_.env_name, **self.env_kwargs)
        self.env.has_offscreen_renderer = bool(self.cameras) or video_camera is not None
        if self.fast_render:
            self.env.set_xml_processor(fast_render_xml)
        self.env.reset()  # the one hard reset (new model, render context: seconds on a CPU) ...
        self.env.hard_reset = False  # ... then soft resets (~0.03 s), so every seeded reset draws alike
        self._loaded_xml = None
        n = self.image_size
        self.observation_space = gym.spaces.Dict(
            {
                "rgb": gym.spaces.Box(0, 255, (len(self.cameras), n, n, 3), np.uint8),
                "proprio": gym.spaces.Box(-np.inf, np.inf, (PROPRIO_DIM,), np.float32),
            }
        )
        shape = (7,) if self.chunk == 1 else (self.chunk, 7)
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape, np.float32)
        self.t = 0

    # -- observations
    def render_images(self, cameras=None, size=None):
        """(n_cam, H, W, 3) uint8, upright (MuJoCo renders upside down; robomimic stores img[::-1])."""
        size = size or self.image_size
        cams = self.cameras if cameras is None else cameras
        frames = [self.env.sim.render(camera_name=c, width=size, height=size)[::-1] for c in cams]
        return np.stack(frames) if frames else np.zeros((0, size, size, 3), np.uint8)

    def robot_obs(self):
        """robosuite's observation dict (proprio and object state; no images)."""
        return self.env._get_observations(force_update=True)

    def observe(self, render=True, robot_obs=None):
        robot_obs = self.robot_obs() if robot_obs is None else robot_obs
        proprio = np.concatenate([robot_obs[k] for k in PROPRIO_KEYS]).astype(np.float32)
        return {"rgb": self.render_images() if render else None, "proprio": proprio}

    # -- gymnasium API
    def reset(self, seed=None, options=None):
        if seed is not None:
            np.random.seed(seed)  # robosuite draws placements and joint noise from numpy's global RNG
        super().reset(seed=seed)
        self.env.reset()
        self.t = 0
        return self.observe(), {"success": False}

    def step(self, action, render=True):
        """Execute one action (7,) or one chunk (chunk, 7); render once, after the last executed action.

        A chunk stops early at success or the horizon; info["steps"] says how many actions ran and
        info["rewards"] holds their rewards (sparse: 1.0 on the success step).
        """
        actions = np.clip(np.asarray(action, dtype=np.float64).reshape(-1, 7), -1.0, 1.0)
        rewards, video, success, robot_obs = [], [], False, None
        for a in actions:
            robot_obs, _, _, _ = self.env.step(a)
            self.t += 1
            success = bool(self.env._check_success())
            rewards.append(float(success))
            if self.video_camera is not None:
                video.append(self.render_images((self.video_camera,))[0])
            if success or self.t >= self.horizon:
                break
        info = {"success": success, "steps": len(rewards), "rewards": np.array(rewards, np.float32)}
        if video:
            info["video"] = np.stack(video)
        obs = self.observe(render=render, robot_obs=robot_obs)
        return obs, float(sum(rewards)), success, (not success) and self.t >= self.horizon, info

    def close(self):
        self.env.close()

    # -- simulator state (replay of datasets)
    def get_state(self):
        """Flattened simulator state [time, qpos, qvel] (robomimic's `states`)."""
        return np.array(self.env.sim.get_state().flatten())

    def model_xml(self):
        return self.env.sim.model.get_xml()

    def load_model(self, xml):
        """Load a model XML stored in a dataset (asset paths fixed to this robosuite install).

        Reloading makes a new render context (seconds on a CPU), so an XML equal to the loaded one is skipped.
        """
        if xml != self._loaded_xml:
            self.env.reset_from_xml_string(self.env.edit_model_xml(xml))
            self._loaded_xml = xml

    def set_state(self, state):
        self.env.sim.set_state_from_flattened(np.asarray(state))
        self.env.sim.forward()

    def render_settings(self):
        """What determines the images: stored with every image dataset and checkpoint, checked on load."""
        import mujoco

        return {
            "task": self.task,
            "cameras": list(self.cameras),
            "image_size": self.image_size,
            "fast_render": self.fast_render,
            "mujoco": mujoco.__version__,
        }


def make_env(task, seed, cameras=None, image_size=None, fast_render=False, chunk=1, video_camera=None):
    """Thunk for gymnasium's vector envs: the simulator is built inside the worker that calls it."""

    def thunk():
        env = RobosuiteEnv(task, cameras, image_size, fast_render, chunk, video_camera)
        env.action_space.seed(seed)
        return env

    return thunk


# ==== END ENV SETUP ====


# ---------------------------------------------------------------- scripted experts
def rot_z(yaw):
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def mat_to_axis_angle(R):
    """Rotation matrix (3, 3) -> axis * angle (3,), angle in [0, pi]."""
    cos = np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)
    angle = np.arccos(cos)
    if angle < 1e-6:
        return np.zeros(3)
    skew = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if np.pi - angle < 1e-4:
        # near pi the skew part vanishes: take the axis from (R + I) / 2 = a a^T
        M = (R + np.eye(3)) / 2.0
        i = int(np.argmax(np.diag(M)))
        axis = M[:, i] / np.sqrt(max(M[i, i], 1e-12))
        if axis @ skew < 0:
            axis = -axis
        return axis / np.linalg.norm(axis) * angle
    return skew / (2.0 * np.sin(angle)) * angle


def yaw_of(R):
    """Heading of a rotation's x axis about world z."""
    return float(np.arctan2(R[1, 0], R[0, 0]))


def wrap(angle, period=2 * np.pi):
    """Angle wrapped into [-period / 2, period / 2)."""
    return (angle + period / 2) % period - period / 2


def eef_pose(env):
    """World-frame grip-site position (3,) and rotation (3, 3) of robot 0."""
    return np.array(env._eef_xpos), np.array(env._eef_xmat).reshape(3, 3)


def pose_action(env, target_pos, target_rot, grip, pos_gain=1.0):
    """OSC_POSE delta action toward (target_pos, target_rot): clip((target - pos) / 0.05) for position,
    axis-angle(R_target R^T) / 0.5 for rotation (the controller's full-scale step sizes); grip +1 closes."""
    pos, rot = eef_pose(env)
    dpos = np.clip(pos_gain * (np.asarray(target_pos) - pos) / 0.05, -1.0, 1.0)
    drot = np.clip(mat_to_axis_angle(np.asarray(target_rot) @ rot.T) / 0.5, -1.0, 1.0)
    return np.concatenate([dpos, drot, [grip]])


def body_pos(env, name):
    return np.array(env.sim.data.body_xpos[env.sim.model.body_name2id(name)])


def body_mat(env, name):
    return np.array(env.sim.data.body_xmat[env.sim.model.body_name2id(name)]).reshape(3, 3)


OPEN, CLOSE = -1.0, 1.0


class PickPlaceExpert:
    """Waypoint expert for tasks made of "pick object, put it at a target" steps (lift, stack_three).

    Per step: above the object -> descend with yaw aligned (cube symmetry: 90 degrees) -> close ~12 steps
    -> lift -> hold the object above its target at +3 cm -> descend -> open -> lift. Targets are re-read
    every control step (closed loop on the held object's position, not the gripper's).
    Subclasses give `plan()`: a list of (object body, target fn -> object-centre position or None = lift).
    """

    hover, lift_height, grasp_steps, release_steps = 0.08, 0.12, 12, 8

    def __init__(self, env, rng):
        self.env, self.rng = env, rng

    def reset(self):
        self.down = eef_pose(self.env)[1]  # the initial pose points the gripper down
        self.steps = iter(self.plan())
        self.phases = self._next_step()

    def _next_step(self):
        step = next(self.steps, None)
        return iter(()) if step is None else self._pick_place(*step)

    def act(self):
        action = next(self.phases, None)
        while action is None:
            self.phases = self._next_step()
            action = next(self.phases, None)
            if action is None:  # plan finished: hold still, gripper open
                return np.array([0, 0, 0, 0, 0, 0, OPEN], dtype=float)
        return action

    def _aligned(self, obj_rot, ref_rot, period=np.pi / 2):
        return rot_z(wrap(yaw_of(obj_rot) - yaw_of(ref_rot), period)) @ ref_rot

    def _go(self, target_fn, rot, grip, tol, max_steps):
        """Yield actions toward target_fn() until within tol (m) or max_steps."""
        for _ in range(max_steps):
            target = target_fn()
            if np.linalg.norm(target - eef_pose(self.env)[0]) < tol:
                return
            yield pose_action(self.env, target, rot, grip)

    def _pick_place(self, body, target_fn):
        env = self.env
        rot = self._aligned(body_mat(env, body), eef_pose(env)[1])
        up = np.array([0, 0, self.hover])
        yield from self._go(lambda: body_pos(env, body) + up, rot, OPEN, 0.01, 80)
        yield from self._go(lambda: body_pos(env, body), rot, OPEN, 0.005, 40)
        for _ in range(self.grasp_steps):
            yield pose_action(env, body_pos(env, body), rot, CLOSE)
        lift_z = body_pos(env, body)[2] + self.lift_height
        if target_fn is None:  # lift: just raise the object
            yield from self._go(lambda: np.r_[eef_pose(env)[0][:2], lift_z], rot, CLOSE, 0.01, 60)
            return
        yield from self._go(
            lambda: np.r_[eef_pose(env)[0][:2], max(lift_z, target_fn()[2] + 0.06)], rot, CLOSE, 0.02, 60
        )
        # rotate the held object onto the target's yaw (mod 90 degrees)

        def held(offset):
            # eef goal that puts the held object's centre at target + offset
            return lambda: eef_pose(env)[0] + (target_fn() + offset - body_pos(env, body))

        yield from self._go(held(np.array([0, 0, 0.03])), rot, CLOSE, 0.006, 120)
        yield from self._go(held(np.array([0, 0, 0.004])), rot, CLOSE, 0.004, 50)
        for _ in range(self.release_steps):
            yield pose_action(env, eef_pose(env)[0], rot, OPEN)
        top = eef_pose(env)[0] + np.array([0, 0, 0.08])
        yield from self._go(lambda: top, rot, OPEN, 0.02, 30)


class LiftExpert(PickPlaceExpert):
    def plan(self):
        return [("cube_main", None)]


class StackThreeExpert(PickPlaceExpert):
    def plan(self):
        env = self.env

        def on(body, half_below, half_above):
            return lambda: body_pos(env, body) + np.array([0, 0, half_below + half_above])

        return [("cubeA_main", on("cubeB_main", 0.025, 0.02)), ("cubeC_main", on("cubeA_main", 0.02, 0.02))]


EXPERTS = {
    "lift": LiftExpert,
    "stack_three": StackThreeExpert,
    "stack_three_d1": StackThreeExpert,
}


def make_expert(task, env, rng):
    if task not in EXPERTS:
        raise SystemExit(f"error: no scripted expert for task {task!r} yet (have: {', '.join(EXPERTS)})")
    return EXPERTS[task](env, rng)


def rollout_expert(env, expert, seed, action_noise=0.0, rng=None):
    """One physics-only expert episode. Returns (success, states (T+1, D), actions (T, 7))."""
    env.reset(seed=seed)
    expert.reset()
    states, actions = [env.get_state()], []
    for _ in range(env.horizon):
        action = expert.act()
        if action_noise > 0:
            action = action.copy()
            action[:6] += rng.normal(0.0, action_noise, 6)
        action = np.clip(action, -1.0, 1.0)
        _, _, terminated, truncated, info = env.step(action, render=False)
        states.append(env.get_state())
        actions.append(action)
        if terminated or truncated:
            return info["success"], np.array(states), np.array(actions)
    return False, np.array(states), np.array(actions)


def evaluate_expert(task, episodes, seed=0):
    """Success rate of the task's expert over seeded episodes (physics only)."""
    env = RobosuiteEnv(task, cameras=())
    expert = make_expert(task, env.env, np.random.default_rng(seed))
    successes, lengths, start = 0, [], time.time()
    for k in range(episodes):
        ok, states, actions = rollout_expert(env, expert, seed + k)
        successes += int(ok)
        lengths.append(len(actions))
        print(
            f"episode {k + 1}/{episodes} seed {seed + k}: {'success' if ok else 'failure'} in {len(actions)} steps"
            f" | running success {successes / (k + 1):.2f} | {time.time() - start:.0f} s",
            flush=True,
        )
    env.close()
    return successes, lengths


# ---------------------------------------------------------------- robomimic-format HDF5
class DatasetError(ValueError):
    """A dataset file that cannot be used; the message says what to do."""


def replay_observations(env, states, final_action=None):
    """Render robomimic observations for each state by setting it and rendering (dataset_states_to_obs).

    states: [T, D]. Returns dict key -> [T, ...] (images uint8 upright, proprio float).
    If final_action is given, it is executed from the last state and its result appended (next_obs).
    """
    out = {f"{c}_image": [] for c in env.cameras}
    out.update({k: [] for k in PROPRIO_KEYS})
    success = []

    def record():
        robot_obs = env.robot_obs()
        for k in PROPRIO_KEYS:
            out[k].append(np.array(robot_obs[k]))
        for c, img in zip(env.cameras, env.render_images()):
            out[f"{c}_image"].append(img)
        success.append(bool(env.env._check_success()))

    for s in states:
        env.set_state(s)
        record()
    if final_action is not None:
        env.env.step(np.asarray(final_action, dtype=np.float64))
        record()
    return {k: np.stack(v) for k, v in out.items()}, np.array(success)


def robosuite_version():
    import robosuite

    return robosuite.__version__


def env_args(env):
    """robomimic's `data.attrs['env_args']` (type 1 = robosuite) plus the render settings of the images."""
    kwargs = dict(env.env_kwargs)
    kwargs.update(
        camera_names=list(env.cameras),
        camera_heights=env.image_size,
        camera_widths=env.image_size,
        use_camera_obs=bool(env.cameras),
        has_offscreen_renderer=True,
    )
    return {
        "env_name": env.spec_.env_name,
        "env_version": robosuite_version(),
        "type": 1,
        "env_kwargs": kwargs,
        "render": env.render_settings(),
    }


class DemoWriter:
    """Writes demos into `path` atomically: everything goes to a temp file renamed on `close()`."""

    def __init__(self, path, env_meta, extra_attrs=None):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.tmp = self.path.with_name(f".{self.path.name}.tmp-{os.getpid()}")
        self.f = h5py.File(self.tmp, "w")
        self.data = self.f.create_group("data")
        self.data.attrs["env_args"] = json.dumps(env_meta)
        for k, v in (extra_attrs or {}).items():
            self.data.attrs[k] = v
        self.names, self.total = [], 0

    def add(self, states, actions, obs, next_obs, rewards, dones, model_xml):
        name = f"demo_{len(self.names)}"
        g = self.data.create_group(name)
        g.attrs["num_samples"] = len(actions)
        g.attrs["model_file"] = model_xml
        g.create_dataset("states", data=np.asarray(states, np.float64))
        g.create_dataset("actions", data=np.asarray(actions, np.float64))
        g.create_dataset("rewards", data=np.asarray(rewards, np.float64))
        g.create_dataset("dones", data=np.asarray(dones, np.int64))
        for group, values in (("obs", obs), ("next_obs", next_obs)):
            for k, v in values.items():
                if v.dtype == np.uint8:  # images: one chunk per frame, light compression
                    g.create_dataset(
                        f"{group}/{k}",
                        data=v,
                        chunks=(1, *v.shape[1:]),
                        compression="gzip",
                        compression_opts=1,
                    )
                else:
                    g.create_dataset(f"{group}/{k}", data=v)
        self.names.append(name)
        self.total += len(actions)

    def close(self, valid_fraction=0.1, seed=0):
        self.data.attrs["total"] = self.total
        n_valid = int(round(valid_fraction * len(self.names)))
        order = np.random.default_rng(seed).permutation(len(self.names))
        valid = sorted(self.names[i] for i in order[:n_valid])
        train = [n for n in self.names if n not in valid]
        self.f.create_dataset("mask/train", data=np.array(train, dtype="S"))
        self.f.create_dataset("mask/valid", data=np.array(valid, dtype="S"))
        self.f.close()
        os.replace(self.tmp, self.path)

    def abort(self):
        self.f.close()
        self.tmp.unlink(missing_ok=True)


def write_demo(writer, env, states, actions, model_xml):
    """Render a demo's observations from its states and add it: obs_t = o(s_t), next_obs_t = o(s_{t+1}),
    reward r(s_{t+1}) = success, done at success or the last step. states: [T + 1, D], actions: [T, 7]."""
    obs_all, success = replay_observations(env, states)
    obs = {k: v[:-1] for k, v in obs_all.items()}
    next_obs = {k: v[1:] for k, v in obs_all.items()}
    rewards = success[1:].astype(np.float64)
    dones = success[1:].astype(np.int64)
    dones[-1] = 1
    writer.add(states[:-1], actions, obs, next_obs, rewards, dones, model_xml)


def collect(args):
    output = args.output or f"data/{args.task}.hdf5"
    env = RobosuiteEnv(args.task, args.cameras, args.image_size, args.fast_render)
    rng = np.random.default_rng(args.seed)
    expert = make_expert(args.task, env.env, rng)
    extra = {
        "source": "collect_demos.py scripted expert",
        "action_noise": args.action_noise,
        "seed": args.seed,
    }
    writer = DemoWriter(output, env_args(env), extra)
    attempts, start = 0, time.time()
    try:
        while len(writer.names) < args.num_demos:
            if attempts >= args.num_demos * args.max_attempts_factor:
                raise SystemExit(
                    f"error: only {len(writer.names)} successes in {attempts} attempts; nothing written"
                )
            ok, states, actions = rollout_expert(env, expert, args.seed + attempts, args.action_noise, rng)
            attempts += 1
            if ok:
                write_demo(writer, env, states, actions, env.model_xml())
            print(
                f"[{len(writer.names)}/{args.num_demos} demos] attempt {attempts} {'ok' if ok else 'failed'}"
                f" ({len(actions)} steps) | success {len(writer.names) / attempts:.2f}"
                f" | {time.time() - start:.0f} s",
                flush=True,
            )
        writer.close(args.valid_fraction, args.seed)
    except BaseException:
        writer.abort()
        raise
    env.close()
    print(f"wrote {output}: {len(writer.names)} demos, {writer.total} samples, {attempts} attempts")
    return output


def open_hdf5(path):
    """Open a dataset read-only, turning h5py's deep errors into one line."""
    if not Path(path).is_file():
        raise DatasetError(f"{path}: no such file")
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise DatasetError(f"{path}: not a readable HDF5 file (corrupt or truncated?): {e}") from None
    if "data" not in f:
        f.close()
        raise DatasetError(f"{path}: no 'data' group: not a robomimic or robosuite demo file")
    return f


def source_env_name(f, path):
    """env_name of a robomimic (`env_args`) or robosuite raw (`env_info` / `env`) file."""
    attrs = f["data"].attrs
    try:
        if "env_args" in attrs:
            return json.loads(attrs["env_args"])["env_name"]
        if "env_info" in attrs:
            return json.loads(attrs["env_info"])["env_name"]
        if "env" in attrs:
            return str(attrs["env"])
    except (json.JSONDecodeError, KeyError, TypeError) as e:
        raise DatasetError(f"{path}: unreadable env metadata ({e})") from None
    raise DatasetError(f"{path}: no env_args / env_info attribute: cannot tell which task it holds")


def sorted_demos(group):
    return sorted(group.keys(), key=lambda n: int(n.split("_")[-1]) if n.split("_")[-1].isdigit() else n)


def convert(args):
    """Render observations for a states-only file (robosuite raw demos, robomimic/MimicGen without images)."""
    output = args.output or f"data/{args.task}_converted.hdf5"
    env = RobosuiteEnv(args.task, args.cameras, args.image_size, args.fast_render)
    with open_hdf5(args.convert) as f:
        name = source_env_name(f, args.convert)
        if name != env.spec_.env_name:
            raise DatasetError(
                f"{args.convert} holds {name} demos, but --task {args.task} is {env.spec_.env_name}"
            )
        demos = [n for n in sorted_demos(f["data"]) if isinstance(f["data"][n], h5py.Group)][: args.num_demos]
        if not demos:
            raise DatasetError(f"{args.convert}: no demos in 'data'")
        writer = DemoWriter(output, env_args(env), {"source": f"converted from {Path(args.convert).name}"})
        start = time.time()
        try:
            for i, demo in enumerate(demos):
                g = f["data"][demo]
                try:
                    states, actions = np.array(g["states"]), np.array(g["actions"])
                    model_xml = g.attrs["model_file"]
                except (KeyError, OSError) as e:
                    raise DatasetError(
                        f"{args.convert}: {demo} lacks states, actions or model_file ({e})"
                    ) from None
                if states.ndim != 2 or states.shape[1] != env.spec_.state_dim or len(states) != len(actions):
                    raise DatasetError(
                        f"{args.convert}: {demo} has states {states.shape} and actions {actions.shape}; "
                        f"{args.task} needs (T, {env.spec_.state_dim}) states, one per action"
                    )
                if np.abs(actions).max() > 1.0:
                    # teleoperation files can exceed the range; the OSC controller clips its input to
                    # [-1, 1], so clipping here changes nothing that was executed
                    print(f"{demo}: clipping {int((np.abs(actions) > 1).sum())} action entries to [-1, 1]")
                    actions = np.clip(actions, -1.0, 1.0)
                if args.use_model_file:
                    try:
                        env.load_model(model_xml if isinstance(model_xml, str) else model_xml.decode())
                    except (ValueError, RuntimeError) as e:
                        raise DatasetError(
                            f"{args.convert}: the model_file of {demo} does not load in robosuite "
                            f"{robosuite_version()} ({str(e)[:120]}...); files recorded with another robosuite "
                            "version can be replayed in this version's own model with --no-use-model-file"
                        ) from None
                obs_all, success = replay_observations(env, states, final_action=actions[-1])
                obs = {k: v[:-1] for k, v in obs_all.items()}
                next_obs = {k: v[1:] for k, v in obs_all.items()}
                dones = success[1:].astype(np.int64)
                dones[-1] = 1
                writer.add(
                    states, actions, obs, next_obs, success[1:].astype(np.float64), dones, env.model_xml()
                )
                print(
                    f"[{i + 1}/{len(demos)}] {demo}: {len(actions)} steps | {time.time() - start:.0f} s",
                    flush=True,
                )
            writer.close(args.valid_fraction, args.seed)
        except BaseException:
            writer.abort()
            raise
    env.close()
    print(f"wrote {output}: {len(demos)} demos, {writer.total} samples")
    return output


if __name__ == "__main__":
    args = tyro.cli(Args)
    try:
        if args.evaluate_expert > 0:
            successes, lengths = evaluate_expert(args.task, args.evaluate_expert, args.seed)
            n = args.evaluate_expert
            print(f"mean episode length: {np.mean(lengths):.0f} steps")
            print(f"expert success: {successes / n:.2f} ({successes}/{n})")
        elif args.convert:
            convert(args)
        else:
            collect(args)
    except DatasetError as e:
        sys.exit(f"error: {e}")
