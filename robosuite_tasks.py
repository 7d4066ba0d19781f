"""The five simulated tasks of HiRE (paper Sec. 5.1): one registry, plus MimicGen's tasks re-implemented.

`TASKS` maps every task id to its robosuite environment, horizon, cameras, default policy image size and
flattened simulator-state size. `lift` and `tool_hang` are robosuite 1.4.1's own `Lift` and `ToolHang`.
`stack_three`, `three_piece_assembly` and `threading` (and their `_d1` variants with wider initial-state
distributions) are MimicGen tasks (Mandlekar et al., CoRL 2023). MimicGen is source-only and
non-commercially licensed, so this file re-implements them from a written description of
the tasks (facts only, no MimicGen code), keeping MimicGen's class, object and body names and its state layout so that
MimicGen datasets load. When the real MimicGen is installed its classes are used instead of ours.

Departures from MimicGen that a user replaying MimicGen data should know (geometry we could not read):
- three_piece_assembly: base = 5x5 cells of 0.019 m with a 3x3 pocket on top, piece_1 = 3x3x3 cells of
  0.017 m that drops into the pocket, piece_2 = 2x2x2 cells of 0.02 m that sits on piece_1. MimicGen's
  box patterns differ in shape, so its demonstrations replay with the same state layout but not the
  same contacts.
- threading: the ring is 16 boxes on a circle of inner radius 0.012 m (MimicGen: a 6x6 box pattern).
- `agentview_full` pose: our own wider view (same orientation as `agentview`, further and higher).
- Body names are those robosuite derives from the object names: `cubeA_main` (BoxObject) and
  `needle_obj_root`, `tripod_obj_root`, `base_root`, `piece_1_root`, `piece_2_root` (CompositeObject).
- The success checks are the specification's. Two consequences to know: threading's "tip within 0.012 m
  of the ring centre" is met a few mm before the tip enters the ring; in three_piece_assembly a seated
  piece_2 sits 0.071 m above the base centre, inside the check's 0.08 +- 0.02 window but near its edge.

Importing this module registers the environments with robosuite (by class name); it has no other side
effects.
"""

import importlib
from dataclasses import dataclass

import numpy as np
from robosuite.environments.base import REGISTERED_ENVS
from robosuite.environments.manipulation.single_arm_env import SingleArmEnv
from robosuite.models.arenas import TableArena
from robosuite.models.objects import BoxObject, CompositeObject
from robosuite.models.tasks import ManipulationTask
from robosuite.utils.mjcf_utils import CustomMaterial
from robosuite.utils.placement_samplers import SequentialCompositeSampler, UniformRandomSampler


@dataclass(frozen=True)
class TaskSpec:
    env_name: str
    """robosuite environment class name"""
    horizon: int
    """episode length in env steps (paper Table 4)"""
    cameras: tuple[str, ...]
    """cameras the policy and the reward observe (first = base camera)"""
    image_size: int
    """default policy image size (square)"""
    state_dim: int
    """size of `env.sim.get_state().flatten()` = [time, qpos, qvel]"""


_CAMS = ("agentview", "robot0_eye_in_hand")
TASKS = {
    "lift": TaskSpec("Lift", 200, _CAMS, 96, 32),
    "stack_three": TaskSpec("StackThree_D0", 400, _CAMS, 96, 58),
    "stack_three_d1": TaskSpec("StackThree_D1", 400, _CAMS, 96, 58),
    "three_piece_assembly": TaskSpec("ThreePieceAssembly_D0", 500, _CAMS, 96, 58),
    "three_piece_assembly_d1": TaskSpec("ThreePieceAssembly_D1", 500, _CAMS, 96, 58),
    "threading": TaskSpec("Threading_D0", 400, _CAMS, 96, 45),
    "threading_d1": TaskSpec("Threading_D1", 400, _CAMS, 96, 45),
    "tool_hang": TaskSpec("ToolHang", 700, ("sideview", "robot0_eye_in_hand"), 240, 58),
}


# The real-robot tasks of the paper (Sec. 5.3, an I2RT YAM arm; real_yam.py, which keeps the same table):
# no simulator, so bc_pretrain.py trains on their teleoperated demos without rollouts. Cameras: RealSense
# base (top) and wrist views. Horizon in 10 Hz control steps (ours: the paper gives none).
REAL_TASKS = {
    "yam_bottle_pick_place": TaskSpec("YAM_BottlePickPlace", 400, ("base", "wrist"), 96, 0),
    "yam_towers_of_hanoi": TaskSpec("YAM_TowersOfHanoi", 800, ("base", "wrist"), 96, 0),
}


def get_task(task: str) -> TaskSpec:
    """The registry entry of `task` (simulated or real), or a one-line error listing the known ids."""
    if task not in TASKS and task not in REAL_TASKS:
        raise ValueError(f"unknown task {task!r}; choose one of: {', '.join([*TASKS, *REAL_TASKS])}")
    return TASKS.get(task) or REAL_TASKS[task]


def real_mimicgen_installed() -> bool:
    """True only for NVlabs MimicGen (PyPI's `mimicgen` is an unrelated package: check DATASET_REGISTRY)."""
    try:
        mimicgen = importlib.import_module("mimicgen")
    except ImportError:
        return False
    return hasattr(mimicgen, "DATASET_REGISTRY")


# Cameras of robosuite's table arena; `agentview_full` is MimicGen's extra wide view (our own pose).
AGENTVIEW = ((0.5, 0.0, 1.35), (0.653, 0.271, 0.271, 0.653))
AGENTVIEW_FULL = ((0.75, 0.0, 1.6), (0.653, 0.271, 0.271, 0.653))


class SingleArmEnv_MG(SingleArmEnv):
    """Table-top single-arm base shared by the MimicGen tasks: a 0.8 x 0.8 x 0.05 table at height 0.8.

    Subclasses define `_make_objects()` (returning the objects), `_make_sampler()` and `_check_success()`.
    """

    swap_agentview = False  # D1 variants of stack_three and three_piece_assembly swap the two poses

    def __init__(
        self,
        robots,
        env_configuration="default",
        controller_configs=None,
        gripper_types="default",
        initialization_noise="default",
        table_full_size=(0.8, 0.8, 0.05),
        table_friction=(1.0, 5e-3, 1e-4),
        use_camera_obs=True,
        use_object_obs=True,
        reward_scale=1.0,
        reward_shaping=False,
        placement_initializer=None,
        has_renderer=False,
        has_offscreen_renderer=True,
        render_camera="frontview",
        render_collision_mesh=False,
        render_visual_mesh=True,
        render_gpu_device_id=-1,
        control_freq=20,
        horizon=1000,
        ignore_done=False,
        hard_reset=True,
        camera_names="agentview",
        camera_heights=256,
        camera_widths=256,
        camera_depths=False,
        camera_segmentations=None,
        renderer="mujoco",
        renderer_config=None,
    ):
        self.table_full_size = table_full_size
        self.table_friction = table_friction
        self.table_offset = np.array((0, 0, 0.8))
        self.reward_scale = reward_scale
        self.reward_shaping = reward_shaping  # sparse only: HiRE's backbone uses the success reward
        self.use_object_obs = use_object_obs
        self.placement_initializer = placement_initializer
        self._user_sampler = placement_initializer is not None
        super().__init__(
            robots=robots,
            env_configuration=env_configuration,
            controller_configs=controller_configs,
            mount_types="default",
            gripper_types=gripper_types,
            initialization_noise=initialization_noise,
            use_camera_obs=use_camera_obs,
            has_renderer=has_renderer,
            has_offscreen_renderer=has_offscreen_renderer,
            render_camera=render_camera,
            render_collision_mesh=render_collision_mesh,
            render_visual_mesh=render_visual_mesh,
            render_gpu_device_id=render_gpu_device_id,
            control_freq=control_freq,
            horizon=horizon,
            ignore_done=ignore_done,
            hard_reset=hard_reset,
            camera_names=camera_names,
            camera_heights=camera_heights,
            camera_widths=camera_widths,
            camera_depths=camera_depths,
            camera_segmentations=camera_segmentations,
            renderer=renderer,
            renderer_config=renderer_config,
        )

    def reward(self, action=None):
        """Sparse success reward (scaled)."""
        return float(self._check_success()) * self.reward_scale

    def _load_model(self):
        super()._load_model()
        xpos = self.robots[0].robot_model.base_xpos_offset["table"](self.table_full_size[0])
        self.robots[0].robot_model.set_base_xpos(xpos)
        arena = TableArena(
            table_full_size=self.table_full_size,
            table_friction=self.table_friction,
            table_offset=self.table_offset,
        )
        arena.set_origin([0, 0, 0])
        near, full = (AGENTVIEW_FULL, AGENTVIEW) if self.swap_agentview else (AGENTVIEW, AGENTVIEW_FULL)
        arena.set_camera(camera_name="agentview", pos=near[0], quat=near[1])
        arena.set_camera(camera_name="agentview_full", pos=full[0], quat=full[1])
        self.objects = self._make_objects()
        if self._user_sampler:
            self.placement_initializer.reset()
            self.placement_initializer.add_objects(self.objects)
        else:  # a hard reset rebuilds the objects, so rebuild their sampler too
            self.placement_initializer = self._make_sampler()
        self.model = ManipulationTask(
            mujoco_arena=arena,
            mujoco_robots=[robot.robot_model for robot in self.robots],
            mujoco_objects=self.objects,
        )

    def _setup_references(self):
        super()._setup_references()
        self.obj_body_id = {obj.name: self.sim.model.body_name2id(obj.root_body) for obj in self.objects}

    def _reset_internal(self):
        super()._reset_internal()
        if not self.deterministic_reset:
            for obj_pos, obj_quat, obj in self.placement_initializer.sample().values():
                self.sim.data.set_joint_qpos(
                    obj.joints[0], np.concatenate([np.array(obj_pos), np.array(obj_quat)])
                )

    def _obj_pos(self, name):
        return np.array(self.sim.data.body_xpos[self.obj_body_id[name]])

    def _obj_mat(self, name):
        return np.array(self.sim.data.body_xmat[self.obj_body_id[name]]).reshape(3, 3)

    def _grasped(self, obj):
        return self._check_grasp(gripper=self.robots[0].gripper, object_geoms=obj)

    def _sampler(self, name, objects, x_range, y_range, rotation, z_offset=0.01):
        return UniformRandomSampler(
            name=name,
            mujoco_objects=objects,
            x_range=x_range,
            y_range=y_range,
            rotation=rotation,
            rotation_axis="z",
            ensure_object_boundary_in_range=False,
            ensure_valid_placement=True,
            reference_pos=self.table_offset,
            z_offset=z_offset,
        )


def _wood(texture, name):
    return CustomMaterial(
        texture=texture,
        tex_name=name,
        mat_name=f"{name}_mat",
        tex_attrib={"type": "cube"},
        mat_attrib={"texrepeat": "1 1", "specular": "0.4", "shininess": "0.1"},
    )


# ---------------------------------------------------------------- stack_three
class StackThree(SingleArmEnv_MG):
    """Stack cubeA (red, 0.02) on cubeB (green, 0.025), then cubeC (blue, 0.02) on cubeA."""

    xy_range = 0.10

    def _make_objects(self):
        def cube(name, half, rgba, texture):
            return BoxObject(
                name=name, size_min=[half] * 3, size_max=[half] * 3, rgba=rgba, material=_wood(*texture)
            )

        self.cubeA = cube("cubeA", 0.02, [1, 0, 0, 1], ("WoodRed", "redwood"))
        self.cubeB = cube("cubeB", 0.025, [0, 1, 0, 1], ("WoodGreen", "greenwood"))
        self.cubeC = cube("cubeC", 0.02, [0, 0, 1, 1], ("WoodBlue", "bluewood"))
        return [self.cubeA, self.cubeB, self.cubeC]

    def _make_sampler(self):
        r = self.xy_range
        return self._sampler("ObjectSampler", self.objects, [-r, r], [-r, r], rotation=None)

    def _placed(self, cube, support, min_z):
        """cube released, its centre min_z above the table, and touching the cube below it."""
        return bool(
            not self._grasped(cube)
            and self._obj_pos(cube.name)[2] > self.table_offset[2] + min_z
            and self.check_contact(cube, support)
        )

    def _check_success(self):  # every env step: short-circuits on the first placement
        return self._placed(self.cubeA, self.cubeB, 0.04) and self._placed(self.cubeC, self.cubeA, 0.08)

    def stages(self):
        """Sub-goals that hold in the current state, in task order (partial progress of a policy).

        A cube counts as placed when it is released, raised above the table by its support and touching
        the cube below; success is both placements at once.
        """
        grasp_a = self._grasped(self.cubeA)
        return {
            "grasp_A": bool(grasp_a),
            "lift_A": bool(grasp_a and self._obj_pos("cubeA")[2] > self.table_offset[2] + 0.06),
            "A_on_B": self._placed(self.cubeA, self.cubeB, 0.04),
            "grasp_C": bool(self._grasped(self.cubeC)),
            "C_on_A": self._placed(self.cubeC, self.cubeA, 0.08),
        }


class StackThree_D0(StackThree):
    pass


class StackThree_D1(StackThree):
    xy_range = 0.20
    swap_agentview = True


# ---------------------------------------------------------------- three_piece_assembly
def _box_pattern(name, cell, layers, rgba, density, joints="default"):
    """A CompositeObject made of cubic cells: `layers` is a list (bottom first) of 2-D 0/1 grids.

    cell: full edge length of one cell (m). The object's origin is the centre of its bounding box.
    """
    n_z, n_y, n_x = len(layers), len(layers[0]), len(layers[0][0])
    half = np.array([n_x, n_y, n_z]) * cell / 2.0
    types, sizes, locs, names = [], [], [], []
    for k, grid in enumerate(layers):
        for j, row in enumerate(grid):
            for i, filled in enumerate(row):
                if filled:
                    types.append("box")
                    sizes.append([cell / 2.0] * 3)
                    locs.append([i * cell, j * cell, k * cell])
                    names.append(f"g{k}_{j}_{i}")
    return CompositeObject(
        name=name,
        total_size=half.tolist(),
        geom_types=types,
        geom_sizes=sizes,
        geom_locations=locs,
        geom_names=names,
        rgba=rgba,
        density=density,
        joints=joints,
        locations_relative_to_center=False,
    )


BASE_CELL, PIECE_1_CELL, PIECE_2_CELL = 0.019, 0.017, 0.02


class ThreePieceAssembly(SingleArmEnv_MG):
    """Insert piece_1 into the base's pocket, then place piece_2 on piece_1."""

    base_range = 0.0  # D0: base fixed at the table centre

    def _make_objects(self):
        full5 = [[1] * 5 for _ in range(5)]
        ring5 = [[1 if i in (0, 4) or j in (0, 4) else 0 for i in range(5)] for j in range(5)]
        self.base = _box_pattern("base", BASE_CELL, [full5, ring5], [0.5, 0.5, 0.5, 1], density=10000.0)
        full3 = [[1] * 3 for _ in range(3)]
        self.piece_1 = _box_pattern("piece_1", PIECE_1_CELL, [full3] * 3, [0.9, 0.3, 0.2, 1], density=300.0)
        full2 = [[1] * 2 for _ in range(2)]
        self.piece_2 = _box_pattern("piece_2", PIECE_2_CELL, [full2] * 2, [0.2, 0.4, 0.9, 1], density=300.0)
        return [self.base, self.piece_1, self.piece_2]

    def _make_sampler(self):
        sampler = SequentialCompositeSampler(name="ObjectSampler")
        r = self.base_range
        sampler.append_sampler(self._sampler("BaseSampler", [self.base], [-r, r], [-r, r], np.pi / 2, 0.001))
        pieces = [self.piece_1, self.piece_2]
        sampler.append_sampler(self._sampler("PieceSampler", pieces, [-0.22, 0.22], [-0.22, 0.22], np.pi / 2))
        return sampler

    def _check_success(self):
        base, p1, p2 = self._obj_pos("base"), self._obj_pos("piece_1"), self._obj_pos("piece_2")
        p1_ok = np.linalg.norm(p1[:2] - base[:2]) < 0.02 and not self._grasped(self.piece_1)
        p2_ok = (
            np.linalg.norm(p2[:2] - p1[:2]) < 0.02
            and abs(p2[2] - (base[2] + 4 * 0.02)) < 0.02
            and not self._grasped(self.piece_2)
        )
        return bool(p1_ok and p2_ok)


class ThreePieceAssembly_D0(ThreePieceAssembly):
    pass


class ThreePieceAssembly_D1(ThreePieceAssembly):
    base_range = 0.22
    swap_agentview = True


# ---------------------------------------------------------------- threading
NEEDLE_HANDLE_HALF, NEEDLE_HALF = 0.02, (0.005, 0.06, 0.005)
# Needle tip in the needle body frame (origin = bounding-box centre; the needle points along +y).
NEEDLE_TIP = np.array([0.0, NEEDLE_HANDLE_HALF + NEEDLE_HALF[1], 0.0])
RING_RADIUS, RING_HEIGHT = 0.012, 0.10  # inner radius; centre height above the tripod's bottom
# Ring centre in the tripod body frame (origin = bounding-box centre; the ring's axis is body x).
TRIPOD_HALF = np.array([0.06, 0.06, (RING_HEIGHT + RING_RADIUS + 0.008) / 2.0])
RING_CENTER = np.array([0.0, 0.0, RING_HEIGHT - TRIPOD_HALF[2]])


def _needle_object():
    h, (nx, ny, nz) = NEEDLE_HANDLE_HALF, NEEDLE_HALF
    # Bounding box centre sits between the handle's back face and the tip.
    return CompositeObject(
        name="needle_obj",
        total_size=[h, h + ny, h],
        geom_types=["box", "box"],
        geom_sizes=[[h, h, h], [nx, ny, nz]],
        geom_locations=[[0, -ny, 0], [0, h, 0]],
        geom_names=["handle", "needle"],
        geom_rgbas=[[0.9, 0.6, 0.1, 1], [0.7, 0.7, 0.7, 1]],
        geom_frictions=[[0.3, 5e-3, 1e-4]] * 2,
        density=[500.0, 500.0],
        locations_relative_to_center=True,
    )


def _tripod_object():
    """Three capsule legs and a post carrying a vertical ring whose axis is the body x axis."""
    types, sizes, locs, quats, names = [], [], [], [], []
    zb = -TRIPOD_HALF[2]  # bottom of the tripod
    post_top = RING_CENTER[2] - RING_RADIUS - 0.006
    for k, yaw in enumerate(np.deg2rad([90.0, 210.0, 330.0])):
        # leg from the post (at height 0.04) down to the table at radius 0.05
        top, foot = (
            np.array([0, 0, zb + 0.04]),
            np.array([0.05 * np.cos(yaw), 0.05 * np.sin(yaw), zb + 0.006]),
        )
        d = top - foot
        length = np.linalg.norm(d)
        axis = np.cross([0, 0, 1.0], d / length)
        angle = np.arccos(d[2] / length)
        q = np.concatenate([[np.cos(angle / 2)], np.sin(angle / 2) * axis / np.linalg.norm(axis)])
        types.append("capsule"), sizes.append([0.006, length / 2]), locs.append(((top + foot) / 2).tolist())
        quats.append(q.tolist()), names.append(f"leg{k}")
    types.append("box"), sizes.append([0.006, 0.006, (post_top - (zb + 0.006)) / 2])
    locs.append([0, 0, (post_top + zb + 0.006) / 2]), quats.append([1, 0, 0, 0]), names.append("post")
    n_seg, thick = 16, 0.003
    r_mid = RING_RADIUS + thick
    for k in range(n_seg):
        th = 2 * np.pi * k / n_seg
        types.append("box")
        sizes.append([0.004, thick, np.pi * r_mid / n_seg + 0.0005])  # (axial, radial, tangential)
        locs.append([0, r_mid * np.cos(th), RING_CENTER[2] + r_mid * np.sin(th)])
        quats.append([np.cos(th / 2), np.sin(th / 2), 0, 0])  # rotate about the ring axis (x)
        names.append(f"ring{k}")
    return CompositeObject(
        name="tripod_obj",
        total_size=TRIPOD_HALF.tolist(),
        geom_types=types,
        geom_sizes=sizes,
        geom_locations=locs,
        geom_quats=quats,
        geom_names=names,
        rgba=[0.3, 0.3, 0.35, 1],
        density=20000.0,  # heavy: the needle must not push it around
        locations_relative_to_center=True,
    )


class Threading(SingleArmEnv_MG):
    """Pick the needle by its handle and thread its tip through the tripod's ring."""

    needle_x, needle_y, needle_yaw = (-0.2, -0.05), (0.15, 0.25), (-120.0, -60.0)
    tripod_x, tripod_y, tripod_yaw = (0.0, 0.0), (-0.15, -0.15), (90.0, 90.0)

    def _make_objects(self):
        self.needle, self.tripod = _needle_object(), _tripod_object()
        return [self.needle, self.tripod]

    def _make_sampler(self):
        sampler = SequentialCompositeSampler(name="ObjectSampler")
        yaw_t, yaw_n = np.deg2rad(self.tripod_yaw), np.deg2rad(self.needle_yaw)
        tripod = self._sampler(
            "TripodSampler", [self.tripod], self.tripod_x, self.tripod_y, tuple(yaw_t), 0.001
        )
        needle = self._sampler("NeedleSampler", [self.needle], self.needle_x, self.needle_y, tuple(yaw_n))
        sampler.append_sampler(tripod)
        sampler.append_sampler(needle)
        return sampler

    def needle_tip(self):
        return self._obj_pos("needle_obj") + self._obj_mat("needle_obj") @ NEEDLE_TIP

    def ring_center(self):
        return self._obj_pos("tripod_obj") + self._obj_mat("tripod_obj") @ RING_CENTER

    def _check_success(self):
        return bool(np.linalg.norm(self.needle_tip() - self.ring_center()) < RING_RADIUS)


class Threading_D0(Threading):
    pass


class Threading_D1(Threading):
    needle_x, needle_yaw = (-0.2, 0.05), (-210.0, 30.0)
    tripod_x, tripod_y, tripod_yaw = (-0.1, 0.15), (-0.2, -0.1), (30.0, 150.0)


OUR_ENVS = [
    StackThree,
    StackThree_D0,
    StackThree_D1,
    ThreePieceAssembly,
    ThreePieceAssembly_D0,
    ThreePieceAssembly_D1,
    Threading,
    Threading_D0,
    Threading_D1,
]


def _prefer_real_mimicgen():
    """Defining our classes registered them by name; where NVlabs MimicGen is installed, put its back."""
    if not real_mimicgen_installed():
        return
    for module in ("stack", "three_piece_assembly", "threading"):
        mod = importlib.import_module(f"mimicgen.envs.robosuite.{module}")
        for cls in OUR_ENVS:
            if hasattr(mod, cls.__name__):
                REGISTERED_ENVS[cls.__name__] = getattr(mod, cls.__name__)


_prefer_real_mimicgen()
