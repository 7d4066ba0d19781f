"""HiRE finetuning on a real I2RT YAM arm (paper Sec. 5.3 and appendix "Real-world experiments").

Leader-follower teleoperation into a robomimic-format dataset (for bc_pretrain.py), HiRE + DICE-RL finetuning
with a human who labels every episode, then a per-position evaluation. `--backend sim` (MuJoCo) and
`--backend fake` (numpy arm, synthetic frames: the tests) run the same loop without hardware. The HiRE,
DICE-RL and base-policy blocks are byte-identical to the simulated scripts' (tests/test_shared_blocks.py).
Setup, commands (check, teleop-record, bc_pretrain.py, finetune, evaluate), keys, schedule, safety limits and
our departures from the paper: docs/real_robot.md.
"""

import atexit
import contextlib
import copy
import errno
import hashlib
import importlib.util
import io
import itertools
import json
import math
import os
import select
import signal
import sys
import tempfile
import termios
import threading
import time
import tty
import warnings
import zlib
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Optional

import h5py
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
import tyro
from PIL import Image


@dataclass
class Args:
    mode: Literal["check", "teleop-record", "finetune", "evaluate"] = "check"
    """check (read-only) | teleop-record (demos) | finetune (HiRE + DICE-RL) | evaluate (per-position table)"""
    task: Literal["yam_bottle_pick_place", "yam_towers_of_hanoi"] = "yam_bottle_pick_place"  # paper Sec. 5.3
    backend: Literal["real", "sim", "fake"] = "real"
    """real: I2RT driver + RealSense; sim: MuJoCo YAM scene; fake: numpy arm and synthetic frames (tests)"""
    seed: int = 1  # seed of networks, noises and sampling
    exp_name: str = os.path.basename(__file__)[: -len(".py")]
    """name of this experiment (TensorBoard run name {task}__{exp_name}__{seed}__{time})"""
    session: Optional[str] = None  # episodes, learner checkpoint, evaluations (default: sessions/{task})
    track: bool = False  # also log to Weights & Biases (if installed)
    wandb_project_name: str = "hire"  # W&B project
    # hardware
    can_channel: str = "can0"  # the follower arm's CAN (`ip link set can0 up type can bitrate 1000000`)
    leader_channel: str = "can1"  # CAN interface of the leader arm (teaching handle) for teleop-record
    camera_serials: Optional[tuple[str, str]] = None
    """RealSense serial numbers of the base (top) and wrist cameras (`rs-enumerate-devices -s`)"""
    robot_xml: Optional[str] = None
    """MJCF of the arm for forward kinematics and --backend sim (default: the i2rt package's YAM model)"""
    control_hz: float = 10.0  # control rate: one joint target per step, 8 steps per chunk
    horizon: Optional[int] = None  # episode length in control steps (default: the task's)
    image_size: Optional[int] = None  # policy image size (default: the task's; must match the base policy's)
    max_joint_step: float = 0.05  # safety: max joint change per control step (rad; 0.5 rad/s at 10 Hz)
    workspace_lo: Optional[tuple[float, float, float]] = None
    """safety: tool-centre box lower corner (m, base frame; default (0.15, -0.35, 0.01): measure your table)"""
    workspace_hi: Optional[tuple[float, float, float]] = None
    """safety: tool-centre box upper corner (m, base frame; default (0.60, 0.35, 0.50))"""
    scripted_labels: Optional[str] = None
    """comma-separated labels (success,failure,discard,abort) instead of the keyboard (tests, dry runs)"""
    # teleop-record
    num_demos: int = 10  # demonstrations to record in this call (appended to the session's demo episodes)
    dataset: Optional[str] = None
    """robomimic-format HDF5 of the demos (default: data/{task}.hdf5); finetune uses it as expert replay"""
    # finetune schedule (paper appendix)
    base_policy: Optional[str] = None  # bc_pretrain.py's policy (default: checkpoints/{task}_diffusion_bc.pt)
    num_positions: int = 6  # initial object positions P1..Pn the episodes cycle through (paper: six, +-10 cm)
    warmup_episodes: int = 20  # base-policy episodes (random noise, no candidate selection) before training
    train_steps: int = 2000  # gradient steps of the whole session
    episodes_every: int = 1000  # collect --new-episodes after every this many gradient steps
    new_episodes: int = 10  # episodes per collection round
    eval_trials_per_position: int = 5  # evaluation trials per initial position (paper: 5 x 6 = 30)
    eval_policy: Literal["finetuned", "base"] = "finetuned"
    """evaluate the finetuned policy (max_q_min over candidates) or the frozen base policy"""
    # DICE-RL (names and defaults of the simulated scripts)
    gamma: float = 0.99  # discount per chunk
    n_step: int = 5  # n-step returns over n non-overlapping chunks
    tau: float = 0.01  # Polyak rate of the target critic
    num_critics: int = 10  # critic ensemble size
    num_candidates: int = 16  # candidate chunks scored per state and noises per state in the actor loss
    num_target_samples: int = 4  # next-state chunks averaged in the critic target
    batch_size: int = 256  # transitions per gradient step (paper appendix)
    actor_every: int = 2  # actor and target updates every N critic updates
    lr: float = 1e-4  # Adam learning rate (actor and critic)
    min_lr: float = 1e-6  # learning rate at the end of each cosine cycle
    weight_decay: float = 1e-5  # Adam weight decay
    lr_warmup: int = 10  # linear warm-up updates at the start of each cosine cycle
    lr_period: int = 1000  # updates per cosine cycle
    max_grad_norm: float = 1.0  # gradient-norm clip
    hidden_dim: int = 1024  # width of the three hidden layers of actor and critics
    bc_weight: float = 50.0  # beta, weight of the residual-size penalty
    buffer_size: int = 200_000  # online replay capacity in chunks
    expert_share_start: float = 0.5  # share of demo chunks in a batch at the start ...
    expert_share_end: float = 0.1  # ... decaying linearly to this share ...
    expert_share_iterations: int = 2000  # ... over this many gradient steps
    base_action_cache: bool = (
        True  # reuse the (z, pi_b(s, z)) computed when acting (stored with each episode)
    )
    save_every: int = 250  # write the learner checkpoint every N gradient steps (and after every round)
    log_every: int = 50  # print and log every N gradient steps
    threads: int = 0  # torch CPU threads (0: torch's default)
    device: str = "auto"
    """where the networks run: auto (CUDA when available, else CPU), cpu, cuda or cuda:N (paper: one RTX 5090)"""
    compile: bool = False  # torch.compile the actor and the critics (pays off on CUDA)
    # HiRE (real-robot values of the paper's appendix)
    encoder: Literal["dinov2_vits14", "siglip_vitb16", "siglip2_vitb16", "pixel_patches"] = "dinov2_vits14"
    """frozen patch encoder of the reward (pixel_patches: training-free stand-in for offline tests)"""
    encoder_weights: Optional[str] = None
    """encoder weights: a transformers model folder, or 'random' (loudly); default: the Hugging Face cache"""
    kappa_pos: float = 10.0  # vMF concentration kappa+ of the success buffer
    kappa_neg: float = 1.0  # vMF concentration kappa- of the failure buffer (paper appendix, real robot)
    contrast_weight: float = 0.1  # lambda, weight of the failure term (paper appendix, real robot)
    pos_capacity: int = 4096  # FIFO capacity of B+ (all chunk-boundary frames of successful episodes)
    neg_capacity: int = 320  # FIFO capacity of B- (the last frames of failed episodes)
    neg_frames_per_failure: int = 16  # frames at the end of each failed episode that enter B-
    encoder_batch: int = 64  # frames per encoder forward pass


# (env name, horizon in control steps, cameras (first = base), image size): bc_pretrain.py's REAL_TASKS too
YAM_TASKS = {
    "yam_bottle_pick_place": ("YAM_BottlePickPlace", 400, ("base", "wrist"), 96),
    "yam_towers_of_hanoi": ("YAM_TowersOfHanoi", 800, ("base", "wrist"), 96),
}


def task_settings(args):  # with --horizon / --image-size applied
    env_name, horizon, cameras, image_size = YAM_TASKS[args.task]
    return env_name, args.horizon or horizon, cameras, args.image_size or image_size


# The script's own errors (one line naming the fix; the main block prints them as `error: ...`, exit 1).
class ArgumentError(ValueError):
    """A command-line value that cannot be used; the message names the flag."""


class SafetyError(ValueError):
    """The robot's state or a requested motion is unsafe and nothing was sent."""


class HardwareError(RuntimeError):
    """A device (CAN interface, RealSense camera) could not be opened or is faulty."""


# Headless rendering for --backend sim; MuJoCo picks its GL backend on import (an explicit MUJOCO_GL wins)
os.environ.setdefault("MUJOCO_GL", "egl")
import mujoco  # noqa: E402

# ---------------------------------------------------------------- YAM FACTS
# Joint names and ranges (rad) of i2rt 1.3.6's yam.xml (the driver clips commands at these +- 0.15 rad);
# joint 7 is the gripper's slide (linear_4310.xml).
ARM_JOINTS = ("joint1", "joint2", "joint3", "joint4", "joint5", "joint6")
GRIPPER_JOINT = "joint7"
YAM_JOINT_LO = (-2.61799, 0.0, 0.0, -1.69297, -1.5708, -2.0944)
YAM_JOINT_HI = (3.14159, 3.66519, 3.14159, 1.5708, 1.5708, 2.0944)
GRIPPER_CLOSED, GRIPPER_OPEN = 0.0, 1.0  # the I2RT driver's gripper convention
# Episodes start at a raised pose (tool ~0.33 m ahead, ~0.33 m up): the folded rest pose lies ON the model's
# lower limits of joints 2 and 3, outside our tighter ones.
YAM_HOME = (0.0, 0.8, 0.8, 0.0, 0.0, 0.0, 1.0)
YAM_REST = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0)
YAM_EE_SITE = "grasp_site"  # tool centre between the finger tips (linear_4310.xml)
CAMERAS = ("base", "wrist")
PROPRIO_DIM = 9
PROPRIO_KEYS = ("robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos")  # the simulated tasks' 3 + 4 + 2
# Actions: a[:6] * max_joint_step = joint delta (rad) per control step, a[6] = +1 closes (robosuite's sign),
# i.e. the driver's target g = (1 - a[6]) / 2. Proprio = eef pos (m) + eef quat (xyzw) + (g, -g).

# The fake and sim backends' arm when no YAM model is at hand: the YAM's joint names and ranges on ~0.2 m
# links, position actuators, two cameras. Not the YAM's geometry: FK and renders are only plausible.
TOY_ARM_XML = """
<mujoco model="toy_yam"> <compiler angle="radian"/> <option timestep="0.002" gravity="0 0 0"/>
  <default> <joint damping="2" armature="0.01"/> <position kp="60"/>
    <geom contype="0" conaffinity="0" rgba="0.6 0.6 0.7 1"/> </default>
  <worldbody>
    <light pos="0 0 2"/> <geom name="floor" type="plane" size="1 1 0.01" rgba="0.3 0.3 0.3 1"/>
    <camera name="base" pos="1.2 0 0.8" xyaxes="0 1 0 -0.55 0 0.83"/>
    <body name="link1" pos="0 0 0.1"> <joint name="joint1" axis="0 0 1" range="-2.6 3.1"/>
      <geom type="cylinder" size="0.04 0.025" mass="0.5"/>
    <body name="link2" pos="0 0 0.05"> <joint name="joint2" axis="0 -1 0" range="0 3.6"/>
      <geom type="capsule" fromto="0 0 0 0.22 0 0" size="0.025" mass="0.5"/>
    <body name="link3" pos="0.22 0 0"> <joint name="joint3" axis="0 1 0" range="0 3.1"/>
      <geom type="capsule" fromto="0 0 0 0.22 0 0" size="0.02" mass="0.4"/>
    <body name="link4" pos="0.22 0 0"> <joint name="joint4" axis="0 1 0" range="-1.6 1.5"/>
      <geom type="capsule" fromto="0 0 0 0.05 0 0" size="0.02" mass="0.2"/>
    <body name="link5" pos="0.05 0 0"> <joint name="joint5" axis="0 0 1" range="-1.5 1.5"/>
      <geom type="sphere" size="0.02" mass="0.1"/>
    <body name="link6" pos="0.03 0 0"> <joint name="joint6" axis="1 0 0" range="-2 2"/>
      <geom type="box" size="0.02 0.04 0.02" mass="0.1"/>
      <camera name="wrist" pos="0 0 0.06" xyaxes="0 -1 0 0.5 0 0.87"/>
      <site name="grasp_site" pos="0.1 0 0" size="0.01"/>
    <body name="finger" pos="0.05 0 0"> <joint name="joint7" type="slide" axis="0 1 0" range="0 0.04"/>
      <geom type="box" size="0.01 0.005 0.03" mass="0.05"/>
    </body> </body> </body> </body> </body> </body> </body> </worldbody>
  <actuator> <position joint="joint1"/> <position joint="joint2"/> <position joint="joint3"/>
    <position joint="joint4"/> <position joint="joint5"/> <position joint="joint6"/>
    <position joint="joint7" kp="200" ctrlrange="0 0.04"/> </actuator>
</mujoco>
"""


def toy_arm_xml_path():  # MuJoCo loads files
    path = Path(tempfile.gettempdir()) / f"real_yam_toy_arm_{zlib.crc32(TOY_ARM_XML.encode()):08x}.xml"
    if not path.is_file():
        write_atomic(path, lambda f: f.write(TOY_ARM_XML.encode()))
    return path


def center_crop_resize(img, size):
    """uint8 [H, W, 3] -> [size, size, 3]: centre square crop; box resize when shrinking (no aliasing)."""
    h, w = img.shape[:2]
    s = min(h, w)
    y0, x0 = (h - s) // 2, (w - s) // 2
    crop = np.ascontiguousarray(img[y0 : y0 + s, x0 : x0 + s], dtype=np.uint8)
    if s == size:
        return crop
    how = Image.Resampling.BOX if size < s else Image.Resampling.BILINEAR
    return np.asarray(Image.fromarray(crop).resize((size, size), how))


# ---------------------------------------------------------------- KINEMATICS
def load_mjcf(path, joints):
    """MJCF file -> (MjModel, ids and qpos addresses of `joints`), or an ArgumentError naming --robot-xml."""
    try:
        model = mujoco.MjModel.from_xml_path(str(path))
    except ValueError as e:  # MuJoCo reports parse and compile errors as ValueError
        why = "; ".join(line.strip() for line in str(e).splitlines() if line.strip()) or "invalid model"
        raise ArgumentError(f"--robot-xml {path}: MuJoCo cannot load it ({why})") from None
    missing = [n for n in joints if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, n) < 0]
    if missing:
        raise ArgumentError(f"--robot-xml {path}: no joint {missing} (the arm needs {', '.join(joints)})")
    ids = [model.joint(n).id for n in joints]
    return model, ids, np.array([model.jnt_qposadr[j] for j in ids])


class Kinematics:
    """Forward kinematics (mj_kinematics, ~10 us a call) to the site `ee_site`; the fingers stay at qpos0."""

    def __init__(self, xml_path, ee_site=YAM_EE_SITE):
        self.xml_path = str(xml_path)
        self.model, _, self.qadr = load_mjcf(xml_path, ARM_JOINTS)
        self.data = mujoco.MjData(self.model)
        try:
            self.site = self.model.site(ee_site).id
        except KeyError:
            raise ArgumentError(f"--robot-xml {xml_path}: no site {ee_site!r} (the tool centre)") from None

    def ee_pose(self, q7):
        """q7 (arm joints first) -> (position [3] m, quaternion xyzw [4]) in the base frame."""
        self.data.qpos[self.qadr] = np.asarray(q7, dtype=np.float64)[:6]
        mujoco.mj_kinematics(self.model, self.data)
        wxyz = np.empty(4)
        mujoco.mju_mat2Quat(wxyz, self.data.site_xmat[self.site])
        # q and -q are one rotation: w >= 0, so teleop data and rollouts see one sign for one pose
        return self.data.site_xpos[self.site].copy(), (wxyz if wxyz[0] >= 0 else -wxyz)[[1, 2, 3, 0]]

    def ee_pos(self, q7):
        return self.ee_pose(q7)[0]

    def proprio(self, q7):
        pos, quat = self.ee_pose(q7)
        return np.concatenate([pos, quat, [q7[6], -q7[6]]]).astype(np.float32)


# ---------------------------------------------------------------- SAFETY
JOINT_MARGIN = 0.05  # rad inside the model limits (the driver only clips at model limits + 0.15 rad)
# Refused at start-up: a step above 0.2 rad is a 16 N m torque jump at the driver's PD (kp 80 N m/rad on
# joints 1-3) in one command; above 1 rad/s (step * hz) the ~0.5 m arm's tool moves ~0.5 m/s, the most we
# let a learning policy move next to people; below 1 Hz a chunk lasts 8 s, above 250 Hz (the driver's loop)
# commands are never executed.
MAX_JOINT_STEP_CAP = 0.2
MAX_JOINT_SPEED = 1.0
CONTROL_HZ_RANGE = (1.0, 250.0)
WORKSPACE_BOUND_M = 2.0  # the tool reaches ~0.88 m: a box corner beyond 2 m is a unit mistake (mm?)
# A joint reading this far outside the limits (rad; gripper 0..1) is no pose the arm can be in (its stops
# are 0.05 rad beyond the limits) but a sensor or CAN fault, as is any non-finite value.
MEASUREMENT_TOLERANCE = 0.5


@dataclass(frozen=True)
class SafetyLimits:
    """Every command passes these (defaults: a YAM on a table at 10 Hz); a NaN step, an empty box: refused."""

    joint_lo: tuple = tuple(lo + JOINT_MARGIN for lo in YAM_JOINT_LO)
    joint_hi: tuple = tuple(hi - JOINT_MARGIN for hi in YAM_JOINT_HI)
    max_joint_step: float = 0.05  # max |dq| per joint per control step (rad); the driver has no such limit
    gripper_lo: float = GRIPPER_CLOSED
    gripper_hi: float = GRIPPER_OPEN
    workspace_lo: tuple = (0.15, -0.35, 0.01)  # tool-centre box (m, base frame), 1 cm above the table
    workspace_hi: tuple = (0.60, 0.35, 0.50)  # (measure it per setup)
    max_frame_age_s: float = 0.25  # RealSense latency is 60-130 ms plus a 33 ms frame period
    max_joint_age_s: float = 0.1  # the driver loop runs at 250 Hz; its motors damp after 400 ms

    def __post_init__(self):
        step = self.max_joint_step
        if not (isinstance(step, (int, float)) and 0 < step <= MAX_JOINT_STEP_CAP):  # NaN fails too
            raise ArgumentError(
                f"--max-joint-step {step}: use a finite step in (0, {MAX_JOINT_STEP_CAP}] rad per control step"
            )
        box_lo = workspace_corner("--workspace-lo", self.workspace_lo)
        box_hi = workspace_corner("--workspace-hi", self.workspace_hi)
        if np.any(box_lo >= box_hi):
            raise ArgumentError(
                f"--workspace-lo {box_lo.tolist()} / --workspace-hi {box_hi.tolist()}: the box is empty on "
                f"{', '.join('xyz'[i] for i in np.flatnonzero(box_lo >= box_hi))} (lo >= hi); give the lower "
                "corner to --workspace-lo and the upper one to --workspace-hi"
            )


def workspace_corner(flag, corner):
    """A box corner: 3 finite numbers within WORKSPACE_BOUND_M of the base -> array (metres)."""
    v = np.asarray(corner, dtype=np.float64)
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise ArgumentError(f"{flag} {corner!r}: needs 3 finite numbers")
    if np.any(np.abs(v) > WORKSPACE_BOUND_M):
        raise ArgumentError(
            f"{flag} {v.tolist()}: beyond {WORKSPACE_BOUND_M} m from the base (the arm reaches ~0.88 m); "
            "the box is in metres"
        )
    return v


def clamp_joint_limits(q6, limits):
    return np.clip(np.asarray(q6, dtype=np.float64), limits.joint_lo, limits.joint_hi)


def cap_joint_step(q6_target, q6_now, limits):
    """The step scaled down, direction kept (a catching-up follower does not swerve), to max_joint_step."""
    q6_now = np.asarray(q6_now, dtype=np.float64)
    delta = np.asarray(q6_target, dtype=np.float64) - q6_now
    return q6_now + delta * min(1.0, limits.max_joint_step / max(np.abs(delta).max(), 1e-300))


def clip_gripper(g, limits):
    return float(np.clip(g, limits.gripper_lo, limits.gripper_hi))


def in_workspace(ee_pos, limits):
    """False for NaN."""
    p = np.asarray(ee_pos, dtype=np.float64)
    return bool(np.all(p >= limits.workspace_lo) and np.all(p <= limits.workspace_hi))


def box_distance(ee_pos, limits):
    p = np.asarray(ee_pos, dtype=np.float64)
    lo, hi = np.asarray(limits.workspace_lo), np.asarray(limits.workspace_hi)
    return float(np.linalg.norm(np.maximum(lo - p, 0.0) + np.maximum(p - hi, 0.0)))


def is_stale(t_now, t_sample, max_age):
    """Older than max_age, no valid stamp, or more than max_age in the future (two clocks mixed up)."""
    return not abs(t_now - t_sample) <= max_age


def measurement_problem(q7, limits):
    """None when a joint measurement can be acted on, else the <reason> of the episode's "aborted_<reason>"
    (a huge finite value is a sensor fault too: a step "capped" from it would still be a huge command)."""
    q = np.asarray(q7, dtype=np.float64)
    if q.shape != (7,):
        return "bad_measurement"
    if not np.all(np.isfinite(q)):
        return "nonfinite_measurement"
    lo = np.r_[limits.joint_lo, limits.gripper_lo] - MEASUREMENT_TOLERANCE
    hi = np.r_[limits.joint_hi, limits.gripper_hi] + MEASUREMENT_TOLERANCE
    return "implausible_measurement" if np.any(q < lo) or np.any(q > hi) else None


def check_command(q7):
    """The last line before every arm's driver -> a float64 copy: i2rt's np.clip passes NaN to the motors."""
    q = np.array(q7, dtype=np.float64)
    if q.shape != (7,) or not np.all(np.isfinite(q)):
        raise SafetyError(f"refusing joint command {q.tolist()}: not 7 finite numbers (nothing was sent)")
    return q


def safe_command(q_target7, q_now7, limits, fk):
    """The safety filter on every command: (target [7], measured [7]) -> (q_cmd [7] or None, events).

    An unusable measurement gives (None, [reason]) (comparisons with NaN are False: every rule would pass
    it); a non-finite target holds. Gripper clipped, joints clamped, step capped; a step whose tool centre
    leaves the box holds unless it brings the tool closer (so an arm outside can come back)."""
    problem = measurement_problem(q_now7, limits)
    if problem is not None:
        return None, [problem]
    q_target7, q_now7 = np.asarray(q_target7, dtype=np.float64), np.asarray(q_now7, dtype=np.float64)
    if q_target7.shape != (7,) or not np.all(np.isfinite(q_target7)):
        return np.r_[q_now7[:6], clip_gripper(q_now7[6], limits)], ["non_finite_target_hold"]
    events = []
    g = clip_gripper(q_target7[6], limits)
    if g != q_target7[6]:
        events.append(f"clip_gripper {q_target7[6]:.3f}->{g:.3f}")
    q6 = clamp_joint_limits(q_target7[:6], limits)
    if np.any(q6 != q_target7[:6]):
        events.append(f"clamp_joint_limits joints {np.flatnonzero(q6 != q_target7[:6]).tolist()}")
    capped = cap_joint_step(q6, q_now7[:6], limits)
    if np.any(capped != q6):
        events.append(f"cap_joint_step max|dq| {np.abs(q6 - q_now7[:6]).max():.3f} rad")
    q_cmd = np.r_[capped, g]
    pos = np.asarray(fk(q_cmd), dtype=np.float64)
    if not in_workspace(pos, limits):
        # "not closer" rather than "farther": a NaN distance (FK failing) holds
        if not box_distance(pos, limits) < box_distance(fk(np.r_[q_now7[:6], g]), limits):
            events.append(f"workspace_hold ee {np.round(pos, 3).tolist()}")
            q_cmd[:6] = q_now7[:6]
        else:
            events.append(f"workspace_return ee {np.round(pos, 3).tolist()}")
    return q_cmd, events


def action_to_target(a7, q_now7, limits):
    """Policy action [7] (clipped into [-1, 1]) -> joint target [7]."""
    a7 = np.clip(np.asarray(a7, dtype=np.float64), -1.0, 1.0)
    return np.r_[np.asarray(q_now7, dtype=np.float64)[:6] + a7[:6] * limits.max_joint_step, (1 - a7[6]) / 2]


def target_to_action(q_cmd7, q_now7, limits):
    """Inverse of action_to_target (clipped)."""
    dq = np.asarray(q_cmd7[:6], np.float64) - np.asarray(q_now7[:6], np.float64)
    return np.clip(np.r_[dq / limits.max_joint_step, 1 - 2 * q_cmd7[6]], -1.0, 1.0)


# ---------------------------------------------------------------- BACKENDS
class FakeClock:
    """time() / sleep() on virtual time: sleep advances it at once (tests run an episode in ms)."""

    def __init__(self, t0=1000.0):
        self.t = float(t0)

    def time(self):
        return self.t

    def sleep(self, dt):
        self.t += max(0.0, float(dt))


class Device:
    """Nothing to open or close (fakes, simulation); read() -> (value, timestamp) on the device's clock."""

    def connect(self):
        pass

    def disconnect(self):
        pass

    def hold(self):  # target the measured pose; a non-finite one sends nothing (the driver keeps its target)
        q = self.read()[0]
        if np.all(np.isfinite(q)):
            self.command(q)

    def move_to(self, q7, duration_s=2.0, hz=10.0):
        """Linear joint ramp from the measured pose in round(duration_s * hz) commands (both ends finite)."""
        q0, q7 = np.asarray(self.read()[0], np.float64), np.asarray(q7, np.float64)
        if q0.shape != (7,) or q7.shape != (7,) or not (np.all(np.isfinite(q0)) and np.all(np.isfinite(q7))):
            raise SafetyError(f"no ramp from {q0.tolist()} to {q7.tolist()}: not finite joint vectors")
        n = max(1, round(duration_s * hz))
        for i in range(1, n + 1):
            self.command(q0 + (q7 - q0) * i / n)
            self.ramp_clock.sleep(1.0 / hz)


class FakeArm(Device):
    """numpy arm: a first-order lag toward the last command on the injected clock; records commands, holds."""

    def __init__(self, home=YAM_HOME, tau_steps=2.0, dt=0.1, clock=time):
        self.q = np.array(home, dtype=np.float64)
        self.q_cmd, self.tau_s, self.clock, self.t_last = self.q.copy(), tau_steps * dt, clock, clock.time()
        self.ramp_clock = clock
        self.frozen, self.commands, self.holds = False, [], 0

    def _advance(self):
        if self.frozen:  # a dead CAN loop: neither the state nor its stamp advance
            return
        now = self.clock.time()
        self.q += (1.0 - math.exp(-max(0.0, now - self.t_last) / self.tau_s)) * (self.q_cmd - self.q)
        self.t_last = now

    def read(self):
        self._advance()
        return self.q.copy(), self.t_last

    def command(self, q7):
        self._advance()
        self.commands.append(np.array(q7, dtype=np.float64))  # recorded first: tests see any attempt
        self.q_cmd = check_command(q7)

    def hold(self):  # target the measured pose: a position-controlled arm stops
        self._advance()
        self.holds += 1
        self.q_cmd = self.q.copy()

    def freeze(self):  # test hook: stale timestamps
        self._advance()
        self.frozen = True


class SimArm(Device):
    """MuJoCo arm, 1/hz s of physics per command: the scene `xml_path` or i2rt's `get_yam_robot(sim=True)`."""

    ramp_clock = FakeClock()  # sim time is stepped by command(): a ramp never waits

    def __init__(self, xml_path=None, hz=10.0, clock=time, home=YAM_HOME):
        self.clock, self.i2rt_robot = clock, None
        if xml_path is None:
            from i2rt.robots.get_robot import get_yam_robot
            from i2rt.robots.utils import GripperType

            self.i2rt_robot = robot = get_yam_robot(gripper_type=GripperType.LINEAR_4310, sim=True)
            # SimRobot keeps its MjModel / MjData private; cameras render the same scene
            self.model, self.data, self.xml_path = robot._model, robot._data, robot.xml_path
            robot.command_joint_pos(np.array(home, dtype=np.float64))
            return
        names, self.xml_path = ARM_JOINTS + (GRIPPER_JOINT,), str(xml_path)
        self.model, jids, self.qadr = load_mjcf(xml_path, names)
        self.data = mujoco.MjData(self.model)
        act_of = {int(self.model.actuator_trnid[a, 0]): a for a in range(self.model.nu)}
        missing = [n for n, j in zip(names, jids) if j not in act_of]
        if missing:
            raise ArgumentError(f"--robot-xml {xml_path}: no position actuator on {missing}")
        self.act = np.array([act_of[j] for j in jids])
        self.g_lo, self.g_hi = self.model.jnt_range[jids[6]]
        self.n_sub = max(1, round(1.0 / (hz * self.model.opt.timestep)))
        self.data.qpos[self.qadr] = self.data.ctrl[self.act] = self._to_mj(home)
        mujoco.mj_forward(self.model, self.data)

    def _to_mj(self, q7):
        return np.r_[q7[:6], self.g_lo + q7[6] * (self.g_hi - self.g_lo)]

    def read(self):  # simulation is never stale: stamped now
        if self.i2rt_robot is not None:
            return np.array(self.i2rt_robot.get_joint_pos(), dtype=np.float64), self.clock.time()
        q = self.data.qpos[self.qadr].copy()
        q[6] = (q[6] - self.g_lo) / (self.g_hi - self.g_lo)
        return q, self.clock.time()

    def command(self, q7):
        q7 = check_command(q7)
        if self.i2rt_robot is not None:
            return self.i2rt_robot.command_joint_pos(q7)
        self.data.ctrl[self.act] = self._to_mj(q7)
        for _ in range(self.n_sub):
            mujoco.mj_step(self.model, self.data)

    def disconnect(self):
        if self.i2rt_robot is not None:
            robot, self.i2rt_robot = self.i2rt_robot, None
            robot.close()


def open_yam(channel, gripper, zero_gravity, what, flag):
    """i2rt's MotorChainRobot on a CAN channel; any driver error (they vary) is one HardwareError."""
    from i2rt.robots.get_robot import get_yam_robot
    from i2rt.robots.utils import GripperType

    try:
        return get_yam_robot(
            channel=channel, gripper_type=getattr(GripperType, gripper), zero_gravity_mode=zero_gravity
        )
    except Exception as e:
        raise HardwareError(
            f"{what} on {channel}: {type(e).__name__}: {e}; check power and the CAN link "
            f"(`ip link set {channel} up type can bitrate 1000000`, {flag})"
        ) from e


class I2RTArm(Device):
    """The real YAM over CAN, not in zero-gravity mode (it drops an arm in the air): the driver holds it."""

    def __init__(self, channel="can0", clock=time):
        self.channel, self.clock, self.robot = channel, clock, None

    def connect(self):
        self.robot = open_yam(self.channel, "LINEAR_4310", False, "YAM arm", "--can-channel")

    def read(self):  # the driver's latest CAN read and its stamp (get_joint_pos() has none)
        js = self.robot._joint_state
        return np.array(js.pos, dtype=np.float64), float(js.timestamp)

    def command(self, q7):
        self.robot.command_joint_pos(check_command(q7))  # a copy: the driver clips its argument in place

    def move_to(self, q7, duration_s=3.0, hz=10.0):  # the driver's own ramp, from its latest joint state
        q_now = self.read()[0]
        if not np.all(np.isfinite(q_now)):
            raise SafetyError(f"YAM joint state {q_now.tolist()} is not finite: no ramp")
        self.robot.move_joints(check_command(q7), time_interval_s=duration_s)

    def disconnect(self, rest=YAM_REST, duration_s=4.0):
        """Ramp to rest (not from a non-finite state), then close the driver (its thread holds the process)."""
        if self.robot is None:
            return
        try:
            print(f"YAM: ramping to the rest pose {rest} before the driver drops torque")
            far = float(np.abs(np.asarray(rest, np.float64)[:6] - self.read()[0][:6]).max())
            # no faster than the default episode speed (0.5 rad/s); NaN -> move_to refuses
            self.move_to(rest, max(duration_s, far / 0.5) if math.isfinite(far) else duration_s)
        except SafetyError as e:
            print(f"YAM: {e}; NOT ramping to rest - support the arm, the driver now drops torque")
        finally:
            robot, self.robot = self.robot, None
            robot.close()


class FakeCamera(Device):
    """Synthetic frames: a disc following the arm's joints and gripper on a noise background from the seed."""

    def __init__(self, name, arm, image_size, seed=0, clock=time, fps=30.0):
        self.name, self.arm, self.size, self.clock, self.fps = name, arm, int(image_size), clock, fps
        rng = np.random.default_rng([seed, zlib.crc32(name.encode())])
        h, w = self.size, self.size * 4 // 3  # 4:3 like the RealSense stream, so read() crops
        self.background = rng.integers(0, 60, (h, w, 3)).astype(np.uint8)
        self.color = rng.integers(120, 256, 3).astype(np.uint8)
        self.frozen_at = None

    def read(self):
        if self.frozen_at is not None:
            return self.frozen_at
        q7, img = self.arm.q, self.background.copy()  # the true arm state: the camera sees the arm
        h, w = img.shape[:2]
        j = (0, 1) if self.name == "base" else (3, 4)
        cx, cy = w / 2 * (1 + 0.6 * math.sin(q7[j[0]])), h / 2 * (1 + 0.6 * math.sin(q7[j[1]] - 0.8))
        r = max(1.0, h * (0.05 + 0.1 * float(np.clip(q7[6], 0, 1))))
        yy, xx = np.mgrid[0:h, 0:w]
        img[(yy - cy) ** 2 + (xx - cx) ** 2 <= r * r] = self.color
        return center_crop_resize(img, self.size), math.floor(self.clock.time() * self.fps) / self.fps

    def freeze(self):  # test hook: a stalled camera repeats its frame and stamp
        self.frozen_at = self.read()


class SimCamera(Device):
    """A named camera of the SimArm's scene, rendered only when read (rendering dominates CPU)."""

    def __init__(self, name, sim_arm, image_size, clock=time):
        self.name, self.arm, self.size, self.clock = name, sim_arm, int(image_size), clock
        model = sim_arm.model
        model.vis.global_.offwidth = max(model.vis.global_.offwidth, self.size)
        model.vis.global_.offheight = max(model.vis.global_.offheight, self.size)
        try:
            self.renderer = mujoco.Renderer(model, self.size, self.size)
        except Exception as e:  # no offscreen GL context (EGL / OSMesa): an environment problem
            raise HardwareError(
                f"--backend sim: MuJoCo cannot render offscreen with MUJOCO_GL={os.environ.get('MUJOCO_GL')} "
                f"({type(e).__name__}: {(str(e).strip().splitlines() or [''])[0]}); try MUJOCO_GL=osmesa"
            ) from None
        try:
            self.camera = model.camera(name).id
        except KeyError:  # i2rt's YAM models carry no cameras: a free view of the arm instead
            print(f"SimCamera: no camera {name!r} in {sim_arm.xml_path}; rendering the free camera")
            self.camera = -1

    def read(self):
        self.renderer.update_scene(self.arm.data, camera=self.camera)
        return self.renderer.render().copy(), self.clock.time()

    def disconnect(self):
        if self.renderer is not None:
            renderer, self.renderer = self.renderer, None
            renderer.close()


class RealSenseCamera:
    """One RealSense colour stream; a thread keeps only the latest frame, so read() never blocks or lags."""

    def __init__(self, serial, image_size):
        self.serial, self.size, self.stop = serial, int(image_size), threading.Event()
        self.pipe = self.thread = self.latest = None  # latest: (frame, stamp), swapped whole (atomic)

    def connect(self):
        import pyrealsense2 as rs

        self.rs, pipe, cfg = rs, rs.pipeline(), rs.config()
        cfg.enable_device(self.serial)
        cfg.enable_stream(rs.stream.color, 640, 480, rs.format.rgb8, 30)
        try:
            pipe.start(cfg)
        except RuntimeError as e:  # pyrealsense2 reports a missing device / busy stream as RuntimeError
            raise HardwareError(
                f"RealSense {self.serial}: {e}; list the connected serials with `rs-enumerate-devices -s` "
                "(--camera-serials BASE WRIST)"
            ) from None
        self.pipe = pipe
        self.thread = threading.Thread(target=self._loop, name=f"realsense-{self.serial}", daemon=True)
        self.thread.start()

    def _loop(self):
        while not self.stop.is_set():
            ok, frames = self.pipe.try_wait_for_frames(1000)
            color = frames.get_color_frame() if ok else None
            if not color:
                continue
            img = np.asanyarray(color.get_data()).copy()
            # global_time: the host clock at capture (the age includes the latency); else the arrival time
            host_clock = color.get_frame_timestamp_domain() == self.rs.timestamp_domain.global_time
            t = color.get_timestamp() / 1000.0 if host_clock else time.time()
            self.latest = (img, t)

    def read(self):  # stamp -inf before the first frame
        if (latest := self.latest) is None:
            return np.zeros((self.size, self.size, 3), np.uint8), -math.inf
        return center_crop_resize(latest[0], self.size), latest[1]

    def disconnect(self):
        self.stop.set()
        if self.thread is not None:  # its wait times out every 1 s: it ends within the join
            self.thread.join(timeout=2.0)
            self.thread = None
        if self.pipe is not None:
            pipe, self.pipe = self.pipe, None
            pipe.stop()


LABEL_KEYS = {"s": "success", "f": "failure", "d": "discard", "a": "abort", "q": "abort"}
LABEL_HELP = "label: [s] success  [f] failure  [d] discard (not learned from)  [a]/[q] abort the session"


class TerminalLabeller:
    """The operator at a terminal (also over SSH): single keys on a tty, else one line per answer."""

    def __init__(self, stdin=None, stdout=None):
        self.stdin, self.stdout, self.saved = stdin or sys.stdin, stdout or sys.stdout, None
        try:
            self.fd = self.stdin.fileno()
        except (AttributeError, OSError, ValueError):
            self.fd = None
        self.tty = self.fd is not None and os.isatty(self.fd)
        if self.tty:  # keys arrive one by one, no Enter; Ctrl-C still interrupts
            self.saved = termios.tcgetattr(self.fd)
            tty.setcbreak(self.fd)
            atexit.register(self.close)

    def _key(self):  # None at end of input
        if self.tty:
            return os.read(self.fd, 1).decode(errors="ignore").lower()
        line = self.stdin.readline()
        return line.strip()[:1].lower() if line else None

    def poll_abort(self):
        """Non-blocking: True if a / q was pressed since the last poll (other keys ignored)."""
        while self.fd is not None and select.select([self.fd], [], [], 0.0)[0]:
            if (ch := self._key()) in (None, "a", "q"):
                return ch is not None
        return False

    def label(self, episode_info):
        """Show the episode summary, wait for s / f / d / a (q) -> "success"|"failure"|"discard"|"abort"."""
        if self.tty:
            termios.tcflush(self.fd, termios.TCIFLUSH)  # keys pressed during the episode are not labels
        print(f"episode: {json.dumps(episode_info, default=str)}\n{LABEL_HELP}", file=self.stdout, flush=True)
        while (ch := self._key()) not in LABEL_KEYS:
            if ch is None:
                return "abort"  # input closed: nobody can label, stop rather than guess
            print(f"unknown key {ch!r}; {LABEL_HELP}", file=self.stdout, flush=True)
        print(f"-> {LABEL_KEYS[ch]}", file=self.stdout, flush=True)
        return LABEL_KEYS[ch]

    def close(self):
        if self.saved is not None:
            termios.tcsetattr(self.fd, termios.TCSADRAIN, self.saved)
            self.saved = None


class ScriptedLabeller:
    """Labels from a list (then "abort"); poll_abort() turns True at its abort_at-th call (0-based)."""

    def __init__(self, labels, abort_at=None):
        self.labels, self.abort_at, self.polls, self.labelled = list(labels), abort_at, 0, []

    def poll_abort(self):
        self.polls += 1
        return self.abort_at is not None and self.polls > self.abort_at

    def label(self, episode_info):
        self.labelled.append(episode_info)
        return self.labels.pop(0) if self.labels else "abort"

    def close(self):
        pass


class FakeLeader(Device):
    """Scripted leader arm: each read() returns the next row of trajectory [N, 7] (then the last)."""

    def __init__(self, trajectory, clock=time):
        self.traj, self.clock, self.i = np.asarray(trajectory, dtype=np.float64), clock, 0

    def read(self):
        self.i += 1
        return self.traj[min(self.i - 1, len(self.traj) - 1)].copy(), self.clock.time()


class I2RTLeader:
    """The YAM teaching handle in gravity compensation: six joints and a trigger that closes the gripper."""

    def __init__(self, channel="can1", clock=time):
        self.channel, self.clock, self.robot = channel, clock, None

    def connect(self):
        self.robot = open_yam(self.channel, "YAM_TEACHING_HANDLE", True, "YAM leader", "--leader-channel")

    def read(self):
        js = self.robot._joint_state  # position + stamp of one CAN read (see I2RTArm.read)
        enc = self.robot.motor_chain.get_same_bus_device_states()  # cached by the driver loop
        trigger = float(enc[0].position) if enc else 0.0
        return np.r_[np.asarray(js.pos, np.float64)[:6], 1.0 - trigger], float(js.timestamp)

    def disconnect(self):
        if self.robot is not None:  # closing stops the driver's non-daemon loop thread
            robot, self.robot = self.robot, None
            robot.close()


def call_all(closers):
    """Call every closer even when one raises (a camera must not leave the arm's driver running), re-raise."""
    first = None
    for close in closers:
        try:
            close()
        except BaseException as e:  # collected, re-raised below
            first = first or e
    if first is not None:
        raise first


@dataclass
class Robot:
    """Everything run_episode / teleop_record / check need: arm, cameras (in order), FK, operator."""

    arm: object
    cameras: dict
    kinematics: Kinematics
    labeller: object
    clock: object = time
    image_size: int = 96
    backend: str = "fake"

    def connect(self):  # the arm, then the cameras; a failure disconnects what was connected
        with contextlib.ExitStack() as undo:
            for part in (self.arm, *self.cameras.values()):
                part.connect()
                undo.callback(part.disconnect)
            undo.pop_all()

    def disconnect(self):  # each part even if another fails; idempotent
        call_all([*(c.disconnect for c in self.cameras.values()), self.arm.disconnect, self.labeller.close])


NEEDS = {  # what --backend real imports, and where to get it
    "i2rt": "the I2RT driver (`pip install dreamscale-i2rt`, or upstream i2rt from its git repository)",
    "pyrealsense2": "the RealSense SDK (`pip install pyrealsense2`)",
}


def make_backend(
    backend, cameras=CAMERAS, image_size=96, seed=0, robot_xml=None, labels=None, hz=10.0, clock=time, **real
):
    """A Robot: "real" (I2RT arm on `can_channel`, RealSense `camera_serials` in camera order), "sim"
    (MuJoCo scene `robot_xml`, or i2rt's sim YAM) or "fake" (FK from `robot_xml`, else the toy arm: never
    i2rt's model, which would import i2rt); labelled by the `labels` list, else the operator's terminal."""
    labeller = ScriptedLabeller(labels) if labels is not None else TerminalLabeller()
    robot = Robot(None, {}, None, labeller, clock, int(image_size), backend)
    if backend == "fake":
        robot.arm = FakeArm(dt=1.0 / hz, clock=clock)
        robot.cameras = {c: FakeCamera(c, robot.arm, image_size, seed, clock) for c in cameras}
        robot.kinematics = Kinematics(robot_xml or toy_arm_xml_path())
    elif backend == "sim":
        if robot_xml is None and importlib.util.find_spec("i2rt") is None:
            print("sim backend: i2rt is not installed and no --robot-xml given: using the toy stand-in arm")
            robot_xml = toy_arm_xml_path()
        robot.arm = SimArm(robot_xml, hz, clock)
        try:  # a failure must not leave the simulated robot (i2rt's may run threads) or renderers open
            for c in cameras:
                robot.cameras[c] = SimCamera(c, robot.arm, image_size, clock)
            robot.kinematics = Kinematics(robot.arm.xml_path)
        except BaseException:
            robot.disconnect()
            raise
    else:  # real (validate_args checked the serials)
        for module, what in NEEDS.items():
            if importlib.util.find_spec(module) is None:
                raise ArgumentError(f"--backend real needs {what} on the robot computer")
        from i2rt.robots.utils import ArmType, GripperType, combine_arm_and_gripper_xml

        xml = robot_xml or combine_arm_and_gripper_xml(ArmType.YAM, GripperType.LINEAR_4310)
        robot.kinematics = Kinematics(xml)
        robot.arm = I2RTArm(real.get("can_channel", "can0"), clock)
        robot.cameras = {c: RealSenseCamera(s, image_size) for c, s in zip(cameras, real["camera_serials"])}
    return robot


# ---------------------------------------------------------------- EPISODES
def pace(clock, t_next, dt):
    """Sleep until t_next -> the next deadline; a late loop does not catch up in a burst (a speed spike)."""
    clock.sleep(max(0.0, t_next - clock.time()))
    return max(t_next, clock.time()) + dt


def hold(robot, events, status, why):
    """Stop the arm where it is, note why -> the episode's status."""
    robot.arm.hold()
    events.append(f"{why}: hold")
    return status


def joint_fault(q, t_q, now, limits):
    """None when a joint reading can be acted on, else "stale" or measurement_problem's reason."""
    return "stale" if is_stale(now, t_q, limits.max_joint_age_s) else measurement_problem(q, limits)


def observe(robot, limits, hz, retries, events, where):
    """Joints and every camera -> ((rgb uint8 [n_cam, H, W, 3], proprio, q7, t, frame stamps), "ok"), or
    (None, status) after a hold. A stale sample holds and is retried after one control step; a faulty
    joint reading is not."""
    for attempt in range(retries + 1):
        q, t_q = robot.arm.read()
        frames, t_frames = zip(*(cam.read() for cam in robot.cameras.values()))
        now = robot.clock.time()
        stale = ["joints"] if is_stale(now, t_q, limits.max_joint_age_s) else []
        stale += [c for c, t in zip(robot.cameras, t_frames) if is_stale(now, t, limits.max_frame_age_s)]
        if not stale:
            break
        hold(robot, events, "", f"{where}: stale {stale} at t={now:.3f} (try {attempt + 1}/{retries + 1})")
        robot.clock.sleep(1.0 / hz)
    else:
        return None, "aborted_stale"
    problem = measurement_problem(q, limits)
    if problem is not None:
        return None, hold(robot, events, f"aborted_{problem}", f"{where}: {problem} {np.asarray(q).tolist()}")
    return (np.stack(frames), robot.kinematics.proprio(q), q, now, list(t_frames)), "ok"


def episode_arrays(robot, rows):
    """observe's samples -> rgb [N, n_cam, H, W, 3], proprio [N, 9], joints [N, 7], timestamps, frame stamps."""
    n_cam, size = len(robot.cameras), robot.image_size
    rgb, proprio, joints, t, t_frames = zip(*rows) if rows else [()] * 5
    return {
        "rgb": np.array(rgb, np.uint8).reshape(-1, n_cam, size, size, 3),
        "proprio": np.array(proprio, np.float32).reshape(-1, PROPRIO_DIM),
        "joints": np.array(joints, np.float64).reshape(-1, 7),
        "timestamps": np.array(t, np.float64),
        "frame_timestamps": np.array(t_frames, np.float64).reshape(-1, n_cam),
    }


def run_chunk(robot, a_chunk, limits, hz, clock, events, where):
    """One chunk at hz through safe_command; an abort or faulty reading holds -> (executed, sent, status)."""
    executed, sent, t_next = [], [], clock.time() + 1.0 / hz
    for i, a in enumerate(a_chunk):
        at = f"{where} step {i}"
        if robot.labeller.poll_abort():
            return executed, sent, hold(robot, events, "aborted", f"{at}: operator abort")
        q_now, t_q = robot.arm.read()
        if fault := joint_fault(q_now, t_q, clock.time(), limits):
            why = f"{at}: {fault} joints {np.asarray(q_now).tolist()} (t_q={t_q:.3f})"
            return executed, sent, hold(robot, events, f"aborted_{fault}", why)
        q_cmd, ev = safe_command(action_to_target(a, q_now, limits), q_now, limits, robot.kinematics.ee_pos)
        events += [f"{at}: {e}" for e in ev]
        robot.arm.command(q_cmd)
        executed.append(target_to_action(q_cmd, q_now, limits))
        sent.append(q_cmd)
        t_next = pace(clock, t_next, 1.0 / hz)
    return executed, sent, "ok"


def run_episode(robot, policy_fn, limits, hz, max_chunks, chunk=8, clock=None, stale_retries=5):
    """One policy episode: observe at each chunk boundary, act `chunk` steps at `hz` through safety.

    policy_fn({"rgb": [n_cam, H, W, 3], "proprio": [9]}) -> (chunk [chunk, 7] in [-1, 1], base chunk). Ends
    early after a hold: "aborted[_<reason>]" (a non-finite action sends nothing of its chunk). -> T whole
    chunks: episode_arrays [T+1, ...], actions (executed) and base_actions [T, chunk, 7], commands
    [T*chunk, 7], partial_commands (sent in a chunk without after-frame), safety_events, status."""
    clock = robot.clock if clock is None else clock
    obs, events, actions, base_actions, commands, partial = [], [], [], [], [], []
    for k in range(max_chunks + 1):
        sample, status = observe(robot, limits, hz, stale_retries, events, f"chunk {k}")
        if sample is None:
            if actions:  # the last chunk never got its after-frame: it is not a transition
                partial = commands[-chunk:]
                del actions[-1], base_actions[-1], commands[-chunk:]
            break
        obs.append(sample)
        if k == max_chunks:
            break
        a_chunk, a_base = policy_fn({"rgb": sample[0], "proprio": sample[1]})
        a_chunk = np.asarray(a_chunk, dtype=np.float64).reshape(chunk, ACTION_DIM)
        a_base = np.asarray(a_base, dtype=np.float32).reshape(chunk, ACTION_DIM)
        if not (np.all(np.isfinite(a_chunk)) and np.all(np.isfinite(a_base))):
            # np.clip keeps NaN, so it would become a NaN target: a broken policy, the episode ends here
            status = hold(robot, events, "aborted_nonfinite_action", f"chunk {k}: non-finite policy action")
            break
        if clock.time() - sample[3] > 1.0 / hz:  # the chunk acts on an observation over a step old
            events.append(f"chunk {k}: policy took {clock.time() - sample[3]:.3f} s")
        executed, sent, status = run_chunk(robot, a_chunk, limits, hz, clock, events, f"chunk {k}")
        if status != "ok":
            partial = sent
            break
        actions.append(np.array(executed, np.float32))
        base_actions.append(a_base)
        commands += sent
    return {
        **episode_arrays(robot, obs),
        "actions": np.array(actions, np.float32).reshape(-1, chunk, ACTION_DIM),
        "base_actions": np.array(base_actions, np.float32).reshape(-1, chunk, ACTION_DIM),
        "commands": np.array(commands, np.float64).reshape(-1, 7),
        "partial_commands": np.array(partial, np.float64).reshape(-1, 7),
        "safety_events": events,
        "status": status,
    }


def move_to_start(robot, q_start7, limits, duration_s=3.0, hz=10.0):
    """Ramp to a safe start pose from a usable joint state, no faster than the capped episode motion."""
    q = np.asarray(q_start7, dtype=np.float64)
    if safe_command(q, q, limits, robot.kinematics.ee_pos)[1]:  # it would be clipped, clamped or held
        raise SafetyError(f"start pose {q.tolist()} is outside the safety limits")
    q_now, t_q = robot.arm.read()
    if fault := joint_fault(q_now, t_q, robot.clock.time(), limits):
        raise SafetyError(
            f"joint state {np.asarray(q_now).tolist()} unusable ({fault}): not moving to the start pose; "
            "check the arm's encoders and CAN link (`--mode check`)"
        )
    far = float(np.abs(q[:6] - np.asarray(q_now)[:6]).max())
    robot.arm.move_to(q, max(duration_s, far / (limits.max_joint_step * hz)), hz)


class EpisodeStore:
    """episode_{k:05d}.npz files, each written atomically, its rename fsynced: a crash loses no episode."""

    def __init__(self, root):
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        self.skipped = []

    def paths(self):  # index order
        found = [p for p in self.root.glob("episode_*.npz") if p.stem[8:].isdigit()]
        return sorted(found, key=lambda p: int(p.stem[8:]))

    @property
    def next_index(self):
        paths = self.paths()
        return int(paths[-1].stem[8:]) + 1 if paths else 0

    def save(self, episode, label, meta):
        """episode dict (arrays, safety_events list, status str) + label + meta (JSON) -> final path."""
        k = self.next_index
        skip = ("safety_events", "status", "label", "meta", "path")  # the last three: a re-saved loaded one
        arrays = {key: np.asarray(v) for key, v in episode.items() if key not in skip}
        arrays["safety_events"] = np.array(json.dumps(list(episode.get("safety_events", []))))
        arrays["status"] = np.array(str(episode.get("status", "ok")))
        arrays["label"] = np.array(str(label))
        arrays["meta"] = np.array(json.dumps({**meta, "index": k}, default=str))
        final = self.root / f"episode_{k:05d}.npz"
        write_atomic(final, lambda f: np.savez(f, **arrays))  # uncompressed: a save must not stall the arm
        fd = os.open(self.root, os.O_RDONLY)  # make the rename itself durable
        os.fsync(fd)
        os.close(fd)
        return final

    @staticmethod
    def load(path):
        """One file -> dict of arrays, with safety_events (list), status, label (str) and meta (dict)."""
        with np.load(path, allow_pickle=False) as z:
            ep = {k: z[k] for k in z.files}
        ep["safety_events"], ep["meta"] = json.loads(str(ep["safety_events"])), json.loads(str(ep["meta"]))
        ep["status"], ep["label"], ep["path"] = str(ep["status"]), str(ep["label"]), str(path)
        return ep

    def load_all(self):
        """Every saved episode in index order; temp leftovers of a crash are skipped and reported."""
        self.skipped = sorted(self.root.glob(".episode_*"))
        for p in self.skipped:
            print(f"EpisodeStore: skipping {p.name} (temp file of an interrupted save)")
        return [self.load(p) for p in self.paths()]


def export_robomimic(episodes, path, cameras, task_name, env_name="YAM", hz=10.0, valid_fraction=0.1, seed=0):
    """Demos -> collect_demos' robomimic layout (+ obs/robot0_joint_pos), built in memory, saved atomically"""
    cams, size = list(cameras), int(episodes[0]["rgb"].shape[2]) if episodes else 0
    kwargs = dict(camera_names=cams, camera_heights=size, camera_widths=size, control_freq=hz)
    kwargs["action_convention"] = "a[:6]*max_joint_step = joint delta (rad); a[6] +1 closes"
    render = dict(task=task_name, cameras=cams, image_size=size, fast_render=False, real=True)
    # robomimic has no env type for a real robot (1 = robosuite)
    env_meta = dict(env_name=env_name, env_version="real", type=None, env_kwargs=kwargs, render=render)
    buf, names = io.BytesIO(), [f"demo_{i}" for i in range(len(episodes))]
    with h5py.File(buf, "w") as f:
        data = f.create_group("data")
        data.attrs["env_args"] = json.dumps(env_meta)
        data.attrs["total"] = sum(len(ep["actions"]) for ep in episodes)
        for name, ep in zip(names, episodes):
            n, proprio = len(ep["actions"]), np.asarray(ep["proprio"], np.float64)
            rows = dict(zip(PROPRIO_KEYS, np.split(proprio, [3, 7], axis=1)))
            rows["robot0_joint_pos"] = np.asarray(ep["joints"][:, :6], np.float64)
            rows |= {f"{c}_image": np.asarray(ep["rgb"][:, ci], np.uint8) for ci, c in enumerate(cams)}
            g = data.create_group(name)
            g.attrs["num_samples"] = n
            g.create_dataset("actions", data=np.asarray(ep["actions"], np.float64))
            last = np.arange(n) == n - 1  # a kept demo ends in success
            g.create_dataset("rewards", data=last.astype(np.float64))
            g.create_dataset("dones", data=last.astype(np.int64))
            for k, v in rows.items():  # images: one chunk per frame, light compression
                kw = dict(chunks=(1, *v.shape[1:]), compression="gzip", compression_opts=1)
                for group, sl in (("obs", slice(0, n)), ("next_obs", slice(1, n + 1))):
                    g.create_dataset(f"{group}/{k}", data=v[sl], **(kw if v.dtype == np.uint8 else {}))
        order = np.random.default_rng(seed).permutation(len(names))
        valid = sorted(names[i] for i in order[: int(round(valid_fraction * len(names)))])
        f.create_dataset("mask/train", data=np.array([n for n in names if n not in valid], dtype="S"))
        f.create_dataset("mask/valid", data=np.array(valid, dtype="S"))
    write_atomic(path, lambda fh: fh.write(buf.getbuffer()))
    return Path(path)


def leader_fault(q7, t, now, limits):
    """None, "stale" or "nonfinite_leader" (its targets pass safe_command: finite is enough)."""
    if is_stale(now, t, limits.max_joint_age_s):
        return "stale"
    q = np.asarray(q7, dtype=np.float64)
    return None if q.shape == (7,) and np.all(np.isfinite(q)) else "nonfinite_leader"


def _sync_follower(robot, leader, limits, hz, tol, max_steps):
    """Bring the follower to the leader's pose at the capped step rate (not recorded) -> synced?"""
    for _ in range(max_steps):
        (q_l, t_l), (q_f, t_f), now = leader.read(), robot.arm.read(), robot.clock.time()
        fault = joint_fault(q_f, t_f, now, limits) or leader_fault(q_l, t_l, now, limits)
        if fault == "stale":
            robot.arm.hold()
        elif fault:  # a sensor fault: no sync (the demo is dropped), hold
            robot.arm.hold()
            print(f"sync stopped: {fault}: hold")
            return False
        elif np.abs(q_l[:6] - q_f[:6]).max() < tol:
            return True
        else:
            robot.arm.command(safe_command(q_l, q_f, limits, robot.kinematics.ee_pos)[0])
        robot.clock.sleep(1.0 / hz)
    robot.arm.hold()
    return False


def record_demo(robot, leader, limits, hz, max_steps):
    """One leader-follower demo at hz until the stop key or a fault: episode_arrays, actions [T, 7], ...."""
    obs, events, actions, commands, lead = [], [], [], [], []
    t_next = robot.clock.time() + 1.0 / hz
    for i in range(max_steps + 1):
        sample, status = observe(robot, limits, hz, 0, events, f"step {i}")
        if sample is None:
            break
        obs.append(sample)
        if i == max_steps or robot.labeller.poll_abort():
            break
        q, (q_l, t_l) = sample[2], leader.read()
        if fault := leader_fault(q_l, t_l, robot.clock.time(), limits):
            status = hold(robot, events, f"aborted_{fault}", f"step {i}: {fault} leader {q_l.tolist()}")
            break
        q_cmd, ev = safe_command(q_l, q, limits, robot.kinematics.ee_pos)
        events += [f"step {i}: {e}" for e in ev]
        robot.arm.command(q_cmd)
        actions.append(target_to_action(q_cmd, q, limits))
        commands.append(q_cmd)
        lead.append(q_l)
        t_next = pace(robot.clock, t_next, 1.0 / hz)
    robot.arm.hold()
    n = max(len(obs) - 1, 0)  # an action whose after-frame is missing (stale) is no transition
    return {
        **episode_arrays(robot, obs),
        "actions": np.array(actions[:n], np.float32).reshape(-1, ACTION_DIM),
        "commands": np.array(commands[:n], np.float64).reshape(-1, 7),
        "leader": np.array(lead[:n], np.float64).reshape(-1, 7),
        "safety_events": events,
        "status": status,
    }


def teleop_record(
    robot, leader, limits, hz, store, num_demos, max_steps, task_name="yam", export_path=None, env_name="YAM"
):
    """Sync, record and label demos into `store`; its teleop successes are exported to `export_path`."""
    saved, dropped, kept = [], 0, 0
    while kept < num_demos:
        print(f"demo {kept + 1}/{num_demos}: syncing the follower to the leader ...", flush=True)
        if not _sync_follower(robot, leader, limits, hz, tol=0.05, max_steps=300):
            print("follower could not reach the leader (limits / workspace box): move the leader back")
            dropped += 1
            if robot.labeller.label({"status": "not_synced"}) == "abort":
                break
            continue
        print("recording: move the leader; press [a] to stop the demo", flush=True)
        ep = record_demo(robot, leader, limits, hz, max_steps)
        info = {"steps": len(ep["actions"]), "status": ep["status"], "events": len(ep["safety_events"])}
        label = robot.labeller.label(info)
        if label == "abort":
            break
        if label in ("success", "failure") and ep["status"] == "ok" and len(ep["actions"]) > 0:
            meta = {"kind": "teleop", "task": task_name, "hz": hz, "cameras": list(robot.cameras)}
            saved.append(store.save(ep, label, meta))
            kept += label == "success"
        else:
            dropped += 1
    demos = [e for e in store.load_all() if e["meta"].get("kind") == "teleop" and e["label"] == "success"]
    out = None
    if export_path is not None and demos:
        out = export_robomimic(demos, export_path, list(robot.cameras), task_name, env_name=env_name, hz=hz)
        print(f"exported {len(demos)} demos to {out}")
    return {"saved": saved, "kept": kept, "dropped": dropped, "export": out}


def check(robot, limits, duration_s=1.0):
    """Read-only health report (sends no command), printed as a table -> dict with "ok" and the details."""
    clock, t_end = robot.clock, robot.clock.time() + duration_s
    reads = {c: [cam.read()] for c, cam in robot.cameras.items()}
    while clock.time() < t_end:
        clock.sleep(0.01)
        for c, cam in robot.cameras.items():
            reads[c].append(cam.read())
    now, report, rows = clock.time(), {"cameras": {}}, []
    for c, r in reads.items():
        (img, t), ts = r[-1], sorted({t for _, t in r if math.isfinite(t)})
        fps = (len(ts) - 1) / (ts[-1] - ts[0]) if len(ts) > 1 else 0.0
        ok = img.shape == (robot.image_size,) * 2 + (3,) and not is_stale(now, t, limits.max_frame_age_s)
        report["cameras"][c] = {"shape": img.shape, "age_s": now - t, "fps": fps, "ok": ok}
        rows.append((f"camera {c}", f"{img.shape} age {(now - t) * 1000:.0f} ms  {fps:.1f} fps", ok))
    q, t_q = robot.arm.read()
    lo, hi, ee, age = limits.joint_lo, limits.joint_hi, robot.kinematics.ee_pos(q), clock.time() - t_q
    inside, fresh = (lo <= q[:6]) & (q[:6] <= hi), not is_stale(clock.time(), t_q, limits.max_joint_age_s)
    report["joints"] = {"q": q.tolist(), "age_s": age, "fresh": fresh, "inside_limits": inside.tolist()}
    report["ee"] = {"pos": ee.tolist(), "in_workspace": in_workspace(ee, limits)}
    rows.append(("joint state", f"age {age * 1000:.0f} ms", fresh))
    for i, n in enumerate(ARM_JOINTS):
        rows.append((n, f"{q[i]:+.3f} rad in [{lo[i]:+.3f}, {hi[i]:+.3f}]", inside[i]))
    gripper_ok = limits.gripper_lo - 0.05 <= q[6] <= limits.gripper_hi + 0.05
    rows.append(("gripper", f"{q[6]:.3f} (0 closed, 1 open)", gripper_ok))
    box = f"{list(limits.workspace_lo)}..{list(limits.workspace_hi)}"
    rows.append(("tool centre", f"{np.round(ee, 3).tolist()} in {box}", report["ee"]["in_workspace"]))
    report["ok"] = all(ok for *_, ok in rows)
    print(f"{'item':<14}{'value':<58}{'ok':>4}")
    for item, value, ok in rows:
        print(f"{item:<14}{value:<58}{'yes' if ok else 'NO':>4}")
    print(f"check: {'all ok' if report['ok'] else 'PROBLEMS above'}", flush=True)
    return report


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


# ==== HIRE POTENTIAL ====
# Paper Sec. 4 in its order (carried byte-identically by real_yam.py): the shaping (Eq. 6), the potential
# (Eq. 5), the buffers it is computed over. Derivations and measurements: docs/DESIGN.md §3 and §9.


def shaping_constants(scale, gamma, chunk_len, n_step):
    """(weight c, discount g) of the per-chunk shaping w_dense c (g Phi(s') - Phi(s)) for --shaping-scale.
    appendix: Eq. 6 as printed, (1 / T_a, gamma), exact PBRS of the chunk MDP. release: the n-step target
    of the release's per-step shaping summed over overlapping chunks, c = ((n - 1) T_a + 1) / (n T_a)
    (33/40) and g = gamma^T_a (docs/DESIGN.md, "Shaping magnitude"; tests check the sums)."""
    if scale == "appendix":
        return 1.0 / chunk_len, gamma
    return ((n_step - 1) * chunk_len + 1) / (n_step * chunk_len), gamma**chunk_len  # release


def shaped_reward(r_sparse, phi, phi_next, done, weight, gamma, reward_mode):
    """Eq. 6 (hire, positive-only) for the chunk transition s_t -> s_{t+h}, arguments broadcast ([num_envs]):
    done = 1 gives the end state potential 0 (exact PBRS with the appendix's constants, Ng et al. 1999),
    done = 0 is Eq. 6 literally (the release). `phi`: Phi(s_t) as computed at s_t (the sum telescopes)."""
    if reward_mode in ("hire", "positive-only"):
        return r_sparse + weight * (gamma * (1 - done) * phi_next - phi)
    if reward_mode in ("no-pbrs", "raw-similarity"):
        return r_sparse + weight * phi_next
    raise ValueError(f"reward_mode {reward_mode!r}: hire, positive-only, no-pbrs or raw-similarity")


def feature_dtype(device, store_bytes=0):
    """(dtype, reason) of the reference store: bfloat16 where the hardware multiplies it (CUDA, CPUs with
    AVX512-BF16 or AMX), else float32 while a float32 store of `store_bytes` takes under a quarter of the
    free memory (torch emulates bf16 GEMMs there, several times slower)."""
    if device.type == "cuda":
        return torch.bfloat16, "CUDA"
    try:
        info = Path("/proc/cpuinfo").read_text()
        free = int(Path("/proc/meminfo").read_text().split("MemAvailable:")[1].split()[0]) * 1024
    except (OSError, IndexError, ValueError):  # not Linux: no flags to read, float32 (no emulation risk)
        return torch.float32, "CPU flags unknown"
    flags = set(next((ln for ln in info.splitlines() if ln.startswith("flags")), "").split())
    if flags & {"avx512_bf16", "amx_bf16"}:
        return torch.bfloat16, "CPU with bf16 units"
    if store_bytes > free / 4:
        return torch.bfloat16, "CPU without bf16 units; a float32 store would not fit (emulated bf16)"
    return torch.float32, "CPU without bf16 units"


def flatten_features(tokens, dtype=torch.bfloat16):
    """Patch tokens [B, C, P, D] of C cameras -> state features [B, C*P*D] in `dtype` (feature_dtype).
    Tokens are L2-normalised and scaled by 1/sqrt(C*P), so the inner product of two states is the camera-
    and patch-averaged cosine sim(s, g) of App. "HiRE reward": N states against M references are one GEMM."""
    b, c, p, d = tokens.shape
    u = F.normalize(tokens.float(), dim=-1) * (c * p) ** -0.5
    return u.reshape(b, c * p * d).to(dtype)


def similarity(x, refs):
    """sim of N states to M references: x [N, F], refs [M, F] (flatten_features) -> [N, M] float32.
    A bf16 GEMM rounds its output to bf16 (up to 2e-3 near sim = 1): on CUDA one GEMM with a float32
    output; on the CPU a second bf16 GEMM (addmm, beta = -1) gives the first one's rounding in float32, so
    y1 + y2 is good to ~1e-6. A float32 store (feature_dtype) is one plain GEMM."""
    n = x.shape[0]
    if refs.shape[0] == 0 or refs.dtype == torch.float32:
        return x.float() @ refs.to(x.device, torch.float32).T
    x, rt = x.to(torch.bfloat16), refs.to(x.device, torch.bfloat16).T
    if x.is_cuda:
        with contextlib.suppress(TypeError, RuntimeError, NotImplementedError):  # else the two-GEMM form
            return torch.mm(x, rt, out_dtype=torch.float32)
    if n > 1 and x.numel() == 1_572_864:
        # torch 2.13's CPU bf16 GEMM dies of SIGFPE (no traceback) when its left operand has exactly this
        # many elements and more than one row, e.g. 8 DINOv2 states of 2 x 256 x 384: one zero row more
        x = torch.cat([x, x.new_zeros(1, x.shape[1])])
    y1 = x @ rt
    return (y1.float() + torch.addmm(y1, x, rt, beta=-1).float())[:n]


def log_mean_exp(sim, kappa):
    """L^kappa_B = (1/kappa) log mean_g exp(kappa sim(s, g)) (paper Sec. 4.1): sim [N, M], M > 0 -> [N]."""
    assert sim.shape[-1] > 0, "log-mean-exp over an empty buffer"
    return (torch.logsumexp(kappa * sim, dim=-1) - math.log(sim.shape[-1])) / kappa


def mixture_log_mean_exp(sims, weights, kappa):
    """(1/kappa) log sum_i w_i mean_{g in B_i} exp(kappa sim): sims [N, M_i] -> [N].
    Empty parts drop out and the weights are renormalised, so B+_on gets rho once it has rows (Sec. 4.2);
    if the non-empty parts all weigh 0 (rho = 1 before the first success) they count equally; none -> 0."""
    parts = [(sim, w) for sim, w in zip(sims, weights) if sim.shape[-1] > 0]
    if sum(w for _, w in parts) <= 0:
        parts = [(sim, 1.0) for sim, _ in parts]
    parts = [(sim, w) for sim, w in parts if w > 0]
    if not parts:
        return torch.zeros(sims[0].shape[0], device=sims[0].device)
    terms = torch.cat([kappa * sim + math.log(w / sim.shape[-1]) for sim, w in parts], dim=-1)
    return (torch.logsumexp(terms, dim=-1) - math.log(sum(w for _, w in parts))) / kappa


def hire_potential(x, pos_off, pos_on, neg, *, kappa_pos, contrast_weight, kappa_neg, pos_online_weight):
    """Phi(s) = L^{kappa+}_{B+}(s) - lambda L^{kappa-}_{B-}(s) (Eq. 5), the exact expectation: x [N, F] and
    the buffers' features [M, F] (flatten_features) -> [N] float32. B+ = (1 - rho) B+_off + rho B+_on; an
    empty (or None) B- adds 0. kappa- = lambda kappa+ is the paper's default (RewardRecipe.DEFAULTS)."""
    sims = [similarity(x, pos_off), similarity(x, pos_on)]
    phi = mixture_log_mean_exp(sims, [1.0 - pos_online_weight, pos_online_weight], kappa_pos)
    if neg is not None and neg.shape[0] > 0 and contrast_weight != 0:
        phi = phi - contrast_weight * log_mean_exp(similarity(x, neg), kappa_neg)
    return phi


def sampled_hire_potential(
    x, pos_off, pos_on, neg, ref_samples, num_cameras, kappa_pos, contrast_weight, pos_online_weight, rng
):
    """The HiRE release's sampled Phi (`--ref-samples K`, for comparison): x [N, F] -> [N], noisy.
    Unlike Eq. 5: K references drawn per buffer at every call (with replacement, the same for the batch;
    for B+ round(rho K) of them from B+_on once it has rows), kappa+ for both buffers, no -log K, and the
    log-sum-exp taken per camera, the cameras' potentials averaged."""

    def draw(buf, count):
        return buf[torch.randint(buf.shape[0], (count,), generator=rng).to(buf.device)]

    def lse(refs):  # [N, C]: per camera, (1/kappa+) log sum_k exp(kappa+ sim_c(s, g_k))
        xc, rc = (t.reshape(t.shape[0], num_cameras, -1).to(x.device, torch.float32) for t in (x, refs))
        sim = torch.einsum("ncf,kcf->nck", xc, rc) * num_cameras  # a slice's products sum to sim_c / C
        return torch.logsumexp(kappa_pos * sim, dim=-1) / kappa_pos

    n_on = round(pos_online_weight * ref_samples) if pos_on.shape[0] > 0 else 0
    parts = [draw(pos_on, n_on)] if n_on else []
    if pos_off.shape[0] > 0:
        parts.append(draw(pos_off, ref_samples - n_on))
    elif pos_on.shape[0] > 0 and n_on < ref_samples:
        parts.append(draw(pos_on, ref_samples - n_on))
    phi = lse(torch.cat(parts)) if parts else torch.zeros(x.shape[0], num_cameras, device=x.device)
    if neg is not None and neg.shape[0] > 0 and contrast_weight != 0:
        phi = phi - contrast_weight * lse(draw(neg, ref_samples))
    return phi.mean(dim=1)


class HirePotential:
    """Phi for `--reward-mode` over pos_buffer / neg_buffer: x [N, F] -> [N] float32. hire / no-pbrs: Eq. 5;
    positive-only: no B- term (App. "Buffer Design"); raw-similarity: sim(s, g*), `goal` [F] the first demo's
    last frame (App. "Reward Composition"); ref_samples > 0: the release's sampled variant."""

    def __init__(self, pos_buffer, neg_buffer, *, reward_mode, ref_samples, num_cameras, goal, seed, **eq5):
        self.pos_buffer, self.neg_buffer, self.eq5 = pos_buffer, neg_buffer, eq5  # hire_potential's kwargs
        self.reward_mode, self.ref_samples = reward_mode, ref_samples
        self.num_cameras, self.goal = num_cameras, goal
        self.generator = torch.Generator().manual_seed(seed)  # only the sampled variant draws

    def __call__(self, x):
        if self.reward_mode == "raw-similarity":  # Phi_raw(s) = sim(s, g*), Sec. 5.4
            return similarity(x, self.goal.reshape(1, -1))[:, 0]
        neg = None if self.reward_mode == "positive-only" else self.neg_buffer.features()
        refs = (x, self.pos_buffer.offline, self.pos_buffer.online.features(), neg)
        if self.ref_samples == 0:
            return hire_potential(*refs, **self.eq5)
        kw = {k: v for k, v in self.eq5.items() if k != "kappa_neg"}  # the release: kappa+ for both buffers
        return sampled_hire_potential(*refs, self.ref_samples, self.num_cameras, **kw, rng=self.generator)

    def state_dict(self):
        pos, neg = self.pos_buffer.state_dict(), self.neg_buffer.state_dict()
        return {"pos": pos, "neg": neg, "rng": self.generator.get_state()}

    def load_state_dict(self, state):
        self.pos_buffer.load_state_dict(state["pos"])
        self.neg_buffer.load_state_dict(state["neg"])
        self.generator.set_state(state["rng"])


class FeatureFIFO:
    """B+_on or B- (paper Sec. 4.2): a preallocated FIFO of at most `capacity` feature rows [capacity, dim]
    (the store's dtype, feature_dtype); the oldest rows are overwritten first. features(): [size, dim] in
    storage order (a view; Phi does not depend on the order); ordered(): oldest first (a copy)."""

    def __init__(self, capacity, dim, device="cpu", dtype=torch.bfloat16):
        assert capacity > 0
        self.capacity, self.dim = capacity, dim
        self.data = torch.zeros(capacity, dim, dtype=dtype, device=device)
        self.next = self.size = self.total_added = 0  # next: the slot of the next write

    def __len__(self):
        return self.size

    def add(self, feats):
        """Append rows feats [n, dim], oldest first (of a batch over capacity only its newest rows stay)."""
        feats = feats.reshape(-1, self.dim)
        self.total_added += feats.shape[0]
        feats = feats[-self.capacity :]
        idx = (self.next + torch.arange(len(feats))) % self.capacity
        self.data[idx.to(self.data.device)] = feats.to(self.data.device, self.data.dtype)
        self.next = (self.next + len(feats)) % self.capacity
        self.size = min(self.size + len(feats), self.capacity)

    def features(self):
        return self.data[: self.size]

    def ordered(self):
        return torch.cat((self.data[self.next : self.size], self.data[: self.next]))

    def state_dict(self):
        return {"capacity": self.capacity, "features": self.ordered().cpu(), "total_added": self.total_added}

    def load_state_dict(self, state):
        assert state["capacity"] == self.capacity, (state["capacity"], self.capacity)
        self.next = self.size = 0  # rows past size are never read
        self.add(state["features"])
        self.total_added = state["total_added"]


def offline_frame_indices(demo_lengths, stride=5, max_refs=4096):
    """(demo, frame) pairs of B+_off: every `stride`-th frame of each demo, first and last included; above
    `max_refs` (0: no cap) evenly spaced over the list, so every demo and phase keeps its share."""
    pairs = [(d, t) for d, n in enumerate(demo_lengths) if n for t in sorted({*range(0, n, stride), n - 1})]
    if max_refs and len(pairs) > max_refs:
        pairs = [pairs[i] for i in np.round(np.linspace(0, len(pairs) - 1, max_refs)).astype(int)]
    return pairs


class PositiveBuffer:
    """B+ = B+_off (fixed demo references [M_off, F], the store's dtype) + B+_on (a FIFO of online successes).
    Only B+_on is saved (B+_off is re-encoded or read from the feature cache; its size is checked)."""

    def __init__(self, offline, online_capacity=128):
        self.offline = offline
        self.online = FeatureFIFO(online_capacity, offline.shape[1], offline.device, offline.dtype)
        self.add_online = self.online.add

    def __len__(self):
        return self.offline.shape[0] + len(self.online)

    def state_dict(self):
        return {"offline_count": self.offline.shape[0], "online": self.online.state_dict()}

    def load_state_dict(self, state):
        same = state["offline_count"] == self.offline.shape[0]
        assert same, "offline references differ from the checkpoint's"
        self.online.load_state_dict(state["online"])


def encode_states(encoder, rgb, batch_size=64, amp_bf16=False, dtype=torch.bfloat16):
    """Camera frames [B, C, H, W, 3] uint8 -> state features [B, C*P*D] in `dtype` (flatten_features): one
    encoder for all cameras, all frames batched together, or one per camera (base_resnet's `per_camera`)."""
    rgb, per_camera = torch.as_tensor(rgb), getattr(encoder, "per_camera", None)
    jobs = list(zip(per_camera, rgb.unbind(1))) if per_camera else [(encoder, rgb.flatten(0, 1))]
    tokens = [torch.cat([e.encode(b, amp_bf16) for b in frames.split(batch_size)]) for e, frames in jobs]
    tokens = torch.stack(tokens, dim=1) if per_camera else tokens[0].unflatten(0, rgb.shape[:2])
    return flatten_features(tokens, dtype)


# ==== END HIRE POTENTIAL ====


# ==== FROZEN ENCODERS ====
# The frozen patch encoders Phi reads (paper Sec. 5: DINOv2 by default, SigLIP), transformers models loaded
# from the Hugging Face cache; nothing here is trained. Carried byte-identically by real_yam.py (DESIGN §4).
IMAGENET_MEAN, IMAGENET_STD, HALF = (0.485, 0.456, 0.406), (0.229, 0.224, 0.225), (0.5, 0.5, 0.5)
VIT_S14 = dict(hidden_size=384, num_hidden_layers=12, num_attention_heads=6, patch_size=14, image_size=518)
VIT_B16 = dict(hidden_size=768, intermediate_size=3072, num_hidden_layers=12, num_attention_heads=12)
HUB_ENCODERS = {  # --encoder: (Hugging Face model, transformers class, architecture: checked on load)
    "dinov2_vits14": ("facebook/dinov2-small", "Dinov2Model", VIT_S14),
    "siglip_vitb16": ("google/siglip-base-patch16-224", "SiglipVisionModel", dict(VIT_B16, patch_size=16)),
    "siglip2_vitb16": ("google/siglip2-base-patch16-224", "SiglipVisionModel", dict(VIT_B16, patch_size=16)),
}


class FrozenPatchEncoder(nn.Module):
    """uint8 camera frames [B, H, W, 3] -> patch tokens [B, P, D]. Subclasses pass the normaliser, set
    image_size, patch_size, embed_dim and implement forward([B, 3, S, S] normalised float) -> [B, P, D]."""

    weights_source = "unset"  # recorded in the run's config: never silently random

    @property
    def num_patches(self):
        return (-(-self.image_size // self.patch_size)) ** 2  # rounded up, as base_resnet's trunk

    def __init__(self, mean, std, resize_mode):
        """Mean, std (buffers: they follow the device) and how frames reach image_size (a mode, or "crop")."""
        super().__init__()
        self.resize_mode = resize_mode
        self.register_buffer("pixel_mean", torch.tensor(mean).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("pixel_std", torch.tensor(std).view(1, 3, 1, 1), persistent=False)

    def preprocess(self, images):
        """[B, H, W, 3] uint8 -> [B, 3, S, S] float32 normalised. The paper resizes the whole frame to 224 px
        (App. "HiRE reward"), antialiased for downsampling (tool_hang's 240 px frames)."""
        images = torch.as_tensor(images)
        assert images.dtype == torch.uint8 and images.ndim == 4 and images.shape[-1] == 3, images.shape
        x, s = images.permute(0, 3, 1, 2).float().div_(255.0), self.image_size
        if self.resize_mode == "crop":
            oy, ox = (int(round((n - s) / 2)) for n in x.shape[-2:])
            x = x[..., oy : oy + s, ox : ox + s]
        elif x.shape[-2:] != (s, s):  # clamped: bicubic overshoots, a resized uint8 image cannot
            x = F.interpolate(x, size=(s, s), mode=self.resize_mode, antialias=True).clamp_(0.0, 1.0)
        return (x - self.pixel_mean) / self.pixel_std

    @torch.inference_mode()
    def encode(self, images, amp_bf16=False):
        """[B, H, W, 3] uint8 -> [B, P, D] float32 (`amp_bf16`: bf16 autocast, cosine >= 0.99999)."""
        device = self.pixel_mean.device
        x = self.preprocess(torch.as_tensor(images).to(device))
        with torch.autocast(device_type=device.type, dtype=torch.bfloat16, enabled=amp_bf16):
            return self(x).float()


def interpolate_pos_embed(pos_embed, h0, w0, offset=0.1):
    """DINOv2's own resize of its position table, [1, 1 + M*M, D] -> [1, 1 + h0*w0, D] (CLS kept): bicubic
    by the scale factor (h0 + 0.1) / M, no antialias, in float32; transformers' `size=` resize differs by
    up to ~6e-2 in the features. The table itself when the grid is already M x M."""
    m = math.isqrt(pos_embed.shape[1] - 1)
    if (h0, w0) == (m, m):
        return pos_embed
    grid = pos_embed[:, 1:].float().reshape(1, m, m, -1).permute(0, 3, 1, 2)
    grid = F.interpolate(grid, scale_factor=((h0 + offset) / m, (w0 + offset) / m), mode="bicubic")
    return torch.cat((pos_embed[:, :1].float(), grid.flatten(2).transpose(1, 2)), 1).to(pos_embed.dtype)


class HubPatchEncoder(FrozenPatchEncoder):
    """A transformers vision tower at 224 px: DINOv2's patch tokens after its final norm (CLS dropped,
    [B, 256, 384]), SigLIP's after post_layernorm ([B, 196, 768]), each with its processor's normalisation.
    DINOv2's 518 px position table is resized once here (interpolate_pos_embed), not by transformers at
    every call: the tokens then equal the official model's (tests/encoder_reference.py)."""

    def __init__(self, model, weights_source, image_size=224):
        dino = model.config.model_type == "dinov2"
        super().__init__(*((IMAGENET_MEAN, IMAGENET_STD, "bilinear") if dino else (HALF, HALF, "bicubic")))
        config, self.model, self.weights_source, self.has_cls = model.config, model, weights_source, dino
        self.image_size, self.patch_size, self.embed_dim = image_size, config.patch_size, config.hidden_size
        if self.has_cls:
            emb, grid = model.embeddings, image_size // self.patch_size
            table = interpolate_pos_embed(emb.position_embeddings.detach(), grid, grid)
            emb.position_embeddings = nn.Parameter(table, requires_grad=False)

    def forward(self, x):
        return self.model(pixel_values=x).last_hidden_state[:, int(self.has_cls) :]  # DINOv2's CLS dropped


class PixelPatches(FrozenPatchEncoder):
    """`--encoder pixel_patches`, the weight-free offline stand-in (not the paper's encoder, no semantics):
    DINOv2's 14 x 14 patch layout, each patch's 588 RGB values in [0, 1] (channel-major) minus their mean,
    so a cosine is a correlation (blind to brightness; a uniform patch is a zero token)."""

    weights_source = "none (pixel patches)"

    def __init__(self, image_size=224, patch_size=14):
        super().__init__((0.0, 0.0, 0.0), (1.0, 1.0, 1.0), "bilinear")
        self.image_size, self.patch_size, self.embed_dim = image_size, patch_size, 3 * patch_size**2

    def forward(self, x):
        patches = F.unfold(x, kernel_size=self.patch_size, stride=self.patch_size).transpose(1, 2)
        return patches - patches.mean(dim=-1, keepdim=True)


class BaseResNetPatches(FrozenPatchEncoder):
    """One camera's trunk of the frozen base policy (`--encoder base_resnet`, an offline stand-in that knows
    the task's geometry, not the paper's encoder): its evaluation crop, [-1, 1], its ResNet trunk; each
    cell of the feature map that its spatial softmax reads is a token: [B, h*w, C]."""

    def __init__(self, policy, camera_index):
        super().__init__(HALF, HALF, "crop")
        camera = policy.encoders[camera_index]
        self.trunk, self.image_size, self.patch_size = camera.backbone, camera.crop, 32  # five halvings
        self.embed_dim = camera.spatial_softmax.nets.in_channels

    def forward(self, x):
        return self.trunk(x).flatten(2).transpose(1, 2)  # [B, C, h, w] -> [B, h*w, C]


class BasePolicyPatches(nn.Module):
    """`--encoder base_resnet`: every camera's BaseResNetPatches, the base policy's own modules (shared, not
    copied; mode untouched); `weights_source` digests their weights: cached references follow a retraining."""

    def __init__(self, policy):
        super().__init__()
        self.per_camera = nn.ModuleList(BaseResNetPatches(policy, c) for c in range(len(policy.encoders)))
        self.num_patches, self.embed_dim = self.per_camera[0].num_patches, self.per_camera[0].embed_dim
        state = self.per_camera.state_dict().values()  # BatchNorm's statistics too
        weights = b"".join(p.detach().float().cpu().numpy().tobytes() for p in state)
        digest = hashlib.sha256(weights).hexdigest()[:16]
        self.weights_source = f"the base policy's own BC-trained ResNet trunks (weights sha256 {digest})"


class EncoderWeightsError(ValueError):
    """Encoder weights that cannot be used (unreadable, or not this encoder's); the message is one line."""


class EncoderWeightsMissing(EncoderWeightsError):
    """No weights given, none in the Hugging Face cache, no download; the message says what to do."""


class RandomEncoderWeightsWarning(UserWarning):
    """The reward encoder runs with random weights: the potential is NOT the paper's."""


def load_encoder(name="dinov2_vits14", weights=None, download=True, base=None):
    """A frozen reward encoder (eval mode, no gradients; `weights_source` says what was loaded): a
    HUB_ENCODERS model, "pixel_patches" or "base_resnet" (the base policy `base`'s trunks). weights: None
    (the Hugging Face cache, else a download), a model folder, or "random" (smoke tests, with a warning)."""
    if name in ("pixel_patches", "base_resnet"):
        if weights is not None:
            raise EncoderWeightsError(f"--encoder {name} has no weights of its own: drop --encoder-weights")
        return PixelPatches().eval() if name == "pixel_patches" else BasePolicyPatches(base)
    import transformers

    transformers.logging.set_verbosity_error()  # its load reports and progress bars: our one line instead
    transformers.logging.disable_progress_bar()
    model_id, class_name, arch = HUB_ENCODERS[name]
    cls = getattr(transformers, class_name)
    if weights == "random":
        msg = f"RANDOM WEIGHTS for the reward encoder {name}: the HiRE potential is meaningless (smoke test only)"
        warnings.warn(msg, RandomEncoderWeightsWarning, stacklevel=2)
        model = cls(cls.config_class(**arch))
        return HubPatchEncoder(model, "random (NOT pretrained)").eval().requires_grad_(False)
    source = str(Path(weights).expanduser()) if weights is not None else model_id
    try:
        try:  # the cache first: no network round trip when the files are there
            model, info = cls.from_pretrained(source, local_files_only=True, output_loading_info=True)
        except OSError:
            if weights is not None or not download:
                raise
            model, info = cls.from_pretrained(source, output_loading_info=True)
    except (OSError, ValueError) as e:  # offline, not in the cache, unreadable files, another model type
        reason = " ".join(str(e).split())[:300]
        if isinstance(e, ValueError):
            raise EncoderWeightsError(f"{source} does not hold {name}'s weights ({reason[:200]})") from None
        if weights is not None:
            raise EncoderWeightsError(
                f"--encoder-weights {weights}: not a readable {name} model folder ({reason}); give a "
                f"folder written by save_pretrained, or the Hub's snapshot of {model_id}"
            ) from None
        raise EncoderWeightsMissing(
            f"No weights for the reward encoder {name}: {model_id} is not in the Hugging Face cache and "
            f"could not be downloaded ({reason}). On a machine with network access run `huggingface-cli "
            f"download {model_id}` and copy its cache folder here (HF_HOME), or pass --encoder-weights DIR; "
            "--encoder-weights random runs a smoke test with random weights (not the paper's reward)."
        ) from None
    # DINOv2's image_size is its pretraining size; the encoder runs at 224 px either way
    wrong = {k: getattr(model.config, k, None) for k, v in arch.items() if k != "image_size"}
    wrong = {k: v for k, v in wrong.items() if v != arch[k]}
    bad = sorted(map(str, info["missing_keys"])) + sorted(map(str, info["mismatched_keys"]))
    if wrong or bad:
        what = f"architecture {wrong}" if wrong else f"missing or mismatched weights {bad[:3]}"
        raise EncoderWeightsError(f"{source} does not hold {name}'s weights: {what}; the model is {model_id}")
    return HubPatchEncoder(model, source).eval().requires_grad_(False)


# ==== END FROZEN ENCODERS ====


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


# ---------------------------------------------------------------- demonstrations as expert replay
class DatasetError(ValueError):
    """A missing or unusable demo dataset; the one-line message says what to do."""


def load_expert_replay(path, task, base, cameras, image_size):
    """The teleop demos as non-overlapping chunk transitions (each demo's last chunk: reward 1, done) in a
    ChunkReplay of the frozen base encoder's features -> (replay, number of demos)."""
    record = f"record one with `python real_yam.py --mode teleop-record --task {task}`"
    if not Path(path).is_file():
        raise DatasetError(f"no demo dataset at {path}: {record}")
    demos = []
    try:
        with h5py.File(path, "r") as f, torch.no_grad():
            env_name = json.loads(f["data"].attrs.get("env_args", "{}")).get("env_name")
            if env_name != YAM_TASKS[task][0]:
                raise DatasetError(f"{path} holds {env_name} demos, not {YAM_TASKS[task][0]} ({task})")
            for n in sorted(f["data"].keys(), key=lambda n: int(n.split("_")[-1])):
                g = f["data"][n]
                actions = np.array(g["actions"], np.float32)
                starts = np.arange(0, len(actions), CHUNK)
                rgb = np.stack([np.array(g["obs"][f"{c}_image"][starts]) for c in cameras], axis=1)
                if rgb.shape[2] != image_size:
                    raise DatasetError(
                        f"{path} has {rgb.shape[2]} px images, the base policy {image_size} px"
                    )
                proprio = np.concatenate([np.array(g["obs"][k][starts], np.float32) for k in PROPRIO_KEYS], 1)
                if not (np.all(np.abs(actions) <= 1.0) and np.all(np.isfinite(proprio))):  # NaN fails too
                    raise DatasetError(f"{path} {n}: non-finite values or actions outside [-1, 1]")
                s = [base.features(rgb[i : i + 64], proprio[i : i + 64]) for i in range(0, len(rgb), 64)]
                idx = np.minimum(starts[:, None] + np.arange(CHUNK), len(actions) - 1)
                demos.append((torch.cat(s).cpu().numpy(), actions[idx].reshape(len(starts), NOISE_DIM)))
    except DatasetError:
        raise
    except (OSError, KeyError, ValueError, TypeError, IndexError) as e:  # not HDF5, truncated, other layout
        raise DatasetError(
            f"{path} is not a real_yam.py demo dataset ({type(e).__name__}: {e}); {record}"
        ) from None
    if not demos:
        raise DatasetError(f"{path}: no demos")
    replay = ChunkReplay(sum(len(a) for _, a in demos), 1, base.state_dim, 0)
    for s, chunks in demos:
        r = (np.arange(len(chunks)) == len(chunks) - 1).astype(np.float32)
        for k in range(len(chunks)):
            nid = [EXPERT_NOISE_IDS + replay.total]
            replay.add(s[k : k + 1], chunks[k : k + 1], r[k : k + 1], r[k : k + 1] > 0, nid)
    return replay, len(demos)


# ---------------------------------------------------------------- HiRE on labelled episodes
class EpisodeHiRE:
    """HiRE's hindsight editing of labelled episodes (paper Sec. 4, appendix "Real-world"): rewards from Phi
    over the buffers as they were before the episode (never relabelled), r_sparse = 1 on a success's last
    chunk; then a success adds all its chunk-boundary frames to B+, a failure its last K to B-."""

    def __init__(self, args, num_cameras, image_size):
        self.args, self.device = args, resolve_device(args.device)
        self.amp = self.device.type == "cuda"  # bf16 autocast of the encoder on CUDA (as hire_dice_rl.py)
        self.encoder = load_encoder(args.encoder, args.encoder_weights).to(self.device)
        probe = self.encode(np.zeros((1, num_cameras, image_size, image_size, 3), np.uint8))
        empty = torch.zeros(0, probe.shape[1], device=self.device, dtype=probe.dtype)
        self.pos_buffer = PositiveBuffer(empty, args.pos_capacity)  # online successes only
        self.neg_buffer = FeatureFIFO(args.neg_capacity, probe.shape[1], self.device, probe.dtype)
        kw = dict(kappa_pos=args.kappa_pos, contrast_weight=args.contrast_weight, kappa_neg=args.kappa_neg)
        kw |= dict(pos_online_weight=1.0, reward_mode="hire", ref_samples=0, goal=None, seed=args.seed)
        self.potential = HirePotential(self.pos_buffer, self.neg_buffer, num_cameras=num_cameras, **kw)
        self.recent = deque(maxlen=100)  # labels of the last 100 training episodes (1 = success)

    def encode(self, rgb):  # uint8 [N, C, H, W, 3] -> normalised patch features [N, C*P*D]
        return encode_states(self.encoder, torch.as_tensor(rgb), self.args.encoder_batch, self.amp)

    @property
    def w_dense(self):
        return 1.0 - float(np.mean(self.recent)) if self.recent else 1.0

    def edit(self, rgb, success):
        """rgb uint8 [T+1, C, H, W, 3] chunk-boundary frames -> (rewards [T] float32, phi [T+1], w_dense)."""
        x = self.encode(rgb)
        phi, w = self.potential(x).cpu(), self.w_dense
        r_sparse, done = torch.zeros(len(rgb) - 1), torch.zeros(len(rgb) - 1)
        r_sparse[-1], done[-1] = float(success), 1.0  # the episode's end: potential 0 (exact PBRS, Eq. 6)
        c, g = shaping_constants("appendix", self.args.gamma, CHUNK, self.args.n_step)  # DESIGN: real robot
        r = shaped_reward(r_sparse, phi[:-1], phi[1:], done, w * c, g, "hire")
        if success:
            self.pos_buffer.add_online(x)
        else:
            self.neg_buffer.add(x[-self.args.neg_frames_per_failure :])
        self.recent.append(float(success))
        return r.numpy().astype(np.float32), phi.numpy(), w


# ---------------------------------------------------------------- the session
def session_dir(args):
    return Path(args.session or f"sessions/{args.task}")


def base_policy_path(args):
    return args.base_policy or f"checkpoints/{args.task}_diffusion_bc.pt"


def load_base(args):
    _, _, cameras, size = task_settings(args)
    kw = dict(task=args.task, cameras=list(cameras), image_size=size, device=resolve_device(args.device))
    return load_base_policy(base_policy_path(args), **kw)


def make_policy(args, base, learner, noise_seed):
    """The policy on the robot (DICE-RL acting, Sec. 3) -> policy_fn(mode, record, k): obs -> (chunk [8, 7],
    its base chunk) by "random_z" (warm-up: the first candidate), "max_q_min" or "base"; chunk t of episode k
    acts with the noises of id episode_noise_id(k, t), whose ids and K base chunks go to `record`."""

    def policy_fn(mode, record, episode_index):
        def fn(obs):
            with torch.no_grad():
                s = base.features(obs["rgb"][None], obs["proprio"][None])
                nid = torch.tensor([episode_noise_id(episode_index, len(record))], device=s.device)
                z = chunk_noises(noise_seed, nid, args.num_candidates)
                base_a = base_chunks(base, s, z)
                cand = base_a if mode == "base" else candidate_chunks(learner.actor, s, z, base_a)[0]
                pick = 0 if mode != "max_q_min" else int(select_max_q_min(learner.critics, s, cand)[0])
            record.append((int(nid[0]), base_a[0].cpu().numpy()))
            return cand[0, pick].cpu().numpy(), record[-1][1][pick]  # flat: run_episode reshapes them

        return fn

    return policy_fn


class Session:
    """Finetuning state rebuilt from disk: learner, replay, HiRE buffers, RNGs (the resumable part)."""

    def __init__(self, args, base, base_ckpt):
        _, _, self.cameras, self.image_size = task_settings(args)
        self.args, self.base, self.dir = args, base, session_dir(args)
        self.store = EpisodeStore(self.dir / "episodes")
        dataset = args.dataset or base_ckpt["meta"]["dataset"]
        self.expert, self.num_demos = load_expert_replay(dataset, args.task, base, *task_settings(args)[2:])
        self.k_cache = args.num_candidates if args.base_action_cache else 0
        torch.manual_seed(args.seed)
        self.rng, self.gen = np.random.default_rng(args.seed), torch.Generator().manual_seed(args.seed)
        if self.k_cache:  # the demo states' base-action cache, once: pi_b(s, z) for K noises each
            rep, k = self.expert, self.k_cache
            rep.cache_k, rep.base = k, np.zeros((rep.capacity, 1, k, NOISE_DIM), np.float16)
            with torch.no_grad():
                for i in range(0, rep.rows, 64):
                    z = chunk_noises(args.seed, torch.from_numpy(rep.nids[i : i + 64, 0]).to(base.device), k)
                    s = torch.from_numpy(rep.states[i : i + 64, 0]).to(base.device)
                    rep.base[i : i + 64, 0] = base_chunks(base, s, z).cpu().numpy()
        self.learner = Learner(args, base.state_dim)
        self.replay = ChunkReplay(args.buffer_size, 1, base.state_dim, self.k_cache)
        self.hire = EpisodeHiRE(args, len(self.cameras), self.image_size)
        self.policy_fn = make_policy(args, base, self.learner, args.seed)
        self.steps, self.train_episodes = 0, 0
        for ep in self.store.load_all():  # the same order as they were labelled: the same rewards
            if ep["meta"].get("kind") == "train" and ep["label"] in ("success", "failure"):
                self.ingest(ep)
        ckpt = self.dir / "checkpoint.pt"
        if ckpt.is_file():
            state = load_session_checkpoint(ckpt, args.task, self.learner)
            self.steps = state["steps"]
            self.rng.bit_generator.state, _ = state["rng"], self.gen.set_state(state["gen"])
            print(f"resumed {ckpt}: {self.steps} gradient steps, {self.train_episodes} training episodes")

    def ingest(self, ep):
        """A labelled training episode -> HiRE rewards, buffers, replay rows (chunk states from its frames)."""
        rewards, phi, w = self.hire.edit(ep["rgb"], ep["label"] == "success")
        T, dev = len(rewards), self.base.device
        with torch.no_grad():
            s = self.base.features(ep["rgb"], ep["proprio"])  # [T+1, 137]
            nids, cache = ep.get("noise_ids"), ep.get("base_cache")
            if nids is None:  # written before noise ids: its noises are not reproducible, so new ones
                nids = np.array([episode_noise_id(ep["meta"]["index"], t, legacy=True) for t in range(T)])
            if self.k_cache and cache is None:  # ... and their pi_b
                z = chunk_noises(self.args.seed, torch.from_numpy(nids).to(dev), self.k_cache)
                cache = base_chunks(self.base, s[:T], z).cpu().numpy()
        s, a = s.cpu().numpy(), ep["actions"].reshape(T, 1, NOISE_DIM)
        done = np.arange(T) == T - 1  # success or failure: the episode ends here
        for t in range(T):
            extra = (cache[t : t + 1],) if self.k_cache else ()
            self.replay.add(s[t : t + 1], a[t], rewards[t : t + 1], done[t : t + 1], nids[t : t + 1], *extra)
        self.train_episodes += 1
        return rewards, phi, w

    def train_round(self, until, writer):
        """Gradient steps up to `until`, checkpointing every save_every steps and at the end."""
        a, t0, start = self.args, time.time(), self.steps
        while self.steps < until:
            share = expert_share(
                self.steps, a.expert_share_start, a.expert_share_end, a.expert_share_iterations
            )
            batch, online = sample_closed_batch(self.replay, self.expert, share, a, self.rng)
            stats = self.learner.update(batch, online, self.base, self.gen)
            self.steps += 1
            if self.steps % a.log_every == 0 or self.steps == until:
                sps = (self.steps - start) / max(1e-9, time.time() - t0)
                stats = {k: float(v) for k, v in stats.items()}  # tensors until read (a GPU wait)
                losses = " ".join(f"{k.split('/')[-1]} {v:.4f}" for k, v in stats.items())
                print(f"step {self.steps}/{a.train_steps} | {sps:.1f} updates/s | {losses}", flush=True)
                stats |= {"charts/updates_per_second": sps, "charts/expert_share": share}
                for k, v in stats.items():
                    writer.add_scalar(k, v, self.steps)
            if self.steps % a.save_every == 0 or self.steps == until:
                self.save()

    def save(self):
        a = self.args
        meta = dict(task=a.task, args=vars(a), cameras=list(self.cameras), image_size=self.image_size)
        meta |= dict(base_policy=a.base_policy, script=Path(__file__).name)
        state = dict(meta=meta, steps=self.steps, learner=self.learner.state_dict(), gen=self.gen.get_state())
        state |= dict(rng=self.rng.bit_generator.state, train_episodes=self.train_episodes)
        save_atomic(state, self.dir / "checkpoint.pt")


def load_session_checkpoint(path, task, learner):
    """A session's checkpoint.pt into `learner` -> its dict, or a CheckpointError."""
    try:
        state = torch.load(path, map_location="cpu", weights_only=False)
        saved_task, _ = state["meta"]["task"], [state[k] for k in ("learner", "steps", "rng", "gen")]
    except Exception as e:  # unpickling, truncation and missing keys: one message
        raise CheckpointError(
            f"{path} is not a real_yam.py session checkpoint ({type(e).__name__}: {e}); move it away to "
            "start the session's learner afresh"
        ) from None
    if saved_task != task:
        raise CheckpointError(f"{path} belongs to task {saved_task}, not {task}")
    try:
        learner.load_state_dict(state["learner"])
    except (RuntimeError, KeyError) as e:  # size mismatch / missing entries
        first = (str(e).strip().splitlines() or [type(e).__name__])[0]
        raise CheckpointError(
            f"{path} was written with other network settings (--hidden-dim, --num-critics): {first}"
        ) from None
    return state


def episode_noise_id(episode_index, t, legacy=False):
    """Noise id of chunk t of episode k: 2^41 + 2^16 k + t (+ 2^39 for episodes recorded before noise ids);
    apart from the demo ids (2^40 + i)."""
    return (1 << 41) + (legacy << 39) + (episode_index << 16) + t


def sample_closed_batch(online_replay, expert_replay, share, args, rng):
    """`share` of the batch demo chunks (all before any online episode); every window is closed."""
    n_exp = args.batch_size if online_replay.rows == 0 else int(round(share * args.batch_size))
    parts = [expert_replay.sample(n_exp, args.n_step, args.gamma, rng, closed=True)]
    if args.batch_size - n_exp:
        parts.insert(
            0, online_replay.sample(args.batch_size - n_exp, args.n_step, args.gamma, rng, closed=True)
        )
    batch = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    device = resolve_device(args.device)
    return to_torch(batch, device), (torch.arange(args.batch_size) < args.batch_size - n_exp).to(device)


# ---------------------------------------------------------------- modes
def make_robot(args, clock=time):
    """The backend's Robot and the run's limits (the toy arm's default box centred on its home); when episodes
    start at YAM_HOME, its tool centre must lie in the box, or every one would be refused."""
    a, (_, _, cameras, size) = args, task_settings(args)
    labels = a.scripted_labels.split(",") if a.scripted_labels else None
    hw = dict(camera_serials=a.camera_serials, can_channel=a.can_channel)
    robot = make_backend(a.backend, cameras, size, a.seed, a.robot_xml, labels, a.control_hz, clock, **hw)
    try:  # a sim backend may already hold a renderer / i2rt's simulated robot
        lo, hi, home = a.workspace_lo, a.workspace_hi, robot.kinematics.ee_pos(np.array(YAM_HOME))
        if Path(robot.kinematics.xml_path).name.startswith("real_yam_toy_arm"):
            lo, hi = (
                lo or tuple((home - 0.25).round(3).tolist()),
                hi or tuple((home + 0.25).round(3).tolist()),
            )
        box = {k: v for k, v in (("workspace_lo", lo), ("workspace_hi", hi)) if v is not None}
        limits = SafetyLimits(max_joint_step=a.max_joint_step, **box)
        at_home = a.mode != "check" and (a.mode != "teleop-record" or robot.backend != "real")
        if at_home and not in_workspace(home, limits):
            raise ArgumentError(
                f"the start pose's tool centre {np.round(home, 3).tolist()} is outside the workspace box "
                f"{list(limits.workspace_lo)}..{list(limits.workspace_hi)}: widen --workspace-lo / --workspace-hi"
            )
    except BaseException:
        robot.disconnect()
        raise
    return robot, limits


def labelled_episode(robot, limits, policy_fn, mode, store, meta, args, streak):
    """Run one episode, ask for its label, write it to disk before it can enter any buffer -> (episode as
    stored, label); an interrupted one is stored "aborted", never used. `streak` holds the aborted_*
    episodes in a row: the third (a dead camera, a faulty encoder, a NaN policy) stops the session."""
    k = store.next_index
    print(f"episode {k}: place the object at P{meta['position']} (+-10 cm); {mode} policy", flush=True)
    move_to_start(robot, np.array(YAM_HOME), limits, hz=args.control_hz)
    record = []
    ep = run_episode(
        robot, policy_fn(mode, record, k), limits, args.control_hz, task_settings(args)[1] // CHUNK
    )
    n = len(ep["actions"])
    ep["noise_ids"] = np.array([r[0] for r in record[:n]], np.int64)
    if args.base_action_cache:
        ep["base_cache"] = np.stack([r[1] for r in record[:n]]).astype(np.float16)
    label = robot.labeller.label({"index": k, **meta}) if ep["status"] == "ok" and n else "aborted"
    path = store.save(ep, label, dict(meta, policy=mode, status=ep["status"], time=time.time()))
    print(f"  -> {label} ({n} chunks, {len(ep['safety_events'])} safety events) saved {path}", flush=True)
    streak[:] = streak + [path] if ep["status"].startswith("aborted_") else []
    if len(streak) >= 3:
        raise HardwareError(
            f"{len(streak)} episodes in a row ended {ep['status']} (last: {path}): fix the robot or the "
            "policy first (`--mode check` tests the sensors); the session resumes from disk"
        )
    return store.load(path), label  # learn from what is on disk: a restarted session sees the same data


def finetune(args, robot, limits):
    """The paper's schedule: warm-up episodes, then rounds of training and new episodes; resumable."""
    from torch.utils.tensorboard import SummaryWriter

    writer, streak = None, []
    try:  # from here on the robot is disconnected (sim resources freed) whatever happens
        base, base_ckpt = load_base(args)
        sess = Session(args, base, base_ckpt)
        run_name = f"{args.task}__{args.exp_name}__{args.seed}__{int(time.time())}"
        if args.track and importlib.util.find_spec("wandb") is None:
            print("--track: wandb is not installed; logging to TensorBoard only")
        elif args.track:
            import wandb

            wandb.init(
                project=args.wandb_project_name, name=run_name, config=vars(args), sync_tensorboard=True
            )
        writer = SummaryWriter(f"runs/{run_name}")
        table = "\n".join(f"|{k}|{v}|" for k, v in vars(args).items())
        writer.add_text("hyperparameters", f"|param|value|\n|-|-|\n{table}")
        print(
            f"session {sess.dir}: {sess.train_episodes} training episodes, {sess.steps} steps, "
            f"{sess.num_demos} demos, B+ {len(sess.hire.pos_buffer)}, B- {len(sess.hire.neg_buffer)}"
        )
        robot.connect()
        while True:
            k, hire = sess.train_episodes, sess.hire
            if k < args.warmup_episodes + (sess.steps // args.episodes_every) * args.new_episodes:
                mode = "random_z" if k < args.warmup_episodes else "max_q_min"
                meta = dict(kind="train", position=k % args.num_positions + 1, steps=sess.steps)
                ep, label = labelled_episode(
                    robot, limits, sess.policy_fn, mode, sess.store, meta, args, streak
                )
                if label == "abort":
                    print("operator abort: session stopped (every labelled episode is on disk)")
                    break
                if label in ("success", "failure"):
                    r, phi, w = sess.ingest(ep)
                    logs = {"charts/episode_success": float(label == "success"), "hire/w_dense": w}
                    logs |= {"charts/train_success_rate": 1.0 - hire.w_dense, "hire/phi": float(phi.mean())}
                    logs |= {"charts/episodic_return": float(r.sum()), "hire/pos_size": len(hire.pos_buffer)}
                    for tag, v in (logs | {"hire/neg_size": len(hire.neg_buffer)}).items():
                        writer.add_scalar(tag, v, k + 1)
            elif sess.steps < args.train_steps:
                next_round = (sess.steps // args.episodes_every + 1) * args.episodes_every
                sess.train_round(min(args.train_steps, next_round), writer)
            else:
                print(f"done: {sess.steps} steps, {sess.train_episodes} training episodes -> {sess.dir}")
                break
    finally:  # the robot, TensorBoard's thread, W&B's run (its service process)
        wandb = sys.modules.get("wandb")
        finish = [wandb.finish] if getattr(wandb, "run", None) is not None else []
        call_all([robot.disconnect] + ([writer.close] if writer is not None else []) + finish)
    return sess


def evaluate(args, robot, limits):
    """Per-initial-position success table (paper: 5 trials x 6 positions); episodes stored, never trained on."""
    try:  # from here on the robot is disconnected (sim resources freed) whatever happens
        base, _ = load_base(args)
        learner = Learner(args, base.state_dim)
        ckpt = session_dir(args) / "checkpoint.pt"
        if args.eval_policy == "finetuned":  # (validate_args checked that there is one)
            load_session_checkpoint(ckpt, args.task, learner)
        policy_fn = make_policy(args, base, learner, args.seed + 10000)  # its own noises: evaluation episodes
        out = session_dir(args) / f"eval_{args.eval_policy}_{int(time.time())}"
        store, streak = EpisodeStore(out / "episodes"), []
        mode = "max_q_min" if args.eval_policy == "finetuned" else "base"
        table = {p: [] for p in range(1, args.num_positions + 1)}
        robot.connect()
        try:
            for p in table:
                while len(table[p]) < args.eval_trials_per_position:
                    meta = dict(kind="eval", position=p)
                    ep, label = labelled_episode(robot, limits, policy_fn, mode, store, meta, args, streak)
                    if label == "abort":
                        raise KeyboardInterrupt
                    if label in ("success", "failure"):
                        table[p].append(label == "success")
        except KeyboardInterrupt:
            print("evaluation aborted: partial table")
    finally:
        robot.disconnect()
    total = [x for v in table.values() for x in v]
    rate = sum(total) / max(1, len(total))
    rows = "\n".join(f"P{p}  {sum(v)}/{len(v)}" for p, v in table.items())
    print(f"position  successes\n{rows}\ntotal  {sum(total)}/{len(total)}  success rate: {rate:.2f}")
    summary = {"table": table, "rate": rate, "policy": args.eval_policy, "steps_checkpoint": str(ckpt)}
    save_atomic(summary, out / "table.pt")
    return table


def teleop(args, robot, limits, leader=None):
    """Leader-follower demos -> robomimic HDF5 for bc_pretrain.py (fake and sim: a scripted leader)."""
    env_name, horizon, _, _ = task_settings(args)
    if leader is None and robot.backend == "real":
        leader = I2RTLeader(args.leader_channel, robot.clock)
    elif leader is None:  # joint 1 swings +-0.3 rad at 60 % of the step cap, the gripper closes halfway
        print(f"--backend {robot.backend}: a scripted leader stands in for the leader arm (no hardware)")
        period = math.ceil(2 * math.pi * 0.3 / (0.6 * limits.max_joint_step))
        traj = np.tile(np.array(YAM_HOME), (horizon + 1, 1))
        traj[:, 0] += 0.3 * np.sin(2 * math.pi * np.arange(horizon + 1) / period)
        traj[(horizon + 1) // 2 :, 6] = GRIPPER_CLOSED
        leader = FakeLeader(traj, clock=robot.clock)
    dataset, a = args.dataset or f"data/{args.task}.hdf5", args
    try:
        store = EpisodeStore(session_dir(args) / "demos")
        robot.connect()
        leader.connect()
        out = teleop_record(
            robot, leader, limits, a.control_hz, store, a.num_demos, horizon, a.task, dataset, env_name
        )
    finally:
        call_all([leader.disconnect, robot.disconnect])
    print(
        f"{out['kept']} new demos -> {dataset}; next: python bc_pretrain.py --task {args.task} --dataset {dataset}"
    )
    return dataset


# ---------------------------------------------------------------- the command line
LABELS = ("success", "failure", "discard", "abort")
# Episode length cap (control steps; the paper's tasks: 400, 800): a teleop demo's frames stay in memory (at
# 96 px, two cameras: ~1.1 GB), and a chunk's noise id needs t < 2^16 (episode_noise_id).
MAX_HORIZON = 20_000
CHANNEL_CHARS = frozenset("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789_.-")


def _flag(name):
    return "--" + name.replace("_", "-")


def _is_number(v, integer=False):
    return isinstance(v, int if integer else (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _number(lo=-math.inf, hi=math.inf, integer=False, lo_open=False, why=""):
    """(test, message) of a rule: a finite number (an int if `integer`) in [lo, hi] (lo_open: (lo, hi]);
    None passes (an Optional field's default)."""
    bounds = [f"{'>' if lo_open else '>='} {lo}"] * (lo > -math.inf) + [f"<= {hi}"] * (hi < math.inf)
    kind = "an integer" if integer else "a finite number"

    def test(v, a):
        return v is None or (_is_number(v, integer) and (v > lo if lo_open else v >= lo) and v <= hi)

    return test, f"{{flag}} {{v}}: use {kind} {' and '.join(bounds)}{why}"


def _readable(path):
    return path is None or (Path(path).is_file() and os.access(path, os.R_OK))  # as the run opens it (no ~)


# Every field of Args: (fields, test(value, args) -> ok, message: a {flag} {v} {a} template or (v, a) -> str)
RULES = [
    # numpy's Generator needs seed >= 0; evaluation adds 10000; 32 bits are plenty
    (("seed",), *_number(0, 2**32 - 1 - 10000, integer=True)),
    (("exp_name",), lambda v, a: v and "/" not in v and "\0" not in v,
     "{flag} {v!r}: use a non-empty name without '/' (it names a run directory)"),
    (("wandb_project_name",), lambda v, a: v or not a.track,
     "{flag}: empty; name the W&B project (or drop --track)"),
    (("can_channel", "leader_channel"), lambda v, a: 1 <= len(v) <= 15 and set(v) <= CHANNEL_CHARS,
     "{flag} {v!r}: not a network interface name (e.g. can0; `ip link` lists them)"),  # Linux: 1-15 chars
    (("leader_channel",), lambda v, a: not (a.mode == "teleop-record" and a.backend == "real" and v == a.can_channel),
     "{flag} {v}: the follower is on it too (--can-channel)"),
    (("camera_serials",), lambda v, a: v is not None or a.backend != "real",
     f"the real backend needs one RealSense serial per camera {CAMERAS}: --camera-serials BASE WRIST "
     "(`rs-enumerate-devices -s` lists them)"),
    (("camera_serials",), lambda v, a: v is None or (len(v) == 2 and all(s.isascii() and s.isalnum() for s in v)),
     "{flag} {v}: give two serial numbers, base then wrist (`rs-enumerate-devices -s`)"),
    (("camera_serials",), lambda v, a: v is None or v[0] != v[1],
     "{flag} {v}: the base and wrist cameras need different serials"),
    (("robot_xml",), lambda v, a: _readable(v), "{flag} {v}: no such readable file"),
    (("control_hz",), *_number(*CONTROL_HZ_RANGE, why=" Hz (the driver's loop runs at ~250 Hz)")),
    (("horizon",), *_number(CHUNK, MAX_HORIZON, integer=True, why=" control steps (one chunk is 8)")),
    (("image_size",), *_number(16, 480, integer=True, why=" px (the cameras stream 640x480)")),
    (("max_joint_step",), lambda v, a: not 0 < v <= MAX_JOINT_STEP_CAP or v * a.control_hz <= MAX_JOINT_SPEED + 1e-12,
     lambda v, a: f"--max-joint-step {v} at --control-hz {a.control_hz} is {v * a.control_hz:.3g} rad/s, above "
     f"the {MAX_JOINT_SPEED} rad/s cap: use --max-joint-step <= {MAX_JOINT_SPEED / a.control_hz:.4g}"),
    (("scripted_labels",), lambda v, a: v is None or set(v.split(",")) <= set(LABELS),
     lambda v, a: f"--scripted-labels {v!r}: unknown {[x for x in v.split(',') if x not in LABELS]}; use "
     f"{','.join(LABELS)}"),
    (("num_demos", "num_positions", "episodes_every", "eval_trials_per_position", "n_step", "num_critics",
      "num_candidates", "num_target_samples", "batch_size", "actor_every", "lr_period", "hidden_dim",
      "buffer_size", "save_every", "log_every", "pos_capacity", "neg_capacity", "neg_frames_per_failure",
      "encoder_batch"), *_number(1, integer=True)),
    (("warmup_episodes", "train_steps", "new_episodes", "expert_share_iterations", "threads"),
     *_number(0, integer=True)),
    (("lr_warmup",), lambda v, a: _is_number(v, True) and 0 <= v < a.lr_period,
     "{flag} {v}: use an integer >= 0 and < --lr-period {a.lr_period} (warm-up inside each cosine cycle)"),
    (("num_target_samples",), lambda v, a: not a.base_action_cache or v <= a.num_candidates,
     "{flag} {v}: at most --num-candidates {a.num_candidates} (the targets are drawn from the cached candidates)"),
    (("gamma", "expert_share_start", "expert_share_end"), *_number(0.0, 1.0)),
    (("tau", "lr"), *_number(0.0, 1.0, lo_open=True)),
    (("min_lr",), lambda v, a: _is_number(v) and 0 <= v <= a.lr, "{flag} {v}: use a finite number >= 0 and <= --lr {a.lr}"),
    (("weight_decay", "bc_weight", "contrast_weight"), *_number(0.0)),
    (("max_grad_norm", "kappa_pos", "kappa_neg"), *_number(0.0, lo_open=True)),
    (("encoder_weights",), lambda v, a: v is None or a.encoder != "pixel_patches",
     "{flag}: pixel_patches has no weights; drop the flag"),
]  # fmt: skip


def _creatable(flag, path, is_dir):
    """A directory (is_dir) or file that the run will write, probed by making its missing directories and a
    temp file, then removing them (os.access says yes to root everywhere, /proc too)."""
    p = Path(path).absolute()
    if p.exists() and is_dir != p.is_dir():
        raise ArgumentError(f"{flag} {path}: exists and is not a {'directory' if is_dir else 'file'}")
    d = p if is_dir else p.parent
    missing = [q for q in (d, *d.parents) if not q.exists()]
    try:
        for q in reversed(missing):
            q.mkdir()
        tempfile.TemporaryFile(dir=d).close()
    except OSError as e:
        raise ArgumentError(f"{flag} {path}: cannot write there ({e.strerror or e})") from None
    finally:
        for q in missing:  # deepest first; rmdir removes only what is still empty
            with contextlib.suppress(OSError):
                q.rmdir()


def validate_args(args):
    """Every field of Args, before anything is touched; what a mode reads must be readable, writes creatable."""
    a = args
    for fields, test, message in RULES:
        for name in fields:
            if not test(v := getattr(a, name), a):
                raise ArgumentError(
                    message(v, a) if callable(message) else message.format(flag=_flag(name), v=v, a=a)
                )
    # the step and the box; with one corner given, make_robot checks the box it makes with the default
    box = {k: v for k in ("workspace_lo", "workspace_hi") if (v := getattr(a, k)) is not None}
    for k, v in box.items():
        workspace_corner(_flag(k), v)
    SafetyLimits(max_joint_step=a.max_joint_step, **(box if len(box) == 2 else {}))
    try:
        a.device = str(resolve_device(a.device))  # 'auto' / 'cuda' -> 'cuda:N' once, for every mode
    except ValueError as e:
        raise ArgumentError(str(e)) from None
    if a.mode != "check":
        _creatable("--session", session_dir(a), is_dir=True)
    if a.mode == "teleop-record":
        _creatable("--dataset", a.dataset or f"data/{a.task}.hdf5", is_dir=False)
    if a.mode in ("finetune", "evaluate") and not _readable(base_policy_path(a)):
        raise ArgumentError(
            f"no base policy at {base_policy_path(a)}: train one with `python bc_pretrain.py --task {a.task}`"
        )
    if a.mode == "finetune":
        if not _readable(a.dataset):
            record = f"`python real_yam.py --mode teleop-record --task {a.task}`"
            raise ArgumentError(f"--dataset {a.dataset}: no such readable file: record demos with {record}")
        if a.encoder_weights not in (None, "random"):  # read now, as the run will (a transformers folder)
            try:
                load_encoder(a.encoder, a.encoder_weights, download=False)
            except (EncoderWeightsError, ValueError) as e:
                raise ArgumentError(str(e)) from None
        _creatable("runs/ (TensorBoard)", "runs", is_dir=True)
    finetuned = a.mode == "evaluate" and a.eval_policy == "finetuned"
    if finetuned and not _readable(session_dir(a) / "checkpoint.pt"):
        raise ArgumentError(
            f"--session {session_dir(a)}: no finetuned policy: run `python real_yam.py --mode finetune` first"
        )


def parse_args(argv=None):
    """tyro.cli(Args) with tyro's boxed parse errors turned into one line `error: ...` (exit status 2)."""
    captured = io.StringIO()
    try:
        with contextlib.redirect_stderr(captured):
            return tyro.cli(Args, args=argv)
    except SystemExit as e:
        text = captured.getvalue()  # the first section of tyro's box is the message, then help text
        inner = (line.strip().strip("│╰╯").strip() for line in text.splitlines()[1:])
        body = list(itertools.takewhile(lambda x: x and not x.startswith("─"), inner))
        if e.code in (0, None) or not body:  # help, or a layout we do not know: tyro's own output
            sys.stderr.write(text)
            raise
        print(f"error: {' '.join(body)} (`python real_yam.py --help` lists the flags)", file=sys.stderr)
        raise SystemExit(2) from None


def _interrupt(signum, frame):
    raise KeyboardInterrupt(signal.Signals(signum).name)


def check_mode(args, robot, limits):  # read-only; a HardwareError when something is wrong
    try:
        robot.connect()
        report = check(robot, limits)
    finally:
        robot.disconnect()
    if not report["ok"]:
        raise HardwareError("check found problems (the rows marked NO above): fix them before moving the arm")


if __name__ == "__main__":
    # SIGTERM (kill, a job scheduler) and SIGHUP (the SSH session dropping) end the run as Ctrl-C does, so
    # every `finally` runs (the arm ramps to rest, driver and camera threads stop, the terminal is restored)
    for sig in (signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, _interrupt)
    try:
        args = parse_args()
        validate_args(args)
        setup_torch(resolve_device(args.device), args.threads)
        modes = {"check": check_mode, "teleop-record": teleop, "finetune": finetune, "evaluate": evaluate}
        modes[args.mode](args, *make_robot(args))
    except KeyboardInterrupt as e:  # Ctrl-C's has no message; the SIGTERM / SIGHUP handler's names its signal
        print(f"interrupted ({str(e) or 'SIGINT'}): stopped after disconnecting the robot", file=sys.stderr)
        sys.exit(130)
    except (
        ArgumentError,
        SafetyError,
        HardwareError,
        CheckpointError,
        DatasetError,
        EncoderWeightsError,
    ) as e:
        sys.exit(f"error: {e}")  # the script's own errors; anything else is a bug and keeps its traceback
