"""Every task builds, steps, renders its cameras, and its success check separates success from start."""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import robosuite_tasks
from collect_demos import TASKS, DemoEnv, ToolHangExpert, get_task, rot_z, task_stages
from conftest import body_pose, park_gripper, set_free_body

ALL_TASKS = list(TASKS)


def success_state(task, env):
    """Arrange the task's objects into a solved configuration (positions from the task's geometry)."""
    table_z = env.env.table_offset[2]
    if task == "lift":
        set_free_body(env, "cube", np.array([0.0, 0.0, table_z + 0.1]))
    elif task.startswith("stack_three"):
        set_free_body(env, "cubeB", np.array([0.1, 0.1, table_z + 0.025]))
        set_free_body(env, "cubeA", np.array([0.1, 0.1, table_z + 0.05 + 0.0199]))
        set_free_body(env, "cubeC", np.array([0.1, 0.1, table_z + 0.09 + 0.0198]))
    elif task.startswith("three_piece_assembly"):
        base = body_pose(env, "base_root")[0]
        set_free_body(env, "piece_1", np.array([base[0], base[1], table_z + 0.051]))  # plate on the table
        set_free_body(
            env, "piece_2", np.array([base[0], base[1], base[2] + 0.099])
        )  # over the bar, on the base
    elif task.startswith("threading"):
        p_t, R_t = body_pose(env, "tripod_obj_root")
        rot = R_t @ rot_z(np.pi / 2)  # needle body -y (its pointing direction) along the ring axis, body x
        set_free_body(
            env, "needle_obj", p_t + R_t @ [0, 0, 0.088] - rot @ [0, -0.02, 0], rot
        )  # centre in ring
    elif task == "tool_hang":
        # hanging a wrench by hand-placed poses needs the contact solution; let the scripted expert build it
        expert = ToolHangExpert(env.env, np.random.default_rng(0))
        expert.reset()
        for _ in range(env.horizon):
            env.env.step(expert.act())
            if env.env._check_success():
                break
    return env.env._check_success()


@pytest.mark.parametrize("task", ALL_TASKS)
def test_task_builds_steps_renders_and_checks_success(task):
    spec = TASKS[task]
    env = DemoEnv(task, image_size=32)
    obs, info = env.reset(seed=0)
    assert obs["rgb"].shape == (2, 32, 32, 3) and obs["rgb"].dtype == np.uint8
    assert obs["proprio"].shape == (9,)
    assert obs["rgb"].std() > 1.0, "rendered images are blank"
    assert env.get_state().shape == (spec.state_dim,)
    assert not info["success"] and not env.env._check_success()
    obs2, reward, terminated, truncated, info = env.step(np.zeros(7))
    assert reward == 0.0 and not terminated and not truncated and info["steps"] == 1
    assert not np.array_equal(obs2["rgb"], np.zeros_like(obs2["rgb"]))
    if task != "tool_hang":
        park_gripper(env)
    assert success_state(task, env), f"{task}: constructed success state not recognised"
    env.close()


def test_unknown_task_is_a_clear_error():
    with pytest.raises(ValueError, match="unknown task 'stack_four'; choose one of: lift"):
        get_task("stack_four")


def test_real_mimicgen_detection_ignores_the_pypi_squatter(tmp_path, monkeypatch):
    (tmp_path / "mimicgen").mkdir()
    (tmp_path / "mimicgen" / "__init__.py").write_text("# PyPI's unrelated package\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    assert not robosuite_tasks.real_mimicgen_installed()
    (tmp_path / "mimicgen" / "__init__.py").write_text("DATASET_REGISTRY = {}\n")
    import importlib
    import sys

    sys.modules.pop("mimicgen", None)
    importlib.invalidate_caches()
    assert robosuite_tasks.real_mimicgen_installed()
    sys.modules.pop("mimicgen", None)


STAGES = {
    "stack_three": (3, ["grasp_A", "A_on_B", "grasp_C", "success"]),
    "three_piece_assembly": (0, ["grasp_piece_1", "piece_1_in", "grasp_piece_2", "success"]),
    "threading_d1": (0, ["grasp_needle", "success"]),
}


@pytest.mark.parametrize("task", list(STAGES))
def test_the_experts_reach_every_stage_in_task_order(task):
    """task_stages() is all False at the start; the scripted expert reaches each stage, first in task order,
    and ends released with the task solved."""
    from collect_demos import make_expert

    seed, names = STAGES[task]
    env = DemoEnv(task, cameras=(), track_stages=True)
    env.reset(seed=seed, options={"render": False})
    expert = make_expert(task, env.env, np.random.default_rng(0))
    expert.reset()
    stages = task_stages(env.env)
    assert list(stages) == names and not any(stages.values())
    first = {}
    for t in range(env.horizon):
        _, _, terminated, truncated, info = env.step(expert.act(), render=False)
        assert info["stages"] == env.reached, "the info reports the episode's stages so far"
        for name, holds in task_stages(env.env).items():
            if holds:
                first.setdefault(name, t)
        if terminated or truncated:
            break
    assert terminated, f"the expert should solve seed {seed}"
    # `first` holds stages in the order they first held (ties: stage order), so this checks reach and order
    assert list(first) == names, f"stages first reached in order {list(first)}"
    final = task_stages(env.env)
    assert final["success"] and (task.startswith("threading") or not final[names[2]])
    # evaluation's record: every stage held at some step, also the grasp released at the end
    assert env.reached == dict.fromkeys(names, True)
    env.close()


def test_scripts_use_installed_mimicgen_without_robosuite_tasks(tmp_path):
    """With NVlabs MimicGen importable, register_task_env takes its classes and never imports robosuite_tasks;
    with neither, it is one line that says what to copy."""
    pkg = tmp_path / "mimicgen" / "envs" / "robosuite"
    pkg.mkdir(parents=True)
    for d in (tmp_path / "mimicgen", tmp_path / "mimicgen" / "envs", pkg):
        (d / "__init__.py").write_text("")
    (pkg / "stack.py").write_text(
        "from robosuite.environments.base import REGISTERED_ENVS\nREGISTERED_ENVS['StackThree_D0'] = 'mimicgen'\n"
    )
    probe = (
        "import sys; import sparse_dice_rl as rl; rl.register_task_env('stack_three')\n"
        "from robosuite.environments.base import REGISTERED_ENVS\n"
        "print(REGISTERED_ENVS['StackThree_D0'], 'robosuite_tasks' in sys.modules)\n"
    )
    root = Path(__file__).resolve().parents[1]
    run = lambda code, path: subprocess.run(  # noqa: E731
        [sys.executable, "-c", code], capture_output=True, text=True, env={**os.environ, "PYTHONPATH": path}
    )
    out = run(probe, f"{tmp_path}{os.pathsep}{root}")
    assert out.returncode == 0 and out.stdout.split() == ["mimicgen", "False"], out.stderr
    # neither MimicGen nor robosuite_tasks.py (a copied script alone): one line naming the file to copy
    alone = "import sys; sys.modules['robosuite_tasks'] = None\n" + probe
    out = run(alone, str(root))
    assert out.returncode == 1 and "copy robosuite_tasks.py" in out.stderr.strip().splitlines()[-1]
