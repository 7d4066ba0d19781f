"""Behaviour-cloning pretraining of the frozen base policy that every HiRE RL script finetunes.

HiRE (paper Sec. 3 and Table "Policy architecture") starts RL from a diffusion policy trained on
demonstrations; tool_hang uses a flow-matching policy. This script trains that base policy on a
robomimic-format HDF5 (ours from `collect_demos.py`, or real robomimic / MimicGen files with images) and
writes a self-describing checkpoint. The block `# ==== BASE POLICY ====` is carried byte-identically by
the RL scripts: they load the checkpoint with `load_base_policy` and use `BasePolicy.features` (the 137-D
state) and `BasePolicy.sample` (the deterministic map from an initial noise chunk z to an action chunk).

    python bc_pretrain.py --task stack_three                      # paper-scale defaults
    python bc_pretrain.py --task lift --cpu-scale --num-demos 5 --train-steps 1000      # CPU scale (docs/tasks_and_data.md)
    python bc_pretrain.py --task stack_three --cpu-scale --lr 1e-3 --train-steps 10000  # CPU scale (docs/tasks_and_data.md)
    python bc_pretrain.py --task lift --evaluate --checkpoint checkpoints/lift_diffusion_bc.pt --eval-episodes 50
    python bc_pretrain.py --task stack_three --import-release state_75.pt --release-config config.yaml \
        --dataset data/stack_three_96.hdf5          # the HiRE release's policy -> checkpoints/stack_three_diffusion_bc.pt

Departures from the paper, all deliberate:
- The optimiser is AdamW (decoupled weight decay 1e-6), diffusion policy's choice for "Adam + decay".
- The network is the HiRE release's (BASE POLICY block), trained here or imported (`--import-release`): the
  EMA policy takes the model's BatchNorm running statistics at every step (the release's EMA walks only the
  parameters, so its `ema` copy keeps BatchNorm's initial statistics); an imported checkpoint's `ema` and
  `model` are both the release file's `model`. tool_hang's modified cameras are set on the loaded MuJoCo model
  (pos, quat, fovy of the release's XML) instead of reloading that XML. The env's proprio is float32 (the
  release normalises robosuite's float64 values), a difference below 1e-7 relative. Images of other sizes than
  96 / 240 px are cropped to --crop-ratio.
- `--cpu-scale` shrinks the networks (ResNet width 16, UNet base 64) and the schedule so that a base
  policy trains on a 2-core CPU in under an hour; it is logged as a departure. At that budget stack_three
  needs a larger learning rate than the paper's 1e-4: `--cpu-scale` sets lr 1e-3 and 10000 steps for it
  (CPU_SCALE_TASKS).
"""

import ast
import contextlib
import copy
import errno
import importlib
import io
import json
import math
import multiprocessing
import operator
import os
import shlex
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Optional

import gymnasium as gym
import h5py
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
import tyro


@dataclass
class Args:
    task: str = "stack_three"
    """task id (TASKS)"""
    seed: int = 1
    """seed of training, noise and evaluation episodes"""
    exp_name: str = "bc_pretrain"
    """name of this experiment (run directory runs/{task}__{exp_name}__{seed}__{time})"""
    track: bool = False
    """also log to Weights & Biases (if installed)"""
    wandb_project_name: str = "hire"
    """W&B project"""
    policy: Optional[Literal["diffusion", "flow"]] = None
    """diffusion (DDPM + DDIM) or flow matching; default: flow for tool_hang (as the paper), else diffusion"""
    dataset: Optional[str] = None
    """robomimic-format HDF5 with images (default: data/{task}.hdf5)"""
    output: Optional[str] = None
    """checkpoint path (default: checkpoints/{task}_{policy}_bc.pt)"""
    num_demos: Optional[int] = None
    """use only the first N training demos (default: all in mask/train, or all demos)"""
    train_steps: int = 100_000
    """gradient steps"""
    batch_size: int = 256
    """samples per gradient step"""
    lr: float = 1e-4
    """AdamW learning rate (cosine schedule after a linear warm-up)"""
    weight_decay: float = 1e-6
    """AdamW weight decay"""
    warmup_steps: int = 500
    """linear learning-rate warm-up steps"""
    ema_decay: float = 0.995
    """EMA decay of the weights; the EMA weights are the policy"""
    crop_ratio: float = 0.9
    """random-crop size / image size during training (centre crop at inference)"""
    resnet_width: int = 64
    """ResNet-18 base width (64: the release's network)"""
    unet_base: int = 128
    """UNet base width, multipliers 1, 2, 2 (128: the release's network)"""
    log_every: int = 100
    """print and log the loss every N steps"""
    eval_every: int = 10_000
    """roll out the EMA policy every N steps (0: only at the end)"""
    eval_episodes: int = 50
    """episodes per evaluation (fixed seeds seed + 10000 + i)"""
    num_eval_envs: int = 2
    """parallel evaluation envs (spawned worker processes)"""
    save_every: int = 5_000
    """write the checkpoint every N steps"""
    threads: int = 0
    """torch CPU threads (0: torch's default)"""
    device: str = "auto"
    """where the policy trains: auto (CUDA when available, else CPU), cpu, cuda or cuda:N"""
    cpu_scale: bool = False
    """small networks and a short schedule for a 2-core CPU (docs/tasks_and_data.md, "CPU-scale base policies")"""
    resume: Optional[str] = None
    """continue training from this checkpoint"""
    evaluate: bool = False
    """only evaluate --checkpoint"""
    checkpoint: Optional[str] = None
    """checkpoint to evaluate"""
    import_release: Optional[str] = None
    """convert the HiRE release's state_E.pt into a project checkpoint at --output (with --release-config,
    --dataset); trains nothing"""
    release_config: Optional[str] = None
    """the release run's .hydra/config.yaml (for --import-release)"""


CPU_SCALE = dict(
    resnet_width=16,
    unet_base=64,
    batch_size=64,
    train_steps=3000,
    eval_every=0,
    save_every=500,
    log_every=50,
    threads=1,  # with other processes on the cores, 2 torch threads ran ~10x slower than 1 (spin-waiting)
)
"""What --cpu-scale changes (each logged as a departure from the paper's defaults)."""
CPU_SCALE_TASKS = {"stack_three": dict(lr=1e-3, train_steps=10_000)}
"""--cpu-scale's additions per task, measured (docs/tasks_and_data.md, CPU-scale base policies): stack_three's base policy
stayed at 0 % success at lr 1e-4 (the paper's, meant for 100k+ steps) for 3000-5000 steps and reached
4 % (grasp_A 0.70, A_on_B 0.50 of 20 episodes) with lr 1e-3 for 10000 steps."""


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

# ==== BASE POLICY ====
# The frozen base policy pi_b (paper appendix Table "Policy architecture"; copies: tools/sync_blocks.py). Per
# camera a ResNet-18 -> spatial softmax (32 keypoints) -> 64-D; cameras fused to 128-D; with the min-max
# normalised 9-D proprio the 137-D state s. A 1-D UNet (FiLM) maps a noisy 8 x 7 action chunk to epsilon
# (diffusion) or a velocity (flow matching), conditioned on s and the time.
ACTION_DIM, CHUNK, FEATURE_DIM = 7, 8, 128


def resolve_device(name="auto"):
    """--device auto | cpu | cuda | cuda:N -> torch.device, CUDA with its index (set_device needs it)."""
    name, device = {"auto": "cuda" if torch.cuda.is_available() else "cpu"}.get(str(name), str(name)), None
    with contextlib.suppress(RuntimeError):  # not a device name ("cuda:x")
        device = torch.device(name)
    if device is None or device.type not in ("cpu", "cuda"):
        raise ValueError(f"--device {name}: use auto, cpu, cuda or cuda:N")
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"--device {name}: this machine has no CUDA device; use --device cpu (or auto)")
    if device.type == "cuda" and (device.index or 0) >= torch.cuda.device_count():
        raise ValueError(f"--device {name}: only {torch.cuda.device_count()} CUDA device(s) here")
    if device.type == "cuda" and device.index is None:
        device = torch.device("cuda", torch.cuda.current_device())
    return device


def setup_torch(device, threads=0):
    """Process-wide speed settings: CPU threads; on CUDA TF32 matmuls and convolutions; keep_freed_memory."""
    if threads:
        torch.set_num_threads(threads)
    if device.type == "cuda":
        torch.cuda.set_device(device)
        torch.backends.cuda.matmul.allow_tf32 = torch.backends.cudnn.allow_tf32 = True
    else:
        keep_freed_memory()


def keep_freed_memory():
    """glibc keeps freed memory (-> True if accepted), else every gradient step page-faults its activations in
    again (benchmarks/update_cost.py --cpu-scale: 55,000-80,000 faults/s -> 600-12,000, 4-12 % faster)."""
    import ctypes

    try:
        libc = ctypes.CDLL("libc.so.6")
    except OSError:  # not glibc (macOS, musl): their allocators do not have this problem to that degree
        return False
    return bool(libc.mallopt(-3, 32 << 20)) and bool(libc.mallopt(-1, 1 << 30))  # M_MMAP_, M_TRIM_THRESHOLD


# The network is the HiRE release's (tool_hang: flow matching, the others diffusion), its module names and its
# order of operations: a release state dict (without `network.`) loads strictly (344 entries, 25,932,423
# parameters at 84 px crops; bc_pretrain.py --import-release) and float32 outputs are the release's.
# `resnet_width` and `unet_base` (64 and 128 in the release) shrink it at --cpu-scale.
class BasicBlock(nn.Module):
    """torchvision's ResNet basic block, its names: [B, c_in, H, W] -> [B, c_out, H / stride, W / stride]."""

    def __init__(self, c_in, c_out, stride):
        super().__init__()
        self.conv1, self.bn1 = nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False), nn.BatchNorm2d(c_out)
        self.conv2, self.bn2 = nn.Conv2d(c_out, c_out, 3, 1, 1, bias=False), nn.BatchNorm2d(c_out)
        self.downsample = None
        if stride != 1 or c_in != c_out:
            proj = nn.Conv2d(c_in, c_out, 1, stride, bias=False)
            self.downsample = nn.Sequential(proj, nn.BatchNorm2d(c_out))

    def forward(self, x):
        h = self.bn2(self.conv2(F.relu(self.bn1(self.conv1(x)))))
        return F.relu(h + (x if self.downsample is None else self.downsample(x)))


def resnet18(w=64):
    """torchvision's resnet18 trunk (the release's `backbone.0..7`): [B, 3, H, W] -> [B, 8w, H/32, W/32]."""
    layers, c = [nn.Conv2d(3, w, 7, 2, 3, bias=False), nn.BatchNorm2d(w), nn.ReLU(), nn.MaxPool2d(3, 2, 1)], w
    for i, c_out in enumerate((w, 2 * w, 4 * w, 8 * w)):
        layers.append(nn.Sequential(BasicBlock(c, c_out, 1 if i == 0 else 2), BasicBlock(c_out, c_out, 1)))
        c = c_out
    return nn.Sequential(*layers)


class SpatialSoftmax(nn.Module):
    """robomimic's spatial softmax: [B, C, h, w] -> keypoints [B, 2K] (x0, y0, x1, ...). The grids are buffers
    of the release's file (pos_x [1, h * w]), so their size also checks that a file fits this crop."""

    def __init__(self, channels, h, w, keypoints=32):
        super().__init__()
        self.nets = nn.Conv2d(channels, keypoints, 1)
        self.register_buffer("temperature", torch.ones(1))
        grids = (torch.linspace(-1, 1, n, dtype=torch.float64) for n in (h, w))
        ys, xs = torch.meshgrid(*grids, indexing="ij")
        self.register_buffer("pos_x", xs.reshape(1, h * w).float())
        self.register_buffer("pos_y", ys.reshape(1, h * w).float())

    def forward(self, x):
        b, _, h, w = x.shape
        attn = F.softmax(self.nets(x).reshape(-1, h * w) / self.temperature, dim=-1)  # [B * K, h * w]
        kx, ky = ((pos * attn).sum(1, keepdim=True) for pos in (self.pos_x, self.pos_y))
        return torch.cat([kx, ky], 1).reshape(b, -1)


class CameraEncoder(nn.Module):
    """One camera, x float [B, 3, H, W] in 0..255 -> [B, 64]: crop (random while the module trains, else
    central) -> x / 255 -> (x - 0.5) / 0.5 -> ResNet-18 -> spatial softmax -> 64-D head."""

    def __init__(self, crop, width=64, keypoints=32, out_dim=64):
        super().__init__()
        self.crop, d = crop, out_dim
        self.backbone = resnet18(width)
        side = -(-crop // 32)  # the trunk halves five times, rounding up (84 -> 3, 216 -> 7)
        self.spatial_softmax = SpatialSoftmax(8 * width, side, side, keypoints)
        self.head = nn.Sequential(nn.Linear(2 * keypoints, d), nn.LayerNorm(d), nn.ReLU(), nn.Dropout(0.05))

    def preprocess(self, x):
        """The crop (random in training: one offset per sample, the release's augmentation) and [-1, 1]."""
        c, (h, w) = self.crop, x.shape[-2:]
        if self.training:
            oy, ox = (torch.randint(0, n - c + 1, (x.shape[0],)).tolist() for n in (h, w))  # y first
            x = torch.stack([x[i, :, oy[i] : oy[i] + c, ox[i] : ox[i] + c] for i in range(x.shape[0])])
        else:
            oy, ox = int(round((h - c) / 2)), int(round((w - c) / 2))  # 6 at 96 -> 84, 12 at 240 -> 216
            x = x[..., oy : oy + c, ox : ox + c]
        return (x / 255.0 - 0.5) / 0.5

    def forward(self, x):
        return self.head(self.spatial_softmax(self.backbone(self.preprocess(x))))


class SinusoidalEmbedding(nn.Module):
    """t [B] (diffusion step, flow time) -> [B, dim]: [sin(t f_i), cos(t f_i)], f_i = 1e4^(-i/(dim/2 - 1))."""

    def __init__(self, dim):
        super().__init__()
        self.dim = dim

    def forward(self, t):
        half = self.dim // 2
        i = torch.arange(half, device=t.device, dtype=t.dtype)
        args = t[:, None] * torch.exp(i * -(math.log(10000) / (half - 1)))[None, :]
        return torch.cat([args.sin(), args.cos()], dim=-1)


class ResBlock1d(nn.Module):
    """Pre-norm residual block at constant width C, FiLM-conditioned with (1 + scale): x [B, C, T],
    c = cat(temb, cond) [B, 192] -> x + conv2(drop(SiLU(GN(conv1(SiLU(GN(x))) (1 + scale) + shift))))."""

    def __init__(self, channels, cond_dim, dropout):
        super().__init__()
        self.norm1, self.norm2 = (nn.GroupNorm(min(8, channels), channels) for _ in range(2))
        self.conv1, self.conv2 = (nn.Conv1d(channels, channels, 3, padding=1) for _ in range(2))
        self.dropout = nn.Dropout(dropout)
        c2 = 2 * channels
        self.mlp = nn.Sequential(nn.Linear(cond_dim, c2), nn.SiLU(), nn.Linear(c2, c2))

    def forward(self, x, c):
        scale, shift = self.mlp(c).chunk(2, dim=1)
        h = self.conv1(F.silu(self.norm1(x)))
        h = h * (1 + scale.unsqueeze(-1)) + shift.unsqueeze(-1)
        return x + self.conv2(self.dropout(F.silu(self.norm2(h))))


class Unet1d(nn.Module):
    """The release's ActionUNet1D: x [B, 8, 7], c [B, 192] -> [B, 8, 7]. One block per level (widths base x
    (1, 2, 2) over T = 8, 4, 2), strided-conv down, transposed-conv up, skips added (not concatenated)."""

    def __init__(self, action_dim=ACTION_DIM, cond_dim=192, base=128, mults=(1, 2, 2), dropout=0.0):
        super().__init__()
        w = [base * m for m in mults]
        self.in_proj = nn.Conv1d(action_dim, w[0], 1)
        self.down_resblocks = nn.ModuleList(ResBlock1d(c, cond_dim, dropout) for c in w)
        self.down_samples = nn.ModuleList(nn.Conv1d(w[i - 1], w[i], 4, 2, 1) for i in range(1, len(w)))
        up = list(reversed(range(1, len(w))))
        self.up_samples = nn.ModuleList(nn.ConvTranspose1d(w[i], w[i - 1], 4, 2, 1) for i in up)
        self.up_resblocks = nn.ModuleList(ResBlock1d(w[i - 1], cond_dim, dropout) for i in up)
        self.out_norm, self.out_proj = nn.GroupNorm(min(8, w[0]), w[0]), nn.Conv1d(w[0], action_dim, 1)

    def forward(self, x, c):
        h = self.down_resblocks[0](self.in_proj(x.permute(0, 2, 1)), c)
        skips = [h]
        for down, block in zip(self.down_samples, self.down_resblocks[1:]):
            h = block(down(h), c)
            skips.append(h)
        for up, block, skip in zip(self.up_samples, self.up_resblocks, reversed(skips[:-1])):
            h = block(up(h) + skip, c)
        return self.out_proj(F.silu(self.out_norm(h))).permute(0, 2, 1)


class PolicyNetwork(nn.Module):
    """The release's `network`: cameras -> visual feature v [B, 128]; (x, t, s = cat(proprio, v) [B, 137]) ->
    epsilon or velocity [B, 8, 7], conditioned on cat(time_embedding(t) [64], cond_proj(s) [128])."""

    def __init__(self, n_cam, crop, dropout, resnet_width=64, unet_base=128):
        super().__init__()
        f, p, state_dim = FEATURE_DIM, dropout, PROPRIO_DIM + FEATURE_DIM
        self.encoders = nn.ModuleList(CameraEncoder(crop, resnet_width) for _ in range(n_cam))
        self.visual_proj = nn.Sequential(nn.Linear(64 * n_cam, f), nn.LayerNorm(f), nn.ReLU(), nn.Dropout(p))
        t_mlp = (nn.Linear(64, 128), nn.GELU(), nn.Linear(128, 64))
        self.time_embedding = nn.Sequential(SinusoidalEmbedding(64), *t_mlp)
        self.cond_proj = nn.Sequential(nn.Linear(state_dim, 128), nn.LayerNorm(128), nn.ReLU(), nn.Dropout(p))
        self.unet = Unet1d(cond_dim=64 + 128, base=unet_base, dropout=dropout)

    def visual(self, rgb):
        """rgb float [B, n_cam, 3, H, W] in 0..255 -> [B, 128]."""
        return self.visual_proj(torch.cat([enc(rgb[:, i]) for i, enc in enumerate(self.encoders)], dim=-1))

    def forward(self, x, t, s):
        """x [B, 8, 7], t [B] (step or raw time, no scaling), s [B, 137] -> [B, 8, 7]."""
        t = t.to(self.cond_proj[0].weight.dtype)  # an integer step is exact in float32, as the release casts
        return self.unet(x, torch.cat([self.time_embedding(t), self.cond_proj(s)], dim=-1))


def cosine_alpha_bar(steps, s=0.008):
    """alpha_bar_t, t < steps, as the release (Nichol & Dhariwal): float64 betas, cumulated in float32."""
    n = steps + 1
    f = np.cos((np.linspace(0, n, n) / n + s) / (1 + s) * np.pi * 0.5) ** 2
    betas = np.clip(1 - (f / f[0])[1:] / (f / f[0])[:-1], 0, 0.999)
    return torch.cumprod(1 - torch.tensor(betas, dtype=torch.float32), 0)


class BasePolicy(nn.Module):
    """pi_b(s, z): images, proprio -> 137-D state s; (s, noise chunk z) -> action chunk; cfg: policy, cameras,
    image_size, crop, dropout, resnet_width, unet_base, ddpm/ddim/flow_steps, denoised_clip, camera_overrides.
    Buffers: the release's float64 min-max normaliser (actions live in the normalised space: env_side())."""

    def __init__(self, cfg):
        super().__init__()
        self.cfg = dict(cfg)
        widths = {k: cfg[k] for k in ("resnet_width", "unet_base") if k in cfg}
        self.network = PolicyNetwork(len(cfg["cameras"]), cfg["crop"], cfg["dropout"], **widths)
        self.state_dim = PROPRIO_DIM + FEATURE_DIM
        for name, n in (("obs", PROPRIO_DIM), ("action", ACTION_DIM)):
            self.register_buffer(f"{name}_min", torch.full((n,), -1.0, dtype=torch.float64))
            self.register_buffer(f"{name}_max", torch.full((n,), 1.0, dtype=torch.float64))
        self.register_buffer("alpha_bar", cosine_alpha_bar(cfg["ddpm_steps"]))

    @property
    def device(self):
        return self.alpha_bar.device

    @property
    def unet(self):  # the denoiser's UNet (what --compile compiles)
        return self.network.unet

    @property
    def encoders(self):  # one CameraEncoder per camera (HiRE's `--encoder base_resnet` reads their trunks)
        return self.network.encoders

    def _mode(self, train):
        if self.network.training != train:  # BatchNorm, dropout and the random crop follow the mode
            self.network.train(train)

    # -- actions: the policy's space is the min-max normalised one
    def normalize_actions(self, a):
        """Dataset actions [..., 7] -> 2 (a - min) / (max - min + 1e-6) - 1 (the release's training data)."""
        lo, hi = self.action_min.to(a.device), self.action_max.to(a.device)
        return (2 * (a.double() - lo) / (hi - lo + 1e-6) - 1).to(a.dtype)

    def env_side(self):
        """RobosuiteEnv's policy_env: actions de-normalised as (a + 1) / 2 (max - min) + min; the cameras."""
        lo, hi, cams = self.action_min.tolist(), self.action_max.tolist(), self.cfg.get("camera_overrides")
        return {"action_min": lo, "action_max": hi, "camera_overrides": cams}

    # -- state
    def features(self, rgb, proprio, train=False):
        """rgb uint8 [B, n_cam, H, W, 3], proprio [B, 9] -> s = cat(normalised proprio, v) [B, 137]."""
        self._mode(train)
        dtype = self.network.cond_proj[0].weight.dtype
        x = torch.as_tensor(rgb, device=self.device).permute(0, 1, 4, 2, 3).to(dtype)
        p = torch.as_tensor(proprio, device=self.device).double()
        state = 2 * ((p - self.obs_min) / (self.obs_max - self.obs_min + 1e-6) - 0.5)
        return torch.cat([state.to(dtype), self.network.visual(x)], dim=-1)

    # -- the deterministic map z -> action chunk used by DICE-RL (training objective: bc_pretrain.bc_loss)
    def ddim_timesteps(self):
        """'leading' spacing over the 50 training steps: 45, 40, ..., 0."""
        ratio = self.cfg["ddpm_steps"] // self.cfg["ddim_steps"]
        return [i * ratio for i in range(self.cfg["ddim_steps"])][::-1]

    @torch.no_grad()
    def sample(self, s, z):
        """s [B, 137], z [B, 8, 7] initial noise -> chunk [B, 8, 7] (policy space). diffusion: DDIM (eta = 0),
        x0 clamped, epsilon recomputed from it (without, outputs differ by up to 2.0); flow: Euler steps."""
        self._mode(False)
        x, b = z, z.shape[0]
        if self.cfg["policy"] == "flow":
            grid = torch.linspace(0, 1, self.cfg["flow_steps"] + 1, device=x.device).to(x.dtype)
            for k in range(self.cfg["flow_steps"]):
                x = x + (grid[k + 1] - grid[k]) * self.network(x, grid[k].expand(b), s)
            return x
        steps, clip = self.ddim_timesteps(), self.cfg["denoised_clip"]
        for i, t in enumerate(steps):
            alpha = self.alpha_bar[t]
            alpha_prev = self.alpha_bar[steps[i + 1]] if i + 1 < len(steps) else torch.ones_like(alpha)
            sqrt_one_minus = (1.0 - alpha) ** 0.5
            eps = self.network(x, torch.full((b,), t, device=x.device), s)
            x0 = ((x - sqrt_one_minus * eps) / alpha**0.5).clamp(-clip, clip)
            eps = (x - alpha**0.5 * x0) / sqrt_one_minus
            x = alpha_prev**0.5 * x0 + (1.0 - alpha_prev).sqrt() * eps
        return x

    def act(self, rgb, proprio, z):
        """Observation batch + noise (any device) -> action chunk (numpy [B, 8, 7], policy space)."""
        with torch.no_grad():
            return self.sample(self.features(rgb, proprio), z.to(self.device)).cpu().numpy()


class CheckpointError(ValueError):
    """A checkpoint that does not fit: the message says why and what to do."""


def load_base_policy(path, task=None, cameras=None, image_size=None, fast_render=None, device="cpu"):
    """A bc_pretrain.py checkpoint's frozen EMA policy on `device` -> (policy, checkpoint), read on CPU."""
    retrain = f"`python bc_pretrain.py --task {task or 'TASK'}`"
    not_bc = f"{path} is not a bc_pretrain.py checkpoint"
    if not Path(path).is_file():
        raise CheckpointError(f"no base policy at {path}: train one with {retrain}")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
        meta = ckpt["meta"]
    except Exception as e:  # a truncated or foreign file, or an RL checkpoint
        raise CheckpointError(f"{not_bc} ({type(e).__name__}: {e})") from None
    if "config" not in meta or "ema" not in ckpt:
        raise CheckpointError(f"{not_bc} (it has no base-policy config)")
    wanted = {"task": task, "cameras": None if cameras is None else list(cameras), "image_size": image_size}
    fix = "train a base policy for these settings or run with the checkpoint's"
    for key, value in {**wanted, "fast_render": fast_render}.items():
        if value is not None and (have := meta["render"][key]) != value:
            why = f"{path} was trained with {key}={have!r}, but this run uses {key}={value!r}"
            raise CheckpointError(f"{why}: {fix}")
    if meta.get("arch", "project") != "release":  # the network this project trained before it had one
        old = f"{path} holds a network of an earlier version of this project"
        raise CheckpointError(f"{old}: retrain it with {retrain} (a release checkpoint: --import-release)")
    policy = BasePolicy(meta["config"])
    policy.load_state_dict(ckpt["ema"], strict=True)
    return policy.eval().requires_grad_(False).to(device), ckpt


def write_atomic(path, write):
    """write(f) into a temp file beside `path`, fsynced, renamed over it: a crash never leaves half a file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "wb") as f:  # a file object: a full disk raises ENOSPC here, not a cryptic torch error
            write(f)
            f.flush()
            os.fsync(f.fileno())  # on disk before the rename makes it the file
        os.replace(tmp, path)
    except BaseException as e:
        tmp.unlink(missing_ok=True)
        if isinstance(e, OSError) and e.errno in (errno.ENOSPC, errno.EDQUOT):
            full = f"disk full at {path}: free space there (the previous file is intact)"
            raise CheckpointError(full) from None
        raise


def save_atomic(obj, path):
    write_atomic(path, lambda f: torch.save(obj, f))


# ==== END BASE POLICY ====


# The base policy's pieces that only training and the release import need (the shared block above is what
# every script runs): the release's tool_hang cameras, the normaliser's setter and the BC objective.
RELEASE_TOOL_HANG_CAMERAS = {
    # The release renders tool_hang through a modified model XML; these are its two camera elements
    # (MuJoCo conventions: pos in the parent body's frame, quat w x y z, fovy in degrees).
    "robot0_eye_in_hand": {"pos": [0.1, 0.0, -0.03], "quat": [0.0, 0.707107, 0.707107, 0.0], "fovy": 90.0},
    "sideview": {"pos": [0.483728, 0.250558, 1.21394], "quat": [0.397133, 0.278075, 0.501661, 0.716446]},
}


def set_normalizer(policy, obs_min, obs_max, action_min, action_max):
    """Copy a min-max normaliser (arrays or tensors) into the policy's float64 buffers."""
    for name, v in dict(
        obs_min=obs_min, obs_max=obs_max, action_min=action_min, action_max=action_max
    ).items():
        getattr(policy, name).copy_(torch.as_tensor(np.asarray(v, np.float64)))


def bc_loss(policy, s, actions):
    """s [B, 137], dataset actions [B, 8, 7] -> epsilon MSE (t ~ U{0..49}) or flow-matching MSE
    (t ~ U(0, 1) clamped to [1e-5, 1 - 1e-5], x_t = t a + (1 - t) noise, target a - noise)."""
    a = policy.normalize_actions(actions)
    noise, b = torch.randn_like(a), a.shape[0]
    if policy.cfg["policy"] == "diffusion":
        t = torch.randint(0, policy.cfg["ddpm_steps"], (b,), device=a.device)
        ab = policy.alpha_bar[t][:, None, None]
        return F.mse_loss(policy.network(ab.sqrt() * a + (1 - ab).sqrt() * noise, t, s), noise)
    t = torch.rand(b, device=a.device).clamp(1e-5, 1 - 1e-5)
    x_t = t[:, None, None] * a + (1 - t[:, None, None]) * noise
    return F.mse_loss(policy.network(x_t, t, s), a - noise)


# ---------------------------------------------------------------- data
class DatasetError(ValueError):
    """A dataset that cannot be used; the message says what to do."""


def open_hdf5(path):
    """Open a dataset read-only, turning h5py's deep errors into one line."""
    try:
        return h5py.File(path, "r")
    except OSError as e:
        raise DatasetError(f"{path}: not a readable HDF5 file (corrupt or truncated?): {e}") from None


class DemoDataset:
    """All (observation, next-8-actions) samples of a robomimic-format file, in memory.

    The chunk at step t is a_t .. a_{t+7}; past the demo's end it repeats the last action (diffusion
    policy's padding). Images stay uint8 until a batch is drawn.
    """

    def __init__(self, path, task, num_demos=None):
        spec = get_task(task)
        if not Path(path).is_file():
            make = f"python collect_demos.py --task {task} --output {path}"
            if task in REAL_TASKS:
                make = f"python real_yam.py --mode teleop-record --task {task}"
            raise DatasetError(f"no dataset at {path}: make one with `{make}`")
        with open_hdf5(path) as f:
            if "data" not in f:
                raise DatasetError(
                    f"{path} has no 'data' group: not a robomimic-format file (collect_demos.py)"
                )
            try:
                meta = json.loads(f["data"].attrs["env_args"])
            except (KeyError, ValueError):
                raise DatasetError(
                    f"{path} has no readable env_args: render it with collect_demos.py --convert"
                ) from None
            if meta.get("env_name") != spec.env_name:
                raise DatasetError(
                    f"{path} holds {meta.get('env_name')} demos, but --task {task} is {spec.env_name}"
                )
            cams = meta.get("render", {}).get("cameras") or meta.get("env_kwargs", {}).get("camera_names")
            if not cams:
                raise DatasetError(
                    f"{path}: data.attrs['env_args'] names no cameras (no env_kwargs.camera_names)"
                )
            cams = [cams] if isinstance(cams, str) else list(cams)
            names = sorted(f["data"].keys(), key=lambda n: int(n.split("_")[-1]))
            if "mask/train" in f:
                train = {x.decode() for x in f["mask/train"][:]}
                names = [n for n in names if n in train]
            if num_demos and num_demos > len(names):
                raise DatasetError(
                    f"{path} has {len(names)} training demos, fewer than --num-demos {num_demos}: "
                    f"use --num-demos {len(names)} or record more"
                )
            names = names[:num_demos] if num_demos else names
            images, proprio, actions, starts = {c: [] for c in cams}, [], [], []
            for n in names:
                g = f["data"][n]
                missing = [k for k in ("actions", "obs") if k not in g]
                missing += [f"obs/{k}" for k in PROPRIO_KEYS if "obs" in g and k not in g["obs"]]
                if missing:
                    raise DatasetError(
                        f"{path}: {n} has no {', '.join(missing)}: not a dataset of collect_demos.py"
                    )
                missing = [f"obs/{c}_image" for c in cams if f"{c}_image" not in g["obs"]]
                if missing:
                    raise DatasetError(
                        f"{path}: {n} lacks {missing[0]}; render images with collect_demos.py --convert"
                    )
                a = np.array(g["actions"], np.float32)
                # denoising clips samples to [-1, 1], so actions outside it could never be reproduced
                if (
                    a.ndim != 2
                    or a.shape[1] != ACTION_DIM
                    or not len(a)
                    or not np.isfinite(a).all()
                    or np.abs(a).max() > 1
                ):
                    raise DatasetError(
                        f"{path}: {n}'s actions are not finite 7-D values in [-1, 1] (shape {a.shape}): re-make the file"
                    )
                starts.append(sum(len(x) for x in actions))
                actions.append(a)
                proprio.append(
                    np.concatenate([np.array(g["obs"][k], np.float32) for k in PROPRIO_KEYS], axis=1)
                )
                for c in cams:
                    images[c].append(np.array(g["obs"][f"{c}_image"]))
        if not names:
            raise DatasetError(f"{path}: no demos")
        self.actions = np.concatenate(actions)
        self.proprio = np.concatenate(proprio)
        self.images = np.stack([np.concatenate(images[c]) for c in cams], axis=1)  # [N, n_cam, H, W, 3]
        self.meta, self.cameras, self.num_demos = meta, cams, len(names)
        self.image_size = int(self.images.shape[2])
        self.fast_render = bool(meta.get("render", {}).get("fast_render", False))
        ends = np.array(starts[1:] + [len(self.actions)])
        demo_of = np.repeat(np.arange(len(names)), np.diff(np.r_[starts, len(self.actions)]))
        # chunk indices: t, t+1, ..., t+7 clipped to the last step of t's demo
        self.chunk_idx = np.minimum(
            np.arange(len(self.actions))[:, None] + np.arange(CHUNK), ends[demo_of][:, None] - 1
        )

    def __len__(self):
        return len(self.actions)

    def batch(self, idx):
        """idx [B] -> (rgb uint8 [B, n_cam, H, W, 3], proprio [B, 9], action chunks [B, 8, 7])."""
        return (
            self.images[idx],
            torch.from_numpy(self.proprio[idx]),
            torch.from_numpy(self.actions[self.chunk_idx[idx]]),
        )


# ---------------------------------------------------------------- evaluation
def evaluate(policy, task, episodes, seed, num_envs, fast_render):
    """Success of the policy over episodes with fixed seeds seed + 10000 + i (noise from its own generator)."""
    cfg = policy.cfg
    envs = make_vector_env(
        task,
        seed + 10000,
        min(num_envs, episodes),
        cameras=cfg["cameras"],
        image_size=cfg["image_size"],
        fast_render=fast_render,
        chunk=CHUNK,
        policy_env=policy.env_side(),
    )
    gen = torch.Generator().manual_seed(seed)

    def act(obs):
        z = torch.randn((len(obs["proprio"]), CHUNK, ACTION_DIM), generator=gen)
        return policy.act(obs["rgb"], obs["proprio"], z)

    start, bar = time.time(), Progress(episodes, "episodes")

    def progress(results):
        seed_k, success, steps, _ = results[-1]
        wins = sum(r[1] for r in results)
        bar.update(
            len(results),
            f"eval episode {len(results)}/{episodes} seed {seed_k}: {'success' if success else 'failure'} in {steps}"
            f" steps | success {wins / len(results):.2f} | {time.time() - start:.0f} s",
        )

    try:
        results = run_episodes(envs, act, [seed + 10000 + i for i in range(episodes)], progress)
    finally:
        bar.close()
        envs.close(timeout=CLOSE_TIMEOUT)
    return results


def print_success(results):
    wins = sum(r[1] for r in results)
    print(f"success rate: {wins / len(results):.2f} ({wins}/{len(results)})", flush=True)
    return wins / len(results)


# ---------------------------------------------------------------- training
def policy_config(args, data):
    """BasePolicy's cfg for this dataset: the release's crop for 96 / 240 px images unless --crop-ratio is
    given, else crop_ratio x size; the release's dropout (0.1 for flow matching, else 0)."""
    size = data.image_size
    crop = RELEASE_CROP.get(size) if args.crop_ratio == Args.crop_ratio else None
    cfg = release_policy_config(
        args.policy,
        data.cameras,
        size,
        crop or int(round(args.crop_ratio * size)),
        0.1 if args.policy == "flow" else 0.0,
    )
    return dict(cfg, resnet_width=args.resnet_width, unet_base=args.unet_base)


# ---------------------------------------------------------------- the HiRE release's checkpoints (--import-release)
RELEASE_TASKS = {  # task -> (model class, image size, crop, demos the release normalised over)
    "stack_three": ("DiffusionModel", 96, 84, 200),
    "three_piece_assembly": ("DiffusionModel", 96, 84, 200),
    "threading": ("DiffusionModel", 96, 84, 30),
    "tool_hang": ("FlowMatchingModel", 240, 216, 20),
}
RELEASE_CROP = {96: 84, 240: 216}
"""image size -> crop of the release's policies (kept unless --crop-ratio is given)."""


class ReleaseConfigError(ValueError):
    """A release config.yaml that cannot be read or does not fit; the message says which key."""


def eval_arithmetic(expr):
    """The `eval` resolver of the release's Hydra configs (`${eval:'${obs_dim} * ${cond_steps}'}`), safely:
    numbers, + - * / // ** and parentheses only (no names, calls or attributes; bounded powers)."""
    ops = {
        ast.Add: operator.add,
        ast.Sub: operator.sub,
        ast.Mult: operator.mul,
        ast.Div: operator.truediv,
        ast.FloorDiv: operator.floordiv,
        ast.Pow: operator.pow,
        ast.UAdd: operator.pos,
        ast.USub: operator.neg,
    }

    def ev(n):
        if isinstance(n, ast.Constant) and type(n.value) in (int, float):
            return n.value
        if isinstance(n, ast.UnaryOp) and type(n.op) in ops:
            return ops[type(n.op)](ev(n.operand))
        if isinstance(n, ast.BinOp) and type(n.op) in ops:
            a, b = ev(n.left), ev(n.right)
            if type(n.op) is not ast.Pow or (abs(a) <= 1e6 and abs(b) <= 64):  # 9 ** 9 ** 9 would hang
                return ops[type(n.op)](a, b)
        raise ValueError

    try:
        return ev(ast.parse(str(expr), mode="eval").body)
    except (SyntaxError, ValueError, ArithmeticError):
        raise ValueError(f"${{eval:{expr!r}}} is not arithmetic on numbers (+ - * / // **)") from None


def release_normalizer(path, num_demos):
    """The release's normalization.npz from a dataset: over the first `num_demos` demos by index (before
    any train/valid split), elementwise min and max of the 9 proprio values and the 7 actions over every
    step, both started at 0 (so each range holds 0). -> dict of float64 arrays."""
    with open_hdf5(path) as f:
        names = sorted(f["data"].keys(), key=lambda n: int(n.split("_")[-1]))
        if len(names) < num_demos:
            raise DatasetError(
                f"{path} has {len(names)} demos; the release normalised over the first {num_demos}: "
                f"use the release's dataset (or --num-demos {len(names)}, which gives another normaliser)"
            )
        out = {
            k: np.zeros(n) for k, n in (("obs_min", 9), ("obs_max", 9), ("action_min", 7), ("action_max", 7))
        }
        for n in names[:num_demos]:
            g = f["data"][n]
            obs = np.concatenate([np.asarray(g["obs"][k], np.float64) for k in PROPRIO_KEYS], axis=1)
            act = np.asarray(g["actions"], np.float64)
            out["obs_min"], out["obs_max"] = (
                np.minimum(out["obs_min"], obs.min(0)),
                np.maximum(out["obs_max"], obs.max(0)),
            )
            out["action_min"] = np.minimum(out["action_min"], act.min(0))
            out["action_max"] = np.maximum(out["action_max"], act.max(0))
    return out


def release_policy_config(
    policy,
    cameras,
    image_size,
    crop,
    dropout,
    ddpm_steps=50,
    ddim_steps=10,
    denoised_clip=1.0,
    flow_steps=20,
    camera_overrides=None,
):
    """BasePolicy's cfg (see its docstring)."""
    return dict(
        policy=policy,
        cameras=list(cameras),
        image_size=int(image_size),
        crop=int(crop),
        dropout=float(dropout),
        ddpm_steps=int(ddpm_steps),
        ddim_steps=int(ddim_steps),
        denoised_clip=float(denoised_clip),
        flow_steps=int(flow_steps),
        camera_overrides=camera_overrides,
    )


def read_release_config(path, task):
    """The settings of a release run's config.yaml that the port needs, checked against --task -> dict.
    Interpolations are resolved by omegaconf, only in the keys read (a Hydra config may hold ${now:...})."""
    from omegaconf import OmegaConf  # only --import-release needs it
    from omegaconf.errors import OmegaConfBaseException

    if not Path(path).is_file():
        raise ReleaseConfigError(
            f"no release config at {path}: give the run's .hydra/config.yaml (--release-config)"
        )
    OmegaConf.register_new_resolver("eval", eval_arithmetic, replace=True)
    try:
        cfg = OmegaConf.load(path)
        why = None if OmegaConf.is_dict(cfg) else "a list, not a mapping"
    except Exception as e:  # YAML's, omegaconf's or the file's (unreadable, not UTF-8)
        why = " ".join(str(e).split())
    if why:
        raise ReleaseConfigError(f"{path} is not Hydra YAML ({why}): give the run's .hydra/config.yaml")

    def value(key, default=KeyError):  # the dotted key, its interpolations resolved, as plain Python
        try:
            v = OmegaConf.select(cfg, key, default=default)
            v = OmegaConf.to_container(v, resolve=True) if OmegaConf.is_config(v) else v
        except OmegaConfBaseException as e:
            raise ReleaseConfigError(
                f"{path}: {key} cannot be resolved ({str(e).splitlines()[0]}): write its value in the file"
            ) from None
        if v is KeyError:
            raise ReleaseConfigError(f"{path} has no {key}: give the run's .hydra/config.yaml")
        return v

    family, size, crop, demos = RELEASE_TASKS[task]
    target = str(value("model._target_")).split(".")[-1]
    if target not in ("DiffusionModel", "FlowMatchingModel"):
        raise ReleaseConfigError(
            f"{path}: model._target_ {target} is neither DiffusionModel nor FlowMatchingModel"
        )
    if target != family:
        raise ReleaseConfigError(
            f"{path} is a {target} run, but --task {task}'s release policy is a {family}: give that task's files or its --task"
        )
    want = dict(
        obs_dim=PROPRIO_DIM, action_dim=ACTION_DIM, horizon_steps=CHUNK, cond_steps=1, act_steps=CHUNK
    )
    for k, v in want.items():
        if value(k) != v:
            raise ReleaseConfigError(f"{path}: {k} is {value(k)!r}, the port needs {v}")
    wrap = "env.wrappers.robomimic_image"
    low_dim = value(f"{wrap}.low_dim_keys")
    if list(low_dim or []) != list(PROPRIO_KEYS):
        raise ReleaseConfigError(f"{path}: {wrap}.low_dim_keys {low_dim} are not {list(PROPRIO_KEYS)}")
    images = [str(k).removesuffix("_image") for k in value(f"{wrap}.image_keys") or []]
    if images != list(get_task(task).cameras):
        raise ReleaseConfigError(
            f"{path}: cameras {images}, but {task} observes {list(get_task(task).cameras)}"
        )
    m = lambda k, d=KeyError: value(f"model.{k}", d)  # noqa: E731
    out = dict(
        policy="diffusion" if family == "DiffusionModel" else "flow",
        cameras=images,
        image_size=size,
        crop=crop,
    )
    if out["policy"] == "diffusion":
        if m("predict_epsilon", True) is not True:
            raise ReleaseConfigError(
                f"{path}: model.predict_epsilon is false; the port samples epsilon models only"
            )
        out.update(
            dropout=0.0,
            ddpm_steps=m("denoising_steps"),
            ddim_steps=m("ddim_steps", None) or 10,
            denoised_clip=m("denoised_clip_value", 1.0),
        )
        if out["ddpm_steps"] % out["ddim_steps"]:
            raise ReleaseConfigError(
                f"{path}: {out['ddim_steps']} DDIM steps do not divide {out['ddpm_steps']}"
            )
    else:
        method, scale = m("integration_method", "euler"), m("init_scale", 1.0)
        if method != "euler" or scale not in (1, 1.0, None):
            raise ReleaseConfigError(
                f"{path}: model.integration_method {method!r}, init_scale {scale!r}; the port integrates euler from unscaled noise"
            )
        out.update(dropout=0.1, flow_steps=m("flow_steps"))
    out["camera_overrides"] = RELEASE_TOOL_HANG_CAMERAS if task == "tool_hang" else None
    return out, demos


def read_release_checkpoint(path, policy):
    """state_E.pt -> its `model` weights without the `network.` prefix, checked entry by entry against
    policy.network (names, shapes, float32); the first mismatches are named in one CheckpointError."""
    if not Path(path).is_file():
        raise CheckpointError(
            f"no release checkpoint at {path}: download {{task}}/checkpoint/state_E.pt (docs/release_policies.md)"
        )
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:
        raise CheckpointError(f"{path} is not a readable torch file ({type(e).__name__})") from None
    if not isinstance(ckpt, dict) or not isinstance(ckpt.get("model"), dict):
        keys = sorted(ckpt)[:5] if isinstance(ckpt, dict) else type(ckpt).__name__
        raise CheckpointError(f"{path} is not a release checkpoint {{epoch, model, ema}} (it has {keys})")
    got = {k.removeprefix("network."): v for k, v in ckpt["model"].items()}
    want = policy.network.state_dict()

    def names(ks):
        ks = sorted(ks)
        return ", ".join(f"network.{k}" for k in ks[:3]) + (f" and {len(ks) - 3} more" if len(ks) > 3 else "")

    missing, extra = set(want) - set(got), set(got) - set(want)
    if not all(k.startswith("network.") for k in ckpt["model"]):
        raise CheckpointError(f"{path}: model keys without the `network.` prefix (not a release file)")
    if missing or extra:
        parts = ([f"missing {len(missing)} keys ({names(missing)})"] if missing else []) + (
            [f"unexpected {len(extra)} keys ({names(extra)})"] if extra else []
        )
        raise CheckpointError(f"{path} does not fit the release's network: {'; '.join(parts)}")
    bad = [k for k in want if tuple(got[k].shape) != tuple(want[k].shape)]
    if bad:
        k = bad[0]
        raise CheckpointError(
            f"{path}: network.{k} is {list(got[k].shape)}, the {policy.cfg['crop']} px crop needs "
            f"{list(want[k].shape)} ({len(bad)} entries differ): is it another task's file?"
        )
    wrong = [k for k in want if want[k].is_floating_point() and got[k].dtype != torch.float32]
    if wrong:
        raise CheckpointError(f"{path}: network.{wrong[0]} is {got[wrong[0]].dtype}, not float32")
    return got, ckpt.get("epoch")


def check_release_dataset(path, task, cfg):
    """The dataset must be the task's, with the policy's cameras at the policy's image size (the RL scripts'
    expert replay encodes its images) -> (env_args meta, fast_render)."""
    spec = get_task(task)
    if not Path(path).is_file():
        raise DatasetError(
            f"no dataset at {path}: give the task's demos (--dataset), rendered at {cfg['image_size']} px"
        )
    with open_hdf5(path) as f:
        try:
            meta = json.loads(f["data"].attrs["env_args"])
            first = sorted(f["data"].keys(), key=lambda n: int(n.split("_")[-1]))[0]
            obs = f["data"][first]["obs"]
            sizes = {c: obs[f"{c}_image"].shape[1] for c in cfg["cameras"] if f"{c}_image" in obs}
        except (KeyError, ValueError, IndexError):
            raise DatasetError(f"{path} is not a robomimic-format dataset with env_args and demos") from None
    if meta.get("env_name") != spec.env_name:
        raise DatasetError(f"{path} holds {meta.get('env_name')} demos, but --task {task} is {spec.env_name}")
    missing = [c for c in cfg["cameras"] if c not in sizes]
    if missing:
        raise DatasetError(
            f"{path} has no {missing[0]}_image: the release's policy sees cameras {cfg['cameras']}"
        )
    wrong = {c: s for c, s in sizes.items() if s != cfg["image_size"]}
    if wrong:
        c = next(iter(wrong))
        raise DatasetError(
            f"{path} has {wrong[c]} px {c} images, the release's {task} policy sees {cfg['image_size']} px: "
            f"render them with `python collect_demos.py --task {task} --convert {path} --image-size {cfg['image_size']}`"
        )
    return meta, bool(meta.get("render", {}).get("fast_render", False))


def import_release(args):
    """--import-release state_E.pt --release-config config.yaml --dataset DATA -> a project checkpoint
    (arch "release") at --output; its `ema` and `model` are both the file's `model` (the release's `ema` copy
    keeps BatchNorm's initial statistics). Also writes the release's normalization.npz beside it."""
    get_task(args.task)
    if args.task not in RELEASE_TASKS:
        raise ArgumentError(
            f"--task {args.task}: the release has policies for {', '.join(RELEASE_TASKS)} only"
        )
    if not args.release_config or not args.dataset:
        raise ArgumentError(
            "--import-release needs --release-config (the run's .hydra/config.yaml) and --dataset"
        )
    policy_name = "diffusion" if RELEASE_TASKS[args.task][0] == "DiffusionModel" else "flow"
    output = args.output or f"checkpoints/{args.task}_{policy_name}_bc.pt"  # the RL scripts' default path
    check_writable(output)
    settings, demos = read_release_config(args.release_config, args.task)
    cfg = release_policy_config(**settings)
    policy = BasePolicy(cfg)
    weights, epoch = read_release_checkpoint(args.import_release, policy)
    env_args, fast_render = check_release_dataset(args.dataset, args.task, cfg)
    if cfg["camera_overrides"] and not (env_args.get("render", {}).get("policy_env") or {}).get(
        "camera_overrides"
    ):
        print(  # the RL scripts' expert replay encodes these images; online frames come through the new cameras
            f"warning: {args.dataset} was not rendered through the release's modified tool_hang cameras, which "
            "the env applies online: its expert states will differ from the online ones"
        )
    num_demos = args.num_demos or demos
    norm = release_normalizer(args.dataset, num_demos)
    policy.network.load_state_dict(weights, strict=True)
    set_normalizer(policy, norm["obs_min"], norm["obs_max"], norm["action_min"], norm["action_max"])
    render = dict(
        task=args.task, cameras=cfg["cameras"], image_size=cfg["image_size"], fast_render=fast_render
    )
    render["policy_env"] = policy.env_side()
    meta = dict(
        task=args.task,
        arch="release",
        config=cfg,
        render=render,
        env_args=env_args,
        normalizer={k: v.tolist() for k, v in norm.items()} | dict(proprio_keys=list(PROPRIO_KEYS)),
        dataset=str(args.dataset),
        num_demos=num_demos,
        release=dict(checkpoint=str(args.import_release), config=str(args.release_config), epoch=epoch),
        args=vars(args),
    )
    state = policy.state_dict()
    save_atomic(dict(meta=meta, step=0, ema=state, model=copy.deepcopy(state)), output)
    npz = Path(output).with_name(Path(output).stem + "_normalization.npz")
    write_atomic(npz, lambda f: np.savez(f, **norm))
    print(
        f"imported {args.import_release} (epoch {epoch}, {cfg['policy']}, {len(weights)} entries) -> {output}; "
        f"normaliser over the first {num_demos} demos of {args.dataset} -> {npz}"
    )
    return output


def export_release(policy, epoch=0):
    """A project checkpoint's BasePolicy -> the release's file layout {epoch, model, ema} (the round trip)."""
    model = {f"network.{k}": v.detach().clone() for k, v in policy.network.state_dict().items()}
    return dict(epoch=epoch, model=model, ema={k: v.clone() for k, v in model.items()})


def torch_rng_state(device):
    """torch's random states that the BC loss draws from: the CPU's, and on CUDA the device's (its noise,
    timesteps and dropout are drawn there). -> {"cpu": ByteTensor, "cuda": ByteTensor or None}."""
    cuda = torch.cuda.get_rng_state(device) if device.type == "cuda" else None
    return {"cpu": torch.get_rng_state(), "cuda": cuda}


def set_torch_rng_state(state, device):
    """Restore torch_rng_state(device). The device's stream continues only on a device of the same kind
    (a CUDA stream cannot go on on a CPU, nor the other way); older checkpoints hold the CPU state alone."""
    state = state if isinstance(state, dict) else {"cpu": state, "cuda": None}
    torch.set_rng_state(state["cpu"])
    if device.type == "cuda" and state["cuda"] is not None:
        torch.cuda.set_rng_state(state["cuda"], device)


def cosine_with_warmup(step, warmup, total):
    if step < warmup:
        return (step + 1) / warmup
    return 0.5 * (1 + math.cos(math.pi * min(1.0, (step - warmup) / max(1, total - warmup))))


def resume_training(args, cfg, model, ema, optim, sched, rng, device):
    """Load --resume's model, EMA, optimiser, schedule and random states -> the step it had reached."""
    if not Path(args.resume).is_file():
        raise CheckpointError(f"no checkpoint to resume at {args.resume}")
    try:
        ckpt = torch.load(args.resume, map_location="cpu", weights_only=False)
        config = ckpt["meta"]["config"]
    except Exception as e:  # truncated, empty, another kind of file
        raise CheckpointError(
            f"{args.resume} is not a bc_pretrain.py checkpoint ({type(e).__name__})"
        ) from None
    if config != cfg:
        raise CheckpointError(f"{args.resume} has another architecture or dataset than this run: {config}")
    model.load_state_dict(ckpt["model"])
    ema.load_state_dict(ckpt["ema"])
    optim.load_state_dict(ckpt["optim"])
    sched.load_state_dict(ckpt["sched"])
    rng.bit_generator.state = ckpt["rng"]
    set_torch_rng_state(ckpt["torch_rng"], device)
    print(f"resumed {args.resume} at step {ckpt['step']}")
    return ckpt["step"]


def checkpoint_meta(args, cfg, data, dataset_path, norm, model):
    """What a checkpoint says about itself: task, network, render settings, normaliser, data, arguments."""
    render = dict(data.meta.get("render", {}), cameras=list(data.cameras), image_size=data.image_size)
    render.update(fast_render=data.fast_render, policy_env=model.env_side())  # the env de-normalises actions
    return dict(
        task=args.task,
        arch="release",  # the release's network (checkpoints of this project's earlier network are refused)
        config=cfg,
        render=render,
        env_args=data.meta,
        normalizer={k: v.tolist() for k, v in norm.items()},
        dataset=str(dataset_path),
        num_demos=data.num_demos,
        num_samples=len(data),
        args=vars(args),
    )


def train(args):
    args = finalize_args(args)
    dataset_path = args.dataset or f"data/{args.task}.hdf5"
    output = args.output or f"checkpoints/{args.task}_{args.policy}_bc.pt"
    check_args(args)
    check_writable(output)
    data = DemoDataset(dataset_path, args.task, args.num_demos)
    if len(data) < args.batch_size:
        raise DatasetError(
            f"{dataset_path} has {len(data)} samples, fewer than one batch of {args.batch_size}"
        )
    device = resolve_device(args.device)
    args.device = str(device)  # 'auto' / 'cuda' resolved once: what the checkpoint records
    setup_torch(device, args.threads)
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    cfg = policy_config(args, data)
    model, norm = BasePolicy(cfg), release_normalizer(dataset_path, data.num_demos)
    set_normalizer(model, norm["obs_min"], norm["obs_max"], norm["action_min"], norm["action_max"])
    model.to(device)
    ema = copy.deepcopy(model).requires_grad_(False)
    optim = torch.optim.AdamW(model.parameters(), lr=args.lr, weight_decay=args.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(
        optim, lambda s: cosine_with_warmup(s, args.warmup_steps, args.train_steps)
    )
    step = resume_training(args, cfg, model, ema, optim, sched, rng, device) if args.resume else 0
    writer = make_writer(args, f"{args.task}__{args.exp_name}__{args.seed}__{int(time.time())}")
    meta = checkpoint_meta(args, cfg, data, dataset_path, norm, model)

    state = dict(meta=meta, model=model, ema=ema, optim=optim, sched=sched)  # what a checkpoint saves
    print(f"{data.num_demos} demos, {len(data)} samples, images {data.image_size}px, cameras {data.cameras}")
    print(f"base policy: {sum(p.numel() for p in model.parameters()) / 1e6:.2f} M parameters -> {output}")
    start, t_log = time.time(), time.time()
    progress = Progress(args.train_steps, "steps", initial=step)
    while step < args.train_steps:
        rgb, proprio, actions = data.batch(rng.integers(0, len(data), args.batch_size))
        loss = bc_loss(model, model.features(rgb, proprio, train=True), actions.to(device, non_blocking=True))
        optim.zero_grad(set_to_none=True)
        loss.backward()
        optim.step()
        sched.step()
        with torch.no_grad():  # EMA of the weights; BatchNorm's running statistics and the normaliser copied
            torch._foreach_lerp_(list(ema.parameters()), list(model.parameters()), 1 - args.ema_decay)
            torch._foreach_copy_(list(ema.buffers()), list(model.buffers()))
        step += 1
        if step % args.log_every == 0 or step == args.train_steps:
            lr, sps = sched.get_last_lr()[0], args.log_every * args.batch_size / (time.time() - t_log)
            t_log, elapsed = time.time(), time.time() - start
            line = f"step {step}/{args.train_steps} loss {loss.item():.4f} lr {lr:.2e} | {sps:.0f} samples/s | {elapsed:.0f} s"
            progress.update(step, line)  # reading the loss waits for the GPU: only when logging
            for tag, value in (
                ("losses/bc_loss", loss.item()),
                ("charts/learning_rate", lr),
                ("charts/SPS", sps),
            ):
                writer.add_scalar(tag, value, step)
        if step % args.save_every == 0:
            save_training(output, step, rng, device, **state)
        if args.eval_every and step % args.eval_every == 0 and step < args.train_steps:
            evaluate_ema(args, ema, data, writer, step)
    progress.close()
    save_training(output, step, rng, device, **state)
    train_time = time.time() - start
    print(f"trained {step} steps in {train_time / 60:.1f} min -> {output}")
    writer.add_scalar("charts/train_minutes", train_time / 60, step)
    if args.eval_episodes > 0:
        evaluate_ema(args, ema, data, writer, step)
    writer.close()
    return output


def save_training(path, step, rng, device, meta, model, ema, optim, sched):
    """The resumable checkpoint: meta, the EMA policy (what the RL scripts load), the model, the optimiser,
    the schedule and every random state."""
    state = dict(
        meta=meta, step=step, ema=ema.state_dict(), model=model.state_dict(), optim=optim.state_dict()
    )
    state.update(sched=sched.state_dict(), rng=rng.bit_generator.state, torch_rng=torch_rng_state(device))
    save_atomic(state, path)


def evaluate_ema(args, ema, data, writer, step):
    """Roll out the EMA policy on the fixed evaluation seeds; print and log its success rate."""
    rate = print_success(
        evaluate(ema, args.task, args.eval_episodes, args.seed, args.num_eval_envs, data.fast_render)
    )
    writer.add_scalar("charts/success_rate", rate, step)


# ---------------------------------------------------------------- prerequisites of the RL scripts
class PrepareError(ValueError):
    """A prerequisite (dataset, base policy) could not be made: the message says what ran and what to do."""


def prepare(rl):
    """Make what an RL run needs and does not have, at its default paths: the base policy
    (checkpoints/{task}_{policy}_bc.pt, by this script) and the dataset it trains on (data/{task}.hdf5, by
    collect_demos.py), with the run's task, --cpu-scale, --collect-args and --bc-args. `rl` is the RL script's
    Args after its finalize_args; an explicit path that is missing stays the RL script's one-line error."""
    scale = ["--task", rl.task] + (["--cpu-scale"] if rl.cpu_scale else [])
    collect = [sys.executable, str(Path(__file__).with_name("collect_demos.py")), *scale]
    data = rl.dataset or f"data/{rl.task}.hdf5"  # this script's default dataset
    if not Path(rl.base_policy).exists():
        if rl.base_policy != f"checkpoints/{rl.task}_{rl.policy}_bc.pt":
            return  # an explicit path: the RL script's load_base_policy says it is missing
        if rl.dataset is None:
            make_prerequisite(data, "dataset", collect + shlex.split(rl.collect_args))
        elif not Path(data).exists():  # an explicit --dataset is never made
            raise DatasetError(
                f"no dataset at {data}: make one with `python collect_demos.py --task {rl.task} --output {data}`"
            )
        bc = [sys.executable, str(Path(__file__)), *scale, "--policy", rl.policy, "--dataset", data]
        make_prerequisite(rl.base_policy, "base policy", bc + shlex.split(rl.bc_args))
    elif rl.dataset is None and not Path(data).exists():  # the base policy's own default dataset is gone
        try:
            meta = torch.load(rl.base_policy, map_location="cpu", weights_only=False)["meta"]
        except Exception:  # not a base policy: the RL script's loader says so in one line
            return
        if meta.get("dataset") == data:  # remade with the images the base policy was trained on
            render = meta.get("render", {})
            collect += ["--image-size", str(render["image_size"]), "--cameras", *render["cameras"]]
            make_prerequisite(
                data, "dataset", collect + (["--fast-render"] if render.get("fast_render") else [])
            )


def make_prerequisite(target, what, command):
    """Run `command --output TEMP` and rename TEMP to `target` (atomic: never half a file), once across
    concurrent runs: the first takes an exclusive lock (fcntl.flock on .{name}.lock beside the target), the
    others wait on it and find the target made. A failed or interrupted maker leaves no temp file, no lock
    file and no target."""
    import fcntl

    target = Path(target)
    if target.exists():
        return
    target.parent.mkdir(parents=True, exist_ok=True)
    lock_path = target.with_name(f".{target.name}.lock")
    with open(lock_path, "a") as lock:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            print(
                f"prepare: waiting for another run that is making the {what} {target} ({lock_path})",
                flush=True,
            )
            fcntl.flock(lock, fcntl.LOCK_EX)
        if target.exists():  # made by the run that held the lock
            return
        temp = target.with_name(f".{target.name}.making-{os.getpid()}{target.suffix}")
        shown = " ".join(["python", Path(command[1]).name, *map(shlex.quote, command[2:])])
        print(
            f"prepare: no {what} at {target}: making it with `{shown}` (--no-prepare turns this off)",
            flush=True,
        )
        try:
            rc = subprocess.run([*command, "--output", str(temp)]).returncode
            if rc == 0 and temp.is_file():
                os.replace(temp, target)
        finally:  # made, failed or interrupted: no temp file and no lock file stay behind
            temp.unlink(missing_ok=True)
            lock_path.unlink(missing_ok=True)
        if rc != 0 or not target.is_file():
            raise PrepareError(
                f"making the {what} {target} failed ({Path(command[1]).name} exit status {rc}, its output is "
                f"above); make it yourself with `{shown} --output {target}`"
            )
    print(f"prepare: made the {what} {target}", flush=True)


def make_writer(args, run_name):
    from torch.utils.tensorboard import SummaryWriter

    if args.track:
        try:
            import wandb

            wandb.init(
                project=args.wandb_project_name, name=run_name, config=vars(args), sync_tensorboard=True
            )
        except ImportError:
            print("--track: wandb is not installed; logging to TensorBoard only")
    writer = SummaryWriter(f"runs/{run_name}")
    table = "\n".join(f"|{k}|{v}|" for k, v in vars(args).items())
    writer.add_text("hyperparameters", f"|param|value|\n|-|-|\n{table}")
    return writer


class ArgumentError(ValueError):
    """A flag value that cannot work: the message names the flag and what it accepts."""


def check_args(args):
    """Every numeric flag at the door, before the dataset is read; one ArgumentError lists the bad ones."""
    rules = dict(
        train_steps=(1, None),
        batch_size=(1, None),
        warmup_steps=(0, None),
        resnet_width=(1, None),
        unet_base=(1, None),
        log_every=(1, None),
        eval_every=(0, None),
        eval_episodes=(0, None),
        num_eval_envs=(1, None),
        save_every=(1, None),
        threads=(0, None),
        num_demos=(1, None),
        lr=(0, None),
        weight_decay=(0, None),
        ema_decay=(0, 1),
        crop_ratio=(0, 1),
    )
    problems = []
    for name, (lo, hi) in rules.items():
        v = getattr(args, name)
        if v is None and name == "num_demos":
            continue
        strict = name in ("lr", "crop_ratio")  # a zero learning rate or crop cannot train
        ok = (
            v is not None and math.isfinite(v) and (v > lo if strict else v >= lo) and (hi is None or v <= hi)
        )
        if not ok:
            need = f"{'>' if strict else '>='} {lo}" + (f" and <= {hi}" if hi is not None else "")
            problems.append(f"--{name.replace('_', '-')} {v}: must be a finite number {need}")
    if problems:
        raise ArgumentError("; ".join(problems))


def check_writable(path):
    """A file can be written at `path` (its missing directories can be made there), before any work starts."""
    path = Path(path)
    if path.is_dir():
        raise ArgumentError(f"{path} is a directory: give a file path (e.g. {path / 'policy.pt'})")
    home = path.parent  # the nearest directory that exists: nothing is created for a run that may fail
    while not home.exists():
        home = home.parent
    if not home.is_dir():
        raise ArgumentError(
            f"cannot write {path}: {home} is a file, not a directory; choose another --output"
        )
    probe = home / f".{path.name}.probe-{os.getpid()}"
    try:
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as e:
        raise ArgumentError(f"cannot write {path}: {e.strerror or e}; choose another --output") from None


def finalize_args(args):
    """Task-dependent defaults, and --cpu-scale: the CPU_SCALE values (and the task's CPU_SCALE_TASKS) for
    fields left at their defaults."""
    args.policy = args.policy or ("flow" if args.task == "tool_hang" else "diffusion")
    if args.cpu_scale:
        for k, v in {**CPU_SCALE, **CPU_SCALE_TASKS.get(args.task, {})}.items():
            if getattr(args, k) == getattr(Args, k) != v:  # flags given explicitly win
                print(f"--cpu-scale: {k} = {v} (paper default {getattr(Args, k)})")
                setattr(args, k, v)
    if args.task in REAL_TASKS and (args.eval_every or args.eval_episodes):
        print(
            f"{args.task} is a real-robot task: no simulated rollouts (evaluate with real_yam.py --mode evaluate)"
        )
        args.eval_every, args.eval_episodes = 0, 0
    return args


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
    signal.signal(signal.SIGTERM, signal.default_int_handler)  # SIGTERM stops training as Ctrl-C does
    try:
        args = finalize_args(parse_args())  # an unknown --task is one line too
        if args.import_release:
            import_release(args)
        elif args.evaluate:
            check_args(args)
            setup_torch(resolve_device(args.device), args.threads)
            if args.task in REAL_TASKS:
                raise ValueError(
                    f"{args.task} has no simulator: evaluate with `python real_yam.py --mode evaluate`"
                )
            path = args.checkpoint or f"checkpoints/{args.task}_{args.policy}_bc.pt"
            policy, ckpt = load_base_policy(path, task=args.task, device=resolve_device(args.device))
            results = evaluate(
                policy,
                args.task,
                args.eval_episodes,
                args.seed,
                args.num_eval_envs,
                ckpt["meta"]["render"]["fast_render"],
            )
            print_success(results)
        else:
            train(args)
    except (DatasetError, CheckpointError, ValueError) as e:
        sys.exit(f"error: {e}")
    except KeyboardInterrupt:
        sys.exit("interrupted: the last checkpoint (every --save-every steps) resumes it (--resume)")
