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

import contextlib
import errno
import importlib
import io
import json
import multiprocessing
import os
import re
import signal
import sys
import tempfile
import threading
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
    """task id (TASKS)"""
    seed: int = 0
    """first episode seed; attempt k uses seed + k"""
    num_demos: int = 100
    """number of successful demonstrations to write (with --convert: at most this many)"""
    output: Optional[str] = None
    """output HDF5 path (default: data/{task}.hdf5)"""
    image_size: Optional[int] = None
    """square image size, 1 to 1024 (default: the task's policy image size)"""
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
    cpu_scale: bool = False
    """the README's 2-core data (CPU_SCALE: 64 px, fast rendering), as the RL scripts' --cpu-scale make it"""


CPU_SCALE = dict(image_size=64, fast_render=True)
"""What --cpu-scale changes (flags given explicitly win); the CPU-scale base policies train on such data."""
CPU_SCALE_TASKS = {"stack_three": dict(num_demos=200)}
"""--cpu-scale's additions per task: the data of the README's live CPU-scale stack_three base policy (180
training demos of 200, with bc_pretrain.py's lr 1e-3 for 10000 steps; 50 demos at lr 1e-4 gave 0 %)."""


def apply_cpu_scale(args):
    """--cpu-scale: the CPU_SCALE values (and the task's CPU_SCALE_TASKS) for the fields left at their
    defaults, each printed."""
    changes = {**CPU_SCALE, **CPU_SCALE_TASKS.get(args.task, {})} if args.cpu_scale else {}
    for k, v in changes.items():
        if getattr(args, k) == getattr(Args, k) != v:
            print(f"--cpu-scale: {k} = {v} (default {getattr(Args, k)})")
            setattr(args, k, v)
    return args


# ==== ENV SETUP ====
# Every script's envs (copies: tools/sync_blocks.py): a robosuite task as a gymnasium env, 7-D OSC_POSE delta
# actions in [-1, 1] (0.05 m, 0.5 rad per step at full scale, world frame; gripper +1 closes), observations
# {"rgb": (n_cam, H, W, 3) uint8 upright, "proprio": (9,) float32 = eef_pos, eef_quat (xyzw), gripper_qpos}.
# An episode ends at success (terminated) or the horizon (truncated: never bootstrap through it). On a CPU
# rendering 2 cameras costs ~20-100 ms (physics ~6 ms): `chunk=k` runs k actions per frame (T_a = 8, Sec. 3).
PROPRIO_KEYS = ("robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos")
PROPRIO_DIM = 9
CONTROLLER_STATE = ("initial_joint", "initial_ee_pos", "initial_ee_ori_mat")  # set at reset, used every step


@dataclass(frozen=True)
class TaskSpec:
    env_name: str  # robosuite environment class
    horizon: int  # episode length in env steps (paper Table 4)
    cameras: tuple[str, ...]  # what the policy and the reward observe, base camera first
    image_size: int  # default policy image size (square)
    state_dim: int  # size of `env.sim.get_state().flatten()` = [time, qpos, qvel]


TASK_CAMERAS = ("agentview", "robot0_eye_in_hand")
TASKS = {
    # The five simulated tasks (paper Sec. 5.1): lift and tool_hang are robosuite's; the MimicGen ones (_d1:
    # wider initial states) NVlabs MimicGen's where installed, else robosuite_tasks.py's (register_task_env).
    "lift": TaskSpec("Lift", 200, TASK_CAMERAS, 96, 32),
    "stack_three": TaskSpec("StackThree_D0", 400, TASK_CAMERAS, 96, 58),
    "stack_three_d1": TaskSpec("StackThree_D1", 400, TASK_CAMERAS, 96, 58),
    "three_piece_assembly": TaskSpec("ThreePieceAssembly_D0", 500, TASK_CAMERAS, 96, 58),
    "three_piece_assembly_d1": TaskSpec("ThreePieceAssembly_D1", 500, TASK_CAMERAS, 96, 58),
    "threading": TaskSpec("Threading_D0", 400, TASK_CAMERAS, 96, 45),
    "threading_d1": TaskSpec("Threading_D1", 400, TASK_CAMERAS, 96, 45),
    "tool_hang": TaskSpec("ToolHang", 700, ("sideview", "robot0_eye_in_hand"), 240, 58),
}
REAL_TASKS = {
    # The real-robot tasks (paper Sec. 5.3, an I2RT YAM arm; real_yam.py keeps the same rows): no simulator,
    # so bc_pretrain.py trains on their teleoperated demos without rollouts. Horizon in 10 Hz control steps.
    "yam_bottle_pick_place": TaskSpec("YAM_BottlePickPlace", 400, ("base", "wrist"), 96, 0),
    "yam_towers_of_hanoi": TaskSpec("YAM_TowersOfHanoi", 800, ("base", "wrist"), 96, 0),
}


def get_task(task):
    if task not in TASKS and task not in REAL_TASKS:
        raise ValueError(f"unknown task {task!r}; choose one of: {', '.join([*TASKS, *REAL_TASKS])}")
    return TASKS.get(task) or REAL_TASKS[task]


def register_task_env(task):
    """Register the task's class: robosuite's, else NVlabs MimicGen's, else robosuite_tasks.py's beside us."""
    from robosuite.environments.base import REGISTERED_ENVS

    name = get_task(task).env_name
    for module in ("stack", "three_piece_assembly", "threading", None):  # MimicGen's modules, then ours
        if name not in REGISTERED_ENVS:
            with contextlib.suppress(ImportError):  # not installed, or PyPI's unrelated `mimicgen`
                importlib.import_module(f"mimicgen.envs.robosuite.{module}" if module else "robosuite_tasks")
    if name not in REGISTERED_ENVS:
        hint = "install NVlabs MimicGen, or copy robosuite_tasks.py from this project beside the script"
        raise ValueError(f"--task {task} needs MimicGen's {name}: {hint}")


def task_stages(env):
    """{sub-goal: holds now} in task order, then success: MimicGen's hooks (robosuite_tasks.py's too)."""

    def grasp(obj):
        return env._check_grasp(gripper=env.robots[0].gripper, object_geoms=obj)

    name, stages = type(env).__name__, {}
    if name.startswith("StackThree"):
        stages = dict(grasp_A=grasp(env.cubeA), A_on_B=env._check_cubeA_stacked(), grasp_C=grasp(env.cubeC))
    elif name.startswith("ThreePieceAssembly"):
        first_in = env._get_partial_task_metrics()["first_piece_assembled"]
        stages = dict(grasp_piece_1=grasp(env.piece_1), piece_1_in=first_in, grasp_piece_2=grasp(env.piece_2))
    elif name.startswith("Threading"):
        stages = {"grasp_needle": grasp(env.needle)}
    elif name == "Lift":
        stages = {"grasp_cube": grasp(env.cube)}
    elif name == "ToolHang":
        stages = {"frame_assembled": env._check_frame_assembled()}
    return {k: bool(v) for k, v in {**stages, "success": env._check_success()}.items()}


def fast_render_xml(xml):
    """Cheaper rendering (no MSAA, no reflections, 1024 shadow maps): other images, so datasets store it."""
    import xml.etree.ElementTree as ET

    node = root = ET.fromstring(xml)
    for tag in ("visual", "quality"):  # found or added
        node = node.find(tag) if node.find(tag) is not None else ET.SubElement(node, tag)
    node.attrib.update(offsamples="0", shadowsize="1024")
    for material in root.iter("material"):
        material.set("reflectance", "0")
    return ET.tostring(root, encoding="unicode")


class RobosuiteEnv(gym.Env):
    """A task of TASKS as a gymnasium env, its simulator built here so that each vector-env worker builds its
    own. `cameras=()`: physics only; `video_camera` adds info["video"]; `track_stages` info["stages"] (the
    task_stages held at any step so far); `step_obs` each step's rgb and proprio; `policy_env`: env_side()."""

    def __init__(self, task, cameras=None, image_size=None, fast_render=False, chunk=1, video_camera=None,
                 track_stages=False, step_obs=False, policy_env=None):  # fmt: skip
        os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering on CPU (Mesa) and GPU machines
        import robosuite

        self.task, self.spec_ = task, get_task(task)
        register_task_env(task)
        self.cameras = tuple(self.spec_.cameras if cameras is None else cameras)
        self.image_size, self.fast_render = int(image_size or self.spec_.image_size), bool(fast_render)
        self.chunk, self.video_camera, self.horizon, self.t = int(chunk), video_camera, self.spec_.horizon, 0
        self.track_stages, self.step_obs, self.reached = bool(track_stages), bool(step_obs), {}
        # no camera obs (frames observed are rendered here, in one render context), no episode ends (ours)
        osc = robosuite.load_controller_config(default_controller="OSC_POSE")
        self.env_kwargs = dict(robots="Panda", controller_configs=osc, use_object_obs=True)
        self.env_kwargs.update(has_renderer=False, control_freq=20, horizon=self.horizon, ignore_done=True)
        self.env_kwargs.update(has_offscreen_renderer=False, use_camera_obs=False, reward_shaping=False)
        # model parameters drawn at build (Lift's cube size) from a fixed seed: the same objects in every env
        rng_state = np.random.get_state()
        np.random.seed(0)
        self.env = robosuite.make(self.spec_.env_name, **self.env_kwargs)
        self.env.has_offscreen_renderer = bool(self.cameras) or video_camera is not None
        if self.fast_render:
            self.env.set_xml_processor(fast_render_xml)
        self.env.reset()  # the one hard reset (new model, render context: seconds on a CPU) ...
        self.env.hard_reset = False  # ... then soft resets (~0.03 s), so every seeded reset draws alike
        np.random.set_state(rng_state)
        rgb = gym.spaces.Box(0, 255, (len(self.cameras), self.image_size, self.image_size, 3), np.uint8)
        spaces = dict(rgb=rgb, proprio=gym.spaces.Box(-np.inf, np.inf, (PROPRIO_DIM,), np.float32))
        if self.step_obs:  # after each action of a chunk; padded with the last frame after an episode's end
            spaces["rgb_steps"] = gym.spaces.Box(0, 255, (self.chunk, *rgb.shape), np.uint8)
            spaces["proprio_steps"] = gym.spaces.Box(-np.inf, np.inf, (self.chunk, PROPRIO_DIM), np.float32)
        self.observation_space = gym.spaces.Dict(spaces)
        self.action_space = gym.spaces.Box(-1, 1, (7,) if self.chunk == 1 else (self.chunk, 7), np.float32)
        # the base policy's actions are min-max normalised (BasePolicy.env_side): de-normalised in step
        self.policy_env = dict(policy_env or {})
        self.action_min = np.asarray(self.policy_env.get("action_min", -1.0), np.float64)
        self.action_max = np.asarray(self.policy_env.get("action_max", 1.0), np.float64)
        model = self.env.sim.model  # cameras moved as the release's tool_hang XML does, on the loaded model
        for name, cam in (self.policy_env.get("camera_overrides") or {}).items():
            i, quat = model.camera_name2id(name), np.asarray(cam["quat"], np.float64)
            model.cam_pos[i], model.cam_quat[i] = cam["pos"], quat / np.linalg.norm(quat)  # as MuJoCo's
            model.cam_fovy[i] = cam.get("fovy", model.cam_fovy[i])

    def render_images(self, cameras=None):
        """(n_cam, H, W, 3) uint8, upright (MuJoCo renders upside down; robomimic stores img[::-1])."""
        size, cams = self.image_size, self.cameras if cameras is None else cameras
        context = getattr(self.env.sim, "_render_context_offscreen", None)
        if cams and context is not None:  # robosuite renders into whichever GL context is current: with two
            context.gl_ctx.make_current()  # envs in one process (train, eval): closing one unbinds ours
        frames = [self.env.sim.render(camera_name=c, width=size, height=size)[::-1] for c in cams]
        return np.stack(frames) if frames else np.zeros((0, size, size, 3), np.uint8)

    def robot_obs(self):  # robosuite's observation dict: proprio and object state, no images
        return self.env._get_observations(force_update=True)

    def observe(self, render=True, robot_obs=None):
        robot_obs = self.robot_obs() if robot_obs is None else robot_obs
        proprio = np.concatenate([robot_obs[k] for k in PROPRIO_KEYS]).astype(np.float32)
        return {"rgb": self.render_images() if render else None, "proprio": proprio}

    def with_steps(self, steps):  # padded with the last after an episode's end: vector envs stack them
        steps = steps + steps[-1:] * (self.chunk - len(steps))
        return dict(steps[-1], **{f"{k}_steps": np.stack([o[k] for o in steps]) for k in ("rgb", "proprio")})

    def reset(self, seed=None, options=None):
        """options={"render": False} skips the first frame (a caller that renders by replay later)."""
        if seed is not None:
            np.random.seed(seed)  # robosuite draws placements and joint noise from numpy's global RNG
        super().reset(seed=seed)
        self.env.reset()
        self.t, self.reached = 0, task_stages(self.env) if self.track_stages else {}
        obs = self.observe(render=(options or {}).get("render", True))
        return self.with_steps([obs]) if self.step_obs else obs, {"success": False}

    def step(self, action, render=True):
        """Action (7,) or chunk (chunk, 7), rendered at the end: info["steps"] ran, their 0-padded rewards."""
        actions = np.asarray(action, dtype=np.float64).reshape(-1, 7)
        if self.policy_env:
            actions = (actions + 1) / 2 * (self.action_max - self.action_min) + self.action_min
        actions = np.clip(actions, -1.0, 1.0)  # robosuite clips its controller inputs there too
        t0, video, steps, success, robot_obs = self.t, [], [], False, None
        for a in actions:
            robot_obs = self.env.step(a)[0]
            self.t += 1
            if self.step_obs and render:
                steps.append(self.observe(robot_obs=robot_obs))
            success = bool(self.env._check_success())
            for name, holds in (task_stages(self.env) if self.track_stages else {}).items():
                self.reached[name] |= holds
            if self.video_camera is not None:
                video.append(self.render_images((self.video_camera,))[0])
            if success or self.t >= self.horizon:
                break
        info = {"success": success, "steps": self.t - t0, "rewards": np.zeros(self.chunk, np.float32)}
        info["rewards"][self.t - t0 - 1] = success
        if self.track_stages:
            info["stages"] = dict(self.reached)
        if video:
            info["video"] = np.stack(video + video[-1:] * (self.chunk - len(video)))
        obs = self.with_steps(steps) if steps else self.observe(render, robot_obs)
        return obs, float(success), success, (not success) and self.t >= self.horizon, info

    def close(self):
        self.env.close()

    @property
    def snapshot_state(self):
        """What continues the episode bit-identically (RL resume, via set_attr): MuJoCo's integration state,
        the step counters, the gripper's integrated command and OSC's reset draws (its nullspace target)."""
        import mujoco

        m, d, kind = self.env.sim.model._model, self.env.sim.data._data, mujoco.mjtState.mjSTATE_INTEGRATION
        state = np.empty(mujoco.mj_stateSize(m, kind))
        mujoco.mj_getState(m, d, state, kind)
        ctrl = [{k: np.array(getattr(r.controller, k)) for k in CONTROLLER_STATE} for r in self.env.robots]
        grippers = [np.array(r.gripper.current_action) for r in self.env.robots]
        clock = dict(t=self.t, timestep=self.env.timestep, cur_time=self.env.cur_time)
        return dict(clock, mj_state=state, controllers=ctrl, grippers=grippers)

    @snapshot_state.setter
    def snapshot_state(self, snap):
        import mujoco

        m, d = self.env.sim.model._model, self.env.sim.data._data
        mujoco.mj_setState(m, d, np.asarray(snap["mj_state"]), mujoco.mjtState.mjSTATE_INTEGRATION)
        mujoco.mj_forward(m, d)
        self.t, self.env.timestep, self.env.cur_time = snap["t"], snap["timestep"], snap["cur_time"]
        for r, gripper, controller in zip(self.env.robots, snap["grippers"], snap["controllers"]):
            r.gripper.current_action = np.array(gripper)
            r.controller.new_update = True  # the controller caches the arm's kinematics: refresh at next use
            for k, v in controller.items():
                setattr(r.controller, k, np.array(v))
        self.robot_obs()  # as after a step: robosuite's observables keep state that the next step reads


def make_env(task, seed, **kwargs):
    """Thunk for vector envs: a spawned worker ignores Ctrl-C (the parent closes it) and exits as soon as its
    parent is gone, however it ended (even SIGKILL): no orphaned simulator holds a gigabyte."""

    def exit_with_parent(parent):
        while os.getppid() == parent:
            time.sleep(0.5)
        os._exit(1)

    def thunk():
        if multiprocessing.parent_process() is not None:  # a spawned worker, not in-process
            signal.signal(signal.SIGINT, signal.SIG_IGN)
            threading.Thread(target=exit_with_parent, args=(os.getppid(),), daemon=True).start()
        env = RobosuiteEnv(task, **kwargs)
        env.action_space.seed(seed)
        return env

    return thunk


CLOSE_TIMEOUT = 10.0  # envs.close(timeout=): after Ctrl-C between two workers' results it waited forever


def make_vector_env(task, seed, num_envs, **kwargs):
    """num_envs workers (in-process when 1), no autoreset. Spawned (a forked child inherits OpenGL state
    broken), env code by value, the main module hidden: workers never import torch (docs/faults.md)."""
    fns = [make_env(task, seed + i, **kwargs) for i in range(num_envs)]
    mode = gym.vector.AutoresetMode.DISABLED
    if num_envs == 1:
        return gym.vector.SyncVectorEnv(fns, autoreset_mode=mode)
    if __name__ != "__main__":  # imported (tests, benchmarks): pickle this module's code by value too
        importlib.import_module("cloudpickle").register_pickle_by_value(sys.modules[__name__])
    main = sys.modules["__main__"]
    main_file = main.__dict__.pop("__file__", None)  # spawn would re-run the main script in each worker
    try:
        return gym.vector.AsyncVectorEnv(fns, context="spawn", autoreset_mode=mode)
    finally:
        if main_file is not None:
            main.__file__ = main_file


def run_episodes(envs, act, seeds, on_episode=None, on_step=None):
    """One episode per seed, workers refilled as their episodes end; act(obs) -> [num_envs, ...] actions.
    on_episode(results so far) after each episode; on_step(obs, info, current seed of each worker) after the
    first reset (info {}) and every step, before refills. Returns [(seed, success, steps, return)] by seed."""
    n, queue, results = envs.num_envs, list(seeds), []
    current = [queue.pop(0) if queue else None for _ in range(n)]
    steps, returns = np.zeros(n, int), np.zeros(n)
    on_step, on_episode = on_step or (lambda *_: None), on_episode or (lambda _: None)
    obs, _ = envs.reset(seed=[c or 0 for c in current])
    on_step(obs, {}, list(current))
    while any(c is not None for c in current):
        obs, reward, terminated, truncated, info = envs.step(act(obs))
        obs = {k: np.array(v) for k, v in obs.items()}  # copy out of shared memory before a partial reset
        on_step(obs, info, list(current))
        steps, returns, done = steps + info["steps"], returns + reward, np.zeros(n, bool)
        for i in np.flatnonzero(terminated | truncated):
            if current[i] is not None:
                results.append((current[i], bool(terminated[i]), int(steps[i]), float(returns[i])))
                on_episode(results)
                current[i], steps[i], returns[i] = (queue.pop(0) if queue else None), 0, 0.0
                done[i] = current[i] is not None
        if done.any():
            fresh, _ = envs.reset(seed=[c or 0 for c in current], options={"reset_mask": done})
            for k in obs:
                obs[k][done] = fresh[k][done]
    return sorted(results)


def duration(seconds):  # 05:07, 1:02:03; infinite or NaN: ?
    from tqdm import tqdm

    return tqdm.format_interval(seconds) if seconds < float("inf") else "?"


class Progress:
    """A tqdm bar on a terminal; in logs the caller's line + ` | RATE UNIT/s | ETA T`, at most one per
    `interval` s and always the last. `initial`: work done before this process (a resumed run)."""

    def __init__(self, total, unit, initial=0, interval=0.0):
        from tqdm import tqdm

        self.bar = tqdm(total=total, initial=initial, unit=f" {unit}", leave=False, disable=None)
        self.unit, self.initial, self.interval = unit, initial, interval
        self.start = self.printed = time.time()  # the first line after `interval`: a short loop's is its last

    def update(self, done, line):
        if not self.bar.disable:
            self.bar.set_postfix_str(line, refresh=False)
            self.bar.update(done - self.bar.n)
        elif done >= self.bar.total or time.time() - self.printed >= self.interval:
            self.printed = time.time()
            rate = (done - self.initial) / max(self.printed - self.start, 1e-9)
            eta = duration((self.bar.total - done) / rate if rate > 0 else float("inf"))
            print(f"{line} | {rate:.3g} {self.unit}/s | ETA {eta}", flush=True)

    def close(self):
        self.bar.close()


# ==== END ENV SETUP ====


class DemoEnv(RobosuiteEnv):
    """The env of the shared block plus what recording and replaying datasets needs (this file only):
    robomimic's flattened states, the model XML stored with each demo, and the render settings."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._loaded_xml = None  # the model XML loaded by load_model (a reload costs seconds)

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


def down_rot(finger_yaw):
    """Gripper pointing straight down with its fingers closing along world direction finger_yaw.

    robosuite's Panda fingers close along the grip site's x axis; its z axis is the approach direction.
    """
    c, s = np.cos(finger_yaw), np.sin(finger_yaw)
    return np.array([[c, s, 0.0], [s, -c, 0.0], [0.0, 0.0, -1.0]])


class PickPlaceExpert:
    """Waypoint expert for tasks made of "pick object, put it at a target" steps (lift, stack_three).

    Per step: above the object -> descend with the fingers aligned to a face (cube symmetry: 90 degrees,
    choosing the finger line that keeps clear of other objects) -> close ~12 steps -> (re-try if the grasp
    missed) -> lift -> hold the object above its target at +3 cm -> descend -> open -> lift. Targets are
    re-read every control step (closed loop on the held object's position, not the gripper's).
    Subclasses give `plan()`: a list of (object body, target fn -> object-centre position, or None = lift).
    """

    hover, lift_height, grasp_steps, release_steps, retries = 0.08, 0.12, 12, 8, 3

    def __init__(self, env, rng):
        self.env, self.rng = env, rng

    def reset(self):
        self.objects = {o.root_body: o for o in self.env.model.mujoco_objects}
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

    def _grasp_rot(self, body):
        """Down pose whose finger line is along a face normal of `body`, away from nearby objects."""
        env, pos = self.env, body_pos(self.env, body)
        current = yaw_of(eef_pose(env)[1])
        best, best_cost = None, np.inf
        for k in range(4):
            yaw = current + wrap(yaw_of(body_mat(env, body)) + k * np.pi / 2 - current)
            axis = np.array([np.cos(yaw), np.sin(yaw)])
            cost = abs(yaw - current) / np.pi  # less wrist rotation is better ...
            for other in self.objects:
                d = body_pos(env, other)[:2] - pos[:2]
                dist = np.linalg.norm(d)
                if other != body and dist < 0.15:  # ... and fingers kept off neighbours matter more
                    cost += 4.0 * abs(axis @ d / dist) * (0.15 - dist) / 0.15
            if cost < best_cost:
                best, best_cost = down_rot(yaw), cost
        return best

    def _go(self, target_fn, rot, grip, tol, max_steps):
        """Yield actions toward target_fn() until within tol (m) or max_steps."""
        for _ in range(max_steps):
            target = target_fn()
            if np.linalg.norm(target - eef_pose(self.env)[0]) < tol:
                return
            yield pose_action(self.env, target, rot, grip)

    def _grasped(self, body):
        return self.env._check_grasp(gripper=self.env.robots[0].gripper, object_geoms=self.objects[body])

    def _pick(self, body):
        """Grasp `body`; yields actions and finally returns the grasp rotation (None if every try missed)."""
        env, up = self.env, np.array([0, 0, self.hover])
        for _ in range(self.retries):
            rot = self._grasp_rot(body)
            # travel at the current height (never sweep across what was just placed), then come down
            z = max(eef_pose(env)[0][2], body_pos(env, body)[2] + self.hover)
            yield from self._go(lambda: np.r_[body_pos(env, body)[:2], z], rot, OPEN, 0.015, 80)
            yield from self._go(lambda: body_pos(env, body) + up, rot, OPEN, 0.01, 40)
            yield from self._go(lambda: body_pos(env, body), rot, OPEN, 0.005, 40)
            for _ in range(self.grasp_steps):
                yield pose_action(env, body_pos(env, body), rot, CLOSE)
            if self._grasped(body):
                return rot
            top = eef_pose(env)[0] + up
            yield from self._go(lambda: top, rot, OPEN, 0.02, 30)
        return None

    def _pick_place(self, body, target_fn):
        env = self.env
        rot = yield from self._pick(body)
        if rot is None:
            return
        lift_z = body_pos(env, body)[2] + self.lift_height
        if target_fn is None:  # lift: just raise the object
            yield from self._go(lambda: np.r_[eef_pose(env)[0][:2], lift_z], rot, CLOSE, 0.01, 60)
            return
        carry_z = max(lift_z, target_fn()[2] + 0.06)
        yield from self._go(lambda: np.r_[eef_pose(env)[0][:2], carry_z], rot, CLOSE, 0.02, 60)

        def held(offset):
            # eef goal that puts the held object's centre at target + offset
            return lambda: eef_pose(env)[0] + (target_fn() + offset - body_pos(env, body))

        yield from self._go(held(np.array([0, 0, 0.03])), rot, CLOSE, 0.006, 120)
        yield from self._go(held(np.array([0, 0, 0.004])), rot, CLOSE, 0.004, 50)
        for _ in range(self.release_steps):
            yield pose_action(env, eef_pose(env)[0], rot, OPEN)
        top = eef_pose(env)[0] + np.array([0, 0, 0.1])
        yield from self._go(lambda: top, rot, OPEN, 0.01, 40)


class LiftExpert(PickPlaceExpert):
    def plan(self):
        return [("cube_main", None)]


class StackThreeExpert(PickPlaceExpert):
    def plan(self):
        env = self.env

        def on(body, half_below, half_above):
            return lambda: body_pos(env, body) + np.array([0, 0, half_below + half_above])

        return [("cubeA_main", on("cubeB_main", 0.025, 0.02)), ("cubeC_main", on("cubeA_main", 0.02, 0.02))]


# ---------------------------------------------------------------- three_piece_assembly expert
# geometry of the task's objects (the same in MimicGen's classes; tests/test_mimicgen_tasks.py checks it)
BASE_U, P1_U, P2_U = 0.019, 0.017, 0.02  # half edge of each object's cubes
BODY = {"base": "base_root", "piece_1": "piece_1_root", "piece_2": "piece_2_root"}
# half extents (z) of each object: the body origin is the bounding-box centre
TOP = {"base": BASE_U, "piece_1": 3 * P1_U, "piece_2": 4 * P2_U}  # top above the body centre
BOTTOM = {"piece_1": 3 * P1_U, "piece_2": 4 * P2_U}  # bottom below the body centre
RADIUS = {"base": 0.13435, "piece_1": 0.07212, "piece_2": 0.08485}  # horizontal bounding radius
# seat heights relative to the base centre: piece_1's plate on the table inside the hole (the base's
# bottom is on the table), piece_2 on the base's top (measured 0.099)
SEAT_DZ = {"piece_1": -BASE_U + 3 * P1_U, "piece_2": 0.099}
# width between the fingers when holding: piece_1's bar (along body y, 2 u wide in x), piece_2's knob
GRIP_W = {"piece_1": 2 * P1_U, "piece_2": 2 * P2_U}
# symmetry of the grasp: piece_1's fingers must close along its body x (across the bar): mod 180 deg;
# piece_2's knob is a cube: mod 90 deg
GRASP_PERIOD = {"piece_1": np.pi, "piece_2": np.pi / 2}
# symmetry of the placement: piece_1's plate in the square hole (mod 90 deg relative to the base);
# piece_2's slot along piece_1's bar (mod 180 deg relative to piece_1)
PLACE_PERIOD = {"piece_1": np.pi / 2, "piece_2": np.pi}

# grasp heights: eef site above the piece centre. The finger collision meshes reach ~1.1 cm below the
# site. piece_1: fingers on the bar (body z -0.017 .. 0.051), kept ~1.3 cm above the plate top (-0.017);
# piece_2: fingers on the knob (body z 0.04 .. 0.08), kept ~0.7 cm above the full layer (top 0.04).
GRASP_DZ = {"piece_1": 0.008, "piece_2": 0.058}

# open fingers: outer edges ~5 cm from the eef axis along the closing direction; their collision meshes reach
# ~1.1 cm below the eef site
FINGER_REACH, FINGER_DROP = 0.06, 0.011
TRANSIT_CLEAR = 0.02  # fingertips above the tops of the objects passed over while travelling open

GRASP_STEPS = 12
# hover height of the eef above the grasp height: descending from well above keeps the elbow bent for
# far pieces (x ~ +0.2 is near the Panda's reach; approaching low gets the arm stuck, see Q4_STRAIGHT)
HOVER_DZ = 0.10
CLEAR = 0.025  # carry clearance between the piece's bottom and the tops of the objects under its path
LOWER_SPEED = 0.005  # m per step while lowering into the seat
FAST_SPEED = 0.02  # m per step while lowering down to the entry height
ENTRY_DZ = 0.015  # slow down this far above the height where the piece starts to engage
XY_TOL_PLACE = {"piece_1": 0.002, "piece_2": 0.0012}
XY_PAUSE = {"piece_1": 0.003, "piece_2": 0.0018}  # no descent while the xy error is larger
YAW_TOL_PLACE = np.deg2rad(1.5)

# Panda joint 4 (elbow): the arm's reach is maximal near q4 = -0.47 rad (limit -0.07). Far pieces
# (x ~ 0.2) drive it past that angle; OSC then straightens it into the limit when asked to move
# toward the robot and the arm stalls. Escape: push outward until the elbow bends again.
# Near the straight elbow (q4 ~ -0.47, a singularity) the arm can also stall without passing it: it cannot
# move back toward the robot. Escape from both: outward and a little down until the elbow is bent to Q4_BENT.
Q4_STRAIGHT, Q4_NEAR, Q4_BENT = -0.30, -0.75, -0.6
R_SAFE = 0.72  # horizontal robot-base-to-gripper distance kept while carrying far from the target
UNSTICK_DROP = {"hover": 0.03, "carry": 0.03, "lower": 0.0}  # how far unstick may go down

TIMEOUT = {
    "unstick": 30,
    "hover": 70,
    "descend": 40,
    "grasp": GRASP_STEPS,
    "lift": 30,
    "carry": 80,
    "lower": 70,
    "release": 30,
    "retreat": 25,
    "done": 10**9,
}


def segment_dist(a, d, c):
    """Distance from point c to the segment from a to a + d."""
    L2 = float(d @ d)
    s = 0.0 if L2 < 1e-9 else float(np.clip((c - a) @ d / L2, 0.0, 1.0))
    return np.linalg.norm(a + s * d - c)


class ThreePieceAssemblyExpert:
    """ThreePieceAssembly_D0 / _D1 on privileged state.

    For each piece (piece_1 -> into the base's hole, then piece_2 -> over piece_1's bar onto the base):

      hover     above the piece at a safe height, gripper yaw aligned with the grasp (piece_1: fingers
                closing across the bar, mod 180 deg; piece_2: on the knob, mod 90 deg)
      descend   straight down to the grasp height (fingers tracking the piece's xy)
      grasp     close for GRASP_STEPS steps
      lift      straight up to the carry height (the piece's bottom CLEAR above every object near its
                path); a failed grasp goes back to `hover`
      carry     move so that the *held piece* (not the gripper) is over the target, and align the piece's
                yaw with the target's (piece_1: base mod 90 deg; piece_2: piece_1 mod 180 deg)
      lower     descend fast to just above the engagement height, then slowly while correcting the
                piece's xy (no descent while the xy error is large); a piece that hangs up above its
                seat is raised a little and re-aligned; stop when the piece reaches its seat
      release   open until the fingers are clear of the piece
      retreat   lift straight up, then check the placement; a misplaced piece is picked again

      done      hold still, open

      unstick   (any of hover / carry / lower) far targets (x ~ +0.2) can drive the Panda's elbow past
                its maximum-reach angle; OSC then straightens it into its joint limit and the arm
                stalls. Push radially outward until the elbow bends again, then resume the phase.

    All positions are re-read every step (closed loop). Every phase has a step timeout.
    """

    def __init__(self, env, rng):
        self.env, self.rng = env, rng

    # ------------------------------------------------------------------ state access (public sim only)
    def _pos(self, name):
        return body_pos(self.env, BODY[name])

    def _piece_yaw(self, name):
        return yaw_of(body_mat(self.env, BODY[name]))

    def _q4(self):
        r = self.env.robots[0]
        return float(self.env.sim.data.qpos[r._ref_joint_pos_indexes[3]])

    def _grasped(self, name):
        env = self.env
        return bool(env._check_grasp(gripper=env.robots[0].gripper, object_geoms=getattr(env, name)))

    def _target(self, piece):
        """(xy, seat centre z, target yaw) for `piece`."""
        b = self._pos("base")
        if piece == "piece_1":
            return b[:2], b[2] + SEAT_DZ["piece_1"], self._piece_yaw("base")
        return self._pos("piece_1")[:2], b[2] + SEAT_DZ["piece_2"], self._piece_yaw("piece_1")

    def _engage_z(self, piece):
        """Piece-centre height at which the piece starts to engage its seat."""
        if piece == "piece_1":  # the plate's bottom at the base's top
            return self._pos("base")[2] + TOP["base"] + BOTTOM["piece_1"]
        # the slot's bottom at the bar's top
        return self._pos("piece_1")[2] + TOP["piece_1"] + BOTTOM["piece_2"]

    def _obstacle_top(self, piece):
        """Highest top of the other objects whose footprint comes near the straight path of `piece` to
        its target (the target itself included)."""
        p = self._pos(piece)[:2]
        t = self._target(piece)[0]
        top = -np.inf
        for other in ("base", "piece_1", "piece_2"):
            if other == piece:
                continue
            c = self._pos(other)
            if segment_dist(p, t - p, c[:2]) < RADIUS[other] + RADIUS[piece] + 0.01:
                top = max(top, c[2] + TOP[other])
        return top

    def _transit(self, e, tgt, exclude):
        """Waypoint toward `tgt` that keeps the open fingers above every object (but `exclude`) near the
        straight path: rise first, travel at the safe height, then come down over the target."""
        d = tgt[:2] - e[:2]
        z_safe = tgt[2]
        for other in ("base", "piece_1", "piece_2"):
            if other == exclude:
                continue
            c = self._pos(other)
            if segment_dist(e[:2], d, c[:2]) < RADIUS[other] + FINGER_REACH:
                z_safe = max(z_safe, c[2] + TOP[other] + FINGER_DROP + TRANSIT_CLEAR)
        if np.linalg.norm(d) < 0.02:
            return tgt
        if e[2] < z_safe - 0.01:
            return np.array([e[0], e[1], z_safe + 0.005])
        return np.array([tgt[0], tgt[1], z_safe])

    # ------------------------------------------------------------------ orientation
    def _down(self, yaw):
        return rot_z(yaw) @ self.R_down

    def _grip_yaw(self):
        _, R = eef_pose(self.env)
        # yaw of the gripper relative to the reference down pose
        return yaw_of(R @ self.R_down.T)

    def _aligned_yaw(self, obj_yaw, period, ref=None):
        """Gripper yaw (relative to R_down) whose finger axis matches obj_yaw mod `period`, closest to `ref`
        (default: the current yaw)."""
        g = self._grip_yaw() if ref is None else ref
        return g + wrap(obj_yaw - self.yaw_ref_obj - g, period)

    # ------------------------------------------------------------------ interface
    def reset(self):
        _, R = eef_pose(self.env)
        # reference "pointing down" pose: the reset orientation with its tilt removed
        # (z axis exactly -world z, x axis = the reset x axis projected onto the table plane)
        x = R[:, 0].copy()
        x[2] = 0.0
        x /= np.linalg.norm(x)
        z = np.array([0.0, 0.0, -1.0])
        y = np.cross(z, x)
        self.R_down = np.stack([x, y, z], axis=1)
        # world yaw of the finger (closing) axis at relative yaw 0
        self.yaw_ref_obj = yaw_of(self.R_down)
        self.piece = "piece_1"
        self.phase = "hover"
        self.k = 0  # steps in the current phase
        self.grip = -1.0
        self.yaw_cmd = 0.0
        self.z_cmd = None
        self.stall = 0
        self.eef_hist = []
        self.p_hist = []
        self.robot_xy = np.array(self.env.robots[0].base_pos[:2])
        # small per-episode variation of the waypoints
        self.hover_dz = HOVER_DZ + self.rng.uniform(-0.01, 0.01)
        self.clear = CLEAR + self.rng.uniform(-0.004, 0.004)

    def _set(self, phase):
        self.phase, self.k = phase, -1  # act() increments: the new phase starts at k = 0
        self.z_cmd = None
        self.stall = 0

    def act(self):
        self.eef_hist.append(eef_pose(self.env)[0])
        del self.eef_hist[:-10]
        self.p_hist.append(self._pos(self.piece))
        del self.p_hist[:-10]
        a = self._act()
        # stalled while asking to move, with the elbow near straight: unstick (next step)
        stalled = len(self.eef_hist) >= 10 and np.linalg.norm(self.eef_hist[-1] - self.eef_hist[0]) < 0.004
        ph = self.phase
        if ph in UNSTICK_DROP and self.k >= 10 and stalled and np.linalg.norm(a[:3]) > 0.2:
            if self._q4() > Q4_NEAR:
                self._start_unstick(ph, a[6])
        self.k += 1
        return np.clip(a, -1.0, 1.0)

    def _act(self):
        """The phase's action (each phase is a method of the same name); p: the current piece's centre."""
        e, _ = eef_pose(self.env)
        return getattr(self, f"_{self.phase}")(
            self.piece, e, self._pos(self.piece), self.k >= TIMEOUT[self.phase]
        )

    def _cmd(self, tgt, grip):
        return pose_action(self.env, tgt, self._down(self.yaw_cmd), grip)

    def _done(self, piece, e, p, timed_out):
        return self._cmd(self.final_pos, -1.0)

    def _hover(self, piece, e, p, timed_out):
        if self.k == 0:
            self.grasp_yaw = self._aligned_yaw(self._piece_yaw(piece), GRASP_PERIOD[piece])
        yaw = self._aligned_yaw(self._piece_yaw(piece), GRASP_PERIOD[piece], self.grasp_yaw)
        tgt = np.array([p[0], p[1], p[2] + GRASP_DZ[piece] + self.hover_dz])
        yaw_err = abs(yaw - self._grip_yaw())
        if (np.linalg.norm(e - tgt) < 0.01 and yaw_err < np.deg2rad(3)) or timed_out:
            self.yaw_cmd = yaw
            self._set("descend")
        return pose_action(self.env, self._transit(e, tgt, piece), self._down(yaw), -1.0)

    def _descend(self, piece, e, p, timed_out):
        self.yaw_cmd = self._aligned_yaw(self._piece_yaw(piece), GRASP_PERIOD[piece], self.grasp_yaw)
        z = p[2] + GRASP_DZ[piece]
        tgt = np.array([p[0], p[1], max(z, e[2] - 0.03)])
        if abs(e[2] - z) < 0.004 and np.linalg.norm(e[:2] - p[:2]) < 0.004 or timed_out:
            self._set("grasp")
        return self._cmd(tgt, -1.0)

    def _grasp(self, piece, e, p, timed_out):
        # hold a fixed goal (a zero delta lets the arm sag and drift while the fingers close)
        if self.k < 2:
            self.hold = np.array([p[0], p[1], p[2] + GRASP_DZ[piece]])
        if timed_out:
            self.grasp_z = e[2]
            self.lift_xy = e[:2].copy()
            self.carry_bottom = self._obstacle_top(piece) + self.clear
            self._set("lift")
        return self._cmd(self.hold, 1.0)

    def _lift(self, piece, e, p, timed_out):
        txy = self._target(piece)[0]
        carry_z = self.carry_bottom + BOTTOM[piece]  # piece centre while carrying
        z = carry_z + (e[2] - p[2])
        # drift toward the target while lifting (mostly vertical): pulling in early keeps far
        # grasps out of the over-extended arm configuration; only once the piece's bottom is above
        # the objects near its path
        dxy = txy - p[:2]
        n = np.linalg.norm(dxy)
        high = p[2] - BOTTOM[piece] > self.carry_bottom - self.clear + 0.005
        if n > 1e-6 and self.k >= 3 and self._q4() < Q4_STRAIGHT and high:
            self.lift_xy = self.lift_xy + dxy * min(1.0, 0.006 / n)
        tgt = np.array([self.lift_xy[0], self.lift_xy[1], min(z, e[2] + 0.03)])
        lifted = p[2] > self.grasp_z - GRASP_DZ[piece] + 0.02
        if self.k > 5 and not self._grasped(piece) and not lifted:
            self._fail("lost grasp while lifting")
        elif abs(e[2] - z) < 0.01 or timed_out:
            if self._grasped(piece):
                self._set("carry")
            else:
                self._fail("no grasp after lift")
        return self._cmd(tgt, 1.0)

    def _align(self, piece, p):
        """(target, xy error, yaw error) of the held piece, or None once it was dropped (then a retry is
        started); the gripper yaw command turns the piece onto the target's yaw."""
        if not self._grasped(piece) and self.k > 3:
            self._fail(f"dropped during {self.phase}")
            return None
        target = self._target(piece)
        yaw_err = wrap(target[2] - self._piece_yaw(piece), PLACE_PERIOD[piece])
        self.yaw_cmd = self._grip_yaw() + yaw_err
        return target, target[0] - p[:2], yaw_err

    def _carry(self, piece, e, p, timed_out):
        # (only once the piece is well off the table: dragging it on the table tilts it in the hand)
        if self._q4() > Q4_STRAIGHT:
            self._start_unstick("carry", 1.0)
            return self._cmd(e, 1.0)
        aligned = self._align(piece, p)
        if aligned is None:
            return self._cmd(e, -1.0)
        _, err_xy, yaw_err = aligned
        carry_z = self.carry_bottom + BOTTOM[piece]
        z = carry_z + (e[2] - p[2])
        tgt = np.array([e[0] + err_xy[0], e[1] + err_xy[1], z])
        # far from the target: keep the gripper within R_SAFE of the robot (at the edge of the
        # workspace the arm stalls when asked to move inward); the last few cm may go further
        rel = tgt[:2] - self.robot_xy
        r = np.linalg.norm(rel)
        if np.linalg.norm(err_xy) > 0.05 and r > R_SAFE:
            tgt[:2] = self.robot_xy + rel * (R_SAFE / r)
        ok = (
            np.linalg.norm(err_xy) < XY_TOL_PLACE[piece]
            and abs(yaw_err) < YAW_TOL_PLACE
            and abs(e[2] - z) < 0.006
        )
        if ok and self.k > 3 or timed_out:
            self._set("lower")
            self.z_cmd = e[2]
        return self._cmd(tgt, 1.0)

    def _lower(self, piece, e, p, timed_out):
        """Fast to just above the engagement height, then slow with xy correction; no descent while the xy
        error is large."""
        aligned = self._align(piece, p)
        if aligned is None:
            return self._cmd(e, -1.0)
        (_, seat_z, _), err_xy, yaw_err = aligned
        off = e[2] - p[2]
        z_goal = seat_z + off + 0.002
        if self.z_cmd is None:  # resumed after `unstick`
            self.z_cmd = e[2]
        entry = self._engage_z(piece) + ENTRY_DZ + off
        if self.z_cmd > entry + 0.001:
            self.z_cmd = max(entry, self.z_cmd - FAST_SPEED)
        elif np.linalg.norm(err_xy) < XY_PAUSE[piece] and abs(yaw_err) < 2 * YAW_TOL_PLACE:
            self.z_cmd = max(z_goal - 0.004, self.z_cmd - LOWER_SPEED)
        # hung up above the seat (the piece has stopped while the command went on down): back up and re-align
        hung = (
            self._q4() < Q4_NEAR
            and len(self.p_hist) >= 6
            and seat_z + 0.006 < p[2] < self._engage_z(piece) + 0.003
            and abs(self.p_hist[-1][2] - self.p_hist[-6][2]) < 0.001
            and self.z_cmd < e[2] - 0.008
        )
        if hung and self.k > 8:
            self.z_cmd = e[2] + 0.012
            self.p_hist.clear()
        tgt = np.array([e[0] + err_xy[0], e[1] + err_xy[1], self.z_cmd])
        if p[2] < seat_z + 0.004:
            self.stall += 1
        if self.stall >= 2 or timed_out:
            self._set("release")
        return self._cmd(tgt, 1.0)

    def _unstick(self, piece, e, p, timed_out):
        # push radially away from the robot until the elbow is bent past its max-reach angle
        u = e[:2] - self.robot_xy
        u /= np.linalg.norm(u)
        z = max(self.unstick_z - UNSTICK_DROP[self.resume_phase], e[2] - 0.015)
        tgt = np.array([e[0] + 0.03 * u[0], e[1] + 0.03 * u[1], z])
        if (self.k >= 6 and self._q4() < Q4_BENT) or timed_out:
            self._set(self.resume_phase)
        return self._cmd(tgt, self.grip)

    def _release(self, piece, e, p, timed_out):
        # wait until the fingers are well clear of the piece before moving away
        q = self.env.sim.data.qpos[self.env.robots[0]._ref_gripper_joint_pos_indexes]
        if (self.k >= 4 and q[0] - q[1] > GRIP_W[piece] + 0.02) or timed_out:
            self.retreat_z = e[2] + 0.06
            self._set("retreat")
        return self._cmd(e, -1.0)

    def _retreat(self, piece, e, p, timed_out):
        tgt = np.array([e[0], e[1], min(self.retreat_z, e[2] + 0.01)])
        if abs(e[2] - tgt[2]) < 0.01 or timed_out:
            self._check_placed()
        return self._cmd(tgt, -1.0)

    # ------------------------------------------------------------------ transitions
    def _start_unstick(self, phase, grip):
        self.resume_phase, self.unstick_z, self.grip = phase, eef_pose(self.env)[0][2], float(grip)
        if phase == "hover":
            self.yaw_cmd = self._grip_yaw()
        self._set("unstick")

    def _placed(self, piece):
        txy, seat_z, _ = self._target(piece)
        p = self._pos(piece)
        return np.linalg.norm(p[:2] - txy) < 0.01 and abs(p[2] - seat_z) < 0.006

    def _check_placed(self):
        piece = self.piece
        if self._placed(piece):
            if piece == "piece_1":
                self._set("hover")
                self.piece = "piece_2"
            else:
                self._set("done")
                self.final_pos = eef_pose(self.env)[0]
        else:
            self._fail("misplaced")

    def _fail(self, why):
        # piece_2 may have knocked piece_1 out of the hole: redo piece_1 first (unless piece_2 lies on it)
        if self.piece == "piece_2" and not self._placed("piece_1"):
            p1, p2 = self._pos("piece_1"), self._pos("piece_2")
            if np.linalg.norm(p2[:2] - p1[:2]) > RADIUS["piece_1"] + RADIUS["piece_2"]:
                self.piece = "piece_1"
        self._set("hover")


# ---------------------------------------------------------------- threading expert
NEEDLE_BODY, TRIPOD_BODY, BASE_BODY = "needle_obj_root", "tripod_obj_root", "robot0_base"
NEEDLE_GEOM = "needle_obj_needle"
RING_GEOMS = tuple(f"tripod_obj_ring_{n}" for n in range(20))
# body-frame geometry of the threading task's needle and tripod (the same in MimicGen's classes)
HANDLE_CENTER = np.array([0.0, 0.06, 0.0])  # handle cube centre in the needle frame
TIP = np.array([0.0, -0.08, 0.0])  # needle tip in the needle frame (the needle points along body -y)
NEEDLE_CENTER = np.array([0.0, -0.02, 0.0])  # centre of the needle geom (the success point)
CENTER_TO_TIP = NEEDLE_CENTER[1] - TIP[1]  # 0.06
HANDLE_TO_CENTER = HANDLE_CENTER[1] - NEEDLE_CENTER[1]  # 0.08: the grasp point to the success point
TRIPOD_TOP = 0.10  # ring top above the tripod body origin
# a clean top-down grasp orientation: eef z = world -z, finger axis (eef x) = world y at yaw 0
R_DOWN = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
# Measured on the Panda: joint 7 ~= 0.8 - (eef yaw - azimuth of the eef seen from the base) (+-0.4),
# joint limits +-2.9. Keep w = yaw - azimuth in this window (at the grasp and at insertion).
WRIST_W = (-2.05, 2.4)
WRIST_W_MID = 0.25
MAX_REACH = 0.75  # horizontal base-to-eef distance beyond which the ring-height pose is not held
YAW_RATE = 0.1  # rad per step for the yaw ramps


def _heading(v):
    return float(np.arctan2(v[1], v[0]))


def _needle_rot(yaw):
    """Level needle pose with the needle (body -y) pointing at world yaw `yaw`, body +z up."""
    y = -np.array([np.cos(yaw), np.sin(yaw), 0.0])
    z = np.array([0.0, 0.0, 1.0])
    return np.stack([np.cross(y, z), y, z], axis=1)


def _eef_yaw(R):
    """Yaw phi such that R ~= rot_z(phi) @ R_DOWN (from the finger axis, eef x = (-sin phi, cos phi))."""
    return float(np.arctan2(-R[0, 0], R[1, 0]))


class ThreadingExpert:
    """Threading_D0 / _D1 on privileged state.

    Phases (each with a tolerance check and a step timeout; a timeout just moves on):
      approach  eef 8 cm above the handle; wrist yaw ramps to the grasp yaw (fingers close across the
                needle: eef x = needle body x); gripper open
      descend   eef down to the handle centre (xy held tight, z only lowered while xy is aligned)
      close     hold the pose and close the gripper; then the grasp is checked (regrasp if it failed)
      lift      straight up until the needle clears the ring top, keeping the needle pose
      transport tip to a point above the pre-insertion point, needle yaw ramping onto the ring axis
      lower     tip down to the pre-insertion point (ring axis, ring height, 3-5 cm in front of the ring)
      insert    tip slowly along the ring axis until the needle centre is at the ring centre
      hold      keep the needle centre at the ring centre (the caller stops at success anyway)

    From "lift" on every step reads the actual needle pose, so the commanded eef pose is the desired
    needle pose composed with the measured needle-to-eef grasp (closed loop on the needle, slip in the
    fingers is corrected). The ring centre is re-read from the ring geoms every step.
    """

    def __init__(self, env, rng):
        self.env, self.rng = env, rng

    # ------------------------------------------------------------------ state access
    def _body(self, name):
        sim = self.env.sim
        i = sim.model.body_name2id(name)
        return np.array(sim.data.body_xpos[i]), np.array(sim.data.body_xmat[i]).reshape(3, 3)

    def _ring_center(self):
        return np.array(self.env.sim.data.geom_xpos[self.ring_ids]).mean(axis=0)

    def _ring_axis(self):
        axis = self._body(TRIPOD_BODY)[1][:, 0].copy()
        axis[2] = 0.0
        return axis / np.linalg.norm(axis)

    def _tip(self):
        p_n, R_n = self._body(NEEDLE_BODY)
        return p_n + R_n @ TIP

    def _needle_center(self):
        return np.array(self.env.sim.data.geom_xpos[self.needle_id])

    def _handle_center(self):
        p_n, R_n = self._body(NEEDLE_BODY)
        return p_n + R_n @ HANDLE_CENTER

    def _needle_yaw(self):
        return _heading(-self._body(NEEDLE_BODY)[1][:, 1])

    def _grasped(self):
        env = self.env
        return bool(env._check_grasp(gripper=env.robots[0].gripper, object_geoms=env.needle))

    # ------------------------------------------------------------------ actions
    def _action(self, target_pos, target_rot, grip, max_xy=1.0, max_z=1.0, max_r=0.4, gain=1.0):
        pos, rot = eef_pose(self.env)
        dpos = gain * (np.asarray(target_pos) - pos) / 0.05
        n = np.linalg.norm(dpos[:2])
        if n > max_xy:
            dpos[:2] *= max_xy / n
        dpos[2] = np.clip(dpos[2], -max_z, max_z)
        drot = mat_to_axis_angle(np.asarray(target_rot) @ rot.T) / 0.5
        n = np.linalg.norm(drot)
        if n > max_r:
            drot *= max_r / n
        return np.clip(np.concatenate([dpos, drot, [grip]]), -1.0, 1.0)

    def _tip_action(self, tip_target, R_needle_goal, grip=1.0, **kw):
        """eef command bringing the measured tip to tip_target and the needle to R_needle_goal."""
        p_e, R_e = eef_pose(self.env)
        _, R_n = self._body(NEEDLE_BODY)
        R_e_goal = R_needle_goal @ (R_n.T @ R_e)  # measured grasp: eef in the needle frame
        o = R_e.T @ (self._tip() - p_e)  # measured tip in the eef frame
        return self._action(np.asarray(tip_target) - R_e_goal @ o, R_e_goal, grip, **kw)

    # ------------------------------------------------------------------ planning
    # penalties (in "degrees of yaw") for leaving the wrist window / the reach limit
    WRIST_PENALTY = (300.0, 3000.0)  # constant + per rad outside WRIST_W
    REACH_PENALTY = (1500.0, 20000.0)  # constant + per m beyond MAX_REACH (out of reach: avoid)

    def _plan_cost(self, dyaw, w, reach):
        cost = np.rad2deg(abs(dyaw)) + 0.1 * np.rad2deg(max(abs(x - WRIST_W_MID) for x in w))
        out = max(max(WRIST_W[0] - x, x - WRIST_W[1], 0.0) for x in w)
        if out > 0:
            cost += self.WRIST_PENALTY[0] + self.WRIST_PENALTY[1] * out
        if reach > MAX_REACH:
            cost += self.REACH_PENALTY[0] + self.REACH_PENALTY[1] * (reach - MAX_REACH)
        return cost

    def reset(self):
        sim = self.env.sim
        self.needle_id = sim.model.geom_name2id(NEEDLE_GEOM)
        self.ring_ids = [sim.model.geom_name2id(g) for g in RING_GEOMS]
        self.phase = "approach"
        self.phase_t = 0
        self.regrasps = 0
        p_n, R_n = self._body(NEEDLE_BODY)
        self.ring = self._ring_center()
        base_xy = self._body(BASE_BODY)[0][:2]

        def azimuth(xy):
            return _heading(np.asarray(xy) - base_xy)

        axis = self._ring_axis()
        needle_yaw = _heading(-R_n[:, 1])
        psi = _heading(R_n[:, 0])  # the finger axis goes along the needle body x: two yaws (mod pi)
        handle = p_n + R_n @ HANDLE_CENTER
        az_grasp = azimuth(handle[:2])
        # waypoints (small random variation for demo diversity)
        self.pre_dist = self.rng.uniform(0.03, 0.05)
        self.grasp_dz = self.rng.uniform(-0.002, 0.004)
        self.safe_dz = TRIPOD_TOP + 0.045 + self.rng.uniform(0.0, 0.02)  # tip height above tripod origin
        best = None
        for sgn in (1.0, -1.0):
            u = sgn * axis
            eef_goal = self.ring[:2] - HANDLE_TO_CENTER * u[:2]
            # the eef is furthest out at the pre-insertion pose (tip pre_dist in front of the ring)
            eef_pre = self.ring[:2] - (HANDLE_TO_CENTER + CENTER_TO_TIP + self.pre_dist) * u[:2]
            reach = max(float(np.linalg.norm(e - base_xy)) for e in (eef_goal, eef_pre))
            az_goal = azimuth(eef_goal)
            d0 = wrap(_heading(u) - needle_yaw)
            for dyaw in (d0, d0 - 2 * np.pi * np.sign(d0)):  # short way, long way round
                for phi in (wrap(psi - np.pi / 2), wrap(psi + np.pi / 2)):
                    w0 = wrap(phi - az_grasp)
                    w = (w0, w0 + dyaw + wrap(az_grasp - az_goal))
                    cost = self._plan_cost(dyaw, w, reach)
                    if best is None or cost < best[0]:
                        best = (cost, sgn, dyaw, phi)
        _, self.sgn, self.dyaw, self.phi = best
        self.grasp_yaw_ramp = _eef_yaw(eef_pose(self.env)[1])
        self.ins_s = 0.0
        self._update_goal()

    def _update_goal(self):
        """Ring centre, insertion direction and the waypoints derived from them (re-read every step)."""
        self.ring = self._ring_center()
        self.u = self.sgn * self._ring_axis()
        self.final_yaw = _heading(self.u)
        self.R_needle_final = _needle_rot(self.final_yaw)
        self.pre = self.ring - self.pre_dist * self.u  # tip there before the insertion
        self.goal_tip = self.ring + CENTER_TO_TIP * self.u  # tip there when the needle centre is in
        self.safe_tip_z = self._body(TRIPOD_BODY)[0][2] + self.safe_dz
        self.above_pre = np.array([self.pre[0], self.pre[1], self.safe_tip_z])

    def _goto(self, phase):
        self.phase = phase
        self.phase_t = 0

    @staticmethod
    def _ramp(cur, goal, rate, direction=None):
        d = wrap(goal - cur)
        if direction is not None and abs(d) > np.pi / 2 and np.sign(d) != np.sign(direction):
            d += 2 * np.pi * np.sign(direction)  # keep turning the planned way (wrist limits)
        return cur + np.clip(d, -rate, rate)

    def act(self):
        self._update_goal()
        a = self._act()
        self.phase_t += 1
        return a.astype(np.float64)

    def _act(self):
        ph, pt = self.phase, self.phase_t
        p_e, R_e = eef_pose(self.env)

        if ph == "approach":
            self.grasp_yaw_ramp = self._ramp(self.grasp_yaw_ramp, self.phi, YAW_RATE)
            R_goal = rot_z(self.grasp_yaw_ramp) @ R_DOWN
            target = self._handle_center() + np.array([0.0, 0.0, 0.08])
            rot_err = np.linalg.norm(mat_to_axis_angle(rot_z(self.phi) @ R_DOWN @ R_e.T))
            if (np.linalg.norm(target - p_e) < 0.01 and rot_err < 0.05) or pt > 70:
                self.R_grasp = rot_z(self.phi) @ R_DOWN
                self._goto("descend")
                return self._act()
            return self._action(target, R_goal, -1.0)

        if ph == "descend":
            h = self._handle_center() + np.array([0.0, 0.0, self.grasp_dz])
            err_xy = np.linalg.norm(h[:2] - p_e[:2])
            if (err_xy < 0.004 and abs(h[2] - p_e[2]) < 0.005) or pt > 50:
                self._goto("close")
                return self._act()
            # lower only while xy is aligned (the fingers straddle the handle with ~2 cm each side)
            z = h[2] if err_xy < 0.006 else p_e[2]
            return self._action([h[0], h[1], z], self.R_grasp, -1.0, max_xy=1.0, max_z=0.5, gain=1.5)

        if ph == "close":
            if pt == 0:
                self.close_pos = self._handle_center() + np.array([0.0, 0.0, self.grasp_dz])
            if pt >= 12:
                self.lift_yaw = self._needle_yaw()
                self.lift_tip = self._tip()
                self._goto("lift")
                return self._act()
            return self._action(self.close_pos, self.R_grasp, 1.0, max_xy=0.5, max_z=0.5)

        if ph == "lift":
            lift_tip = np.array([self.lift_tip[0], self.lift_tip[1], self.safe_tip_z])
            if self._tip()[2] > self.safe_tip_z - 0.015 or pt > 40:
                if not self._grasped() and self.regrasps < 2:
                    self.regrasps += 1
                    self._goto("approach")
                    return self._act()
                self.yaw_ramp = self._needle_yaw()
                self._goto("transport")
                return self._act()
            return self._tip_action(lift_tip, _needle_rot(self.lift_yaw), max_xy=0.5, max_z=0.8)

        if ph == "transport":
            self.yaw_ramp = self._ramp(self.yaw_ramp, self.final_yaw, YAW_RATE, self.dyaw)
            tip = self._tip()
            rot_err = np.linalg.norm(mat_to_axis_angle(self.R_needle_final @ self._body(NEEDLE_BODY)[1].T))
            if (np.linalg.norm(tip - self.above_pre) < 0.01 and rot_err < 0.05) or pt > 100:
                self._goto("lower")
                return self._act()
            return self._tip_action(self.above_pre, _needle_rot(self.yaw_ramp), max_xy=0.8, max_z=0.8)

        if ph == "lower":
            if np.linalg.norm(self._tip() - self.pre) < 0.003 or pt > 60:
                self._goto("insert")
                return self._act()
            return self._tip_action(self.pre, self.R_needle_final, max_xy=0.5, max_z=0.5)

        if ph == "insert":
            tip = self._tip()
            total = self.pre_dist + CENTER_TO_TIP
            if np.linalg.norm(self._needle_center() - self.ring) < 0.004 or pt > 120:
                self._goto("hold")
                return self._act()
            # moving target along the axis, at most 1 cm ahead of the tip
            self.ins_s = min(total, self.ins_s + 0.002)
            s = min(self.ins_s, (tip - self.pre) @ self.u + 0.01)
            return self._tip_action(
                self.pre + s * self.u, self.R_needle_final, max_xy=0.3, max_z=0.3, gain=1.5
            )

        # hold
        return self._tip_action(self.goal_tip, self.R_needle_final, max_xy=0.2, max_z=0.2, gain=1.5)


# ---------------------------------------------------------------- tool_hang expert
def _rot_err(Ra, Rb):
    return float(np.linalg.norm(mat_to_axis_angle(Ra @ Rb.T)))


class ToolHangExpert:
    """Two state machines on privileged state (ToolHang, robosuite 1.4.1; 0.96 over 50 seeds).

    frame: grasp its grip block (lying flat), lift, turn it upright with the hook toward the robot, bring the
    cone tip over the stand's mount, insert it down to the stand base, release, back off.
    tool: grasp the wrench's grip block from above, carry its big hole (hole1, the one the success check
    uses) over the hook with the ring horizontal and the handle pointing outward along the bar (a handle
    across the bar tips the ring so the bar lies in its plane), lower the ring onto the bar, release.
    Moves of a held object are closed loop: the eef goal is recomputed from the object's current pose.
    Geometry the thresholds rest on: the mount's gap is 10 mm for a 7.5 mm bar; the assembly check needs
    the tip fully inserted (z < ~0.828, base top 0.811); hole1's effective inner radius is ~9.8 mm and
    the check wants it > 5 % along the bar from frame_hang_site, hence RING_IN.
    """

    # grasp / timing constants
    GRASP_STEPS = 12
    RELEASE_STEPS = 8
    RING_IN = 0.005  # ring centre this far inward of the hook centre along the bar
    FINE = dict(max_dpos=0.3, max_drot=0.3, pos_gain=1.5)  # action limits of the last alignment
    INSERT = dict(max_dpos=0.25, max_drot=0.3, pos_gain=1.5)  # ... and of the final descent

    def __init__(self, env, rng):
        # hook toward the robot (-x): with it at +y wrist joint 5 hits its limit; finger axis along frame +x
        # (the other sign drives joint 7 to its limit)
        self.hook_dir, self.fsign = np.array([-1.0, 0.0, 0.0]), 1.0
        self.env, self.rng = env, rng

    # ------------------------------------------------------------------ state access
    # env.sim is rebuilt on hard resets and model loads: never cache sim/data.
    def _site(self, n):
        s = self.env.sim
        return np.array(s.data.site_xpos[s.model.site_name2id(n)])

    def _geom(self, n):
        s = self.env.sim
        return np.array(s.data.geom_xpos[s.model.geom_name2id(n)])

    # ------------------------------------------------------------------ actions
    def _act(self, tpos, trot, grip, max_dpos=1.0, max_drot=1.0, pos_gain=1.0):
        pos, rot = eef_pose(self.env)
        dpos = pos_gain * (np.asarray(tpos) - pos) / 0.05
        n = np.linalg.norm(dpos)
        if n > max_dpos:
            dpos *= max_dpos / n
        drot = mat_to_axis_angle(np.asarray(trot) @ rot.T) / 0.5
        n = np.linalg.norm(drot)
        if n > max_drot:
            drot *= max_drot / n
        return np.concatenate([np.clip(dpos, -1, 1), np.clip(drot, -1, 1), [grip]])

    def _obj_target(self, q, R_obj, q_des, R_obj_des):
        """Desired eef pose that moves object point q (world) to q_des and object rotation R_obj to R_obj_des."""
        p, R = eef_pose(self.env)
        dR = R_obj_des @ R_obj.T
        return q_des - dR @ (q - p), dR @ R

    # ------------------------------------------------------------------ bookkeeping
    def reset(self):
        self.phase = "f_above"
        self.pt = 0  # steps in phase
        env = self.env
        # mount centre = mean of the four stand wall geoms
        walls = np.array([self._geom(f"stand_wall{i}") for i in range(4)])
        self.mount_xy = walls[:, :2].mean(axis=0)
        self.stand_top = self._site("stand_mount_site")[2]
        self.base_z = self._geom("stand_base")[2]
        # frame grasp orientation: down, finger axis = -frame x (gives a natural "pointing +x" final wrist)
        Rf = body_mat(self.env, "frame_root")
        self.R_fgrasp = down_rot(yaw_of(self.fsign * Rf))
        # frame target orientation: z up, x = -hook direction (hook sits at frame -x end)
        fx = -self.hook_dir
        fz = np.array([0.0, 0.0, 1.0])
        self.R_frame_des = np.stack([fx, np.cross(fz, fx), fz], axis=1)
        self.R_home = eef_pose(env)[1]

    def _set(self, phase):
        self.phase = phase
        self.pt = 0

    def act(self):
        a = self._step()
        self.pt += 1
        return a

    # ------------------------------------------------------------------ state machine
    def _pick(self, prefix, geom, rot, above_steps, max_drot, lift_z, lifted_z, then):
        """Phases {prefix}above -> down -> grasp -> lift of the grip geom `geom`, then phase `then`."""
        stage, (p, R) = self.phase[len(prefix) :], eef_pose(self.env)
        if stage in ("above", "down"):
            tgt = self._geom(geom) + np.array([0, 0, 0.08 if stage == "above" else 0.004])
            if stage == "above":
                a = self._act(tgt, rot, -1, max_drot=max_drot)
                if (np.linalg.norm(tgt - p) < 0.01 and _rot_err(rot, R) < 0.05) or self.pt > above_steps:
                    self._set(prefix + "down")
                return a
            a = self._act(tgt, rot, -1, max_dpos=0.5)
            if np.linalg.norm(tgt - p) < 0.004 or self.pt > 50:
                self._set(prefix + "grasp")
            return a
        if stage == "grasp":
            a = self._act(p, rot, 1)
            if self.pt >= self.GRASP_STEPS:
                self._set(prefix + "lift")
            return a
        a = self._act(np.array([p[0], p[1], lift_z]), rot, 1, max_dpos=0.8)
        if p[2] > lifted_z or self.pt > 40:
            self._set(then)
        return a

    def _step(self):
        ph = self.phase
        if ph[2:] in ("above", "down", "grasp", "lift"):
            if ph.startswith("f_"):
                return self._pick("f_", "frame_grip_frame", self.R_fgrasp, 80, 0.6, 1.10, 0.98, "f_rotate")
            return self._pick("t_", "tool_grip_g0", self.R_tgrasp, 60, 0.5, 1.15, 1.10, "t_carry")
        if ph in ("f_rotate", "f_align", "f_insert"):
            return self._place_frame(ph)
        if ph in ("t_carry", "t_align", "t_lower"):
            return self._place_tool(ph)
        p, R = eef_pose(self.env)
        if ph in ("f_release", "t_release"):
            if self.pt >= self.RELEASE_STEPS:
                frame = ph == "f_release"
                self._set("f_back" if frame else "t_retreat")
                # the frame: back off along the approach axis first; the tool: straight up
                self.back_tgt = p - 0.08 * R[:, 2] if frame else p + np.array([0, 0, 0.10])
            return self._act(p, R, -1)
        if ph in ("f_back", "f_up", "t_retreat"):
            a = self._act(self.back_tgt, R, -1, max_dpos=0.5 if ph == "t_retreat" else 0.6)
            tol, steps = (0.01, 40) if ph == "t_retreat" else (0.015, 30)
            if np.linalg.norm(self.back_tgt - p) < tol or self.pt > steps:
                self._set({"f_back": "f_up", "f_up": "t_rise", "t_retreat": "done"}[ph])
                if ph == "f_back":
                    self.back_tgt = p + np.array([0, 0, 0.06])
                elif ph == "f_up":
                    self._plan_tool(body_mat(self.env, "tool_root"))
            return a
        if ph == "t_rise":
            # back to a neutral, down-pointing wrist before travelling
            tgt = np.array([p[0], p[1], 1.20])
            a = self._act(tgt, self.R_home, -1, max_dpos=0.8, max_drot=0.5)
            if (p[2] > 1.17 and _rot_err(self.R_home, R) < 0.1) or self.pt > 50:
                self._set("t_travel")
            return a
        if ph == "t_travel":
            g = self._geom("tool_grip_g0")
            tgt = np.array([g[0], g[1], 1.15])
            a = self._act(tgt, self.R_tgrasp, -1, max_drot=0.5)
            if (np.linalg.norm(tgt - p) < 0.02 and _rot_err(self.R_tgrasp, R) < 0.1) or self.pt > 80:
                self._set("t_above")
            return a
        return self._act(p, R, -1)  # done: hold still, open

    def _move_held(self, q, R_obj, q_des, R_des, arrived, steps, then, **limits):
        """Action that moves the held object's point q to q_des and its rotation R_obj to R_des; phase `then`
        once arrived or after `steps` steps."""
        tp, tr = self._obj_target(q, R_obj, q_des, R_des)
        if arrived or self.pt > steps:
            self._set(then)
        return self._act(tp, tr, 1, **limits)

    def _place_frame(self, ph):
        """The frame upright with its cone tip 4 cm (f_rotate), then 1.5 cm (f_align) over the mount, then
        down to the stand base keeping the bar on the mount axis (f_insert)."""
        tip, Rf, R_des = self._site("frame_tip_site"), body_mat(self.env, "frame_root"), self.R_frame_des
        x, y = self.mount_xy
        if ph == "f_rotate":
            tip_des = np.array([x, y, self.stand_top + 0.04])
            arrived = np.linalg.norm(tip_des - tip) < 0.01 and _rot_err(R_des, Rf) < 0.05
            return self._move_held(
                tip, Rf, tip_des, R_des, arrived, 150, "f_align", max_dpos=0.6, max_drot=0.5
            )
        if ph == "f_align":
            tip_des = np.array([x, y, self.stand_top + 0.015])
            arrived = np.linalg.norm(tip_des - tip) < 0.002 and _rot_err(R_des, Rf) < 0.02
            return self._move_held(tip, Rf, tip_des, R_des, arrived, 60, "f_insert", **self.FINE)
        tip_des = np.array([x, y, self.base_z])
        arrived = tip[2] < self.base_z + 0.012
        return self._move_held(tip, Rf, tip_des, R_des, arrived, 120, "f_release", **self.INSERT)

    def _place_tool(self, ph):
        """Hole1 4.5 cm (t_carry), then 3 cm (t_align) over the bar, ring horizontal and handle outward along
        the bar, then down onto the bar (t_lower)."""
        hole, Rt = self._site("tool_hole1_center"), body_mat(self.env, "tool_root")
        hang, u = self._bar()
        Rt_des = self._tool_rot(u)
        base = hang + u * (0.0035 + self.RING_IN)
        if ph == "t_carry":
            hd = base + np.array([0, 0, 0.045])
            arrived = np.linalg.norm(hd - hole) < 0.01 and _rot_err(Rt_des, Rt) < 0.06
            return self._move_held(hole, Rt, hd, Rt_des, arrived, 150, "t_align", max_dpos=0.6, max_drot=0.5)
        if ph == "t_align":
            hd = base + np.array([0, 0, 0.03])
            arrived = np.linalg.norm(hd - hole) < 0.002 and _rot_err(Rt_des, Rt) < 0.03
            return self._move_held(hole, Rt, hd, Rt_des, arrived, 50, "t_lower", **self.FINE)
        hd = base + np.array([0, 0, 0.00375 + 0.0035 + 0.0005])
        arrived = np.linalg.norm(hd - hole) < 0.003
        return self._move_held(hole, Rt, hd, Rt_des, arrived, 50, "t_release", **self.INSERT)

    def _bar(self):
        """frame_hang_site and the unit direction from it along the hook bar."""
        hang = self._site("frame_hang_site")
        u = self._site("frame_intersection_site") - hang
        return hang, u / np.linalg.norm(u)

    # ------------------------------------------------------------------ tool planning
    def _plan_tool(self, Rt):
        """Fingers close across the tool grip (finger axis = +-tool y). The tool must end with its x axis
        pointing outward along the hook bar (handle beyond the bar end) so that it tips about a horizontal
        axis perpendicular to the bar and the ring ends up threaded on the bar. Pick the finger sign whose
        final wrist yaw is closest to the natural one (eef x = +world y)."""
        Rt_fin = self._tool_rot(self._bar()[1])
        # heuristic: wrist joint 7 ~ q7_home - (yaw - pi/2); keep it well inside +-2.9 at grasp and at the end
        tool_turn = wrap(np.arctan2(Rt_fin[1, 0], Rt_fin[0, 0]) - np.arctan2(Rt[1, 0], Rt[0, 0]))
        best = None
        for s in (1.0, -1.0):
            Rg = down_rot(np.arctan2(s * Rt[1, 1], s * Rt[0, 1]))
            gyaw = np.arctan2(Rg[1, 0], Rg[0, 0])
            q_grasp = 0.8 - wrap(gyaw - np.pi / 2)
            q_final = q_grasp - tool_turn
            d = max(abs(q_grasp), abs(q_final))
            if best is None or d < best[0]:
                best = (d, s, Rg)
        self.R_tgrasp = best[2]

    @staticmethod
    def _tool_rot(u):
        """tool z up, tool x = -u (outward along the bar, horizontal)."""
        z = np.array([0.0, 0.0, 1.0])
        x = -np.array([u[0], u[1], 0.0])
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        return np.stack([x, y, z], axis=1)


EXPERTS = {
    "lift": LiftExpert,
    "stack_three": StackThreeExpert,
    "stack_three_d1": StackThreeExpert,
    "three_piece_assembly": ThreePieceAssemblyExpert,
    "three_piece_assembly_d1": ThreePieceAssemblyExpert,
    "threading": ThreadingExpert,
    "threading_d1": ThreadingExpert,
    "tool_hang": ToolHangExpert,
}


def make_expert(task, env, rng):
    if task not in EXPERTS:
        raise ArgumentError(f"no scripted expert for task {task!r} yet (have: {', '.join(EXPERTS)})")
    return EXPERTS[task](env, rng)


def rollout_expert(env, expert, seed, action_noise=0.0, rng=None):
    """One physics-only expert episode. Returns (success, states (T+1, D), actions (T, 7))."""
    env.reset(seed=seed, options={"render": False})  # frames come later, from replaying successes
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
    env = DemoEnv(task, cameras=())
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


# ---------------------------------------------------------------- errors reported in one line
# The command line turns these into `error: ...` (the block under __main__); anything else is a bug and keeps
# its traceback.
class ArgumentError(ValueError):
    """A command-line value that cannot work; raised at the door, before the simulator is built."""


class DatasetError(ValueError):
    """A dataset file that cannot be used; the message says what to do."""


class OutputError(ValueError):
    """The output cannot be written: found before collecting, or a write failed (its temp file is gone)."""


class CollectionError(ValueError):
    """The expert succeeded too rarely; nothing was written."""


# One demo is rendered in memory before it is written: horizon x cameras x size^2 x 3 bytes, 4.4 GB for
# tool_hang at 1024 px (its policies use 240); MuJoCo's offscreen framebuffer fails outright around 16k.
MAX_IMAGE_SIZE = 1024
SEED_MAX = 2**32 - 1  # np.random.seed's range: attempt k of a run seeds with seed + k
DISK_FULL = (errno.ENOSPC, errno.EDQUOT)


def output_path(args):
    """The file a run writes: --output, else data/{task}.hdf5 (data/{task}_converted.hdf5 with --convert)."""
    if args.output is not None:
        return args.output
    return f"data/{args.task}_converted.hdf5" if args.convert is not None else f"data/{args.task}.hdf5"


def temp_path(path):
    """Where DemoWriter writes before renaming: beside `path`, so the rename stays on one filesystem."""
    path = Path(path)
    return path.with_name(f".{path.name}.tmp-{os.getpid()}")


def write_error(e, path):
    """OutputError in one line for a failed write: `disk full at PATH` for ENOSPC / EDQUOT, else the OS error.

    h5py raises OSError or RuntimeError (from flushes and closes, without errno) carrying HDF5's multi-line
    message, which quotes the OS error as `errno = N`: the last one quoted is the root cause."""
    text = " ".join(str(e).split())
    quoted = re.findall(r"errno = (\d+)", text)
    code = int(quoted[-1]) if quoted else getattr(e, "errno", None)
    if code in DISK_FULL or getattr(e, "errno", None) in DISK_FULL:
        return OutputError(
            f"disk full at {path}: free space there and run again (a previous file there is intact)"
        )
    reason = f"{os.strerror(code)} (errno {code})" if code else f"{type(e).__name__}: {text[:200]}"
    return OutputError(f"cannot write {path}: {reason}")


def check_output(path, source=None):
    """OutputError unless DemoWriter can write `path`: not a directory, its missing parents creatable, a temp
    file creatable beside it; `source` (the --convert input) is never overwritten.

    Permission bits do not answer this (root passes them, read-only mounts and sysfs refuse anyway), so a
    probe file is created in the nearest existing directory and removed at once."""
    text = str(path)
    if not text.strip():
        raise OutputError("--output is empty: give a file path such as data/lift.hdf5")
    p = Path(path)
    if text.endswith(os.sep) or p.is_dir():
        raise OutputError(f"--output {path} is a directory: give a file path, e.g. {p / 'demos.hdf5'}")
    if p.exists() and not p.is_file():
        raise OutputError(f"--output {path} exists and is not a regular file: it would be replaced")
    if source is not None and p.exists() and os.path.samefile(p, source):
        raise OutputError(
            f"--output {path} is the --convert input: write the converted demos to another file"
        )
    missing, ancestor = [], p.parent
    while not ancestor.exists():  # also false below a file (ENOTDIR): then the file is the ancestor
        missing.append(ancestor.name)
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        raise OutputError(f"cannot write {path}: {ancestor} is a file, not a directory")
    try:
        name_max = os.pathconf(ancestor, "PC_NAME_MAX")
    except (OSError, ValueError):
        name_max = 255
    for name in [*missing, temp_path(p).name]:  # the temp name is the longest: .NAME.tmp-PID
        if len(os.fsencode(name)) > name_max:
            raise OutputError(f"cannot write {path}: {name[:40]}... is longer than {name_max} bytes")
    try:
        fd, probe = tempfile.mkstemp(prefix=".probe-", dir=ancestor)
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        raise write_error(e, path) from None


def check_input(path):
    """DatasetError unless `path` is an existing regular file (a fifo would block the HDF5 open)."""
    p = Path(path)
    if not p.exists():
        raise DatasetError(f"{path}: no such file")
    if not p.is_file():
        raise DatasetError(f"{path} is not a file: give the HDF5 file to convert")


def check_args(args):
    """Refuse, in one line, every value of Args that cannot work, before the simulator is built or anything is
    written: ArgumentError, or OutputError / DatasetError for the output and input paths. Camera names are
    known only from the task's model: check_cameras runs once it is built, before any rollout."""
    if args.task not in TASKS:
        if args.task in REAL_TASKS:
            raise ArgumentError(
                f"--task {args.task} is a real-robot task without a simulator: record its demos with "
                "`python real_yam.py --mode teleop-record`"
            )
        raise ArgumentError(f"unknown --task {args.task!r}; choose one of: {', '.join(TASKS)}")
    if args.convert is None and args.task not in EXPERTS:
        raise ArgumentError(f"no scripted expert for task {args.task!r} yet (have: {', '.join(EXPERTS)})")
    if args.evaluate_expert < 0:
        raise ArgumentError(
            f"--evaluate-expert {args.evaluate_expert}: give a number of episodes >= 1 (0: off)"
        )
    if args.evaluate_expert and args.convert is not None:
        raise ArgumentError("--evaluate-expert and --convert exclude each other: run them separately")
    for flag, value in (("--num-demos", args.num_demos), ("--max-attempts-factor", args.max_attempts_factor)):
        if value < 1:
            raise ArgumentError(f"{flag} {value}: must be >= 1")
    episodes = args.evaluate_expert or (
        0 if args.convert is not None else args.num_demos * args.max_attempts_factor
    )
    if args.seed < 0 or args.seed + max(episodes - 1, 0) > SEED_MAX:
        raise ArgumentError(
            f"--seed {args.seed}: seeds of the run's {episodes} episodes must lie in [0, {SEED_MAX}] (numpy's range)"
        )
    if not (np.isfinite(args.action_noise) and args.action_noise >= 0):
        raise ArgumentError(f"--action-noise {args.action_noise}: must be a finite std >= 0")
    if not 0.0 <= args.valid_fraction <= 1.0:  # also refuses nan
        raise ArgumentError(f"--valid-fraction {args.valid_fraction}: must lie in [0, 1]")
    if args.image_size is not None and not 1 <= args.image_size <= MAX_IMAGE_SIZE:
        raise ArgumentError(f"--image-size {args.image_size}: must lie in [1, {MAX_IMAGE_SIZE}] pixels")
    if args.cameras is not None:
        if not args.cameras:
            raise ArgumentError(
                "--cameras is empty: name at least one camera (or leave it out for the task's)"
            )
        repeated = sorted({c for c in args.cameras if args.cameras.count(c) > 1})
        if repeated:
            raise ArgumentError(
                f"--cameras names {', '.join(repeated)} twice: each camera makes one image key"
            )
    if args.evaluate_expert:
        return  # physics only: writes nothing, renders nothing
    if args.convert is not None:
        check_input(args.convert)
    check_output(output_path(args), args.convert)


def check_cameras(env, demo=None, path=None):
    """Every camera of `env` exists in its current model: ArgumentError for the task's own model, DatasetError
    naming the demo when a --convert file's model_file replaced it."""
    have = env.env.sim.model.camera_names
    unknown = [c for c in env.cameras if c not in have]
    if not unknown:
        return
    names = ", ".join(unknown)
    if demo is None:
        raise ArgumentError(f"--cameras: no camera {names} in {env.spec_.env_name}; it has {', '.join(have)}")
    raise DatasetError(
        f"{path}: the model_file of {demo} has no camera {names} (it has {', '.join(have)}): choose --cameras "
        "among those, or replay in this robosuite's model with --no-use-model-file"
    )


# ---------------------------------------------------------------- robomimic-format HDF5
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


def create_hdf5(path):
    """The one place DemoWriter's temp file is created (tests make its writes fail from here)."""
    return h5py.File(path, "w")


def put(group, name, **kwargs):
    """create_dataset, flushed while this code holds it. HDF5 buffers raw data (sieve buffer, chunk cache)
    and writes it when the dataset closes: for a dataset nobody holds that is in h5py's deallocation, where a
    failed write (a full disk) is printed and ignored and the run goes on. Flushed here, it fails here."""
    ds = group.create_dataset(name, **kwargs)
    ds.id.flush()  # `ds` stays held by this frame (in the traceback) until DemoWriter.abort has closed it


class DemoWriter:
    """Writes demos into `path` atomically: everything goes to a temp file renamed on `close()`.

    The first failed write stops the run with one line (OutputError: `disk full at PATH`, or the OS error):
    the temp file is removed and a previous file at `path` stays as it was.
    """

    def __init__(self, path, env_meta, extra_attrs=None):
        self.path, self.tmp, self.f = Path(path), temp_path(path), None
        self.names, self.total = [], 0
        with self.writing():
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self.f = create_hdf5(self.tmp)
            self.data = self.f.create_group("data")
            self.data.attrs["env_args"] = json.dumps(env_meta)
            for k, v in (extra_attrs or {}).items():
                self.data.attrs[k] = v

    @contextlib.contextmanager
    def writing(self):
        """Any failure inside aborts (temp file removed); a failed write becomes write_error's one line."""
        try:
            yield
        except BaseException as e:
            self.abort()
            if isinstance(e, (OSError, RuntimeError)):  # h5py reports some failed writes as RuntimeError
                raise write_error(e, self.path) from None
            raise

    def add(self, states, actions, obs, next_obs, rewards, dones, model_xml):
        name = f"demo_{len(self.names)}"
        with self.writing():
            g = self.data.create_group(name)
            g.attrs["num_samples"] = len(actions)
            g.attrs["model_file"] = model_xml
            put(g, "states", data=np.asarray(states, np.float64))
            put(g, "actions", data=np.asarray(actions, np.float64))
            put(g, "rewards", data=np.asarray(rewards, np.float64))
            put(g, "dones", data=np.asarray(dones, np.int64))
            for group, values in (("obs", obs), ("next_obs", next_obs)):
                for k, v in values.items():
                    if v.dtype == np.uint8:  # images: one chunk per frame, light compression
                        put(
                            g,
                            f"{group}/{k}",
                            data=v,
                            chunks=(1, *v.shape[1:]),
                            compression="gzip",
                            compression_opts=1,
                        )
                    else:
                        put(g, f"{group}/{k}", data=v)
            self.f.flush()  # metadata too, so a full disk stops the run at the demo that fills it
        self.names.append(name)
        self.total += len(actions)

    def close(self, valid_fraction=0.1, seed=0):
        with self.writing():
            self.data.attrs["total"] = self.total
            n_valid = int(round(valid_fraction * len(self.names)))
            order = np.random.default_rng(seed).permutation(len(self.names))
            valid = sorted(self.names[i] for i in order[:n_valid])
            train = [n for n in self.names if n not in valid]
            put(self.f, "mask/train", data=np.array(train, dtype="S"))
            put(self.f, "mask/valid", data=np.array(valid, dtype="S"))
            f, self.f = self.f, None
            f.close()
            fd = os.open(self.tmp, os.O_RDONLY)
            try:
                os.fsync(fd)  # on disk before the rename makes it the file
            finally:
                os.close(fd)
            os.replace(self.tmp, self.path)

    def abort(self):
        """Close and delete the temp file (idempotent).

        After a failed write HDF5 retries its pending writes when the file and each of its objects close; on a
        full disk they fail again, and those failing in h5py's object deallocation print a traceback each and
        keep the file open. The temp file is discarded anyway, so its descriptor is first pointed at
        /dev/null: the retries succeed into nothing and the file closes cleanly."""
        f, self.f = self.f, None
        if f is not None:
            with contextlib.suppress(Exception):  # only the default (sec2) driver has one descriptor
                null = os.open(os.devnull, os.O_RDWR)
                try:
                    os.dup2(null, f.id.get_vfd_handle())
                finally:
                    os.close(null)
            for _ in range(2):  # should the close fail all the same, a second one releases what is left
                try:
                    f.close()
                    break
                except Exception:
                    pass
        with contextlib.suppress(OSError):
            self.tmp.unlink()


def write_demo(writer, env, states, actions, model_xml, final_action=None):
    """Render a demo's observations from its states and add it: obs_t = o(s_t), next_obs_t = o(s_{t+1}),
    reward r(s_{t+1}) = success, done at success or the last step.

    states: [T + 1, D] ending with the state after the last action, or [T, D] with final_action given:
    then the state after the last action is made by executing it (files that store no final state).
    """
    obs_all, success = replay_observations(env, states, final_action)
    obs = {k: v[:-1] for k, v in obs_all.items()}
    next_obs = {k: v[1:] for k, v in obs_all.items()}
    dones = success[1:].astype(np.int64)
    dones[-1] = 1
    writer.add(
        states[: len(actions)], actions, obs, next_obs, success[1:].astype(np.float64), dones, model_xml
    )


def collect(args):
    apply_cpu_scale(args)
    check_args(args)
    output = output_path(args)
    env = DemoEnv(args.task, args.cameras, args.image_size, args.fast_render)
    try:
        check_cameras(env)
        rng = np.random.default_rng(args.seed)
        expert = make_expert(args.task, env.env, rng)
        extra = {
            "source": "collect_demos.py scripted expert",
            "action_noise": args.action_noise,
            "seed": args.seed,
        }
        writer = DemoWriter(output, env_args(env), extra)
        attempts, start, progress = 0, time.time(), Progress(args.num_demos, "demos")
        try:
            while len(writer.names) < args.num_demos:
                if attempts >= args.num_demos * args.max_attempts_factor:
                    raise CollectionError(
                        f"only {len(writer.names)} successes in {attempts} attempts; nothing written (check the "
                        "expert with --evaluate-expert, or raise --max-attempts-factor)"
                    )
                ok, states, actions = rollout_expert(
                    env, expert, args.seed + attempts, args.action_noise, rng
                )
                attempts += 1
                if ok:
                    write_demo(writer, env, states, actions, env.model_xml())
                progress.update(
                    len(writer.names),
                    f"[{len(writer.names)}/{args.num_demos} demos] attempt {attempts} {'ok' if ok else 'failed'}"
                    f" ({len(actions)} steps) | success {len(writer.names) / attempts:.2f}"
                    f" | {time.time() - start:.0f} s",
                )
            progress.close()
            writer.close(args.valid_fraction, args.seed)
        except BaseException:
            writer.abort()
            raise
    finally:
        env.close()
    print(f"wrote {output}: {len(writer.names)} demos, {writer.total} samples, {attempts} attempts")
    return output


def open_hdf5(path):
    """Open a dataset read-only, turning h5py's deep errors into one line."""
    check_input(path)
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        reason = " ".join(str(e).split())  # HDF5's messages span lines
        raise DatasetError(f"{path}: not a readable HDF5 file (corrupt or truncated?): {reason}") from None
    if not isinstance(f.get("data"), h5py.Group):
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
    """Names in numeric order (demo_2 before demo_10), other names after them: keys never compare int to str."""

    def key(name):
        suffix = name.split("_")[-1]
        return (0, int(suffix), name) if suffix.isdigit() else (1, 0, name)

    return sorted(group.keys(), key=key)


def demo_model_xml(g, demo, path):
    """The model_file attribute of a demo group (the MuJoCo model its states belong to), as text."""
    try:
        xml = g.attrs["model_file"] if "model_file" in g.attrs else None
    except OSError as e:
        raise DatasetError(
            f"{path}: the model_file of {demo} cannot be read: {' '.join(str(e).split())}"
        ) from None
    if xml is None:
        raise DatasetError(f"{path}: {demo} has no model_file attribute (the MuJoCo model of its states)")
    if isinstance(xml, bytes):
        xml = xml.decode("utf-8", errors="replace")
    if not isinstance(xml, str) or "<mujoco" not in xml:
        raise DatasetError(f"{path}: the model_file of {demo} is not a MuJoCo model XML")
    return xml


def read_demo(g, demo, path, task, state_dim):
    """(states, actions, model_xml) of one demo of a --convert input, or a one-line DatasetError that names the
    demo and what is wrong: a missing or unreadable key, a shape, non-numbers, NaN or infinite values."""
    arrays = {}
    for key in ("states", "actions"):
        if not isinstance(g.get(key), h5py.Dataset):
            raise DatasetError(f"{path}: {demo} has no '{key}' dataset")
        try:
            a = np.asarray(g[key][()])
        except (OSError, ValueError, TypeError) as e:  # a damaged chunk in an otherwise readable file
            reason = " ".join(str(e).split())
            raise DatasetError(f"{path}: {demo}/{key} cannot be read (corrupt file?): {reason}") from None
        if a.dtype.kind not in "fiu":
            raise DatasetError(f"{path}: {demo}/{key} holds {a.dtype} values, not numbers")
        arrays[key] = a
    states, actions = arrays["states"], arrays["actions"]
    if (
        states.ndim != 2
        or states.shape[1] != state_dim
        or actions.ndim != 2
        or actions.shape[1] != 7
        or len(states) != len(actions)
        or len(actions) == 0
    ):
        raise DatasetError(
            f"{path}: {demo} has states {states.shape} and actions {actions.shape}; {task} needs "
            f"(T, {state_dim}) states, one per (T, 7) action, T >= 1"
        )
    for key, a in arrays.items():
        bad = ~np.isfinite(a)
        if bad.any():  # would replay as garbage or be written as NaN training targets
            step = int(np.argwhere(bad)[0][0])
            raise DatasetError(
                f"{path}: {demo}/{key} has {int(bad.sum())} NaN or infinite entries (first at step {step}); "
                "nothing was converted"
            )
    return states.astype(np.float64), actions.astype(np.float64), demo_model_xml(g, demo, path)


def object_geoms(xml, bodies):
    """{geom name: (type, size, pos, quat)} of the geoms in (and below) the named bodies of a model XML.

    MuJoCo writes omitted attributes as their defaults, so those are filled in before comparing."""
    import xml.etree.ElementTree as ET

    root, out = ET.fromstring(xml), {}
    defaults = {"type": "sphere", "size": "0 0 0", "pos": "0 0 0", "quat": "1 0 0 0"}
    for body in root.iter("body"):
        if body.get("name") in bodies:
            for g in body.iter("geom"):
                a = {k: g.get(k, v) for k, v in defaults.items()}
                nums = tuple(np.array(a[k].split(), dtype=float) for k in ("size", "pos", "quat"))
                out[g.get("name")] = (a["type"], *nums)
    return out


# tasks whose object geometry is drawn when the model is built, so files differ from our model legitimately
DRAWN_GEOMETRY = {"Lift": "robosuite draws the cube's half size in [0.020, 0.022] m per build"}


def own_object_geoms(env):
    """object_geoms of the env's own model (read before any file's model is loaded into it)."""
    return object_geoms(env.model_xml(), {obj.root_body for obj in env.env.model.mujoco_objects})


def check_object_geometry(env, ours, xml, demo, path, use_model_file):
    """One-line DatasetError unless the file's objects can be replayed here; ours = own_object_geoms(env).

    With the file's model (use_model_file) robosuite looks up every geom name of our object models in it,
    so the names must match. Replaying states in our own model additionally needs the same geometry:
    otherwise the states put differently shaped objects in the same poses and the success labels are wrong.
    """
    import xml.etree.ElementTree as ET

    try:
        theirs = object_geoms(xml, {obj.root_body for obj in env.env.model.mujoco_objects})
    except (ET.ParseError, ValueError) as e:  # not XML, or a geom size / pos that is not numbers
        raise DatasetError(f"{path}: the model_file of {demo} is not a readable MuJoCo XML ({e})") from None
    missing = [name for name in ours if name not in theirs]  # in model order
    if missing:
        extra = [name for name in theirs if name not in ours]
        raise DatasetError(
            f"{path}: the objects in the model_file of {demo} name their geoms differently from this "
            f"{env.spec_.env_name} ({len(missing)} of ours missing, e.g. {', '.join(missing[:3])}; the file has "
            f"{', '.join(extra[:3]) or 'no others'}): it was recorded with another build of the task, whose "
            "states cannot be replayed with this one"
        )
    if use_model_file or env.spec_.env_name in DRAWN_GEOMETRY:
        return
    for name, (kind, *values) in ours.items():
        other_kind, *other = theirs[name]
        if kind != other_kind or any(
            a.shape != b.shape or not np.allclose(a, b, atol=1e-6) for a, b in zip(values, other)
        ):
            raise DatasetError(
                f"{path}: geom {name} in the model_file of {demo} is not this {env.spec_.env_name}'s "
                f"({other_kind} size {other[0]} at {other[1]} vs {kind} size {values[0]} at {values[1]}): its "
                "states replayed in our model would get wrong success labels; leave out --no-use-model-file"
            )


def convert(args):
    """Render observations for a states-only file (robosuite raw demos, robomimic/MimicGen without images).

    Every demo is read and checked (keys, shapes, finite values) before the simulator is built, and its model's
    objects before anything is written; only a model_file that does not load is found while writing (loading
    takes seconds), and then the temp file is removed."""
    apply_cpu_scale(args)
    check_args(args)
    output, spec = output_path(args), get_task(args.task)
    with open_hdf5(args.convert) as f:
        name = source_env_name(f, args.convert)
        if name != spec.env_name:
            raise DatasetError(
                f"{args.convert} holds {name} demos, but --task {args.task} is {spec.env_name}"
            )
        data = f["data"]
        demos = [n for n in sorted_demos(data) if isinstance(data.get(n), h5py.Group)][: args.num_demos]
        if not demos:
            raise DatasetError(f"{args.convert}: no demos in 'data'")
        for demo in demos:
            read_demo(data[demo], demo, args.convert, args.task, spec.state_dim)
        env = DemoEnv(args.task, args.cameras, args.image_size, args.fast_render)
        try:
            check_cameras(env)
            ours = own_object_geoms(env)  # once: loading a demo's model_file replaces the env's model
            for demo in demos:
                model_xml = demo_model_xml(data[demo], demo, args.convert)
                check_object_geometry(env, ours, model_xml, demo, args.convert, args.use_model_file)
            writer = DemoWriter(
                output, env_args(env), {"source": f"converted from {Path(args.convert).name}"}
            )
            start, progress = time.time(), Progress(len(demos), "demos")
            try:
                for i, demo in enumerate(demos):
                    states, actions, model_xml = read_demo(
                        data[demo], demo, args.convert, args.task, spec.state_dim
                    )
                    if np.abs(actions).max() > 1.0:
                        # teleoperation files can exceed the range; the OSC controller clips its input to
                        # [-1, 1], so clipping here changes nothing that was executed
                        print(
                            f"{demo}: clipping {int((np.abs(actions) > 1).sum())} action entries to [-1, 1]"
                        )
                        actions = np.clip(actions, -1.0, 1.0)
                    if args.use_model_file:
                        try:
                            env.load_model(model_xml)
                        except (ValueError, RuntimeError) as e:
                            raise DatasetError(
                                f"{args.convert}: the model_file of {demo} does not load in robosuite "
                                f"{robosuite_version()} ({str(e)[:120]}...); files recorded with another robosuite "
                                "version can be replayed in this version's own model with --no-use-model-file"
                            ) from None
                        check_cameras(env, demo, args.convert)
                    write_demo(writer, env, states, actions, env.model_xml(), final_action=actions[-1])
                    progress.update(
                        i + 1,
                        f"[{i + 1}/{len(demos)}] {demo}: {len(actions)} steps | {time.time() - start:.0f} s",
                    )
                progress.close()
                writer.close(args.valid_fraction, args.seed)
            except BaseException:
                writer.abort()
                raise
        finally:
            env.close()
    print(f"wrote {output}: {len(demos)} demos, {writer.total} samples")
    return output


def parse_args(argv=None):
    """tyro.cli(Args), with tyro's boxed parse error (a flag that does not parse, an unknown flag) turned
    into the one `error: ...` line of every other bad input, exit status 2 as tyro's; --help unchanged."""
    captured = io.StringIO()
    try:
        with contextlib.redirect_stderr(captured):
            return tyro.cli(Args, args=argv)
    except SystemExit as e:
        text, message = captured.getvalue(), []
        for line in text.splitlines()[1:]:  # the box's first section is the message, the rest is help
            inner = line.strip().strip("│╰╯").strip()
            if not inner or inner.startswith("─"):
                break
            message.append(inner)
        if e.code in (0, None) or not message:  # --help, or a layout this does not know: tyro's own output
            sys.stderr.write(text)
            raise
        print(
            f"error: {' '.join(message)} (`python {Path(__file__).name} --help` lists the flags)",
            file=sys.stderr,
        )
        raise SystemExit(2) from None


if __name__ == "__main__":
    signal.signal(signal.SIGTERM, signal.default_int_handler)  # SIGTERM stops a collection as Ctrl-C does
    args = parse_args()
    try:
        if args.evaluate_expert > 0:
            check_args(args)  # collect and convert check at their start
            successes, lengths = evaluate_expert(args.task, args.evaluate_expert, args.seed)
            n = args.evaluate_expert
            print(f"mean episode length: {np.mean(lengths):.0f} steps")
            print(f"expert success: {successes / n:.2f} ({successes}/{n})")
        elif args.convert is not None:
            convert(args)
        else:
            collect(args)
    except (ArgumentError, DatasetError, OutputError, CollectionError) as e:
        sys.exit(f"error: {e}")
    except KeyboardInterrupt:  # the temp file was removed on the way out; a previous output is intact
        sys.exit("interrupted: nothing was written (a previous file at --output is intact)")
