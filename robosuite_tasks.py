"""MimicGen's three tasks of HiRE (paper Sec. 5.1), re-implemented for robosuite 1.4.1.

The task table (every task id's robosuite class, horizon, cameras, image size and state size) lives in the
scripts' ENV SETUP block (`TASKS`), which imports this module only for a MimicGen task on a machine without
NVlabs MimicGen (`register_task_env`). `lift` and `tool_hang` are robosuite 1.4.1's own `Lift` and `ToolHang`.
`stack_three`, `three_piece_assembly` and `threading` (and their `_d1` variants with wider initial-state
distributions) are MimicGen tasks (Mandlekar et al., CoRL 2023). MimicGen is source-only and
non-commercially licensed, so this file re-implements them from measured facts of MimicGen's classes
(NVlabs/mimicgen @72bd767 with robosuite 1.4.1; no MimicGen code): the same objects box by box (names,
sizes, densities, frictions, robosuite wood textures), the same samplers in the same order (so a seeded
reset places every object where MimicGen's does), the same cameras, success checks, the hook methods that
MimicGen's datasets and tools call (`_check_cubeA_stacked`, `_check_first_piece_is_assembled`,
`_get_partial_task_metrics`, `staged_rewards`, ...) and the same `object-state` observables (39 / 42 /
28-D). A MimicGen dataset of these tasks therefore loads with its stored model files and replays with
MimicGen's success labels. Where NVlabs MimicGen is installed, its own classes are used instead of ours.

No geometry departs from MimicGen's. What users should know about MimicGen's own checks:
- threading succeeds when the needle's *centre* (6 cm behind its tip) is within 0.012 m of the ring centre,
  so the needle has to pass about 6 cm through the ring.
- three_piece_assembly: a seated piece_2 rests 0.099 m above the base centre; the check's window is
  0.08 +- 0.02 m, so it holds with 1 mm to spare.
- Body names are those robosuite derives from the object names: `cubeA_main` (BoxObject) and
  `needle_obj_root`, `tripod_obj_root`, `base_root`, `piece_1_root`, `piece_2_root` (CompositeObject).

The RL scripts' `task_stages(env)` (ENV SETUP) reads a task's sub-goals through those hooks only, so it
works on MimicGen's classes too. Importing this module registers the environments with robosuite (by
class name); it has no other side effects.
"""

import importlib
import numpy as np
from robosuite.environments.base import REGISTERED_ENVS
from robosuite.environments.manipulation.single_arm_env import SingleArmEnv
from robosuite.models.arenas import TableArena
from robosuite.models.objects import BoxObject, CompositeObject
from robosuite.models.tasks import ManipulationTask
from robosuite.utils.mjcf_utils import CustomMaterial
from robosuite.utils.observables import Observable, sensor
from robosuite.utils.placement_samplers import SequentialCompositeSampler, UniformRandomSampler
import robosuite.utils.transform_utils as T


def real_mimicgen_installed():
    """True only for NVlabs MimicGen (PyPI's `mimicgen` is an unrelated package: check DATASET_REGISTRY)."""
    try:
        mimicgen = importlib.import_module("mimicgen")
    except ImportError:
        return False
    return hasattr(mimicgen, "DATASET_REGISTRY")


# Cameras of robosuite's table arena. `agentview_full` is MimicGen's wider view; some tasks exchange the two
# poses (`swap_agentview`), so a policy's "agentview" is the wide view there.
AGENTVIEW = ((0.5, 0.0, 1.35), (0.653, 0.271, 0.271, 0.653))
AGENTVIEW_FULL = (
    (0.753078462147161, 2.062036796036723e-08, 1.5194726087166726),
    (0.6432409286499023, 0.293668270111084, 0.2936684489250183, 0.6432408690452576),
)


def _make_sensor(name, modality, fn):
    """A robosuite sensor called `name` (the observable's key) that returns fn()."""

    @sensor(modality=modality)
    def read(obs_cache):
        return fn()

    read.__name__ = name
    return read


def _relative_pose(pos_a, mat_a, pos_b, mat_b):
    """Pose of frame b in frame a: position (3,) and quaternion (4, xyzw)."""
    return mat_a.T @ (pos_b - pos_a), T.mat2quat(mat_a.T @ mat_b)


class SingleArmEnv_MG(SingleArmEnv):
    """Table-top single-arm base shared by the MimicGen tasks: a 0.8 x 0.8 x 0.05 table at height 0.8.

    Subclasses define `_make_objects()` (returning the objects in model order), `_make_sampler()`,
    `_check_success()` and `_object_sensors()` ({modality: [(observable name, fn() -> array)]}, in order).
    """

    swap_agentview = False  # StackThree_D1 and both ThreePieceAssembly variants exchange the two poses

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
        self.obj_body_id = {
            key: self.sim.model.body_name2id(obj.root_body) for key, obj in self._objects_by_key().items()
        }

    def _objects_by_key(self):
        """Objects under the keys of `obj_body_id` and of the observables (default: the object names)."""
        return {obj.name: obj for obj in self.objects}

    def _reset_internal(self):
        super()._reset_internal()
        if not self.deterministic_reset:
            for obj_pos, obj_quat, obj in self.placement_initializer.sample().values():
                self.sim.data.set_joint_qpos(
                    obj.joints[0], np.concatenate([np.array(obj_pos), np.array(obj_quat)])
                )

    def _setup_observables(self):
        observables = super()._setup_observables()
        if self.use_object_obs:
            # the inactive ones are helpers that MimicGen's tools read on demand (4x4 homogeneous matrices)
            helpers = {
                "world_pose_in_gripper": self._world_in_gripper,
                "eef_control_frame_pose": self._control_frame,
            }
            entries = [
                (m, name, fn, True) for m, sensors in self._object_sensors().items() for name, fn in sensors
            ]
            entries += [("object", name, helpers[name], False) for name in self.inactive_helpers]
            for modality, name, fn, active in entries:
                observables[name] = Observable(
                    name=name,
                    sensor=_make_sensor(name, modality, fn),
                    sampling_rate=self.control_freq,
                    active=active,
                )
        return observables

    inactive_helpers = ()  # which of the two a task registers (as MimicGen's classes do)

    def _gripper_pose(self):
        """The eef pose that the `robot0_eef_pos` / `robot0_eef_quat` observations describe: the grip site's
        position with the hand body's orientation (robosuite reads the quaternion from the hand body, which
        is turned 90 degrees about z from the grip site). The `_to_robot0_eef` observables use this frame."""
        hand = self.sim.model.body_name2id(self.robots[0].robot_model.eef_name)
        return np.array(self._eef_xpos), np.array(self.sim.data.body_xmat[hand]).reshape(3, 3)

    def _world_in_gripper(self):
        pos, mat = self._gripper_pose()
        pose = np.eye(4)
        pose[:3, :3], pose[:3, 3] = mat.T, -mat.T @ pos
        return pose

    def _control_frame(self):
        """The grip site's pose (the frame OSC controls and `object_centric-state` uses)."""
        pose = np.eye(4)
        pose[:3, :3], pose[:3, 3] = self._eef_mat(), self._eef_xpos
        return pose

    def _pose_sensors(self, keys):
        """For each key, (name, fn) of `<key>_pos`, `<key>_quat` (xyzw) and the object's pose in the gripper
        frame of the eef observations (`_gripper_pose`), `<key>_to_robot0_eef_pos` / `_quat`: the 14-D block
        per object of the assembly and threading tasks."""
        sensors = []
        for key in keys:

            def in_eef(what, key=key):
                def fn():
                    return _relative_pose(*self._gripper_pose(), self._obj_pos(key), self._obj_mat(key))[what]

                return fn

            sensors += [
                (f"{key}_pos", lambda key=key: self._obj_pos(key)),
                (f"{key}_quat", lambda key=key: self._obj_quat(key)),
                (f"{key}_to_robot0_eef_pos", in_eef(0)),
                (f"{key}_to_robot0_eef_quat", in_eef(1)),
            ]
        return sensors

    def _eef_mat(self):
        return np.array(self._eef_xmat).reshape(3, 3)

    def _obj_pos(self, key):
        return np.array(self.sim.data.body_xpos[self.obj_body_id[key]])

    def _obj_mat(self, key):
        return np.array(self.sim.data.body_xmat[self.obj_body_id[key]]).reshape(3, 3)

    def _obj_quat(self, key):
        """(x, y, z, w), robosuite's observation convention."""
        return T.convert_quat(np.array(self.sim.data.body_xquat[self.obj_body_id[key]]), to="xyzw")

    def _grasped(self, obj):
        return self._check_grasp(gripper=self.robots[0].gripper, object_geoms=obj)

    def _sampler(self, name, objects, x_range, y_range, rotation, z_offset):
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
    """robosuite wood texture as a cube-mapped material (compiled as `<obj>_<name>` / `<obj>_<name>_mat`)."""
    return CustomMaterial(
        texture=texture,
        tex_name=name,
        mat_name=f"{name}_mat",
        tex_attrib={"type": "cube"},
        mat_attrib={"texrepeat": "1 1", "specular": "0.4", "shininess": "0.1"},
    )


def _composite(name, parts, half_size, material, density=100.0):
    """A CompositeObject from parts (part name, geom type, size, centre, quat or None, friction or None).

    Centres are in the object frame, whose origin is the bounding-box centre (half extents `half_size`).
    Every part compiles to a collision geom `<name>_<part>` and a textured visual geom `<name>_<part>_vis`.
    """
    names, types, sizes, centres, quats, frictions = zip(*parts)
    obj = CompositeObject(
        name=name,
        total_size=list(half_size),
        geom_types=list(types),
        geom_sizes=[list(s) for s in sizes],
        geom_locations=[list(c) for c in centres],
        geom_quats=list(quats),
        geom_names=list(names),
        geom_materials=[material.mat_attrib["name"]] * len(parts),
        geom_frictions=list(frictions),
        rgba=[0.5, 0.5, 0.5, 1.0],
        density=density,
        locations_relative_to_center=True,
    )
    obj.append_material(material)
    return obj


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
        return self._sampler("ObjectSampler", self.objects, [-r, r], [-r, r], None, 0.01)

    def _setup_references(self):
        super()._setup_references()
        self.cubeA_body_id, self.cubeB_body_id, self.cubeC_body_id = (
            self.obj_body_id[k] for k in ("cubeA", "cubeB", "cubeC")
        )

    # MimicGen's hooks (its datasets' subtask signals and tools call them)
    def _check_lifted(self, body_id, margin=0.04):
        return bool(self.sim.data.body_xpos[body_id][2] > self.table_offset[2] + margin)

    def _check_cubeA_lifted(self):
        return self._check_lifted(self.cubeA_body_id, margin=0.04)

    def _check_cubeC_lifted(self):
        return self._check_lifted(self.cubeC_body_id, margin=0.08)

    def _check_cubeA_stacked(self):
        """cubeA released, raised by cubeB's height and touching cubeB."""
        return bool(
            not self._grasped(self.cubeA)
            and self._check_cubeA_lifted()
            and self.check_contact(self.cubeA, self.cubeB)
        )

    def _check_cubeC_stacked(self):
        """cubeC released, raised by both cubes' height and touching cubeA."""
        return bool(
            not self._grasped(self.cubeC)
            and self._check_cubeC_lifted()
            and self.check_contact(self.cubeC, self.cubeA)
        )

    def staged_rewards(self):
        """(0, 0, r_stack): the sparse stacking stage only, 1.0 when both cubes are stacked."""
        r_stack = 1.0 if self._check_cubeA_stacked() and self._check_cubeC_stacked() else 0.0
        return 0.0, 0.0, r_stack

    def _check_success(self):  # every env step: the `and` above stops at the first unstacked cube
        return self.staged_rewards()[2] > 0

    def _object_sensors(self):
        """`object-state`, 39-D, in MimicGen's order and sign conventions (note cubeB_to_cubeC = B - C)."""
        p, q = self._obj_pos, self._obj_quat
        eef = lambda: np.array(self._eef_xpos)  # noqa: E731
        return {
            "object": [
                ("cubeA_pos", lambda: p("cubeA")),
                ("cubeA_quat", lambda: q("cubeA")),
                ("cubeB_pos", lambda: p("cubeB")),
                ("cubeB_quat", lambda: q("cubeB")),
                ("gripper_to_cubeA", lambda: p("cubeA") - eef()),
                ("gripper_to_cubeB", lambda: p("cubeB") - eef()),
                ("cubeA_to_cubeB", lambda: p("cubeB") - p("cubeA")),
                ("cubeC_pos", lambda: p("cubeC")),
                ("cubeC_quat", lambda: q("cubeC")),
                ("gripper_to_cubeC", lambda: p("cubeC") - eef()),
                ("cubeA_to_cubeC", lambda: p("cubeC") - p("cubeA")),
                ("cubeB_to_cubeC", lambda: p("cubeB") - p("cubeC")),
            ]
        }


class StackThree_D0(StackThree):
    pass


class StackThree_D1(StackThree_D0):
    xy_range = 0.20
    swap_agentview = True


# ---------------------------------------------------------------- three_piece_assembly
# Box patterns [k][i][j] (k = layer from the bottom, i = x index, j = y index; 1 = a full cube of half edge u).
BASE_PATTERN = [[[1, 1, 1, 1, 1], [1, 0, 0, 0, 1], [1, 0, 0, 0, 1], [1, 0, 0, 0, 1], [1, 1, 1, 1, 1]]]
_FULL3, _BAR3, _SLOT3, _KNOB3 = (
    [[1] * 3] * 3,
    [[0] * 3, [1] * 3, [0] * 3],
    [[1] * 3, [0] * 3, [1] * 3],
    [
        [0] * 3,
        [0, 1, 0],
        [0] * 3,
    ],
)
PIECE_1_PATTERN = [_FULL3, _BAR3, _BAR3]  # a plate carrying a bar along y, two cells high
PIECE_2_PATTERN = [_SLOT3, _SLOT3, _FULL3, _KNOB3]  # a slot along y two cells high, a full layer, a knob
BASE_SIZE, PIECE_1_SIZE, PIECE_2_SIZE = 0.019, 0.017, 0.02  # half edge u of each object's cubes


def _pattern_object(name, u, pattern, density):
    """Cubes of half edge u on a grid of pitch 2u; part `<k>_<i>_<j>`, ordered by k, then i, then j."""
    n_z, n_x, n_y = len(pattern), len(pattern[0]), len(pattern[0][0])
    half = np.array([n_x, n_y, n_z]) * u
    parts = [
        (f"{k}_{i}_{j}", "box", (u, u, u), tuple(2 * u * np.array([i, j, k]) - half + u), None, None)
        for k in range(n_z)
        for i in range(n_x)
        for j in range(n_y)
        if pattern[k][i][j] > 0
    ]
    return _composite(name, parts, half, _wood("WoodRed", "redwood"), density)


class ThreePieceAssembly(SingleArmEnv_MG):
    """Put piece_1 into the base's square hole, then piece_2 over piece_1's bar, resting on the base.

    base: a one-cell-high square frame (5 x 5 cells of 0.038 m) around a 0.114 m hole. piece_1: a 0.102 m
    plate carrying a 0.034 m bar along its y axis; it rests on the table inside the hole. piece_2: a 0.12 m
    block with a 0.04 x 0.08 m slot along its y axis under a full layer and a one-cell knob on top; seated
    it straddles the bar and rests on the base (0.099 m above the base's centre).
    """

    swap_agentview = True
    inactive_helpers = ("world_pose_in_gripper", "eef_control_frame_pose")
    base_range = 0.0  # D0: the base at the table centre
    base_size, piece_1_size, piece_2_size = BASE_SIZE, PIECE_1_SIZE, PIECE_2_SIZE

    def _make_objects(self):
        self.base = _pattern_object("base", BASE_SIZE, BASE_PATTERN, density=10000.0)
        self.piece_1 = _pattern_object("piece_1", PIECE_1_SIZE, PIECE_1_PATTERN, density=100.0)
        self.piece_2 = _pattern_object("piece_2", PIECE_2_SIZE, PIECE_2_PATTERN, density=100.0)
        return [self.base, self.piece_1, self.piece_2]

    def _make_sampler(self):
        r, piece_range, yaw = self.base_range, (-0.22, 0.22), (1.5708, 1.5708)
        sampler = SequentialCompositeSampler(name="ObjectSampler")
        sampler.append_sampler(self._sampler("BaseSampler", [self.base], (-r, r), (-r, r), (0.0, 0.0), 0.001))
        sampler.append_sampler(
            self._sampler("Piece1Sampler", [self.piece_1], piece_range, piece_range, yaw, 0.001)
        )
        sampler.append_sampler(
            self._sampler("Piece2Sampler", [self.piece_2], piece_range, piece_range, yaw, 0.001)
        )
        return sampler

    # MimicGen's hooks and success check
    def _check_first_piece_is_assembled(self, xy_thresh=0.02):
        """piece_1 centred on the base (in xy) and released."""
        d_xy = np.linalg.norm(self._obj_pos("piece_1")[:2] - self._obj_pos("base")[:2])
        return bool(d_xy < xy_thresh and not self._grasped(self.piece_1))

    def _check_second_piece_is_assembled(self, xy_thresh=0.02, z_thresh=0.02):
        """piece_1 assembled, piece_2 centred on piece_1 at its seat height (4 cells of piece_2 above the
        base's centre, within z_thresh) and released."""
        base, p1, p2 = self._obj_pos("base"), self._obj_pos("piece_1"), self._obj_pos("piece_2")
        return bool(
            self._check_first_piece_is_assembled(xy_thresh=xy_thresh)
            and np.linalg.norm(p1[:2] - p2[:2]) < xy_thresh
            and abs(p2[2] - (base[2] + 4 * self.piece_2_size)) < z_thresh
            and not self._grasped(self.piece_2)
        )

    def _get_partial_task_metrics(self):
        return {
            "first_piece_assembled": self._check_first_piece_is_assembled(),
            "task": self._check_second_piece_is_assembled(),
        }

    def _check_success(self):
        return self._get_partial_task_metrics()["task"]

    def _object_sensors(self):
        """`object-state` (42-D: pose and pose in the eef frame of base, piece_1, piece_2) and
        `object_centric-state` (35-D: the eef in each object's frame, piece_1 in the base's, piece_2 in
        piece_1's)."""

        def pose(key):  # "robot0_eef" is the grip site
            if key == "robot0_eef":
                return np.array(self._eef_xpos), self._eef_mat()
            return self._obj_pos(key), self._obj_mat(key)

        def rel(a, b, what):  # pose of b in the frame of a
            return f"{b}_{('pos', 'quat')[what]}_rel_{a}", lambda: _relative_pose(*pose(a), *pose(b))[what]

        pairs = [("base", "robot0_eef"), ("piece_1", "robot0_eef"), ("piece_2", "robot0_eef")]
        pairs += [("base", "piece_1"), ("piece_1", "piece_2")]
        centric = [rel(a, b, what) for a, b in pairs for what in (0, 1)]
        return {"object": self._pose_sensors(("base", "piece_1", "piece_2")), "object_centric": centric}


class ThreePieceAssembly_D0(ThreePieceAssembly):
    pass


class ThreePieceAssembly_D1(ThreePieceAssembly_D0):
    base_range = 0.22


# ---------------------------------------------------------------- threading
_RING_Y = (-0.010, -0.006, -0.002, 0.002, 0.006, 0.010)
_RING_Z = (0.078, 0.082, 0.086, 0.090, 0.094, 0.098)
# the border of the 6 x 6 grid in the tripod's y-z plane, z layer by z layer, y ascending
RING_CENTRES = [
    (0.0, y, z) for z in _RING_Z for y in _RING_Y if z in (_RING_Z[0], _RING_Z[-1]) or abs(y) == 0.010
]
RING_SIZE = (0.005, 0.012, 0.012)  # (thickness, success radius, success radius) of the ring


def _needle_object():
    """A 0.12 m needle pointing along body -y (tip at y = -0.08) with a 0.04 m cubic handle at its back."""
    parts = [
        ("needle", "box", (0.005, 0.06, 0.005), (0.0, -0.02, 0.0), None, (0.3, 5e-3, 1e-4)),
        ("handle", "box", (0.02, 0.02, 0.02), (0.0, 0.06, 0.0), None, None),
    ]
    return _composite("needle_obj", parts, (0.02, 0.08, 0.02), _wood("WoodDark", "darkwood"))


def _tripod_object():
    """Three tilted capsule legs, a plate and a column carrying a square ring whose axis is body +x.

    The ring is 20 boxes around a 0.016 x 0.016 m opening centred 0.088 m above the body origin.
    """
    ring_friction = (0.3, 5e-3, 1e-4)
    parts = [
        (f"ring_{n}", "box", (0.005, 0.002, 0.002), c, None, ring_friction)
        for n, c in enumerate(RING_CENTRES)
    ]
    legs = [
        ((-0.04, -0.04, -0.06), (0.965926, -0.183013, 0.183013, 0.0)),
        ((-0.04, 0.04, -0.06), (0.965926, 0.183013, 0.183013, 0.0)),
        ((0.04, 0.0, -0.06), (0.965926, 0.0, -0.258819, 0.0)),
    ]
    parts += [(f"tripod_{n}", "capsule", (0.01, 0.03), c, q, None) for n, (c, q) in enumerate(legs)]
    parts += [
        ("post_0", "box", (0.05, 0.05, 0.005), (0.0, 0.0, -0.015), None, None),
        ("post_1", "box", (0.005, 0.005, 0.043), (0.0, 0.0, 0.033), None, None),
    ]
    tripod = _composite("tripod_obj", parts, (0.05, 0.05, 0.1), _wood("WoodLight", "lightwood"))
    tripod.num_ring_geoms, tripod.ring_size = len(RING_CENTRES), RING_SIZE
    return tripod


class Threading(SingleArmEnv_MG):
    """Pick the needle and push it through the tripod's ring until the needle's centre is in the ring."""

    inactive_helpers = ("world_pose_in_gripper",)
    # (x range, y range, yaw range, z offset) of the two samplers; the needle is placed first
    needle_place = ((-0.2, -0.05), (0.15, 0.25), (-2 * np.pi / 3, -np.pi / 3), 0.0)
    tripod_place = ((0.0, 0.0), (-0.15, -0.15), (np.pi / 2, np.pi / 2), 0.001)

    def _make_objects(self):
        self.needle, self.tripod = _needle_object(), _tripod_object()
        return [self.needle, self.tripod]

    def _objects_by_key(self):
        return {"needle": self.needle, "tripod": self.tripod}

    def _make_sampler(self):
        sampler = SequentialCompositeSampler(name="ObjectSampler")
        sampler.append_sampler(self._sampler("NeedleSampler", [self.needle], *self.needle_place))
        sampler.append_sampler(self._sampler("TripodSampler", [self.tripod], *self.tripod_place))
        return sampler

    def _setup_references(self):
        super()._setup_references()
        self.needle_geom_id = self.sim.model.geom_name2id("needle_obj_needle")
        self.ring_geom_ids = [
            self.sim.model.geom_name2id(f"tripod_obj_ring_{n}") for n in range(len(RING_CENTRES))
        ]

    def _check_success(self):
        """The needle's centre (not its tip, 6 cm ahead) within ring_size[1] of the ring's centre."""
        needle = self.sim.data.geom_xpos[self.needle_geom_id]
        ring = self.sim.data.geom_xpos[self.ring_geom_ids].mean(axis=0)
        return bool(np.linalg.norm(needle - ring) < self.tripod.ring_size[1])

    def _object_sensors(self):
        """`object-state`, 28-D: pose and pose in the eef frame of the needle, then of the tripod."""
        return {"object": self._pose_sensors(("needle", "tripod"))}


class Threading_D0(Threading):
    pass


class Threading_D1(Threading_D0):
    needle_place = ((-0.2, 0.05), (0.15, 0.25), (-7 * np.pi / 6, np.pi / 6), 0.0)
    tripod_place = ((-0.1, 0.15), (-0.2, -0.1), (np.pi / 6, 5 * np.pi / 6), 0.001)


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
