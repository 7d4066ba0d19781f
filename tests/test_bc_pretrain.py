"""bc_pretrain.py: samplers against slow references, the UNet, normalisation, checkpoints, a smoke run."""

import numpy as np
import pytest
import torch

import bc_pretrain as bc

TINY = dict(
    policy="diffusion",
    cameras=["agentview", "robot0_eye_in_hand"],
    image_size=32,
    crop=29,
    dropout=0.0,
    resnet_width=8,
    unet_base=16,
    ddpm_steps=50,
    ddim_steps=10,
    denoised_clip=1.0,
    flow_steps=20,
    camera_overrides=None,
)


def tiny_policy(**overrides):
    torch.manual_seed(0)
    return bc.BasePolicy(dict(TINY, **overrides)).eval()


def test_squared_cosine_schedule_is_decreasing_and_starts_near_one():
    ab = bc.cosine_alpha_bar(50)
    assert ab.shape == (50,) and 0.99 < ab[0] < 1 and ab[-1] < 1e-3
    assert torch.all(ab[1:] < ab[:-1])


def test_ddim_map_is_deterministic_in_the_noise():
    """(tests/test_release_bc.py checks the sampler against a float64 reference of the release's maths.)"""
    policy = tiny_policy()
    assert policy.ddim_timesteps() == [45, 40, 35, 30, 25, 20, 15, 10, 5, 0]
    s, z = torch.randn(3, 137), torch.randn(3, 8, 7)
    a1, a2 = policy.sample(s, z), policy.sample(s, z.clone())
    torch.testing.assert_close(a1, a2, rtol=0, atol=0)
    assert not torch.allclose(a1, policy.sample(s, torch.randn(3, 8, 7)))  # other noise, other chunk
    assert a1.abs().max() <= 1.0 + 1e-6  # x0 clamped, and the last step lands on x0


class ConstantPlusLinear(torch.nn.Module):
    """v(x, t) = c - x: Euler with step 1/n gives x_n = c + (1 - 1/n)^n (z - c)."""

    def __init__(self, c):
        super().__init__()
        self.c = c

    def forward(self, x, t, cond):
        return self.c - x


def test_flow_sampler_integrates_a_known_velocity_field():
    policy = tiny_policy(policy="flow")
    policy.network = ConstantPlusLinear(0.3)
    z = torch.randn(4, 8, 7) * 0.5
    expected = 0.3 + (1 - 1 / 20) ** 20 * (z - 0.3)
    torch.testing.assert_close(policy.sample(torch.zeros(4, 137), z), expected, rtol=1e-5, atol=1e-5)


class TimeField(torch.nn.Module):
    """v(x, t) = t (the raw flow time): Euler at the left end of each step gives x_n = z + (1/n) sum_k k/n =
    z + (n - 1) / (2n); the right end would give (n + 1) / (2n)."""

    def forward(self, x, t, cond):
        return t[:, None, None].expand_as(x)


def test_flow_sampler_evaluates_each_step_at_its_start():
    policy = tiny_policy(policy="flow")
    policy.network = TimeField()
    z = torch.randn(3, 8, 7) * 0.1
    torch.testing.assert_close(policy.sample(torch.zeros(3, 137), z), z + 19 / 40, rtol=0, atol=1e-6)


class Probe(torch.nn.Module):
    """A fixed, input-dependent stand-in for the network: f(x, t, s) = 0.5 x + t / 100 + mean(s)."""

    def forward(self, x, t, cond):
        return 0.5 * x + (t.float() / 100.0)[:, None, None] + cond.mean(1)[:, None, None]


@pytest.mark.parametrize("kind", ["diffusion", "flow"])
def test_training_losses_match_the_formulas(kind):
    """epsilon-prediction MSE at a random DDPM step / velocity (data - noise) MSE at x_t = (1-t) noise + t data
    on the min-max normalised actions, recomputed in float64 from the same random draws."""
    policy = tiny_policy(policy=kind)
    bc.set_normalizer(policy, -np.ones(9), np.ones(9), np.full(7, -0.5), np.full(7, 2.0))
    policy.network = Probe()
    s, actions = torch.randn(6, 137), torch.rand(6, 8, 7) * 2.5 - 0.5
    torch.manual_seed(7)
    loss = bc.bc_loss(policy, s, actions).item()
    torch.manual_seed(7)
    a, c = 2 * (actions.double() + 0.5) / (2.5 + 1e-6) - 1, s.double().mean(1)[:, None, None]
    noise = torch.randn_like(actions).double()
    if kind == "diffusion":
        t = torch.randint(0, 50, (6,))
        f = [np.cos(((k / 50) + 0.008) / 1.008 * np.pi / 2) ** 2 for k in range(51)]
        ab = torch.tensor(np.cumprod([1 - min(1 - f[k + 1] / f[k], 0.999) for k in range(50)]))[t][
            :, None, None
        ]
        x = ab.sqrt() * a + (1 - ab).sqrt() * noise
        ref = ((0.5 * x + t.double()[:, None, None] / 100 + c - noise) ** 2).mean()
    else:
        t = torch.rand(6).double().clamp(1e-5, 1 - 1e-5)[:, None, None]
        x = (1 - t) * noise + t * a
        ref = ((0.5 * x + t / 100 + c - (a - noise)) ** 2).mean()
    assert loss == pytest.approx(ref.item(), rel=1e-5)


def test_network_shape_and_conditioning():
    torch.manual_seed(0)
    net = bc.PolicyNetwork(n_cam=1, crop=16, dropout=0.0, resnet_width=8, unet_base=16).eval()
    x, t, c = torch.randn(5, 8, 7), torch.randint(0, 50, (5,)), torch.randn(5, 137)
    y = net(x, t, c)
    assert y.shape == (5, 8, 7)
    assert not torch.allclose(y, net(x, t, torch.randn(5, 137)), atol=1e-4)  # FiLM conditioning acts
    assert not torch.allclose(y, net(x, (t + 7) % 50, c), atol=1e-4)  # the step embedding acts
    torch.testing.assert_close(net(x[:2], t[:2], c[:2]), y[:2], rtol=1e-4, atol=1e-5)  # per-sample


def test_proprio_normalisation_is_the_release_formula():
    policy = tiny_policy()
    lo, hi = torch.randn(9).double() - 2, torch.randn(9).double() + 2
    hi[4] = lo[4]  # a dimension that never moved
    bc.set_normalizer(policy, lo, hi, -np.ones(7), np.ones(7))
    p = lo + torch.rand(6, 9).double() * (hi - lo)
    rgb = np.zeros((6, 2, 32, 32, 3), np.uint8)
    ref = 2 * ((p - lo) / (hi - lo + 1e-6) - 0.5)
    torch.testing.assert_close(policy.features(rgb, p)[:, :9], ref.float())


def test_features_are_137_dimensional_and_crops_are_random_only_in_training():
    policy = tiny_policy()
    rgb = np.random.default_rng(0).integers(0, 256, (2, 2, 32, 32, 3), dtype=np.uint8)
    s = policy.features(rgb, torch.zeros(2, 9))
    assert s.shape == (2, 137)
    torch.testing.assert_close(policy.features(rgb, torch.zeros(2, 9)), s)
    camera, x = policy.encoders[0], torch.as_tensor(rgb[:, 0]).permute(0, 3, 1, 2).float()
    assert torch.equal(camera.eval().preprocess(x), camera.preprocess(x))
    camera.train()
    torch.manual_seed(1)
    a = camera.preprocess(x)
    torch.manual_seed(2)
    assert a.shape == (2, 3, 29, 29) and not torch.equal(a, camera.preprocess(x))


def test_dataset_chunks_are_padded_with_the_last_action(lift_file):
    data = bc.DemoDataset(str(lift_file), "lift")
    assert data.num_demos == 1  # mask/train holds one of the two demos
    _, _, chunks = data.batch(np.array([len(data) - 1, 0]))
    last = torch.from_numpy(data.actions[-1])
    assert torch.equal(chunks[0], last.expand(8, 7))  # the final step repeats its action
    torch.testing.assert_close(chunks[1], torch.from_numpy(data.actions[:8]))


def test_missing_dataset_names_the_command_that_makes_it(tmp_path):
    with pytest.raises(bc.DatasetError, match="python collect_demos.py --task lift --output"):
        bc.DemoDataset(str(tmp_path / "nope.hdf5"), "lift")


def test_checkpoint_round_trip_gives_identical_actions(trained):
    path, _ = trained
    policy, ckpt = bc.load_base_policy(
        path, task="lift", cameras=["agentview", "robot0_eye_in_hand"], image_size=32
    )
    meta = ckpt["meta"]
    assert meta["task"] == "lift" and meta["render"]["fast_render"] is True and meta["num_demos"] == 1
    assert meta["config"]["image_size"] == 32 and ckpt["step"] == 3 and meta["dataset"].endswith("lift.hdf5")
    reference = bc.BasePolicy(meta["config"]).eval()
    reference.load_state_dict(ckpt["ema"])
    rgb = np.random.default_rng(0).integers(0, 256, (2, 2, 32, 32, 3), dtype=np.uint8)
    proprio, z = torch.randn(2, 9), torch.randn(2, 8, 7)
    np.testing.assert_array_equal(policy.act(rgb, proprio, z), reference.act(rgb, proprio, z))
    torch.testing.assert_close(
        policy.obs_min, torch.tensor(meta["normalizer"]["obs_min"], dtype=torch.float64)
    )


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(task="stack_three"), "task='lift'"),
        (dict(cameras=["agentview"]), "cameras="),
        (dict(image_size=96), "image_size=32"),
        (dict(fast_render=False), "fast_render=True"),
    ],
)
def test_checkpoint_for_other_settings_is_refused(trained, kwargs, message):
    with pytest.raises(bc.CheckpointError, match=message):
        bc.load_base_policy(trained[0], **kwargs)


def test_missing_or_broken_checkpoint_is_a_clear_error(tmp_path):
    with pytest.raises(bc.CheckpointError, match="train one with `python bc_pretrain.py --task lift`"):
        bc.load_base_policy(tmp_path / "none.pt", task="lift")
    (tmp_path / "bad.pt").write_bytes(b"garbage")
    with pytest.raises(bc.CheckpointError, match="not a bc_pretrain.py checkpoint"):
        bc.load_base_policy(tmp_path / "bad.pt")


def test_resume_continues_where_training_stopped(trained, tmp_path):
    path, args = trained
    resumed = tmp_path / "resumed.pt"
    import shutil

    shutil.copy(path, resumed)
    bc.train(
        bc.Args(**dict(vars(args), resume=str(resumed), output=str(resumed), train_steps=5, eval_episodes=0))
    )
    assert torch.load(resumed, weights_only=False)["step"] == 5


def test_stage_progress_reports_every_stack_three_stage_per_episode():
    """benchmarks/stage_progress.py on an untrained policy: one record per episode, stages as flags."""
    import importlib.util

    from conftest import ROOT

    spec = importlib.util.spec_from_file_location("stage_progress", ROOT / "benchmarks/stage_progress.py")
    sp = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(sp)
    results = list(sp.stage_progress(tiny_policy(), "stack_three", True, episodes=1, seed=1))
    (seed, reached, success), *rest = results
    assert not rest and seed == 10001
    assert list(reached) == ["grasp_A", "A_on_B", "grasp_C", "success"]
    assert all(isinstance(v, bool) for v in reached.values()) and success is False and not reached["success"]


def test_cpu_scale_gives_stack_three_its_measured_schedule_and_explicit_flags_win():
    """--cpu-scale on stack_three: lr 1e-3 and 10000 steps (its base policy is dead at the paper's 1e-4 in a
    CPU-scale schedule); other tasks keep the paper's lr; an explicit --lr is never overridden."""
    stack = bc.finalize_args(bc.parse_args(["--task", "stack_three", "--cpu-scale"]))
    assert (stack.lr, stack.train_steps, stack.batch_size) == (1e-3, 10_000, bc.CPU_SCALE["batch_size"])
    lift = bc.finalize_args(bc.parse_args(["--task", "lift", "--cpu-scale"]))
    assert (lift.lr, lift.train_steps) == (bc.Args.lr, bc.CPU_SCALE["train_steps"])
    explicit = bc.finalize_args(bc.parse_args(["--task", "stack_three", "--cpu-scale", "--lr", "5e-4"]))
    assert (explicit.lr, explicit.train_steps) == (5e-4, 10_000)
    paper = bc.finalize_args(bc.parse_args(["--task", "stack_three"]))
    assert (paper.lr, paper.train_steps) == (bc.Args.lr, bc.Args.train_steps)
