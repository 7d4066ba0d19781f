"""DICE-RL finetuning of a frozen diffusion base policy with the sparse success reward.

The reward baseline of the HiRE paper (CoRL 2026, Sec. 5) and the template of every RL script here: the others
are this file with their own `# ==== REWARD RECIPE ====` blocks (tests/test_shared_blocks.py). DICE-RL (Sun &
Song 2026; paper Sec. 4.2, docs/DESIGN.md §2): the frozen base policy pi_b(s, z) proposes action chunks from
noise z, a residual actor mu(s, z) corrects them, and of 16 candidates the one with the largest
min-over-the-ensemble Q is executed.

    python sparse_dice_rl.py --task stack_three                   # paper-scale defaults
    python sparse_dice_rl.py --task lift --cpu-scale              # the README's 2-core run
    python sparse_dice_rl.py --task lift --evaluate --checkpoint runs/RUN/checkpoint.pt

Departures, all deliberate (docs/DESIGN.md has the reasons and the measurements):
- n-step returns sum n non-overlapping chunks (the release's shifted-by-one sums count a dense reward 8x).
- A timeout ends the episode as a failure (done: no bootstrap through the time limit).
- Actor loss as both releases': BC = per-element mean of mu^2; Q = batch mean of online Q / online mean |Q|.
- `--chunk-starts`: every-step, the release's replay as T_a lanes (ChunkStarts); per-chunk at --cpu-scale.
- One chunk per env per iteration (8 envs -> 64 simulator steps); the paper's table says "100 steps/iter".
- Base-action cache (--cpu-scale only): acting's pi_b(s, z_k) reused, z_k = Philox(seed, chunk id, k).
- The residual actor's output layer starts at zero, so finetuning starts exactly at the base policy.
- Critic and actor each have their own cosine schedule, counted in their own updates.
- `--total-iterations` (default 30,000, ~1.9M env steps with 8 envs) is ours; the paper gives curves only.
- `--overlap-env` (default): the envs simulate while the learner updates (one chunk stale); off: sequential.
- The replay is checkpointed as append-only segment files: a resumed run continues bit-exactly, on any device.
"""

import contextlib
import copy
import errno
import importlib
import io
import json
import math
import multiprocessing
import os
import signal
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal, Optional

import gymnasium as gym
import h5py
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
import tyro

# ==== REWARD RECIPE IMPORTS: sparse ====
# (none: the sparse reward needs only the backbone's imports)
# ==== END REWARD RECIPE IMPORTS ====


@dataclass
class Args:
    task: str = "stack_three"
    """task id (TASKS)"""
    seed: int = 1
    """seed of the run (networks, noises, training episodes); evaluation seeds are seed + 10000 + i"""
    exp_name: str = os.path.basename(__file__)[: -len(".py")]
    """name of this experiment (run directory runs/{task}__{exp_name}__{seed}__{time})"""
    track: bool = False
    """also log to Weights & Biases (if installed)"""
    wandb_project_name: Annotated[str, tyro.conf.arg(aliases=["--wandb-project"])] = "hire"
    """W&B project"""
    wandb_mode: Optional[Literal["online", "offline", "disabled"]] = None
    """W&B mode with --track (default: $WANDB_MODE, else online; offline runs sync later with `wandb sync`)"""
    base_policy: Optional[str] = None
    """frozen base policy from bc_pretrain.py (default: checkpoints/{task}_{policy}_bc.pt)"""
    policy: Optional[Literal["diffusion", "flow"]] = None
    """base policy type, for the default path (default: flow for tool_hang, else diffusion)"""
    dataset: Optional[str] = None
    """demonstrations for the expert replay (default: the base policy's dataset)"""
    num_demos: Optional[int] = None
    """use the first N training demos (default: the base policy's demo count)"""
    total_iterations: Optional[int] = None
    """iterations: one chunk in every env, then the gradient steps (default: 30,000; resumed: the run's)"""
    num_envs: int = 8
    """parallel training envs (spawned worker processes)"""
    num_eval_envs: int = 8
    """parallel evaluation envs (their own workers)"""
    gamma: float = 0.99
    """discount per chunk"""
    n_step: int = 5
    """n-step returns over n non-overlapping chunks"""
    tau: float = 0.01
    """Polyak rate of the target critic"""
    num_critics: int = 10
    """critic ensemble size"""
    num_candidates: int = 16
    """candidate chunks scored per state (max_q_min selection) and noises per state in the actor loss"""
    num_target_samples: int = 4
    """next-state chunks averaged in the critic target"""
    random_z_iterations: int = 3000
    """iterations at the start that act with one random z instead of max_q_min"""
    updates_per_iteration: Optional[int] = None
    """gradient steps per iteration (default: 10 for tool_hang, else 20)"""
    batch_size: int = 256
    """transitions per gradient step"""
    actor_every: int = 2
    """actor and target updates every N critic updates (the paper's 1:2)"""
    lr: float = 1e-4
    """Adam learning rate (actor and critic)"""
    min_lr: float = 1e-6
    """learning rate at the end of each cosine cycle"""
    weight_decay: float = 1e-5
    """Adam weight decay"""
    lr_warmup: int = 10
    """linear warm-up updates at the start of each cosine cycle"""
    lr_period: int = 1000
    """updates per cosine cycle (the schedule restarts)"""
    max_grad_norm: float = 1.0
    """gradient-norm clip"""
    hidden_dim: int = 1024
    """width of the three hidden layers of actor and critics"""
    bc_weight: Optional[float] = None
    """beta, weight of the residual-size penalty (default: 100 for tool_hang, else 50)"""
    buffer_size: int = 2_000_000
    """online replay capacity in chunks"""
    expert_share_start: float = 0.5
    """share of expert chunks in a batch at the start ..."""
    expert_share_end: float = 0.1
    """... decaying linearly to this share ..."""
    expert_share_iterations: int = 10_000
    """... over this many iterations"""
    base_action_cache: Optional[bool] = None
    """reuse acting's (z, pi_b(s, z)) in the updates (default: off, as the releases; on at --cpu-scale)"""
    chunk_starts: Optional[str] = None
    """every-step: a chunk from every simulator step, as the release; per-chunk: one per executed chunk"""
    eval_every: int = 200
    """evaluate every N iterations (0: only at the start and the end)"""
    eval_episodes: int = 100
    """episodes per evaluation, fixed seeds seed + 10000 + i"""
    log_every: int = 10
    """print and log every N iterations"""
    save_every: int = 1000
    """write the resumable checkpoint every N iterations"""
    capture_video: bool = False
    """save the first evaluation episode of every evaluation (videos/{run}/iter_N.npz, uint8 frames)"""
    output: Optional[str] = None
    """checkpoint path (default: runs/{run}/checkpoint.pt)"""
    threads: int = 0
    """torch CPU threads (0: torch's default)"""
    device: str = "auto"
    """where the networks run: auto (CUDA when available, else CPU), cpu, cuda or cuda:N"""
    compile: bool = False
    """torch.compile the actor, the critics and the base policy's UNet (pays off on CUDA at paper scale)"""
    overlap_env: bool = True
    """step the envs while the learner updates (updates see the replay one chunk stale); off: sequential"""
    cpu_scale: bool = False
    """the README's 2-core configuration (CPU_SCALE; each change is printed and logged)"""
    prepare: bool = True
    """make a missing default dataset / base policy first (collect_demos.py, bc_pretrain.py); off: an error"""
    collect_args: str = ""
    """extra flags for collect_demos.py when it makes the default dataset (e.g. "--num-demos 50")"""
    bc_args: str = ""
    """extra flags for bc_pretrain.py when it makes the default base policy (e.g. "--train-steps 1000")"""
    log_dir: Optional[str] = None
    """TensorBoard run directory (default: runs/{run}; a resumed run keeps its own)"""
    resume: Optional[str] = None
    """continue this checkpoint's run (its settings; --total-iterations may extend it)"""
    evaluate: bool = False
    """only evaluate --checkpoint (the finetuned policy with max_q_min)"""
    checkpoint: Optional[str] = None
    """RL checkpoint to evaluate"""
    # ==== REWARD RECIPE ARGS: sparse ====
    # (the sparse reward has no arguments of its own)
    # ==== END REWARD RECIPE ARGS ====


CPU_SCALE = dict(  # what --cpu-scale changes, each printed and logged as a departure from the paper's values
    num_envs=4, num_eval_envs=2, total_iterations=1200, batch_size=64, updates_per_iteration=4,
    hidden_dim=128, random_z_iterations=100, expert_share_iterations=1000, buffer_size=200_000,
    eval_every=300, eval_episodes=30, save_every=300,
    threads=1,  # with other processes on the cores, 2 torch threads ran ~10x slower than 1 (spin-waiting)
    base_action_cache=True,  # 10 UNet passes on B x 20 noises saved per update (docs/scripts.md)
    chunk_starts="per-chunk",  # 1/8 the renders and encoder passes (docs/scripts.md, "Chunk starts")
)  # fmt: skip

TASK_DEFAULTS = {
    # field: (paper value, {task: its value where it differs}) of the appendix's DICE-RL table, for Args' None
    "total_iterations": (30_000, {}),
    "policy": ("diffusion", {"tool_hang": "flow"}),
    "updates_per_iteration": (20, {"tool_hang": 10}),
    "bc_weight": (50.0, {"tool_hang": 100.0}),
    "base_action_cache": (False, {}),  # the releases draw fresh noises at every gradient step
    "chunk_starts": ("every-step", {}),  # the release's replay: a chunk from every start step
}
CHUNK_STARTS = ("every-step", "per-chunk")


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


# ==== DICE-RL ====
# The DICE-RL backbone (actor, critics, acting, replay, schedules) of every RL script and real_yam.py.
# ---------------------------------------------------------------- actor and critics (paper Table "DICE-RL")
NOISE_DIM = CHUNK * ACTION_DIM  # z and action chunks are flattened to 56 numbers


def mlp(d_in, d_out, hidden, linear=nn.Linear, norm=nn.LayerNorm):
    """[d_in -> hidden x 3 -> d_out]: linear, norm, GELU on each hidden layer, a linear output."""
    hid = [m for d in (d_in, hidden, hidden) for m in (linear(d, hidden), norm(hidden), nn.GELU())]
    return nn.Sequential(*hid, linear(hidden, d_out))


class ResidualActor(nn.Module):
    """mu_theta(s, z): state [..., 137] and flattened noise [..., 56] -> residual chunk [..., 56]."""

    def __init__(self, state_dim, hidden):
        super().__init__()
        self.net = mlp(state_dim + NOISE_DIM, NOISE_DIM, hidden)
        for p in self.net[-1].parameters():
            nn.init.zeros_(p)  # start exactly at the base policy (ours; see the docstring)

    def forward(self, s, z):
        return self.net(torch.cat([s, z], dim=-1))


class EnsembleLinear(nn.Module):
    """E independent linear layers applied as one batched matmul: x [E, M, d_in] -> [E, M, d_out]."""

    def __init__(self, num, d_in, d_out):
        super().__init__()
        bound = 1 / math.sqrt(d_in)  # nn.Linear's default initialisation, per member
        self.weight = nn.Parameter(torch.empty(num, d_in, d_out).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(num, 1, d_out).uniform_(-bound, bound))

    def forward(self, x):
        return torch.baddbmm(self.bias, x, self.weight)


class EnsembleNorm(nn.Module):
    """LayerNorm with its own affine parameters per ensemble member: x [E, M, d]."""

    def __init__(self, num, d):
        super().__init__()
        self.weight, self.bias = nn.Parameter(torch.ones(num, 1, d)), nn.Parameter(torch.zeros(num, 1, d))

    def forward(self, x):
        return F.layer_norm(x, x.shape[-1:]) * self.weight + self.bias


class EnsembleCritic(nn.Module):
    """E independent MLPs Q_i(s, A) [137 + 56 -> hidden x 3 -> 1]: s [..., 137], A [..., 56] -> Q [E, ...]."""

    def __init__(self, num, state_dim, hidden):
        super().__init__()
        self.num, linear, norm = num, lambda i, o: EnsembleLinear(num, i, o), lambda d: EnsembleNorm(num, d)
        self.net = mlp(state_dim + NOISE_DIM, 1, hidden, linear, norm)

    def forward(self, s, a):
        x = torch.cat([s, a], dim=-1)
        q = self.net(x.reshape(1, -1, x.shape[-1]).expand(self.num, -1, -1))  # [E, M, 1]
        return q.reshape(self.num, *x.shape[:-1])


def base_chunks(base, s, z):
    """pi_b(s, z) (frozen, deterministic) for K noises per state: s [B, 137], z [B, K, 56] -> [B, K, 56]."""
    b, k = z.shape[:2]
    chunks = base.sample(s.repeat_interleave(k, 0), z.reshape(b * k, CHUNK, ACTION_DIM))
    return chunks.reshape(b, k, NOISE_DIM)


def candidate_chunks(actor, s, z, base_a):
    """A = clip(pi_b(s, z) + mu(s, z), -1, 1): s [B, 137], z and base_a [B, K, 56] -> (A, mu) [B, K, 56]."""
    mu = actor(s[:, None].expand(-1, z.shape[1], -1), z)
    return (base_a + mu).clamp(-1, 1), mu


def select_max_q_min(critics, s, cand):
    """max_q_min: s [B, 137], candidates [B, K, 56] -> index [B] of argmax_k min_i Q_i(s, A_k)."""
    return critics(s[:, None].expand(-1, cand.shape[1], -1), cand).min(0).values.argmax(1)


@torch.no_grad()
def act(base, actor, critics, s, z, random_z=False):
    """max_q_min (random_z: candidate 0): s [B, 137], z [B, K, 56] -> (chunk [B, 56], pi_b(s, z))."""
    base_a = base_chunks(base, s, z)
    cand, _ = candidate_chunks(actor, s, z, base_a)
    pick = 0 if random_z else select_max_q_min(critics, s, cand)
    return cand[torch.arange(len(s), device=s.device), pick], base_a


# ---------------------------------------------------------------- counter-based noises
# The replay does not store a chunk's K noises: noise k of chunk id n is Philox4x32-10 (Salmon et al. 2011)
# of (seed, n, k) on the counter (14 k + j, n_lo, n_hi, 0), j < 14 blocks of 4 words -> 56 Box-Muller normals
# in float64: exact on every device, so an update regenerates the noises the chunk was acted with.
PHILOX_M, PHILOX_W, MASK32 = (0xD2511F53, 0xCD9E8D57), (0x9E3779B9, 0xBB67AE85), 0xFFFFFFFF
EXPERT_NOISE_IDS = 1 << 40  # demo chunk i has noise id 2^40 + i; online chunks count up from 0


def _mulhilo32(m, x):
    """(hi, lo) 32-bit halves of m * x for int64 tensors x < 2^32, in 16-bit pieces so nothing overflows."""
    p_lo, p_hi = (x & 0xFFFF) * m, (x >> 16) * m
    q = ((p_hi & 0xFFFF) << 16) + p_lo
    return (p_hi >> 16) + (q >> 32), q & MASK32


def philox4x32(c, key):
    """Philox4x32-10: four int64 tensors of 32-bit counter words and a (k0, k1) key -> four output words."""
    (c0, c1, c2, c3), (k0, k1) = c, key
    for _ in range(10):  # the key bump after the last round is unused
        hi0, lo0 = _mulhilo32(PHILOX_M[0], c0)
        hi1, lo1 = _mulhilo32(PHILOX_M[1], c2)
        c0, c1, c2, c3 = hi1 ^ c1 ^ k0, lo1, hi0 ^ c3 ^ k1, lo0
        k0, k1 = (k0 + PHILOX_W[0]) & MASK32, (k1 + PHILOX_W[1]) & MASK32
    return c0, c1, c2, c3


def chunk_noises(seed, nid, k):
    """The noises of chunks: nid [B] int64 noise ids, k = K (all K) or indices [B, J] -> z [B, K or J, 56]."""
    if isinstance(k, int):
        k = torch.arange(k, device=nid.device).expand(len(nid), -1)
    c0 = k[..., None] * (NOISE_DIM // 4) + torch.arange(NOISE_DIM // 4, device=nid.device)  # [B, J, 14]
    c1, c2 = (x[:, None, None].expand_as(c0) for x in (nid & MASK32, nid >> 32))
    w = philox4x32((c0, c1, c2, torch.zeros_like(c0)), (seed & MASK32, (seed >> 32) & MASK32))
    u = [x.double() * 2.0**-32 for x in w]
    polar = [((-2 * torch.log1p(-u[i])).sqrt(), 2 * math.pi * u[i + 1]) for i in (0, 2)]  # 1 - u in (0, 1]
    z = torch.stack([r * f(t) for r, t in polar for f in (torch.cos, torch.sin)], -1)
    return z.reshape(*k.shape, NOISE_DIM).float()


# ---------------------------------------------------------------- replay of chunk transitions
class ChunkReplay:
    """Chunk transitions in a ring of [T, num_envs] rows (row g at g mod T; fields: `layout`). The base-action
    cache holds pi_b(s, z_k) in float16; an `invalid` row (`holes`) is never sampled nor inside a window.
    np.zeros: unused capacity costs no memory. Checkpoints: append-only segment files of the new rows."""

    def __init__(self, capacity, num_envs, state_dim, cache_k, cache_dtype=np.float16, holes=False):
        t = max(1, capacity // num_envs)
        self.capacity, self.num_envs, self.total, self.cache_k, self.invalid = t, num_envs, 0, cache_k, None
        self.record = self.layout(state_dim, cache_k, cache_dtype, holes)
        for k in self.record.names:
            setattr(self, k, np.zeros((t, num_envs), self.record[k]))  # [T, num_envs, *field shape]

    @staticmethod
    def layout(state_dim, cache_k, cache_dtype=np.float16, holes=False):
        """One env's row as a numpy record: the arrays' fields, and the dtype of a segment file."""
        f32, base = np.float32, [("base", cache_dtype, (cache_k, NOISE_DIM))] if cache_k else []
        fields = [("states", f32, state_dim), ("actions", f32, NOISE_DIM), ("rewards", f32), ("dones", bool)]
        return np.dtype(fields + [("nids", np.int64)] + base + [("invalid", bool)] * holes)

    @staticmethod
    def bytes_per_chunk(state_dim, cache_k):
        return ChunkReplay.layout(state_dim, cache_k).itemsize

    def next_nids(self):
        """Noise ids [num_envs] of the row the next `add` writes (online chunks: g * num_envs + env)."""
        return self.total * self.num_envs + np.arange(self.num_envs)

    def add(self, s, a, r, done, nid, base_a=None, invalid=None):
        """One row of E envs: s [E, 137], a [E, 56], r, done, noise ids, holes [E], base chunks [E, K, 56]."""
        i = self.total % self.capacity
        self.states[i], self.actions[i], self.rewards[i], self.dones[i], self.nids[i] = s, a, r, done, nid
        if self.cache_k:
            self.base[i] = base_a
        if self.invalid is not None:
            self.invalid[i] = False if invalid is None else invalid
        self.total += 1

    @property
    def rows(self):
        return min(self.total, self.capacity)

    def phys(self, t):
        """Logical row (0 = oldest kept) -> physical row."""
        return (t + max(0, self.total - self.capacity)) % self.capacity

    def num_valid(self, n_step, closed=False):
        """Rows that can start a transition: their n-chunk window is complete (or `closed`: ends in done)."""
        return self.rows if closed else max(0, self.rows - n_step)

    def sample(self, count, n_step, gamma, rng, closed=False):
        """count transitions (uniform) -> dict of numpy arrays (see n_step_window)."""
        n = self.num_valid(n_step, closed)
        t, e = rng.integers(0, n, count), rng.integers(0, self.num_envs, count)
        while self.invalid is not None and (hole := self.invalid[self.phys(t), e]).any():  # draw them again
            t[hole], e[hole] = rng.integers(0, n, hole.sum()), rng.integers(0, self.num_envs, hole.sum())
        return self.n_step_window(t, e, n_step, gamma)

    def n_step_window(self, t, e, n_step, gamma):
        """n-step transitions at logical rows t [B], envs e [B]: R = sum_{k<m} gamma^k r_{t+k}, m <= n chunks
        up to the first done; s' = row t+m, disc = gamma^m."""
        ret, disc = np.zeros(len(t), np.float32), np.ones(len(t), np.float32)
        alive, m = np.ones(len(t), bool), np.zeros(len(t), int)
        for k in range(n_step):
            row = self.phys(t + k)
            ret, m = ret + np.where(alive, disc * self.rewards[row, e], 0), m + alive
            disc = np.where(alive, disc * gamma, disc)
            alive &= ~self.dones[row, e]
        now, nxt = self.phys(t), self.phys(np.minimum(t + m, self.rows - 1))  # s' only used when not done
        out = dict(s=self.states[now, e], a=self.actions[now, e], ret=ret, disc=disc, done=~alive)
        out.update(s_next=self.states[nxt, e], nid=self.nids[now, e], nid_next=self.nids[nxt, e])
        return out | (dict(base=self.base[now, e], base_next=self.base[nxt, e]) if self.cache_k else {})

    # ------------------------------------------------------------ checkpoints: append-only segment files
    def write_segment(self, directory, segments):
        """Rows since `segments` [(file, first, end)] -> a new .npy in `directory`; -> the kept segments."""
        lo = max(0, self.total - self.capacity)
        segments = [seg for seg in segments if seg[2] > lo]
        first = max([lo] + [seg[2] for seg in segments])
        if first == self.total:
            return segments
        rec, rows = np.empty((self.total - first, self.num_envs), self.record), np.arange(first, self.total)
        for k in self.record.names:
            rec[k] = getattr(self, k)[rows % self.capacity]
        name = f"rows_{first:010d}_{self.total:010d}.npy"
        write_atomic(Path(directory) / name, lambda f: np.save(f, rec))
        return segments + [(name, first, self.total)]

    def load_segments(self, directory, segments, total):
        """The rows of a checkpoint: `segments` from `directory` (memory-mapped), up to row `total`."""
        lo = max(0, total - self.capacity)
        ends = [lo] + [end for _, first, end in segments if end > lo]
        starts = [first for _, first, end in segments if end > lo]
        if ends[-1] != total or any(s > e for s, e in zip(starts, ends)):
            raise CheckpointError(f"the replay segments in {directory} do not cover rows {lo}..{total}")
        for name, first, end in segments:
            path = Path(directory) / name
            try:
                rec = np.load(path, mmap_mode="r")
            except (OSError, ValueError) as e:
                why = f"is missing or unreadable ({e}): the checkpoint needs it; copy the whole run directory"
                raise CheckpointError(f"replay segment {path} {why}") from None
            if rec.dtype != self.record or rec.shape != (end - first, self.num_envs):
                raise CheckpointError(f"replay segment {path} does not match this run's replay layout")
            a, b = max(first, lo), min(end, total)
            for k in self.record.names:
                getattr(self, k)[np.arange(a, b) % self.capacity] = rec[k][a - first : b - first]
        self.total = total

    @staticmethod
    def prune(directory, segments):
        """Remove the segment files `segments` does not list (after the checkpoint listing them landed)."""
        for path in set(Path(directory).glob("rows_*.npy")) - {Path(directory) / seg[0] for seg in segments}:
            path.unlink(missing_ok=True)


# ---------------------------------------------------------------- schedules
def expert_share(iteration, start, end, iterations):
    """Share of expert chunks in a batch: linear from start to end over `iterations` (RLPD-style)."""
    return start + (end - start) * min(1.0, iteration / max(1, iterations))


def cosine_restart_lr(update, lr, min_lr, warmup, period):
    """Cosine schedule with linear warm-up that restarts every `period` updates (paper: "cosine warm-up")."""
    k = update % period
    if k < warmup:
        return lr * (k + 1) / warmup
    return min_lr + 0.5 * (lr - min_lr) * (1 + math.cos(math.pi * (k - warmup) / max(1, period - warmup)))


def polyak(target, source, tau):
    with torch.no_grad():  # one fused call over all tensors (a kernel per tensor costs on CUDA)
        torch._foreach_lerp_(list(target.parameters()), list(source.parameters()), tau)


# ==== END DICE-RL ====


# ---------------------------------------------------------------- expert demonstrations
class DatasetError(ValueError):
    """A dataset that cannot be used; the message says what to do."""


def need(ok, message):
    if not ok:
        raise DatasetError(message)


class ExpertDemos:
    """The demos as chunk transitions (chunks t = 0, 8, ...; with `lanes` = T_a every t, in column t mod T_a):
    a successful episode's last chunk has reward 1 and done, its missing actions repeat the final one."""

    def __init__(self, path, task, num_demos, base, render, lanes=1):
        env_name = get_task(task).env_name
        make = f"python collect_demos.py --task {task} --output {path}"
        need(Path(path).is_file(), f"no dataset at {path}: make one with `{make}`")
        try:
            f = h5py.File(path, "r")
        except OSError as e:
            raise DatasetError(f"{path}: not a readable HDF5 file (corrupt or truncated?): {e}") from None
        with f:
            need("data" in f, f"{path} has no 'data' group: not a robomimic-format file (collect_demos.py)")
            meta = json.loads(f["data"].attrs.get("env_args", "{}"))
            found = meta.get("env_name")
            need(found == env_name, f"{path} holds {found} demos, but --task {task} is {env_name}")
            cams = meta.get("render", {}).get("cameras") or meta.get("env_kwargs", {}).get("camera_names")
            need(cams, f"{path}: data.attrs['env_args'] names no cameras (no env_kwargs.camera_names)")
            cams = [cams] if isinstance(cams, str) else list(cams)
            names = sorted(f["data"].keys(), key=lambda n: int(n.split("_")[-1]))
            if "mask/train" in f:
                train = {x.decode() for x in f["mask/train"][:]}
                names = [n for n in names if n in train]
            k = len(names)
            few = f"{path} has {k} training demos, fewer than --num-demos {num_demos}: use --num-demos {k}"
            need(k >= (num_demos or 0), f"{few} or make more with collect_demos.py")
            names = names[: num_demos or None]
            theirs = f"the base policy {render['cameras']}: use the base policy's dataset"
            need(cams == list(render["cameras"]), f"{path} has cameras {cams}, {theirs}")
            need(names, f"{path}: no demos")
            demos, self.num_steps = [], 0  # per demo: (states, chunks, dones) of its chunk starts; its frames
            bar = Progress(len(names), "demos", interval=10.0)
            for d, n in enumerate(names):
                *demo, length = self.read_demo(path, f["data"][n], n, cams, base, render, lanes)
                demos.append(demo)
                self.num_steps += length
                bar.update(d + 1, f"expert replay: encoded demo {d + 1}/{len(names)} of {path}")
            bar.close()
        self.path, self.names, self.cameras = str(path), names, cams
        # column o: the lane-o chunks (starts o, o + T_a, ... of each demo) of every demo, one after another
        cols = [[np.concatenate([x[o::lanes] for x in part]) for part in zip(*demos)] for o in range(lanes)]
        self.num_chunks, length = sum(len(s) for s, _, _ in cols), max(len(s) for s, _, _ in cols)
        rep = self.replay = ChunkReplay(length * lanes, lanes, base.state_dim, 0, holes=lanes > 1)
        for o, (s, chunks, done) in enumerate(cols):
            for column, x in ((rep.states, s), (rep.actions, chunks), (rep.dones, done), (rep.rewards, done)):
                column[: len(x), o] = x
        if lanes > 1:  # the rows past a column's last chunk are holes
            rep.invalid[:] = np.arange(length)[:, None] >= [len(s) for s, _, _ in cols]
        rep.nids[:] = EXPERT_NOISE_IDS + np.arange(length)[:, None] * lanes + np.arange(lanes)
        rep.total = length

    @staticmethod
    def read_demo(path, g, n, cams, base, render, lanes):
        """One demo group -> (states [N, 137], chunks [N, 56] (policy space), done [N], length), checked."""
        missing = [k for k in ("actions", "obs") if k not in g]
        missing += [f"obs/{k}" for k in PROPRIO_KEYS if "obs" in g and k not in g["obs"]]
        need(not missing, f"{path}: {n} has no {', '.join(missing)}: not a dataset of collect_demos.py")
        convert = "render them with collect_demos.py --convert"
        need(f"{cams[0]}_image" in g["obs"], f"{path}: {n} has no images; {convert}")
        actions = np.array(g["actions"], np.float32)
        ok = actions.ndim == 2 and len(actions) and np.isfinite(actions).all() and np.abs(actions).max() <= 1
        shape = f"(shape {actions.shape}): re-make the file"
        need(ok, f"{path}: {n}'s actions are not finite 7-D values in [-1, 1] {shape}")
        starts = np.arange(0, len(actions), CHUNK // lanes)
        idx = np.minimum(starts[:, None] + np.arange(CHUNK), len(actions) - 1)
        rgb = np.stack([np.array(g["obs"][f"{c}_image"][starts]) for c in cams], axis=1)
        px = render["image_size"]
        need(rgb.shape[2] == px, f"{path} has {rgb.shape[2]} px images, the base policy {px} px")
        proprio = np.concatenate([np.array(g["obs"][k][starts], np.float32) for k in PROPRIO_KEYS], 1)
        chunks = base.normalize_actions(torch.from_numpy(actions[idx])).numpy().reshape(-1, NOISE_DIM)
        with torch.no_grad():
            s = [base.features(rgb[i : i + 64], proprio[i : i + 64]).cpu() for i in range(0, len(rgb), 64)]
        done = starts + CHUNK >= len(actions)  # the chunk holds the demo's last (success) step
        return torch.cat(s).numpy(), chunks, done, len(actions)

    def fill_cache(self, base, k, seed):
        """The base-action cache of the expert states, once at start-up: pi_b(s, z) for K noises each."""
        rep = self.replay
        rep.cache_k = k
        rep.base = np.zeros((rep.capacity, 1, k, NOISE_DIM), np.float16)
        with torch.no_grad():
            for i in range(0, rep.rows, 64):
                s = torch.from_numpy(rep.states[i : i + 64, 0]).to(base.device)
                z = chunk_noises(seed, torch.from_numpy(rep.nids[i : i + 64, 0]).to(base.device), k)
                rep.base[i : i + 64, 0] = base_chunks(base, s, z).cpu().numpy()


class ChunkStarts:
    """The replay rows one executed chunk adds, and the recipe's rewards for them (docs/DESIGN.md §2, "Chunk
    starts"). per-chunk (lanes = 1): one row per env. every-step (lanes = T_a): lane o = t mod T_a (column
    e T_a + o) holds the chunks starting at steps t; the row of a start inside chunk c - 1 is written after c;
    an episode's final starts fill the lane's slot of the next episode's first chunk (none: a hole). The
    recipe sees each lane as an env (v = e T_a + o) and fills its buffers from lane 0, the executed chunks."""

    def __init__(self, num_envs, lanes, state_dim):
        self.num_envs, self.lanes, e = num_envs, lanes, num_envs
        self.prev_s = np.zeros((e, lanes, state_dim), np.float32)  # after steps 1..T_a of the last chunk
        self.prev_a = np.zeros((e, NOISE_DIM), np.float32)  # the last executed chunk
        self.ep_chunk = np.zeros(e, np.int64)  # chunks of the running episode executed before this one
        # the rows of the final starts of the episode that ended in the last chunk (hole: none)
        self.pending = dict(s=np.zeros_like(self.prev_s), a=np.zeros((e, lanes, NOISE_DIM), np.float32))
        self.pending |= dict(r=np.zeros((e, lanes), np.float32), hole=np.ones((e, lanes), bool))

    def spread(self, obs, idx, values=True):
        """obs [N, ...] at lanes idx [N] of E * T_a (zeros elsewhere), mask [E * T_a]: recipe.reset's args."""
        n = self.num_envs * self.lanes
        wide = {k: np.zeros((n, *obs[k].shape[1:]), obs[k].dtype) for k in ("rgb", "proprio")}
        mask = np.zeros(n, bool)
        for k in wide:
            wide[k][idx] = obs[k]
        mask[idx] = values
        return wide, mask

    def lane_zero(self, obs, mask):
        """An env-level obs dict and mask [E] -> the same at lane 0 of each env [E * lanes] (recipe.reset)."""
        return (obs, mask) if self.lanes == 1 else self.spread(obs, self.lanes * np.arange(len(mask)), mask)

    def step_states(self, base, obs):
        """Features of the frames after steps 1..T_a - 1 of the chunk [E, T_a, 137] (every-step; else None)."""
        if self.lanes == 1:
            return None
        rgb, proprio = obs["rgb_steps"][:, :-1], obs["proprio_steps"][:, :-1]
        with torch.no_grad():
            s = base.features(rgb.reshape(-1, *rgb.shape[2:]), proprio.reshape(-1, proprio.shape[-1]))
        s = s.cpu().numpy().reshape(self.num_envs, self.lanes - 1, -1)
        return np.concatenate([s, np.zeros_like(s[:, :1])], 1)  # [:, o - 1]: the state after step o

    def __call__(self, recipe, s, chunk, step_s, obs, terminated, truncated, steps):
        """s [E, 137], chunk [E, 56] executed, step_s (step_states), obs after it (before resets), steps [E]
        -> (s, a, r, done, hole) [E * lanes, ...] for ChunkReplay.add, lane-0 rewards [E]."""
        r_sparse = terminated.astype(np.float32)  # success inside the chunk (episodes end at success)
        if self.lanes == 1:
            r = recipe(obs, r_sparse, terminated, truncated)
            return (s, chunk, r, terminated | truncated, None), r
        E, L, A, keys = self.num_envs, self.lanes, ACTION_DIM, ("rgb", "proprio")
        done, o = terminated | truncated, np.arange(L)
        end = np.where(o == 0, L, o)  # the step of the chunk where lane o's row ends (lane 0: the last)
        inside = done[:, None] & (steps[:, None] <= end)  # [E, L]: the episode ends inside the row's chunk
        regular = (self.ep_chunk[:, None] > 0) | (o == 0)  # a row of this episode (o >= 1: not its first)
        k = np.minimum(end, steps[:, None]) - 1  # the frame a row ends on: its end step or the episode's last
        ev, ov = np.nonzero(regular)
        rows = {key: obs[f"{key}_steps"][ev, k[ev, ov]] for key in keys}
        ended = inside[ev, ov]
        r_reg = recipe(rows, r_sparse[ev] * ended, terminated[ev] & ended, truncated[ev] & ended, ev * L + ov)
        # lanes o >= 1 of an episode's first chunk start now, on the frame after step o
        first = (self.ep_chunk[:, None] == 0) & (o >= 1) & (o < steps[:, None])
        if first.any():
            fe, fo = np.nonzero(first)
            recipe.reset(*self.spread({key: obs[f"{key}_steps"][fe, fo - 1] for key in keys}, fe * L + fo))
        # this chunk's rows: lane 0 the executed chunk, lanes o >= 1 the chunks started in the last one
        # (or, in an episode's first chunk, the last episode's final starts held back)
        out_s, out_a = self.prev_s[:, np.maximum(o - 1, 0)].copy(), np.zeros((E, L, NOISE_DIM), np.float32)
        out_s[:, 0] = s
        for j in range(L):
            out_a[:, j] = np.concatenate([self.prev_a[:, j * A :], chunk[:, : j * A]], 1)
        out_a[:, 0] = chunk
        out_r, out_done, hole = np.zeros((E, L), np.float32), inside.copy(), np.zeros((E, L), bool)
        out_r[ev, ov] = r_reg
        held = ~regular
        out_s[held], out_a[held], out_r[held] = (self.pending[k][held] for k in ("s", "a", "r"))
        hole[held], out_done[held] = self.pending["hole"][held], True
        # the final starts of an episode that ended in this chunk: rewards now, rows in the next chunk
        final = done[:, None] & (o >= 1) & (o < steps[:, None])
        self.pending["hole"][:] = True
        if final.any():
            fe, fo = np.nonzero(final)
            last = {key: obs[key][fe] for key in keys}
            r_fin = recipe(last, r_sparse[fe], terminated[fe], truncated[fe], fe * L + fo)
            tail = chunk.reshape(E, L, A)[fe[:, None], np.minimum(fo[:, None] + o, L - 1)]  # [F, L, A]
            self.pending["s"][fe, fo], self.pending["a"][fe, fo] = step_s[fe, fo - 1], tail.reshape(-1, L * A)
            self.pending["r"][fe, fo], self.pending["hole"][fe, fo] = r_fin, False
        self.prev_s, self.prev_a = step_s, chunk.copy()
        self.ep_chunk = np.where(done, 0, self.ep_chunk + 1)
        flat = tuple(x.reshape(E * L, *x.shape[2:]) for x in (out_s, out_a, out_r, out_done, hole))
        return flat, out_r[:, 0]

    def state_dict(self):
        return dict(prev_s=self.prev_s, prev_a=self.prev_a, ep_chunk=self.ep_chunk, pending=self.pending)

    def load_state_dict(self, state):
        self.prev_s, self.prev_a, self.ep_chunk = state["prev_s"], state["prev_a"], state["ep_chunk"]
        self.pending = {k: np.array(v) for k, v in state["pending"].items()}


# ==== REWARD RECIPE: sparse ====
class RewardRecipe:
    """The sparse success reward: r = 1 for the chunk in which the task succeeds, else 0 (paper Sec. 5).

    Every recipe's interface: DEFAULTS (TASK_DEFAULTS' format, or a callable of args); check_args(args) ->
    problems of its flags; reset(obs, mask) when episodes start; __call__(next_obs, r_sparse, terminated,
    truncated, idx=None) -> rewards of the chunks just executed by envs idx (every-step: an env is a lane,
    buffers fed from idx % lanes == 0); expert_rewards(r_sparse); update(iteration, recent outcomes) ->
    scalars to log; on_evaluation(frames, success, writer, step, endings): the first evaluation episode and,
    per episode, (success, last `eval_frames` chunk-boundary frames [K, C, H, W, 3]); state_dict for resume.
    """

    DEFAULTS = {}  # the recipe's rows of TASK_DEFAULTS (none)
    eval_frames = 0  # last frames of each evaluation episode that on_evaluation receives (none)

    def __init__(self, args, num_envs, base, expert):
        self.num_envs = num_envs

    @staticmethod
    def check_args(args):
        return []  # no arguments of its own

    def reset(self, obs, mask):
        pass

    def __call__(self, next_obs, r_sparse, terminated, truncated, idx=None):
        return np.asarray(r_sparse, np.float32)

    def expert_rewards(self, r_sparse):
        return np.asarray(r_sparse, np.float32)

    def update(self, iteration, recent):
        return {}

    def on_evaluation(self, frames, success, writer, step, endings):
        pass

    def state_dict(self):
        return {}

    def load_state_dict(self, state):
        pass


# ==== END REWARD RECIPE ====


# ==== DICE-RL UPDATES ====
# ---------------------------------------------------------------- losses (DICE-RL, paper Sec. 4.2)
def to_device(t, device):
    """A CPU tensor on `device`; to CUDA through pinned memory, without blocking (no wait for the GPU)."""
    return t.pin_memory().to(device, non_blocking=True) if device.type == "cuda" else t


def to_torch(batch, device="cpu"):
    """numpy batch -> float32 / bool / int64 tensors on `device` (float16 crosses as such: half the bytes)."""
    device = resolve_device(device)
    moved = {k: to_device(torch.from_numpy(np.ascontiguousarray(v)), device) for k, v in batch.items()}
    return {k: t.float() if t.is_floating_point() else t for k, t in moved.items()}


def next_noises(batch, args, base, gen):
    """(z', pi_b(s', z')) [B, J, 56] for the critic target: J = num_target_samples of the K cached, or new."""
    b, j, device = len(batch["ret"]), args.num_target_samples, batch["ret"].device
    if args.base_action_cache:
        pick = to_device(torch.rand(batch["base_next"].shape[:2], generator=gen).argsort(1)[:, :j], device)
        rows = torch.arange(b, device=device)[:, None]
        return chunk_noises(args.seed, batch["nid_next"], pick), batch["base_next"][rows, pick]
    z = to_device(torch.randn((b, j, NOISE_DIM), generator=gen), device)
    return z, base_chunks(base, batch["s_next"], z)


def actor_noises(batch, args, base, gen):
    """(z, pi_b(s, z)) [B, K, 56] for the actor loss: the K cached at s, or K = num_candidates fresh ones."""
    if args.base_action_cache:
        return chunk_noises(args.seed, batch["nid"], batch["base"].shape[1]), batch["base"]
    z = torch.randn((len(batch["ret"]), args.num_candidates, NOISE_DIM), generator=gen)
    z = to_device(z, batch["s"].device)
    return z, base_chunks(base, batch["s"], z)


def critic_loss(critics, target, actor, batch, z_next, base_next):
    """Sum_i MSE(Q_i(s, A), y), y = R + gamma^m (1 - done) mean_j min_i Qbar_i(s', clip(pi_b + mu)(s', z_j)):
    s, s_next [B, 137], a [B, 56], ret, disc, done [B]; z_next, base_next [B, J, 56] -> (loss, Q [E, B])."""
    with torch.no_grad():
        a_next, _ = candidate_chunks(actor, batch["s_next"], z_next, base_next)
        s_next = batch["s_next"][:, None].expand(-1, z_next.shape[1], -1)
        q_next = target(s_next, a_next).min(0).values.mean(1)  # [B]
        y = batch["ret"] + batch["disc"] * (~batch["done"]).float() * q_next
    q = critics(batch["s"], batch["a"])
    return ((q - y) ** 2).mean(1).sum(), q


def actor_loss(actor, critics, batch, z, base_a, online, bc_weight):
    """L = L_Q + beta * L_BC as both releases' `actor_loss` (distill_residual_rl.py): L_Q = -(1/B) sum_rows
    online * mean_k min_i Q_i(s, A_k) / mean|Q| of the online rows (detached); L_BC = mean of mu(s, z_k)^2
    per element. z, base_a [B, K, 56]; online [B] bool -> (loss, L_Q, L_BC)."""
    cand, mu = candidate_chunks(actor, batch["s"], z, base_a)
    q = critics(batch["s"][:, None].expand(-1, z.shape[1], -1), cand).min(0).values  # [B, K]
    w = online.to(q.dtype)[:, None].expand_as(q)  # masked sums: boolean indexing would wait for the GPU
    q_abs = (q.abs() * w).sum() / w.sum().clamp_min(1.0)  # 0 without online rows
    loss_q = -(q * w).mean() / q_abs.detach().clamp_min(1e-6)
    loss_bc = (mu**2).mean()
    return loss_q + bc_weight * loss_bc, loss_q, loss_bc


class Learner:
    """Actor, critic ensemble, target critic, their optimisers and schedules on `args.device`; `update`
    returns its statistics as tensors (reading one waits for the GPU: the loop reads them when it logs)."""

    PARTS = ("actor", "critics", "target", "actor_optim", "critic_optim")

    def __init__(self, args, state_dim):
        self.args, self.device = args, resolve_device(args.device)
        self.actor = ResidualActor(state_dim, args.hidden_dim).to(self.device)
        self.critics = EnsembleCritic(args.num_critics, state_dim, args.hidden_dim).to(self.device)
        self.target = copy.deepcopy(self.critics).requires_grad_(False)
        adam = dict(lr=args.lr, weight_decay=args.weight_decay, fused=self.device.type == "cuda")
        self.actor_optim = torch.optim.Adam(self.actor.parameters(), **adam)
        self.critic_optim = torch.optim.Adam(self.critics.parameters(), **adam)
        self.critic_updates = self.actor_updates = 0
        for m in (self.actor, self.critics, self.target) if args.compile else ():
            m.compile()  # in place: state_dict keys stay those of the eager modules

    def step(self, optim, updates, loss, params):
        """One clipped gradient step on `loss` at the cosine-restart learning rate of update `updates`."""
        hp = self.args  # hyperparameters (not `a`: the paper's symbol for an action)
        for group in optim.param_groups:
            group["lr"] = cosine_restart_lr(updates, hp.lr, hp.min_lr, hp.lr_warmup, hp.lr_period)
        optim.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(params, hp.max_grad_norm)
        optim.step()

    def update(self, batch, online, base, gen):
        """One gradient step of the critics; every actor_every-th also the actor and the Polyak target."""
        hp = self.args
        z_next, base_next = next_noises(batch, hp, base, gen)
        loss_c, q = critic_loss(self.critics, self.target, self.actor, batch, z_next, base_next)
        self.step(self.critic_optim, self.critic_updates, loss_c, self.critics.parameters())
        self.critic_updates, q = self.critic_updates + 1, q.detach()
        stats = dict(critic_loss=loss_c.detach(), q_mean=q.mean(), q_abs=q.abs().mean(), q_min=q.min())
        stats["q_max"] = q.max()
        if self.critic_updates % hp.actor_every == 0:
            z, base_a = actor_noises(batch, hp, base, gen)
            # the actor loss needs dQ/dA only: with the critics' weights frozen for this pass, backward
            # skips their weight gradients (which the actor step would throw away)
            self.critics.requires_grad_(False)
            loss, q_loss, bc = actor_loss(self.actor, self.critics, batch, z, base_a, online, hp.bc_weight)
            self.critics.requires_grad_(True)
            self.step(self.actor_optim, self.actor_updates, loss, self.actor.parameters())
            self.actor_updates += 1
            polyak(self.target, self.critics, hp.tau)
            stats |= dict(actor_loss=loss.detach(), actor_q_loss=q_loss.detach())
            stats["residual_rms"] = bc.detach().sqrt()  # per chunk element, in action units
        lr = self.critic_optim.param_groups[0]["lr"]
        return {f"losses/{k}": v for k, v in stats.items()} | {"charts/learning_rate": lr}

    def state_dict(self):
        counts = dict(critic_updates=self.critic_updates, actor_updates=self.actor_updates)
        return {k: getattr(self, k).state_dict() for k in self.PARTS} | counts

    def load_state_dict(self, d):
        # an optimiser keeps this device's 'fused' (a CPU checkpoint resumed on CUDA: fused Adam, steps there)
        fused = self.critic_optim.param_groups[0]["fused"]
        for k in self.PARTS:
            groups = [g | {"fused": fused} for g in d[k]["param_groups"]] if "optim" in k else None
            getattr(self, k).load_state_dict(d[k] | {"param_groups": groups} if groups else d[k])
        self.critic_updates, self.actor_updates = d["critic_updates"], d["actor_updates"]


def sample_batch(online_replay, expert_replay, share, args, rng):
    """A batch with round(share * B) expert rows (RLPD-style mixing) -> (torch batch, online mask [B])."""
    n_exp = int(round(share * args.batch_size))
    on = online_replay.sample(args.batch_size - n_exp, args.n_step, args.gamma, rng)
    ex = expert_replay.sample(n_exp, args.n_step, args.gamma, rng, closed=True)
    device = resolve_device(args.device)
    online = torch.arange(args.batch_size, device=device) < args.batch_size - n_exp  # made there: no copy
    return to_torch({k: np.concatenate([on[k], ex[k]]) for k in on}, device), online


# ==== END DICE-RL UPDATES ====


# ---------------------------------------------------------------- evaluation
def evaluate(args, base, learner, render, gen, num_candidates, keep_last=0, use_base=False):
    """Episodes on seeds seed + 10000 + i: max_q_min over num_candidates fresh noises of its own `gen` (the
    training RNG stays untouched), or the base policy alone -> (results, EpisodeRecorder)."""
    episodes, first = args.eval_episodes, args.seed + 10000
    kwargs = {k: render.get(k) for k in ("cameras", "image_size", "fast_render", "video_camera")}
    kwargs |= dict(chunk=CHUNK, policy_env=base.env_side(), track_stages=True)
    envs = make_vector_env(args.task, first, min(args.num_eval_envs, episodes), **kwargs)
    start, bar, recorder = time.time(), Progress(episodes, "episodes"), EpisodeRecorder(first, keep_last)

    @torch.no_grad()
    def act_fn(obs):
        s = base.features(obs["rgb"], obs["proprio"])
        if use_base:
            z = torch.randn((len(s), CHUNK, ACTION_DIM), generator=gen).to(base.device)
            return base.sample(s, z).cpu().numpy()
        z = torch.randn((len(s), num_candidates, NOISE_DIM), generator=gen).to(base.device)
        return act(base, learner.actor, learner.critics, s, z)[0].reshape(-1, CHUNK, ACTION_DIM).cpu().numpy()

    def progress(results):
        n, rate = len(results), success_rate(results)
        if n % 10 == 0 or n == episodes:
            bar.update(n, f"  eval {n}/{episodes} success {rate:.2f} | {time.time() - start:.0f} s")

    try:
        return run_episodes(envs, act_fn, [first + i for i in range(episodes)], progress, recorder), recorder
    finally:
        bar.close()
        envs.close(timeout=CLOSE_TIMEOUT)


def success_rate(results):
    return sum(r[1] for r in results) / max(1, len(results))


def stage_summary(fractions):
    """' | stages reached: grasp_A 0.70, A_on_B 0.50, ...' (success is reported already), or ''."""
    parts = [f"{k} {v:.2f}" for k, v in fractions.items() if k != "success"]
    return f" | stages reached: {', '.join(parts)}" if parts else ""


def reward_landscape(writer, tag, step, curves, success):
    """The paper's reward-landscape figure of the first evaluation episode: curves {label: values [T] at its
    chunk-boundary frames}, written as `{tag}_{step}.png` ("/" -> "_") in the run directory and logged."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg  # here: every start of a script is faster
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6.4, 3.6), dpi=100)
    canvas, ax = FigureCanvasAgg(fig), fig.add_subplot()
    for label, y in curves.items():
        ax.plot(np.asarray(y, np.float64), marker=".", label=label)
    ax.set(xlabel=f"chunk boundary along the episode ({CHUNK} env steps each)", ylabel="reward signal")
    outcome = "success" if success else "failure"
    ax.set_title(f"{tag} at {step:,} env steps, first evaluation episode: {outcome}", fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    canvas.draw()
    png = Path(writer.log_dir) / f"{tag.replace('/', '_')}_{step}.png"
    write_atomic(png, lambda f: fig.savefig(f, format="png"))
    writer.add_image(tag, np.asarray(canvas.buffer_rgba())[..., :3].copy(), step, dataformats="HWC")


class EpisodeRecorder:
    """on_step hook of run_episodes: the first episode's frames (and video), the stages every episode reached
    and the last `keep_last` chunk-boundary frames of every episode (the recipe's buffers may take them)."""

    def __init__(self, first_seed, keep_last=0):
        self.first_seed, self.frames, self.video, self.done = first_seed, [], [], False
        self.stages = {}  # episode seed -> {stage: reached}; a seed's last write is at its episode's end
        self.keep_last, self.last = keep_last, {}  # episode seed -> deque of its latest frames

    def endings(self, results):
        """[(success, last frames [K, C, H, W, 3])] of run_episodes' results, in their (seed) order."""
        return [(success, np.stack(self.last[seed])) for seed, success, *_ in results]

    def stage_fractions(self):
        """{stage: fraction of the recorded episodes that reached it}, in task order."""
        names = next(iter(self.stages.values()), {})
        return {k: float(np.mean([ep[k] for ep in self.stages.values()])) for k in names}

    def __call__(self, obs, info, current):
        stages = {k: v for k, v in info.get("stages", {}).items() if not k.startswith("_")}  # "_k": masks
        for i, seed in enumerate(current):
            if seed is not None and "stages" in info:
                self.stages[seed] = {k: bool(v[i]) for k, v in stages.items()}
            if seed is not None and self.keep_last:
                self.last.setdefault(seed, deque(maxlen=self.keep_last)).append(np.array(obs["rgb"][i]))
        if self.done or current[0] != self.first_seed:
            self.done = self.done or bool(self.frames)
            return
        self.frames.append(np.array(obs["rgb"][0]))
        if "video" in info:
            self.video.extend(np.array(info["video"][0][: info["steps"][0]]))


# ---------------------------------------------------------------- checkpoints and logging
def make_writer(args, run_name, purge_step=None):
    """The run's TensorBoard writer with the hyperparameter table; with --track also a W&B run mirroring it
    (as CleanRL's), ended on close; purge_step: a resumed run drops the events after its checkpoint."""
    from torch.utils.tensorboard import SummaryWriter

    run = None
    if args.track:  # before the writer: W&B patches it
        try:
            import wandb
        except ImportError:
            wandb = None
            print("--track: wandb is not installed (pip install wandb); logging to TensorBoard only")
        try:  # mode None: $WANDB_MODE, else online
            kw = dict(name=run_name, config=vars(args), sync_tensorboard=True, mode=args.wandb_mode)
            run = wandb and wandb.init(project=args.wandb_project_name, **kw)
        except Exception as e:  # no login, no network: one line, before the run spends anything more
            why = f"{type(e).__name__}: {str(e).splitlines()[0][:160] if str(e) else ''}"
            fix = "log in with `wandb login`, or use --wandb-mode offline and `wandb sync` later"
            raise ArgumentError(f"--track: W&B did not start ({why}); {fix}") from None
    writer = SummaryWriter(args.log_dir or f"runs/{run_name}", purge_step=purge_step)
    table = "\n".join(f"|{k}|{v}|" for k, v in vars(args).items())
    writer.add_text("hyperparameters", f"|param|value|\n|-|-|\n{table}")
    if run is not None:
        close = writer.close
        writer.close = lambda: (close(), finish_tracking(run))
    return writer


def finish_tracking(run, timeout=60.0):
    """End the W&B run without letting a slow or dead network hold the process: wait at most `timeout` s."""
    done = threading.Thread(target=run.finish, daemon=True)
    done.start()
    done.join(timeout)
    if done.is_alive():
        stay = f"its files stay in {run.dir} (`wandb sync`)"
        print(f"--track: W&B still uploading after {timeout:.0f} s; {stay}")


def finalize_args(args):
    """--cpu-scale's values, then the task's defaults (fill_task_defaults); resolves --device. -> the settings
    that differ from the paper's for this task (printed and logged)."""
    if args.cpu_scale:  # first: the task defaults below must not pre-empt CPU_SCALE's values
        for k, v in CPU_SCALE.items():
            if getattr(args, k) in (getattr(Args, k), None):  # flags given explicitly win
                setattr(args, k, v)
    fill_task_defaults(args)
    args.base_policy = args.base_policy or f"checkpoints/{args.task}_{args.policy}_bc.pt"
    args.device = str(resolve_device(args.device))  # 'auto' resolved once; recipes read args.device
    paper = fill_task_defaults(Args(task=args.task))
    hyper = [(k, getattr(args, k), getattr(paper, k)) for k in Args.__dataclass_fields__]
    return [f"{k} = {v} (paper {p})" for k, v, p in hyper if v != p and k not in NOT_HYPERPARAMETERS]


# the Args fields that are not the paper's hyperparameters (finalize_args does not report them as departures)
NOT_HYPERPARAMETERS = """seed exp_name track wandb_project_name wandb_mode base_policy policy dataset num_demos
output resume evaluate checkpoint capture_video task device compile overlap_env prepare collect_args bc_args
log_dir""".split()


def fill_task_defaults(args):
    """Fields still None from TASK_DEFAULTS, then the recipe's DEFAULTS (which may read the first) -> args."""
    for name, rule in {**TASK_DEFAULTS, **RewardRecipe.DEFAULTS}.items():
        if getattr(args, name) is None:
            setattr(args, name, rule(args) if callable(rule) else rule[1].get(args.task, rule[0]))
    return args


class ArgumentError(ValueError):
    """A flag value that cannot work: the message names the flag and what it accepts."""


def flag(name):
    return "--" + name.replace("_", "-")


def check_range(args, names, lo=None, hi=None, lo_open=False, hi_open=False, optional=False):
    """Problems of the flags `names`: each a finite number in the interval (ends open or closed)."""
    interval = f"in {'(' if lo_open else '['}{lo}, {hi}{')' if hi_open else ']'}"
    need, problems = f"{'>' if lo_open else '>='} {lo}" if hi is None else interval, []
    for name in names:
        v = getattr(args, name)
        ok = v is not None and math.isfinite(v) and (lo is None or (v > lo if lo_open else v >= lo))
        if (v is not None or not optional) and not (ok and (hi is None or (v < hi if hi_open else v <= hi))):
            problems.append(f"{flag(name)} {v}: must be {'a finite number ' if v is not None else ''}{need}")
    return problems


ARG_RANGES = (  # (flags, range) of every numeric flag of the backbone, checked at the door (check_range)
    ("num_envs num_eval_envs n_step num_critics num_candidates num_target_samples batch_size actor_every "
     "hidden_dim buffer_size expert_share_iterations log_every save_every lr_period total_iterations "
     "updates_per_iteration", dict(lo=1)),
    ("random_z_iterations eval_every eval_episodes lr_warmup threads", dict(lo=0)),
    ("num_demos", dict(lo=1, optional=True)),
    ("gamma tau", dict(lo=0, hi=1, lo_open=True)),
    ("expert_share_start expert_share_end", dict(lo=0, hi=1)),
    ("lr max_grad_norm", dict(lo=0, lo_open=True)),
    ("min_lr weight_decay bc_weight", dict(lo=0)),
)  # fmt: skip


def check_args(args):
    """Every flag at the door, the recipe's too, before anything is built: one ArgumentError lists the bad."""
    problems = [p for names, rule in ARG_RANGES for p in check_range(args, names.split(), **rule)]
    if not problems and args.num_target_samples > args.num_candidates:
        most = f"at most --num-candidates ({args.num_candidates}), the distinct cached noises per state"
        problems.append(f"--num-target-samples {args.num_target_samples}: {most}")
    if args.chunk_starts not in CHUNK_STARTS:
        problems.append(f"--chunk-starts {args.chunk_starts}: choose from {', '.join(CHUNK_STARTS)}")
    elif args.chunk_starts == "every-step" and args.base_action_cache:
        why = "draws fresh noises (a cache would hold K base chunks per step): add --no-base-action-cache"
        problems.append(f"--chunk-starts every-step {why}, or use --chunk-starts per-chunk")
    problems += RewardRecipe.check_args(args)
    if problems:
        raise ArgumentError("; ".join(problems))


def check_writable(path):
    """A file can be written at `path` (its missing directories can be made there), before any work starts."""
    path = Path(path)
    if path.is_dir():
        raise ArgumentError(f"{path} is a directory: give a file path (e.g. {path / 'checkpoint.pt'})")
    home = next(p for p in path.parents if p.exists())  # nothing is created for a run that may fail
    probe = home / f".{path.name}.probe-{os.getpid()}"
    try:
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as e:
        why = f"{home} is a file, not a directory" if not home.is_dir() else e.strerror or e
        raise ArgumentError(f"cannot write {path}: {why}; choose another --output") from None


def resumed_args(args, ckpt):
    """The settings of the run `ckpt` (this script's) continues: its own, except --device, --compile,
    --threads, --output and --total-iterations (default: the run's); any other flag given must agree."""
    if ckpt["meta"].get("script") != Path(__file__).name:
        writer = ckpt["meta"].get("script") or ("bc_pretrain.py" if "ema" in ckpt else "another tool")
        raise CheckpointError(f"{args.resume} is not a {Path(__file__).name} checkpoint (it is {writer}'s)")
    run = Args(**ckpt["meta"]["args"])
    free = {"resume", "device", "compile", "threads", "output", "total_iterations"}
    for name in Args.__dataclass_fields__:
        given, default = getattr(args, name), getattr(Args, name)
        if name not in free and given != default and given != getattr(run, name):
            opt, was = flag(name), getattr(run, name)
            keeps = f"{args.resume} is a run with {opt} {was}, not {given}: a resumed run keeps its settings"
            raise ArgumentError(f"{keeps} (drop {opt}, or start a new run without --resume)")
    if args.total_iterations is not None and args.total_iterations < ckpt["iteration"]:
        at = f"{args.resume} is at iteration {ckpt['iteration']} already"
        raise ArgumentError(f"--total-iterations {args.total_iterations}: {at}")
    run.total_iterations = args.total_iterations or run.total_iterations
    run.resume, run.output = args.resume, args.output or args.resume  # it continues in its own checkpoint
    run.device, run.compile, run.threads = args.device, args.compile, args.threads
    return run


def read_checkpoint(path, what, hint=""):
    """torch.load of a checkpoint onto the CPU; a missing, truncated or foreign file is one CheckpointError."""
    if not Path(path).is_file():
        raise CheckpointError(f"no {what} at {path}{hint}")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as e:  # truncated, empty or not a torch file at all
        why = f"is not a readable checkpoint (truncated or another file?): {type(e).__name__}"
        raise CheckpointError(f"{path} {why}") from None
    if not isinstance(ckpt, dict) or "meta" not in ckpt:
        raise CheckpointError(f"{path} is not a checkpoint of this project (it has no meta)")
    return ckpt


def print_row(it, env_steps, sps, timers, stats, extra, total=None):
    """One log line; with a shaping recipe the gate: mean |episode shaping| (`reward/episode_shaping_abs`)
    over the last batch's mean |Q| (near 0 the shaping cannot matter). ETA at this run's steps/iter, SPS."""
    eta = (total - it) * env_steps / max(1, it) / sps if total and sps > 0 else math.inf
    done = f" / {total} | ETA {duration(eta)}" if total else ""
    learner = "no update yet (the replay holds less than one batch)"
    if "losses/critic_loss" in stats:
        rms = stats.get("losses/residual_rms", math.nan)
        learner = f"critic {stats['losses/critic_loss']:.4f} | residual rms {rms:.4f}"
    if "reward/episode_shaping_abs" in stats:  # the gate
        ratio = stats["reward/episode_shaping_abs"] / max(stats.get("losses/q_abs", math.nan), 1e-9)
        learner += f" | shaping/|Q| {ratio:.3f}"
    row = f"iter {it}{done} | env steps {env_steps} | SPS {sps:.0f} | {extra} | {learner}"
    times = " ".join(f"{k} {timers[k]:.0f}s" for k in ("env", "policy", "update", "reward"))
    print(f"{row} | time {times}", flush=True)


def prepare_prerequisites(args):
    """A missing default dataset or base policy is made first (bc_pretrain.prepare); not with --no-prepare."""
    if not args.prepare or args.resume:
        return
    try:
        bc_pretrain = importlib.import_module("bc_pretrain")
    except ModuleNotFoundError as e:  # this script copied alone: a missing input is the loader's error
        if e.name != "bc_pretrain":
            raise
        return
    bc_pretrain.prepare(args)


# ---------------------------------------------------------------- training
LAST_CHECKPOINT = {}  # {"path": the checkpoint this process last wrote or resumed}: what Ctrl-C can point at


class Run:
    """One training run: base policy, expert replay, recipe, Learner, online replay, counters, the loop's
    steps. A checkpoint is read before the envs exist (`envs`: set by train, which closes them)."""

    def __init__(self, args, resume, departures):
        self.args, self.envs = args, None
        self.device = device = torch.device(args.device)
        setup_torch(device, args.threads)
        self.base, base_ckpt = load_base_policy(args.base_policy, task=args.task, device=device)
        if args.compile:
            self.base.unet.compile()
        base_meta = base_ckpt["meta"]
        self.render, dataset = dict(base_meta["render"]), args.dataset or base_meta["dataset"]
        torch.manual_seed(args.seed)
        self.rng = np.random.default_rng(args.seed)
        self.gen = torch.Generator().manual_seed(args.seed)  # target-noise picks, fresh update noises
        self.lanes = CHUNK if args.chunk_starts == "every-step" else 1  # replay columns per env (ChunkStarts)
        demos = args.num_demos or base_meta["num_demos"]
        self.expert = ExpertDemos(dataset, args.task, demos, self.base, self.render, self.lanes)
        n_exp = int(round(args.expert_share_start * args.batch_size))
        if self.expert.num_chunks < max(1, n_exp):
            have = f"{self.expert.num_chunks} expert chunks from {len(self.expert.names)} demos"
            fix = "use more demos (--num-demos) or a smaller --batch-size"
            raise DatasetError(f"{dataset}: {have}, fewer than the {n_exp} expert rows of one batch: {fix}")
        self.k_cache = args.num_candidates if args.base_action_cache else 0
        if self.k_cache:
            self.expert.fill_cache(self.base, self.k_cache, args.seed)
        columns, dim = args.num_envs * self.lanes, self.base.state_dim
        self.recipe = RewardRecipe(args, columns, self.base, self.expert)
        self.expert.replay.rewards[:] = self.recipe.expert_rewards(self.expert.replay.rewards)
        self.replay = ChunkReplay(args.buffer_size, columns, dim, self.k_cache, holes=self.lanes > 1)
        self.starts, self.learner = ChunkStarts(args.num_envs, self.lanes, dim), Learner(args, dim)
        self.run_name = f"{args.task}__{args.exp_name}__{args.seed}__{int(time.time())}"
        if resume is not None:  # a resumed run continues in its own directory and TensorBoard run
            self.run_name = resume["meta"].get("run_name") or Path(args.resume).parent.name
        self.output = Path(args.output or f"runs/{self.run_name}/checkpoint.pt")
        check_writable(self.output)
        self.replay_dir = self.output.with_name(self.output.stem + "_replay")  # segment files beside it
        self.iteration, self.env_steps, self.evals, self.segments = 0, 0, [], []  # segments: the last save's
        self.recent = deque(maxlen=100)  # successes of the last 100 completed training episodes
        self.ep_return, self.ep_len = np.zeros(args.num_envs), np.zeros(args.num_envs, int)
        self.s, self.envs_state = None, None  # envs_state: a resumed run's envs
        self.timers, self.last = dict(env=0.0, policy=0.0, update=0.0, reward=0.0), time.time()
        if resume is not None:
            self.restore(resume)
        meta = dict(script=Path(__file__).name, task=args.task, run_name=self.run_name, args=vars(args))
        meta.update(render=self.render, base_policy=args.base_policy, base_config=self.base.cfg)
        meta.update(dataset=dataset, num_demos=len(self.expert.names), normalizer=base_meta["normalizer"])
        self.meta = dict(meta, reward_recipe=RewardRecipe.__doc__.split("\n")[0])
        # a resumed run drops the events written after its checkpoint; those of the checkpoint's own
        # iteration (its log row and its evaluation, both written before the save, at the same env step) stay
        purge_step = self.env_steps + 1 if resume is not None else None
        self.writer = make_writer(args, self.run_name, purge_step=purge_step)
        for d in departures:
            print(f"departure from the paper's defaults: {d}")
        self.writer.add_text("departures", "\n".join(departures) or "none")
        per_chunk, n = ChunkReplay.bytes_per_chunk(dim, self.k_cache), args.buffer_size
        expert = f"{self.expert.num_chunks} chunks from {len(self.expert.names)} demos of {dataset}"
        print(f"replay: {per_chunk} bytes per chunk ({per_chunk * n / 2**30:.2f} GiB at capacity {n}); "
              f"expert replay: {expert}")  # fmt: skip

    def clock(self, phase=None):
        """Charge the wall time since the previous call to `phase` (env, policy, update, reward; None: none)."""
        now = time.time()
        if phase is not None:
            self.timers[phase] += now - self.last
        self.last = now

    def restore(self, resume):  # what `save` wrote
        self.learner.load_state_dict(resume["learner"])
        state = resume["replay"]
        loaded_dir = Path(self.args.resume).parent / state["dir"]
        self.replay.load_segments(loaded_dir, state["segments"], state["total"])
        self.segments = state["segments"] if loaded_dir.resolve() == self.replay_dir.resolve() else []
        self.recipe.load_state_dict(resume["recipe"])
        self.starts.load_state_dict(resume["starts"])
        self.s, self.envs_state = resume["s"].to(self.device), list(resume["envs"])
        self.rng.bit_generator.state, _ = resume["rng"], self.gen.set_state(resume["gen"])
        torch.set_rng_state(resume["torch_rng"])
        self.iteration, self.env_steps, self.evals = resume["iteration"], resume["env_steps"], resume["evals"]
        self.recent.extend(resume["recent"])
        self.ep_return, self.ep_len = resume["ep_return"], resume["ep_len"]
        print(f"resumed {self.args.resume} at iteration {self.iteration}")
        LAST_CHECKPOINT["path"] = str(self.args.resume)

    def save(self):
        """New rows as a segment file, then the checkpoint listing them (a crash between loses nothing)."""
        self.segments = self.replay.write_segment(self.replay_dir, self.segments)
        replay = dict(dir=self.replay_dir.name, segments=self.segments, total=self.replay.total)
        snapshot = dict(meta=self.meta, replay=dict(replay, capacity=self.replay.capacity))
        snapshot |= {k: getattr(self, k) for k in ("iteration", "env_steps", "evals", "ep_return", "ep_len")}
        snapshot.update(learner=self.learner.state_dict(), recipe=self.recipe.state_dict())
        snapshot.update(starts=self.starts.state_dict(), envs=self.envs.get_attr("snapshot_state"))
        snapshot.update(s=self.s.cpu(), rng=self.rng.bit_generator.state, gen=self.gen.get_state())
        save_atomic(dict(snapshot, recent=list(self.recent), torch_rng=torch.get_rng_state()), self.output)
        LAST_CHECKPOINT["path"] = str(self.output)
        ChunkReplay.prune(self.replay_dir, self.segments)

    def start(self):
        """Reset the envs and evaluate the base policy (a new run), or put them back as they were (resumed)."""
        if self.envs_state is not None:
            self.envs.set_attr("snapshot_state", self.envs_state)
            return
        obs, _ = self.envs.reset(seed=[int(x) for x in self.rng.integers(0, 2**31, self.args.num_envs)])
        self.recipe.reset(*self.starts.lane_zero(obs, np.ones(self.args.num_envs, bool)))
        with torch.no_grad():
            self.s = self.base.features(obs["rgb"], obs["proprio"])
        if self.args.eval_episodes > 0:
            self.evaluate(use_base=True)  # the base policy once, on the same seeds

    def evaluate(self, use_base=False):
        """Evaluate the finetuned (or base) policy: logged, printed, shown to the recipe -> success rate."""
        args, writer, env_steps = self.args, self.writer, self.env_steps
        egen = torch.Generator().manual_seed(args.seed + self.iteration)  # own noises: training RNG untouched
        render = dict(self.render, video_camera=self.render["cameras"][0] if args.capture_video else None)
        policy = (self.base, self.learner, render, egen, args.num_candidates, self.recipe.eval_frames)
        results, recorder = evaluate(args, *policy, use_base=use_base)
        rate, stages = success_rate(results), recorder.stage_fractions()
        writer.add_scalar("charts/base_success_rate" if use_base else "charts/success_rate", rate, env_steps)
        for name, fraction in stages.items():  # partial progress: report.py --metric NAME reads these
            writer.add_scalar(f"{'stages_base' if use_base else 'stages'}/{name}", fraction, env_steps)
        if not use_base:
            writer.add_scalar("charts/eval_return", np.mean([r[3] for r in results]), env_steps)
        endings = recorder.endings(results) if self.recipe.eval_frames else []
        self.recipe.on_evaluation(recorder.frames, bool(results[0][1]), writer, env_steps, endings)
        if args.capture_video and recorder.video:
            path = Path(f"videos/{self.run_name}/iter_{self.iteration}.npz")
            path.parent.mkdir(parents=True, exist_ok=True)
            np.savez_compressed(path, frames=np.stack(recorder.video))
        self.evals.append((self.iteration, env_steps, rate))
        wins = f"({sum(r[1] for r in results)}/{len(results)}){stage_summary(stages)}"
        who = "base policy" if use_base else "eval"
        print(f"{who} at iteration {self.iteration}: success rate {rate:.2f} {wins}", flush=True)
        return rate

    def updates(self, share):
        """The iteration's gradient steps (none before the replay holds one batch) -> last stats."""
        out, args = {}, self.args
        if self.replay.num_valid(args.n_step) * self.replay.num_envs >= args.batch_size:
            for _ in range(args.updates_per_iteration):
                batch, online = sample_batch(self.replay, self.expert.replay, share, args, self.rng)
                out.update(self.learner.update(batch, online, self.base, self.gen))
        return out

    def iterate(self):
        """Act one chunk per env, update (while the envs step), store the rows, reset ended episodes."""
        args, base, envs, clock, it = self.args, self.base, self.envs, self.clock, self.iteration
        share = expert_share(it, args.expert_share_start, args.expert_share_end, args.expert_share_iterations)
        clock()
        nids = self.replay.next_nids()  # the chunks' noises follow from their ids (lane 0: the executed one)
        executed = torch.from_numpy(nids[:: self.lanes]).to(self.device)
        z = chunk_noises(args.seed, executed, args.num_candidates)
        random_z = it < args.random_z_iterations
        chunk, base_a = act(base, self.learner.actor, self.learner.critics, self.s, z, random_z=random_z)
        actions = chunk.reshape(-1, CHUNK, ACTION_DIM).cpu().numpy()
        if hasattr(envs, "step_async"):  # the workers simulate from here ...
            envs.step_async(actions)
        clock("policy")
        # ... while the learner updates from the replay as it was before this chunk (one chunk stale;
        # --no-overlap-env updates after the chunk is stored, as a sequential loop does)
        stats = self.updates(share) if args.overlap_env else {}
        clock("update")
        if hasattr(envs, "step_async"):
            next_obs, _, terminated, truncated, info = envs.step_wait()
        else:  # one in-process env
            next_obs, _, terminated, truncated, info = envs.step(actions)
        next_obs = {k: np.array(v) for k, v in next_obs.items()}  # out of shared memory before a reset
        clock("env")  # waiting for the workers' steps
        step_s = self.starts.step_states(base, next_obs)
        clock("policy")
        ends = (step_s, next_obs, terminated, truncated, info["steps"])
        rows, rewards = self.starts(self.recipe, self.s.cpu().numpy(), chunk.cpu().numpy(), *ends)
        clock("reward")
        done = terminated | truncated  # a timeout is a failure: done, no bootstrap through the time limit
        self.replay.add(*rows[:4], nids, base_a.cpu().numpy() if self.k_cache else None, rows[4])
        self.env_steps += int(info["steps"].sum())
        self.ep_return += rewards
        self.ep_len += info["steps"]
        for i in np.flatnonzero(done):
            self.recent.append(float(terminated[i]))
            self.writer.add_scalar("charts/episodic_return", self.ep_return[i], self.env_steps)
            self.writer.add_scalar("charts/episodic_length", self.ep_len[i], self.env_steps)
            self.ep_return[i], self.ep_len[i] = 0.0, 0
        if done.any():
            seeds = [int(x) for x in self.rng.integers(0, 2**31, args.num_envs)]
            fresh, _ = envs.reset(seed=seeds, options={"reset_mask": done})
            for k in next_obs:
                next_obs[k][done] = fresh[k][done]
            self.recipe.reset(*self.starts.lane_zero(next_obs, done))
        clock("env")  # storing the chunk, the workers' resets
        with torch.no_grad():
            self.s = base.features(next_obs["rgb"], next_obs["proprio"])
        stats.update(self.recipe.update(self.iteration, list(self.recent)))
        clock("policy")
        if not args.overlap_env:
            stats.update(self.updates(share))
        clock("update")
        self.iteration += 1
        return stats, share

    def log(self, stats, share, sps):
        stats = {k: float(v) for k, v in stats.items()}  # the one wait for the GPU per log line
        success = float(np.mean(self.recent)) if self.recent else 0.0
        extra = f"train success {success:.2f} ({len(self.recent)} eps) | expert share {share:.2f}"
        print_row(self.iteration, self.env_steps, sps, self.timers, stats, extra, self.args.total_iterations)
        scalars = {"charts/SPS": sps, "charts/train_success_rate": success, "charts/expert_share": share}
        scalars.update({"charts/iteration": self.iteration, **stats})
        scalars.update({f"time/{k}_seconds": v for k, v in self.timers.items()})
        for k, v in scalars.items():
            self.writer.add_scalar(k, v, self.env_steps)


def train(args):
    resume = read_checkpoint(args.resume, "checkpoint to resume") if args.resume else None
    args = args if resume is None else resumed_args(args, resume)  # a run may continue on another device
    departures = finalize_args(args)
    check_args(args)  # every flag before anything is imported, loaded or built
    register_task_env(args.task)  # an unknown task, or MimicGen's classes missing, fails here in one line
    prepare_prerequisites(args)  # a missing default dataset / base policy is made first (--no-prepare: not)
    run = Run(args, resume, departures)
    try:  # from here on the envs may exist: every way out closes them
        view = {k: run.render[k] for k in ("cameras", "image_size", "fast_render")}
        view.update(chunk=CHUNK, policy_env=run.base.env_side(), step_obs=run.lanes > 1)
        run.envs = make_vector_env(args.task, args.seed, args.num_envs, **view)
        run.start()
        start, start_steps = time.time(), run.env_steps
        while run.iteration < args.total_iterations:
            stats, share = run.iterate()
            last = run.iteration == args.total_iterations
            if run.iteration % args.log_every == 0 or last:
                run.log(stats, share, (run.env_steps - start_steps) / max(1e-9, time.time() - start))
            if args.eval_every and run.iteration % args.eval_every == 0 and not last:
                run.evaluate()
            if run.iteration % args.save_every == 0 or last:
                run.save()
        if args.eval_episodes > 0:
            run.evaluate()
    finally:
        if run.envs is not None:
            run.envs.close(timeout=CLOSE_TIMEOUT)
        run.writer.close()
    minutes = (time.time() - start) / 60
    print(f"{run.iteration} iterations, {run.env_steps} env steps in {minutes:.1f} min -> {run.output}")
    return run.output, run.evals


def evaluate_checkpoint(args):
    """--evaluate: the success rate of an RL checkpoint's finetuned policy (this script's, for --task)."""
    finalize_args(args)
    check_args(args)
    device, path, script = torch.device(args.device), args.checkpoint or args.resume, Path(__file__).name
    setup_torch(device, args.threads)
    if path is None:
        raise CheckpointError("--evaluate needs --checkpoint PATH (an RL checkpoint from this script)")
    ckpt = read_checkpoint(path, "RL checkpoint", f": train one with `python {script} --task {args.task}`")
    if (ckpt["meta"].get("script"), ckpt["meta"].get("task")) != (script, args.task):
        it_is = f"it is {ckpt['meta'].get('script')} / {ckpt['meta'].get('task')}"
        raise CheckpointError(f"{path} is not a {script} checkpoint for --task {args.task} ({it_is})")
    run_args = Args(**dict(ckpt["meta"]["args"], device=args.device))
    base, _ = load_base_policy(run_args.base_policy, task=args.task, device=device)
    learner = Learner(run_args, base.state_dim)
    learner.load_state_dict(ckpt["learner"])
    gen = torch.Generator().manual_seed(args.seed)
    results, recorder = evaluate(args, base, learner, ckpt["meta"]["render"], gen, run_args.num_candidates)
    rate, stages = success_rate(results), stage_summary(recorder.stage_fractions())
    print(f"success rate: {rate:.2f} ({sum(r[1] for r in results)}/{len(results)}){stages}", flush=True)
    return rate


def parse_args(argv=None):
    """tyro.cli(Args), tyro's boxed parse error turned into one `error: ...` line (exit status 2)."""
    captured = io.StringIO()
    try:
        with contextlib.redirect_stderr(captured):
            return tyro.cli(Args, args=argv)
    except SystemExit as e:
        text = captured.getvalue()  # the box's first section is the message, the rest is help
        inner = [line.strip().strip("│╰╯").strip() for line in text.splitlines()[1:]] + [""]
        message = inner[: next(i for i, s in enumerate(inner) if not s or s.startswith("─"))]
        if e.code in (0, None) or not message:  # --help, or a layout this does not know: tyro's own output
            sys.stderr.write(text)
            raise
        hint = f"(`python {Path(__file__).name} --help` lists the flags)"
        print(f"error: {' '.join(message)} {hint}", file=sys.stderr)
        raise SystemExit(2) from None


if __name__ == "__main__":
    signal.signal(signal.SIGTERM, signal.default_int_handler)  # SIGTERM stops a run as Ctrl-C does
    args = parse_args()
    try:
        evaluate_checkpoint(args) if args.evaluate else train(args)
    except ValueError as e:  # DatasetError, CheckpointError, ArgumentError, PrepareError among them
        sys.exit(f"error: {e}")
    except (KeyboardInterrupt, SystemError) as e:  # the envs' workers were closed on the way out
        # (SystemError: the interrupt landed inside the simulator's compiled code, an in-process env)
        if isinstance(e, SystemError) and not isinstance(e.__cause__ or e.__context__, KeyboardInterrupt):
            raise
        path, first = LAST_CHECKPOINT.get("path"), "interrupted before the run's first checkpoint"
        if path is None:
            sys.exit(f"{first}: nothing to resume; run the command again")
        sys.exit(f"interrupted: the run stopped; its last checkpoint resumes it (--resume {path})")
