"""collect_demos.py: robomimic-format output, replay round trip, conversion, clear errors, atomic writes."""

import json
from pathlib import Path

import h5py
import numpy as np
import pytest

import collect_demos
from collect_demos import Args, CollectionError, DatasetError, DemoEnv, collect, convert


def robosuite_lift_demo():
    """robosuite ships one raw teleoperation file (Lift, recorded with robosuite 1.4.0)."""
    import robosuite

    return Path(robosuite.__file__).parent / "models/assets/demonstrations/lift/demo.hdf5"


def assert_images_match(a, b):
    """Equal up to rounding: a model reloaded from its saved XML (printed with finite precision) moves a
    few edge pixels; anything visible (a moved object, another camera, another render setting) fails."""
    diff = np.abs(np.asarray(a, np.int16) - np.asarray(b, np.int16))
    assert diff.mean() < 0.1 and (diff > 2).mean() < 0.005, (
        f"mean diff {diff.mean():.3f}, {(diff > 2).mean():.2%}"
    )


def load_demo(f, name):
    g = f["data"][name]
    return (
        {k: np.array(v) for k, v in g["obs"].items()},
        {k: np.array(v) for k, v in g["next_obs"].items()},
        g,
    )


def test_layout_is_robomimic(lift_file):
    with h5py.File(lift_file, "r") as f:
        meta = json.loads(f["data"].attrs["env_args"])
        assert meta["env_name"] == "Lift" and meta["type"] == 1
        assert meta["env_kwargs"]["camera_names"] == ["agentview", "robot0_eye_in_hand"]
        assert meta["render"]["fast_render"] is True and meta["render"]["image_size"] == 32
        demos = sorted(f["data"].keys())
        assert demos == ["demo_0", "demo_1"]
        masks = sorted(x.decode() for k in ("train", "valid") for x in f[f"mask/{k}"][:])
        assert masks == demos and len(f["mask/valid"]) == 1
        total = 0
        for name in demos:
            obs, next_obs, g = load_demo(f, name)
            n = g.attrs["num_samples"]
            total += n
            assert g["states"].shape == (n, 32) and g["actions"].shape == (n, 7)
            assert np.abs(g["actions"][:]).max() <= 1.0
            assert obs["agentview_image"].shape == (n, 32, 32, 3) and obs["agentview_image"].dtype == np.uint8
            assert obs["robot0_eef_pos"].shape == (n, 3) and obs["robot0_gripper_qpos"].shape == (n, 2)
            for k in obs:  # next_obs is obs shifted by one step
                np.testing.assert_array_equal(next_obs[k][:-1], obs[k][1:])
            assert g["rewards"][-1] == 1.0 and g["rewards"][:-1].sum() == 0  # the episode ends at success
            assert g["dones"][-1] == 1
            assert "<mujoco" in g.attrs["model_file"]
        assert f["data"].attrs["total"] == total


def test_replaying_states_reproduces_observations(lift_file):
    with h5py.File(lift_file, "r") as f:
        render = json.loads(f["data"].attrs["env_args"])["render"]
        env = DemoEnv("lift", render["cameras"], render["image_size"], render["fast_render"])
        obs, _, g = load_demo(f, "demo_1")
        env.load_model(g.attrs["model_file"])
        for t in range(0, len(g["states"]), 7):
            env.set_state(g["states"][t])
            o = env.observe()
            assert_images_match(o["rgb"][0], obs["agentview_image"][t])
            assert_images_match(o["rgb"][1], obs["robot0_eye_in_hand_image"][t])
            np.testing.assert_allclose(o["proprio"][:3], obs["robot0_eef_pos"][t], atol=1e-6)
        # the recorded actions are the executed ones: replaying them from the first state succeeds
        env.set_state(g["states"][0])
        for a in g["actions"]:
            env.env.step(a)
        assert env.env._check_success()
        env.close()


def test_convert_reproduces_a_robomimic_file(lift_file, tmp_path):
    out = tmp_path / "converted.hdf5"
    convert(Args(task="lift", convert=str(lift_file), image_size=32, fast_render=True, output=str(out)))
    with h5py.File(lift_file, "r") as a, h5py.File(out, "r") as b:
        for name in ("demo_0", "demo_1"):
            obs_a, _, ga = load_demo(a, name)
            obs_b, _, gb = load_demo(b, name)
            np.testing.assert_array_equal(ga["states"][:], gb["states"][:])
            for k in obs_a:
                if k.endswith("_image"):
                    assert_images_match(obs_a[k], obs_b[k])
                else:
                    np.testing.assert_allclose(obs_a[k], obs_b[k], atol=1e-6, err_msg=k)


def raw_robosuite_file(path, steps=30):
    """The first `steps` of robosuite's own raw demo, in robosuite's raw format (states, actions, model)."""
    with h5py.File(robosuite_lift_demo(), "r") as src, h5py.File(path, "w") as dst:
        dst.create_group("data")
        for k, v in src["data"].attrs.items():
            dst["data"].attrs[k] = v
        g = dst.create_group("data/demo_1")
        g.attrs["model_file"] = src["data/demo_1"].attrs["model_file"]
        g.create_dataset("states", data=src["data/demo_1/states"][:steps])
        g.create_dataset("actions", data=src["data/demo_1/actions"][:steps])
    return path


def test_convert_robosuite_raw_demos(tmp_path):
    raw = raw_robosuite_file(tmp_path / "raw.hdf5")
    out = tmp_path / "out.hdf5"
    with pytest.raises(DatasetError, match="does not load in robosuite 1.4.1.*--no-use-model-file"):
        convert(Args(task="lift", convert=str(raw), image_size=32, output=str(out)))
    assert not out.exists()
    convert(Args(task="lift", convert=str(raw), image_size=32, output=str(out), use_model_file=False))
    with h5py.File(out, "r") as f, h5py.File(raw, "r") as r:
        obs, next_obs, g = load_demo(f, "demo_0")
        np.testing.assert_array_equal(g["states"][:], r["data/demo_1/states"][:])
        assert g["rewards"][:].sum() == 0 and g["dones"][-1] == 1 and g["dones"][:-1].sum() == 0  # cut short
        assert obs["agentview_image"].shape == (30, 32, 32, 3) and next_obs["agentview_image"].shape == (
            30,
            32,
            32,
            3,
        )
        assert np.abs(g["actions"][:]).max() <= 1.0


@pytest.mark.parametrize("damage", ["garbage", "truncated", "missing"])
def test_broken_input_is_a_one_line_error(lift_file, tmp_path, damage):
    bad = tmp_path / "bad.hdf5"
    if damage == "garbage":
        bad.write_bytes(b"not an hdf5 file at all" * 100)
    elif damage == "truncated":
        data = lift_file.read_bytes()
        bad.write_bytes(data[: len(data) // 3])
    with pytest.raises(DatasetError) as e:
        convert(Args(task="lift", convert=str(bad), output=str(tmp_path / "o.hdf5")))
    assert "\n" not in str(e.value) and str(bad) in str(e.value)
    assert not (tmp_path / "o.hdf5").exists()


def test_task_mismatch_is_refused(lift_file, tmp_path):
    with pytest.raises(DatasetError, match="holds Lift demos, but --task stack_three is StackThree_D0"):
        convert(Args(task="stack_three", convert=str(lift_file), output=str(tmp_path / "o.hdf5")))


def test_failed_collection_leaves_no_file(tmp_path, monkeypatch):
    def always_fails(env, expert, seed, action_noise=0.0, rng=None):
        return False, np.zeros((2, 32)), np.zeros((1, 7))

    monkeypatch.setattr(collect_demos, "rollout_expert", always_fails)
    out = tmp_path / "lift.hdf5"
    with pytest.raises(CollectionError, match="only 0 successes in 2 attempts; nothing written"):
        collect(Args(task="lift", num_demos=1, max_attempts_factor=2, image_size=32, output=str(out)))
    assert list(tmp_path.iterdir()) == []


def test_cpu_scale_collects_the_demo_count_stack_three_needs_and_explicit_flags_win():
    """--cpu-scale: 64 px fast-render for every task, 200 demos for stack_three (its CPU-scale base policy
    was dead from 50); an explicit --num-demos or --image-size is kept."""
    stack = collect_demos.apply_cpu_scale(Args(task="stack_three", cpu_scale=True))
    assert (stack.num_demos, stack.image_size, stack.fast_render) == (200, 64, True)
    lift = collect_demos.apply_cpu_scale(Args(task="lift", cpu_scale=True))
    assert (lift.num_demos, lift.image_size) == (Args.num_demos, 64)
    explicit = collect_demos.apply_cpu_scale(
        Args(task="stack_three", cpu_scale=True, num_demos=7, image_size=32)
    )
    assert (explicit.num_demos, explicit.image_size) == (7, 32)
    assert collect_demos.apply_cpu_scale(Args(task="stack_three")).num_demos == Args.num_demos


def mimicgen_style_file(path, xml_edit=lambda xml: xml, edits=None):
    """A states-only Threading_D0 file as MimicGen writes them (env_args, states, actions, model_file), made
    from our env: a reset state, then a state with the needle's centre in the ring (success). One demo per
    entry of `edits` (functions applied to the model XML; default: just xml_edit)."""
    from test_tasks import success_state

    env = DemoEnv("threading", cameras=())
    env.reset(seed=0, options={"render": False})
    start = env.get_state()
    assert success_state("threading", env)
    states, xml = np.stack([start, env.get_state()]), env.model_xml()
    env.close()
    with h5py.File(path, "w") as f:
        f.create_group("data").attrs["env_args"] = json.dumps({"env_name": "Threading_D0", "type": 1})
        for k, edit in enumerate(edits or [xml_edit]):
            g = f.create_group(f"data/demo_{k}")
            g.attrs["model_file"] = edit(xml)
            g.create_dataset("states", data=states)
            g.create_dataset("actions", data=np.zeros((2, 7)))
    return path


@pytest.mark.parametrize("use_model_file", [True, False])
def test_convert_a_mimicgen_file_keeps_its_success_labels(tmp_path, use_model_file):
    src, out = mimicgen_style_file(tmp_path / "mg.hdf5"), tmp_path / "out.hdf5"
    convert(
        Args(
            task="threading", convert=str(src), image_size=16, output=str(out), use_model_file=use_model_file
        )
    )
    with h5py.File(out, "r") as f:
        assert f["data/demo_0/rewards"][0] == 1.0  # r(s_1): the needle's centre is in the ring


def test_convert_reports_geom_names_and_refuses_other_geometry(tmp_path):
    import re

    renamed = mimicgen_style_file(
        tmp_path / "renamed.hdf5", lambda x: x.replace("tripod_obj_ring_", "tripod_obj_ring")
    )
    with pytest.raises(
        DatasetError, match="name their geoms differently.*tripod_obj_ring_0.*tripod_obj_ring0"
    ) as e:
        convert(Args(task="threading", convert=str(renamed), image_size=16, output=str(tmp_path / "o.hdf5")))
    assert "\n" not in str(e.value) and "robosuite 1.4" not in str(e.value)  # not blamed on the version
    # every demo is checked, not only the first
    second = mimicgen_style_file(
        tmp_path / "second.hdf5",
        edits=[lambda x: x, lambda x: x.replace("tripod_obj_ring_", "tripod_obj_ring")],
    )
    with pytest.raises(DatasetError, match="model_file of demo_1 name their geoms differently"):
        convert(Args(task="threading", convert=str(second), image_size=16, output=str(tmp_path / "o.hdf5")))

    def longer_needle(xml):
        edited, n = re.subn(
            r'(name="needle_obj_needle"[^>]*size=")0.005 0.06 0.005"', r'\g<1>0.005 0.07 0.005"', xml
        )
        edited, m = re.subn(
            r'(size=")0.005 0.06 0.005("[^>]*name="needle_obj_needle")', r"\g<1>0.005 0.07 0.005\2", edited
        )
        assert n + m == 1, "test setup: the needle geom was not found"
        return edited

    other = mimicgen_style_file(tmp_path / "other.hdf5", longer_needle)
    with pytest.raises(DatasetError, match="geom needle_obj_needle .* wrong success labels") as e:
        convert(
            Args(
                task="threading",
                convert=str(other),
                image_size=16,
                output=str(tmp_path / "o.hdf5"),
                use_model_file=False,
            )
        )
    assert "\n" not in str(e.value) and not (tmp_path / "o.hdf5").exists()
    # with its own model file the other geometry is simply what gets replayed
    convert(Args(task="threading", convert=str(other), image_size=16, output=str(tmp_path / "o.hdf5")))
    assert (tmp_path / "o.hdf5").exists()
