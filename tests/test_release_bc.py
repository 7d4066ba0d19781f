"""The HiRE release's BC policies (the base-policy network): layout, import, float64 reference, env side, refusals, smoke.

The release's files cannot be downloaded here, so its layout is rebuilt from the port with random weights (and
random BatchNorm statistics); `features` and `sample` of an imported, strictly loaded checkpoint are compared
with a slow reference written from the release's formulas with functional ops (manual BatchNorm, LayerNorm,
GroupNorm, softmax, GELU): in float64 they agree to float64 rounding (max |diff| < 1e-9, not bit for bit:
the reference's sums run in another order)."""

import json
import math
import subprocess
import sys

import h5py
import numpy as np
import pytest
import torch
import torch.nn.functional as F

import bc_pretrain as bc
import sparse_dice_rl as rl
from conftest import ROOT, assert_one_line_error

torch.set_num_threads(1)
CAMS = ["agentview", "robot0_eye_in_hand"]

CONFIG = """\
obs_dim: 9
action_dim: 7
horizon_steps: 8
cond_steps: 1
act_steps: ${{horizon_steps}}
denoising_steps: 50
name: stack_three_diffusion  # a comment
model:
  _target_: {target}
  denoising_steps: ${{denoising_steps}}
  predict_epsilon: true
  denoised_clip_value: 1.0
  final_action_clip_value: null
  flow_steps: 20
  integration_method: euler
  obs_dim: ${{obs_dim}}
  network:
    _target_: VisionResNetDiffusionMLP
    cond_dim: ${{eval:'${{obs_dim}} * ${{cond_steps}}'}}
    unet_channel_mults: [1, 2, 2]
env:
  name: StackThree_D0
  wrappers:
    robomimic_image:
      normalization_path: ${{normalization_path}}
      low_dim_keys:
      - robot0_eef_pos
      - robot0_eef_quat
      - robot0_gripper_qpos
      image_keys:
      - {cam0}
      - robot0_eye_in_hand_image
normalization_path: '/data/${{env.name}}/normalization.npz'
train:
  lr: 1e-4
  items:
  - a: 1
    b: 2
  - plain
"""


def write_config(
    path, target="hire_dice_rl.model.diffusion.diffusion.DiffusionModel", cam0="agentview_image"
):
    path.write_text(CONFIG.format(target=target, cam0=cam0))
    return path


def mimicgen_cfg(**kw):
    return bc.release_policy_config(
        **dict(policy="diffusion", cameras=CAMS, image_size=96, crop=84, dropout=0.0) | kw
    )


def random_release_file(cfg, path, seed=0):
    """A state_E.pt in the release's layout: the port's network with random weights and BatchNorm statistics."""
    torch.manual_seed(seed)
    net = rl.BasePolicy(cfg).network
    with torch.no_grad():  # BatchNorm that is not the identity: random statistics and affine parameters
        for m in net.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                (
                    m.running_mean.normal_(0, 0.1),
                    m.running_var.uniform_(0.5, 1.5),
                    m.num_batches_tracked.fill_(1234),
                )
                m.weight.normal_(1, 0.1), m.bias.normal_(0, 0.1)
    model = {f"network.{k}": v.clone() for k, v in net.state_dict().items()}
    torch.save({"epoch": 75, "model": model, "ema": {k: v.clone() for k, v in model.items()}}, path)
    return model


def write_dataset(
    path, env_name="StackThree_D0", size=96, names=("demo_0", "demo_1", "demo_2", "demo_10"), steps=12
):
    """A robomimic-format file with random demos; demo_10 sorts after demo_2 by index, and mask/train leaves
    demo_1 out (the release's normaliser is taken before the split)."""
    rng = np.random.default_rng(1)
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["env_args"] = json.dumps({"env_name": env_name, "env_kwargs": {"camera_names": CAMS},
                                             "render": {"cameras": CAMS, "fast_render": True}})  # fmt: skip
        for n in names:
            g = data.create_group(n)
            g["actions"] = rng.uniform(-0.9, 0.9, (steps, 7)) + (0.05 if n == "demo_10" else 0.0)
            for k, d in zip(rl.PROPRIO_KEYS, (3, 4, 2)):
                g[f"obs/{k}"] = rng.normal(0.3, 0.5, (steps, d)) + (5.0 if n == "demo_10" else 0.0)
            for c in CAMS:
                g[f"obs/{c}_image"] = rng.integers(0, 256, (steps, size, size, 3), dtype=np.uint8)
        f["mask/train"] = np.array([n.encode() for n in names if n != "demo_1"])
    return path


@pytest.fixture(scope="module")
def release(tmp_path_factory):
    """(state_E.pt, config.yaml, dataset, imported checkpoint, the file's model dict) for stack_three."""
    d = tmp_path_factory.mktemp("release")
    model = random_release_file(mimicgen_cfg(), d / "state_E.pt")
    write_config(d / "config.yaml")
    write_dataset(d / "data.hdf5")
    out = d / "stack_three_diffusion_bc.pt"
    bc.import_release(bc.Args(task="stack_three", import_release=str(d / "state_E.pt"), num_demos=3,
                              release_config=str(d / "config.yaml"), dataset=str(d / "data.hdf5"), output=str(out)))  # fmt: skip
    return d / "state_E.pt", d / "config.yaml", d / "data.hdf5", out, model


# ---------------------------------------------------------------- the slow reference (release formulas)
def bn(x, sd, p):
    w, b, m, v = (sd[f"{p}.{k}"] for k in ("weight", "bias", "running_mean", "running_var"))
    sh = (1, -1) + (1,) * (x.dim() - 2)
    return (x - m.reshape(sh)) / torch.sqrt(v.reshape(sh) + 1e-5) * w.reshape(sh) + b.reshape(sh)


def ln(x, sd, p):
    mu, var = x.mean(-1, keepdim=True), ((x - x.mean(-1, keepdim=True)) ** 2).mean(-1, keepdim=True)
    return (x - mu) / torch.sqrt(var + 1e-5) * sd[f"{p}.weight"] + sd[f"{p}.bias"]


def gn(x, sd, p, groups=8):
    b, c, t = x.shape
    g = x.reshape(b, groups, -1)
    mu, var = g.mean(-1, keepdim=True), ((g - g.mean(-1, keepdim=True)) ** 2).mean(-1, keepdim=True)
    y = ((g - mu) / torch.sqrt(var + 1e-5)).reshape(b, c, t)
    return y * sd[f"{p}.weight"][None, :, None] + sd[f"{p}.bias"][None, :, None]


def lin(x, sd, p):
    return x @ sd[f"{p}.weight"].T + sd[f"{p}.bias"]


def silu(x):
    return x / (1 + torch.exp(-x))


def ref_encoder(sd, p, img, crop):
    """img float64 [B, 3, H, W] in 0..255 -> [B, 64]: torchvision resnet18 by hand, robomimic's keypoints."""
    o = (img.shape[-1] - crop) // 2
    x = (img[..., o : o + crop, o : o + crop] / 255.0 - 0.5) / 0.5
    x = F.relu(bn(F.conv2d(x, sd[f"{p}.backbone.0.weight"], stride=2, padding=3), sd, f"{p}.backbone.1"))
    x = F.max_pool2d(x, 3, 2, 1)
    for layer in range(4, 8):
        for blk in range(2):
            q, stride = f"{p}.backbone.{layer}.{blk}", 2 if layer > 4 and blk == 0 else 1
            h = F.relu(bn(F.conv2d(x, sd[f"{q}.conv1.weight"], stride=stride, padding=1), sd, f"{q}.bn1"))
            h = bn(F.conv2d(h, sd[f"{q}.conv2.weight"], padding=1), sd, f"{q}.bn2")
            if f"{q}.downsample.0.weight" in sd:
                x = bn(F.conv2d(x, sd[f"{q}.downsample.0.weight"], stride=stride), sd, f"{q}.downsample.1")
            x = F.relu(h + x)
    b, _, hh, ww = x.shape
    logits = torch.einsum("bchw,kc->bkhw", x, sd[f"{p}.spatial_softmax.nets.weight"][:, :, 0, 0])
    logits = (logits + sd[f"{p}.spatial_softmax.nets.bias"][None, :, None, None]).reshape(b, -1, hh * ww)
    attn = torch.exp(logits - logits.max(-1, keepdim=True).values)
    attn = attn / attn.sum(-1, keepdim=True)
    gx = torch.tensor(
        [[-1 + 2 * j / (ww - 1) for j in range(ww)] for _ in range(hh)], dtype=x.dtype
    ).flatten()
    gy = torch.tensor(
        [[-1 + 2 * i / (hh - 1) for _ in range(ww)] for i in range(hh)], dtype=x.dtype
    ).flatten()
    kp = torch.stack([(attn * gx).sum(-1), (attn * gy).sum(-1)], -1).reshape(b, -1)  # x0, y0, x1, y1, ...
    return F.relu(ln(lin(kp, sd, f"{p}.head.0"), sd, f"{p}.head.1"))


def ref_features(sd, rgb, proprio, norm, crop):
    img = torch.as_tensor(rgb).double().permute(0, 1, 4, 2, 3)
    v = torch.cat([ref_encoder(sd, f"encoders.{i}", img[:, i], crop) for i in range(img.shape[1])], -1)
    v = F.relu(ln(lin(v, sd, "visual_proj.0"), sd, "visual_proj.1"))
    p = torch.as_tensor(proprio).double()
    state = 2 * ((p - norm["obs_min"]) / (norm["obs_max"] - norm["obs_min"] + 1e-6) - 0.5)
    return torch.cat([state, v], -1)


def ref_block(sd, p, x, c):
    scale, shift = lin(silu(lin(c, sd, f"{p}.mlp.0")), sd, f"{p}.mlp.2").chunk(2, -1)
    h = F.conv1d(silu(gn(x, sd, f"{p}.norm1")), sd[f"{p}.conv1.weight"], sd[f"{p}.conv1.bias"], padding=1)
    h = h * (1 + scale[..., None]) + shift[..., None]
    return x + F.conv1d(
        silu(gn(h, sd, f"{p}.norm2")), sd[f"{p}.conv2.weight"], sd[f"{p}.conv2.bias"], padding=1
    )


def ref_net(sd, x, t, s):
    """epsilon / velocity [B, 8, 7] of the release's denoiser at (x, t, s); t [B] used as given."""
    i = torch.arange(32, dtype=torch.float64)
    arg = t.double()[:, None] * torch.exp(-i * math.log(1e4) / 31)[None]
    temb = lin(torch.cat([arg.sin(), arg.cos()], -1), sd, "time_embedding.1")
    temb = lin(0.5 * temb * (1 + torch.erf(temb / math.sqrt(2))), sd, "time_embedding.3")
    c = torch.cat([temb, F.relu(ln(lin(s, sd, "cond_proj.0"), sd, "cond_proj.1"))], -1)
    u = "unet"
    d0 = ref_block(
        sd,
        f"{u}.down_resblocks.0",
        F.conv1d(x.permute(0, 2, 1), sd[f"{u}.in_proj.weight"], sd[f"{u}.in_proj.bias"]),
        c,
    )
    d1 = ref_block(
        sd,
        f"{u}.down_resblocks.1",
        F.conv1d(d0, sd[f"{u}.down_samples.0.weight"], sd[f"{u}.down_samples.0.bias"], 2, 1),
        c,
    )
    d2 = ref_block(
        sd,
        f"{u}.down_resblocks.2",
        F.conv1d(d1, sd[f"{u}.down_samples.1.weight"], sd[f"{u}.down_samples.1.bias"], 2, 1),
        c,
    )
    up = F.conv_transpose1d(d2, sd[f"{u}.up_samples.0.weight"], sd[f"{u}.up_samples.0.bias"], 2, 1)
    h = ref_block(sd, f"{u}.up_resblocks.0", up + d1, c)
    up = F.conv_transpose1d(h, sd[f"{u}.up_samples.1.weight"], sd[f"{u}.up_samples.1.bias"], 2, 1)
    h = ref_block(sd, f"{u}.up_resblocks.1", up + d0, c)
    out = F.conv1d(silu(gn(h, sd, f"{u}.out_norm")), sd[f"{u}.out_proj.weight"], sd[f"{u}.out_proj.bias"])
    return out.permute(0, 2, 1)  # fmt: skip


def ref_alpha_bar():
    """cosine_beta_schedule(50): float64 betas on the grid linspace(0, 51, 51) / 51, clipped, cast to float32;
    then torch's float32 cumprod, which on the CPU accumulates in float64 and rounds each output."""
    x = np.linspace(0, 51, 51)
    f = np.cos((x / 51 + 0.008) / 1.008 * np.pi / 2) ** 2
    betas = np.clip(1 - f[1:] / f[:-1], 0, 0.999).astype(np.float32)
    return np.cumprod((1 - betas).astype(np.float64)).astype(np.float32)


def ref_ddim(sd, s, z, recompute=True):
    ab = torch.from_numpy(ref_alpha_bar()).double()
    x = z
    for t in range(45, -1, -5):
        a, a_prev = ab[t], (ab[t - 5] if t else torch.tensor(1.0, dtype=torch.float64))
        eps = ref_net(sd, x, torch.full((len(x),), float(t)), s)
        x0 = ((x - torch.sqrt(1 - a) * eps) / torch.sqrt(a)).clamp(-1, 1)
        if recompute:
            eps = (x - torch.sqrt(a) * x0) / torch.sqrt(1 - a)
        x = torch.sqrt(a_prev) * x0 + torch.sqrt(1 - a_prev) * eps
    return x


def ref_flow(sd, s, z):
    grid = torch.linspace(0, 1, 21, dtype=torch.float32).double()
    x = z
    for k in range(20):
        x = x + (grid[k + 1] - grid[k]) * ref_net(sd, x, grid[k].expand(len(x)), s)  # raw t, no clamp
    return x


def double_sd(policy):
    return {k: v.double() if v.is_floating_point() else v for k, v in policy.network.state_dict().items()}


# ---------------------------------------------------------------- tests
def test_release_layout_has_the_releases_entries_and_parameters():
    net = rl.BasePolicy(mimicgen_cfg()).network
    sd = net.state_dict()
    assert len(sd) == 344 and sum(p.numel() for p in net.parameters()) == 25_932_423
    assert sum(p.numel() for p in net.encoders[0].backbone.parameters()) == 11_176_512
    denoiser = sum(p.numel() for m in (net.cond_proj, net.time_embedding, net.unet) for p in m.parameters())
    assert denoiser == 3_521_223 and sum(v.numel() for k, v in sd.items() if "running" in k) == 19_200
    assert (
        sd["encoders.0.spatial_softmax.pos_x"].shape == (1, 9)
        and sd["encoders.1.spatial_softmax.temperature"] == 1
    )
    flow = rl.BasePolicy(
        mimicgen_cfg(policy="flow", image_size=240, crop=216, dropout=0.1)
    ).network.state_dict()
    assert flow["encoders.0.spatial_softmax.pos_y"].shape == (1, 49) and len(flow) == 344
    ab = rl.cosine_alpha_bar(50)
    assert ab.dtype == torch.float32 and np.array_equal(ab.numpy(), ref_alpha_bar())


def test_release_config_resolves_hydra_interpolations(tmp_path):
    """act_steps is ${horizon_steps}, model.denoising_steps ${denoising_steps}; model.ddim_steps is absent (10)."""
    settings, demos = bc.read_release_config(write_config(tmp_path / "c.yaml"), "stack_three")
    want = dict(policy="diffusion", cameras=CAMS, image_size=96, crop=84, dropout=0.0, ddpm_steps=50,
                ddim_steps=10, denoised_clip=1.0, camera_overrides=None)  # fmt: skip
    assert settings == want and type(settings["ddpm_steps"]) is int and demos == 200
    assert bc.release_policy_config(**settings)["ddpm_steps"] == 50


def test_eval_resolver_does_arithmetic_and_nothing_else(tmp_path):
    def config(ddim):  # the CONFIG with model.ddim_steps: {ddim}
        text = write_config(tmp_path / "c.yaml").read_text()
        (tmp_path / "e.yaml").write_text(
            text.replace("  predict_epsilon", f"  ddim_steps: {ddim}\n  predict_epsilon")
        )
        return tmp_path / "e.yaml"

    ok = config("${eval:'(${denoising_steps} + 10) // 2 ** 2 - -(-10) * 4 / 4'}")  # 60 // 4 - 10.0
    assert bc.read_release_config(ok, "stack_three")[0]["ddim_steps"] == 5
    marker = tmp_path / "marker"
    for bad in (f"__import__('os').system('touch {marker}')", "(1).__class__", "9 ** 9 ** 9", "5 % 3"):
        with pytest.raises(bc.ReleaseConfigError) as e:
            bc.read_release_config(config(f'${{eval:"{bad}"}}'), "stack_three")
        msg, want = str(e.value), ("e.yaml: model.ddim_steps cannot be resolved", "not arithmetic on numbers")
        assert "\n" not in msg and all(p in msg for p in want), msg
    assert not marker.exists()


def test_release_normaliser_is_reproduced(release):
    _, _, data, out, _ = release
    with h5py.File(data) as f:  # the first 3 demos by index: demo_0, demo_1 (not in mask/train), demo_2
        obs = np.concatenate([np.concatenate([f[f"data/{n}/obs/{k}"][:] for k in rl.PROPRIO_KEYS], 1)
                              for n in ("demo_0", "demo_1", "demo_2")])  # fmt: skip
        act = np.concatenate([f[f"data/{n}/actions"][:] for n in ("demo_0", "demo_1", "demo_2")])
    want = dict(obs_min=np.minimum(obs.min(0), 0), obs_max=np.maximum(obs.max(0), 0),
                action_min=np.minimum(act.min(0), 0), action_max=np.maximum(act.max(0), 0))  # fmt: skip
    npz = np.load(out.with_name(out.stem + "_normalization.npz"))
    meta = torch.load(out, weights_only=False)["meta"]
    for k, v in want.items():
        assert (
            npz[k].dtype == np.float64
            and np.array_equal(npz[k], v)
            and np.array_equal(meta["normalizer"][k], v)
        )
    assert (want["obs_min"] <= 0).all() and (want["action_max"] >= 0).all()


def test_import_loads_strictly_and_matches_the_float64_reference(release):
    _, _, _, out, model = release
    policy, ckpt = rl.load_base_policy(str(out), task="stack_three")
    meta = ckpt["meta"]
    assert (
        meta["arch"] == "release" and meta["render"]["image_size"] == 96 and meta["render"]["cameras"] == CAMS
    )
    assert meta["render"]["policy_env"]["camera_overrides"] is None and meta["release"]["epoch"] == 75
    policy = policy.double()
    rng = np.random.default_rng(2)
    rgb = rng.integers(0, 256, (3, 2, 96, 96, 3), dtype=np.uint8)
    proprio = rng.normal(0.3, 0.5, (3, 9))
    sd = {k.removeprefix("network."): v.double() if v.is_floating_point() else v for k, v in model.items()}
    norm = {k: torch.tensor(meta["normalizer"][k], dtype=torch.float64) for k in ("obs_min", "obs_max")}
    s = policy.features(rgb, proprio)
    s_ref = ref_features(sd, rgb, proprio, norm, 84)
    assert s.dtype == torch.float64 and (s - s_ref).abs().max() < 1e-9
    z = torch.randn(3, 8, 7, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    a, a_ref = policy.sample(s_ref, z), ref_ddim(sd, s_ref, z)
    assert (a - a_ref).abs().max() < 1e-9
    assert (a - ref_ddim(sd, s_ref, z, recompute=False)).abs().max() > 1e-3  # the recomputation matters here


def test_flow_sampler_feeds_raw_time_and_does_not_clamp():
    cfg = mimicgen_cfg(policy="flow", image_size=240, crop=216, dropout=0.1)
    policy = rl.BasePolicy(cfg).eval().double()
    torch.manual_seed(3)
    with torch.no_grad():
        policy.network.unet.out_proj.weight.mul_(30)  # velocities large enough to leave [-1, 1]
    sd = double_sd(policy)
    rgb = np.random.default_rng(4).integers(0, 256, (2, 2, 240, 240, 3), dtype=np.uint8)
    norm = {"obs_min": policy.obs_min, "obs_max": policy.obs_max}
    s = policy.features(rgb, np.zeros((2, 9)))
    assert (s - ref_features(sd, rgb, np.zeros((2, 9)), norm, 216)).abs().max() < 1e-9
    z = torch.randn(2, 8, 7, dtype=torch.float64)
    a = policy.sample(s, z)
    assert (a - ref_flow(sd, s, z)).abs().max() < 1e-9 and a.abs().max() > 1


def test_converter_round_trip_gives_the_releases_file_back(release):
    path, _, _, out, model = release
    policy, _ = rl.load_base_policy(str(out))
    back = bc.export_release(policy, epoch=75)
    assert back["model"].keys() == model.keys()
    assert all(
        torch.equal(back["model"][k], model[k]) and back["model"][k].dtype == model[k].dtype for k in model
    )
    ckpt = torch.load(out, weights_only=False)
    assert all(torch.equal(ckpt["ema"][k], ckpt["model"][k]) for k in ckpt["model"])  # ema := model


def run_import(*flags):
    return subprocess.run(
        [sys.executable, str(ROOT / "bc_pretrain.py"), *flags], capture_output=True, text=True, timeout=120
    )


@pytest.fixture(scope="module")
def bad_inputs(release, tmp_path_factory):
    d = tmp_path_factory.mktemp("bad")
    path, _, _, _, model = release
    torch.save(
        {"epoch": 1, "model": {k: v for k, v in model.items() if "running_var" not in k}}, d / "missing.pt"
    )
    write_config(d / "cams.yaml", cam0="frontview_image")
    write_config(d / "flow.yaml", target="FlowMatchingModel")
    write_config(d / "unresolved.yaml", target="${now:%Y-%m-%d}")  # a Hydra resolver, not the release's
    (d / "broken.yaml").write_text(
        write_config(d / "b.yaml").read_text().replace("  _target_: hire", "  _target_: [hire")
    )
    write_dataset(d / "small.hdf5", size=84, names=("demo_0", "demo_1", "demo_2"), steps=2)
    write_dataset(d / "other.hdf5", env_name="Threading_D0", size=96, names=("demo_0",), steps=2)
    return d


CASES = {
    "missing": (dict(ckpt="missing.pt"), ["missing 40 keys", "network.encoders.0.backbone.1.running_var"]),
    "task": (dict(task="tool_hang"), ["--task tool_hang", "FlowMatchingModel"]),
    "size": (dict(data="small.hdf5"), ["84 px agentview images", "96 px", "collect_demos.py"]),
    "cams": (dict(config="cams.yaml"), ["cameras ['frontview', 'robot0_eye_in_hand']"]),
    "env": (dict(data="other.hdf5"), ["Threading_D0"]),
    "unresolved": (dict(config="unresolved.yaml"), ["model._target_ cannot be resolved", "type now"]),
    "yaml": (dict(config="broken.yaml"), ["broken.yaml is not Hydra YAML", "line 9", ".hydra/config.yaml"]),
}


def import_flags(release, bad, case, out):
    path, config, data, _, _ = release
    flags = dict(task="stack_three", ckpt=path, config=config, data=data)
    flags.update({k: v if k == "task" else bad / v for k, v in CASES[case][0].items()})
    return bc.Args(task=flags["task"], import_release=str(flags["ckpt"]), release_config=str(flags["config"]),
                   dataset=str(flags["data"]), output=str(out))  # fmt: skip


@pytest.mark.parametrize("case", ["missing", "task", "size"])
def test_mismatches_are_refused_in_one_line_by_the_cli(release, bad_inputs, tmp_path, case):
    a = import_flags(release, bad_inputs, case, tmp_path / "x.pt")
    result = run_import("--task", a.task, "--import-release", a.import_release, "--release-config",
                        a.release_config, "--dataset", a.dataset, "--output", a.output)  # fmt: skip
    assert_one_line_error(result, *CASES[case][1])
    assert not (tmp_path / "x.pt").exists()


@pytest.mark.parametrize("case", ["cams", "env", "unresolved", "yaml"])
def test_mismatches_are_refused_in_one_line(release, bad_inputs, tmp_path, case):
    """The same refusals in-process (each CLI run costs seconds of imports): one line, nothing written."""
    with pytest.raises((bc.DatasetError, bc.CheckpointError, ValueError)) as e:
        bc.import_release(import_flags(release, bad_inputs, case, tmp_path / "x.pt"))
    assert "\n" not in str(e.value) and all(p in str(e.value) for p in CASES[case][1]), str(e.value)
    assert not list(tmp_path.iterdir())


def test_release_env_denormalises_actions_and_moves_the_camera():
    policy_env = {"action_min": [-0.5] * 6 + [-1.0], "action_max": [0.25] * 6 + [1.0],
                  "camera_overrides": bc.RELEASE_TOOL_HANG_CAMERAS}  # fmt: skip
    env = rl.RobosuiteEnv("lift", cameras=(), policy_env=policy_env)
    plain = rl.RobosuiteEnv("lift", cameras=())
    try:
        model = env.env.sim.model
        i = model.camera_name2id("robot0_eye_in_hand")
        assert model.cam_fovy[i] == 90 and np.allclose(model.cam_pos[i], [0.1, 0, -0.03])
        assert env.policy_env == policy_env
        a = np.random.default_rng(5).uniform(-1, 1, 7)
        env.reset(seed=7), plain.reset(seed=7)
        lo, hi = np.array(policy_env["action_min"]), np.array(policy_env["action_max"])
        obs, *_ = env.step(a)
        ref, *_ = plain.step((a + 1) / 2 * (hi - lo) + lo)
        assert np.array_equal(obs["proprio"], ref["proprio"])
        obs2, *_ = plain.step(a)
        assert not np.array_equal(obs2["proprio"], obs["proprio"])
    finally:
        env.close(), plain.close()


def test_bc_pretrain_trains_the_release_network_and_an_rl_script_finetunes_it(lift_file, tmp_path):
    out = tmp_path / "lift_release.pt"
    bc.train(bc.Args(task="lift", dataset=str(lift_file), output=str(out), train_steps=2,
                     batch_size=4, warmup_steps=1, log_every=1, eval_episodes=0, save_every=2))  # fmt: skip
    policy, ckpt = rl.load_base_policy(str(out), task="lift")
    assert isinstance(policy, rl.BasePolicy) and ckpt["meta"]["arch"] == "release"
    assert ckpt["meta"]["config"]["crop"] == 29  # 0.9 of 32 px (the release's crops are for 96 / 240 px)
    ema_bn = ckpt["ema"]["network.encoders.0.backbone.1.running_mean"]
    assert (
        torch.equal(ema_bn, ckpt["model"]["network.encoders.0.backbone.1.running_mean"])
        and ema_bn.abs().sum() > 0
    )
    rl_out = tmp_path / "rl.pt"
    args = rl.Args(task="lift", base_policy=str(out), num_envs=1, num_eval_envs=1, batch_size=8,
                   updates_per_iteration=1, hidden_dim=32, num_critics=2, random_z_iterations=2, eval_every=0,
                   eval_episodes=0, log_every=10, save_every=6, buffer_size=1000, expert_share_iterations=5,
                   total_iterations=6, output=str(rl_out))  # fmt: skip
    rl.train(args)
    run = torch.load(rl_out, weights_only=False)
    assert run["iteration"] == 6 and run["meta"]["render"]["policy_env"] == policy.env_side()
    # the expert replay holds the demos' chunks in the policy's (normalised) action space
    expert = rl.ExpertDemos(str(lift_file), "lift", 1, policy, ckpt["meta"]["render"])
    with h5py.File(lift_file) as f:
        first = f[f"data/{expert.names[0]}/actions"][:8].astype(np.float32)
    lo, hi = (
        np.array(ckpt["meta"]["normalizer"]["action_min"]),
        np.array(ckpt["meta"]["normalizer"]["action_max"]),
    )
    want = (2 * (first - lo) / (hi - lo + 1e-6) - 1).astype(np.float32).reshape(-1)
    assert np.abs(expert.replay.actions[0, 0] - want).max() < 1e-6 and not np.allclose(
        want, first.reshape(-1)
    )
