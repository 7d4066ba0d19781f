"""gcr_dice_rl.py: the GCR(SC) reward model (encoder layouts, --reward-init loading, VIP loss against a loop
reference, goal contrast, reward rule, state dict) and the recipe on the real pipeline (docs/DESIGN.md §6).
CPU, one thread, small images and widths."""

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

import gcr_dice_rl as gc
from conftest import assert_timeouts_are_done, read_rows
from gcr_dice_rl import (
    CLIPAttentionPool,
    GCRReward,
    ResNetEncoder,
    RewardInitError,
    goal_contrast_loss,
    load_reward_init,
    phi,
    sample_vip_tuples,
    vip_loss,
)

torch.set_num_threads(1)


def n_params(model):
    return sum(p.numel() for p in model.parameters())


def torchvision_keys(depth, fc=False):
    """torchvision resnet{18,50} state-dict keys, written out from the architecture (not from our module)."""

    def bn(name):
        return [
            f"{name}.{s}" for s in ("weight", "bias", "running_mean", "running_var", "num_batches_tracked")
        ]

    keys = ["conv1.weight", *bn("bn1")]
    blocks, convs = ((2, 2, 2, 2), 2) if depth == 18 else ((3, 4, 6, 3), 3)
    for li, nb in enumerate(blocks, start=1):
        for b in range(nb):
            p = f"layer{li}.{b}"
            for c in range(1, convs + 1):
                keys += [f"{p}.conv{c}.weight", *bn(f"{p}.bn{c}")]
            if b == 0 and (depth == 50 or li > 1):  # torchvision: a projection shortcut where shapes change
                keys += [f"{p}.downsample.0.weight", *bn(f"{p}.downsample.1")]
    return keys + (["fc.weight", "fc.bias"] if fc else [])


def analytic_resnet_params(depth):
    """Trunk parameters (no fc) from the architecture: conv kernels + 2 per BatchNorm channel."""
    total = 3 * 64 * 49 + 2 * 64  # 7x7 stem conv + bn1
    inplanes = 64
    for i, nb in enumerate((2, 2, 2, 2) if depth == 18 else (3, 4, 6, 3)):
        planes = 64 * 2**i
        for b in range(nb):
            if depth == 18:
                total += inplanes * planes * 9 + planes * planes * 9 + 4 * planes
                out = planes
            else:
                out = 4 * planes
                total += inplanes * planes + planes * planes * 9 + planes * out + 2 * (2 * planes + out)
            if b == 0 and inplanes != out:
                total += inplanes * out + 2 * out
            inplanes = out
    return total


# ---------------------------------------------------------------- encoder
def test_resnet50_torchvision_layout_matches_torchvision():
    model = ResNetEncoder(depth=50)
    # torchvision resnet50: 25,557,032 parameters, of which fc holds 2048 * 1000 + 1000 = 2,049,000.
    assert n_params(model) == analytic_resnet_params(50) == 23_508_032
    assert list(model.state_dict()) == torchvision_keys(50)  # names and order, 318 entries
    assert model.state_dict()["layer2.0.conv2.weight"].shape == (128, 128, 3, 3)  # v1.5: stride on the 3x3
    assert model.layer2[0].conv2.stride == (2, 2) and model.layer2[0].conv1.stride == (1, 1)
    model.eval()
    with torch.no_grad():
        e = model(torch.randint(0, 256, (2, 32, 32, 3), dtype=torch.uint8))
    assert e.shape == (2, 2048) and model.out_dim == 2048


def test_resnet18_and_vip_style_fc():
    model = ResNetEncoder(depth=18)
    assert n_params(model) == analytic_resnet_params(18) == 11_176_512  # torchvision 11,689,512 - fc 513,000
    assert list(model.state_dict()) == torchvision_keys(18)
    with_fc = ResNetEncoder(depth=18, out_dim=1024)
    assert list(with_fc.state_dict()) == torchvision_keys(18, fc=True)
    with torch.no_grad():
        e = with_fc.eval()(np.random.default_rng(0).integers(0, 256, (3, 40, 48, 3), dtype=np.uint8))
    assert e.shape == (3, 1024)


def test_clip_layout_matches_liv_rn50():
    model = ResNetEncoder(depth=50, layout="clip")
    sd = model.state_dict()
    # CLIP RN50 visual: 3-conv stem 28,768 + bottlenecks 23,498,496 + attention pool 14,789,632.
    assert n_params(model) == 38_316_896
    for key, shape in {
        "conv1.weight": (32, 3, 3, 3),
        "conv2.weight": (32, 32, 3, 3),
        "conv3.weight": (64, 32, 3, 3),
        "bn3.running_var": (64,),
        "layer1.0.downsample.0.weight": (256, 64, 1, 1),
        "layer2.0.downsample.1.running_mean": (512,),
        "layer4.2.bn3.weight": (2048,),
        "attnpool.positional_embedding": (50, 2048),
        "attnpool.q_proj.weight": (2048, 2048),
        "attnpool.c_proj.weight": (1024, 2048),
    }.items():
        assert sd[key].shape == shape, key
    assert not any(".-1." in k for k in sd)  # the anti-aliasing pools hold no parameters
    assert model.layer2[0].conv2.stride == (1, 1)  # CLIP: stride 1 everywhere, AvgPool downsamples
    assert model.attnpool.heads == 32
    small = ResNetEncoder(depth=50, layout="clip", width=8, image_size=64).eval()
    with torch.no_grad():
        e = small(torch.randint(0, 256, (2, 48, 48, 3), dtype=torch.uint8))  # resized to 64 inside
    assert e.shape == (2, 1024)


def test_attention_pool_matches_torch_multi_head_attention():
    torch.manual_seed(0)
    pool = CLIPAttentionPool(grid=2, embed_dim=32, heads=4, out_dim=16)
    x = torch.randn(3, 32, 2, 2)
    t = x.flatten(2).permute(2, 0, 1)  # (HW)NC, CLIP's formulation with torch's MHA
    t = torch.cat([t.mean(0, keepdim=True), t]) + pool.positional_embedding[:, None]
    ref, _ = F.multi_head_attention_forward(
        query=t[:1], key=t, value=t, embed_dim_to_check=32, num_heads=4,
        q_proj_weight=pool.q_proj.weight, k_proj_weight=pool.k_proj.weight, v_proj_weight=pool.v_proj.weight,
        in_proj_weight=None, in_proj_bias=torch.cat([pool.q_proj.bias, pool.k_proj.bias, pool.v_proj.bias]),
        bias_k=None, bias_v=None, add_zero_attn=False, dropout_p=0.0, out_proj_weight=pool.c_proj.weight,
        out_proj_bias=pool.c_proj.bias, use_separate_proj_weight=True, training=False, need_weights=False,
    )  # fmt: skip
    torch.testing.assert_close(pool(x), ref[0], rtol=1e-5, atol=1e-6)


def test_preprocess_normalisation_and_resize():
    clip = ResNetEncoder(depth=50, layout="clip", width=8, image_size=64)
    white = np.full((1, 40, 80, 3), 255, np.uint8)
    x = clip.preprocess(white)
    assert x.shape == (1, 3, 64, 64)  # shorter side to 64, centre crop
    want = (1 - torch.tensor([0.48145466, 0.4578275, 0.40821073])) / torch.tensor(
        [0.26862954, 0.26130258, 0.27577711]
    )
    torch.testing.assert_close(x[0, :, 10, 10], want)
    tv = ResNetEncoder(depth=18, width=8)
    x = tv.preprocess(np.zeros((2, 24, 24, 3), np.uint8))
    assert x.shape == (2, 3, 24, 24)  # no resize by default
    torch.testing.assert_close(
        x[0, :, 0, 0], -torch.tensor([0.485, 0.456, 0.406]) / torch.tensor([0.229, 0.224, 0.225])
    )
    with pytest.raises(ValueError, match="uint8"):
        tv.preprocess(np.zeros((2, 24, 24, 3), np.float32))


# ---------------------------------------------------------------- losses
def vip_loss_reference(e0, et, et1, eg, r, gamma):
    """Slow, obviously-correct VIP loss: python loops and floats."""

    def v(a, g):
        return -math.sqrt(sum((x - y) ** 2 for x, y in zip(a, g)))

    n = len(r)
    first = (1 - gamma) * sum(-v(e0[i], eg[i]) for i in range(n)) / n
    terms = [-(r[i] + gamma * v(et1[i], eg[i]) - v(et[i], eg[i])) for i in range(n)]
    m = max(terms)
    return first + m + math.log(sum(math.exp(x - m) for x in terms) / n)


def test_vip_loss_matches_loop_reference():
    g = torch.Generator().manual_seed(0)
    e0, et, et1, eg = (torch.randn(6, 5, generator=g, dtype=torch.float64) for _ in range(4))
    r = torch.tensor([-1, -1, 0, -1, -1, 0], dtype=torch.float64)
    et[2] = eg[2]  # o_t is the goal where r = 0
    for gamma in (0.98, 0.5):
        ref = vip_loss_reference(e0.tolist(), et.tolist(), et1.tolist(), eg.tolist(), r.tolist(), gamma)
        assert vip_loss(e0, et, et1, eg, r, gamma).item() == pytest.approx(ref, rel=1e-12)
    # Large distances: exp would overflow in float32 without the log-sum-exp form.
    big = 200.0
    loss = vip_loss(
        (e0 * big).float(), (et * big).float(), (et1 * big).float(), (eg * big).float(), r.float()
    )
    ref = vip_loss_reference(*((t * big).tolist() for t in (e0, et, et1, eg)), r.tolist(), 0.98)
    assert torch.isfinite(loss) and loss.item() == pytest.approx(ref, rel=1e-5)


def test_vip_loss_gradient_finite_when_state_is_goal():
    e = torch.randn(4, 8, requires_grad=True)
    eg = e.detach().clone()
    eg.requires_grad_(True)
    loss = vip_loss(e, e, e, eg, torch.zeros(4))  # every distance is 0
    loss.backward()
    assert torch.isfinite(e.grad).all() and torch.isfinite(eg.grad).all()


def test_vip_sampler_draws_tuples_from_one_demo():
    # Pixel value encodes (demo, frame): demo d, frame k -> value 10 * d + k.
    lengths = [3, 5, 7]
    demos = [
        np.stack([np.full((2, 2, 3), 10 * d + k, np.uint8) for k in range(n)]) for d, n in enumerate(lengths)
    ]
    o0, ot, ot1, g, r = sample_vip_tuples(demos, 4000, np.random.default_rng(0))
    d, t, t1, k0, kg = (
        ot[:, 0, 0, 0] // 10,
        ot[:, 0, 0, 0] % 10,
        ot1[:, 0, 0, 0] % 10,
        o0[:, 0, 0, 0],
        g[:, 0, 0, 0],
    )
    last = np.array(lengths)[d] - 1
    assert (ot1[:, 0, 0, 0] // 10 == d).all() and (k0 == 10 * d).all() and (kg == 10 * d + last).all()
    np.testing.assert_array_equal(t1, np.minimum(t + 1, last))
    np.testing.assert_array_equal(r, np.where(t == last, 0.0, -1.0))
    assert r.dtype == np.float32 and set(np.unique(d)) == {0, 1, 2}
    counts = np.bincount(t[d == 2], minlength=7)
    assert (counts > 0).all()  # t covers 0 .. T-1, the goal included


def test_contrast_gradient_step_raises_positive_and_lowers_negative_cosine():
    torch.manual_seed(0)
    ga, gb, gn, f = (torch.randn(8, 16, requires_grad=True) for _ in range(4))
    loss, l_pos, l_neg = goal_contrast_loss(ga, gb, gn, f, pos_weight=1.0, neg_weight=1.0)
    assert loss.item() == pytest.approx(l_pos.item() + l_neg.item())
    loss.backward()
    with torch.no_grad():
        before_pos, before_neg = F.cosine_similarity(ga, gb), F.cosine_similarity(gn, f)
        for t in (ga, gb, gn, f):
            t -= 0.5 * t.grad
        assert (F.cosine_similarity(ga, gb) > before_pos).all()
        assert (F.cosine_similarity(gn, f) < before_neg).all()
    # Weights scale the terms; no failures means no negative term.
    loss2, _, l_neg2 = goal_contrast_loss(ga, gb, None, None, pos_weight=2.0, neg_weight=3.0)
    assert l_neg2.item() == 0.0 and loss2.item() == pytest.approx(2.0 * (1 - phi(ga, gb)).mean().item())


def test_phi_is_rescaled_cosine():
    a, b = (
        torch.tensor([[1.0, 0.0], [1.0, 0.0], [2.0, 0.0]]),
        torch.tensor([[0.0, 3.0], [-1.0, 0.0], [5.0, 0.0]]),
    )
    torch.testing.assert_close(phi(a, b), torch.tensor([0.5, 0.0, 1.0]))


# ---------------------------------------------------------------- GCRReward
def make_demos(n=3, length=6, size=16, seed=0):
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 256, (length + i, size, size, 3), dtype=np.uint8) for i in range(n)]


def make_gcr(seed=0, **kw):
    torch.manual_seed(seed)
    kw = {"batch_size": 4, "lr": 1e-3, "seed": seed, **kw}
    return GCRReward(ResNetEncoder(depth=18, width=8), make_demos(), **kw)


def contrast_terms(model, a, b, n, f):
    """(L_pos, L_neg) of fixed image pairs, with train-mode BatchNorm as in the update itself."""
    with torch.no_grad():
        e = model(torch.from_numpy(np.concatenate([a, b, n, f]))).split(len(a))
    return (1 - phi(e[0], e[1])).mean().item(), phi(e[3], e[2]).mean().item()


def test_contrast_through_the_encoder_moves_phi_the_right_way():
    for seed in range(3):
        gcr = make_gcr(seed=seed, vip_weight=0.0, lr=1e-3)
        rng = np.random.default_rng(seed + 10)
        gcr.add_failed_episode(rng.integers(0, 256, (8, 16, 16, 3), dtype=np.uint8))
        goals = np.stack([d[-1] for d in gcr.demos])  # one successful goal per demo
        pairs = goals[[0, 0, 1, 1]], goals[[1, 2, 2, 0]], goals[[0, 1, 2, 0]], np.stack(gcr.failures)[:4]
        pos0, neg0 = contrast_terms(gcr.model, *pairs)
        m = gcr.update(5)
        pos1, neg1 = contrast_terms(gcr.model, *pairs)
        assert pos1 < pos0 and neg1 < neg0, (seed, pos0, pos1, neg0, neg1)
        assert m["vip"] > 0 and m["neg"] > 0 and m["loss"] == pytest.approx(m["pos"] + m["neg"], rel=1e-5)


def test_pretrain_uses_no_failures_and_losses_are_finite():
    gcr = make_gcr()
    gcr.add_failed_episode(np.zeros((5, 16, 16, 3), np.uint8))
    m = gcr.pretrain(2)
    assert m["neg"] == 0.0 and all(math.isfinite(v) for v in m.values()) and gcr.steps == 2
    assert gcr.update(1)["neg"] > 0


def test_reward_formula_expert_rows_and_one_snapshot():
    gcr = make_gcr()
    gcr.pretrain(1)  # non-trivial BatchNorm running statistics
    rng = np.random.default_rng(2)
    s, s1, g = (rng.integers(0, 256, (5, 16, 16, 3), dtype=np.uint8) for _ in range(3))
    s1[3] = s[3]  # s' == s: the shaping term must vanish exactly
    r_sparse = np.array([0, 1, 0, 1, 0], np.float32)
    expert = np.array([False, False, False, False, True])

    calls = []
    forward = gcr.model.forward
    gcr.model.forward = lambda x: (calls.append(len(x)), forward(x))[1]
    r = gcr.reward(s, s1, r_sparse, g, expert=expert)
    assert calls == [15]  # s, s' and g in one forward pass: one snapshot for both Phi terms
    del gcr.model.forward
    assert gcr.model.training  # the training mode is restored

    gcr.model.eval()
    with torch.no_grad():
        e_s, e_s1, e_g = (gcr.model(torch.from_numpy(a)) for a in (s, s1, g))
    gcr.model.train()
    want = 10 * (r_sparse + (phi(e_s1, e_g) - phi(e_s, e_g)).numpy())
    want[4] = 10 * r_sparse[4]
    np.testing.assert_allclose(r, want, rtol=1e-5, atol=1e-5)
    assert r.dtype == np.float32 and r[3] == pytest.approx(10.0, abs=1e-6)
    np.testing.assert_array_equal(gcr.expert_reward(r_sparse), 10 * r_sparse)
    # Eval-mode snapshot: a row's reward does not depend on the rest of the batch (train-mode BN would).
    r0 = gcr.reward(s[:1], s1[:1], r_sparse[:1], g[:1])
    assert r0[0] == pytest.approx(r[0], abs=1e-5)


def test_goals_are_successful_frames():
    gcr = make_gcr()
    finals = {d[-1].tobytes() for d in gcr.demos}
    goals = gcr.sample_goals(6)
    assert goals.shape == (6, 16, 16, 3) and all(x.tobytes() in finals for x in goals)
    seg = make_gcr(goal_segment=2)
    tails = {d[k].tobytes() for d in seg.demos for k in (-1, -2)}
    assert all(x.tobytes() in tails for x in seg.sample_goals(20))


def test_failure_fifo_keeps_terminal_segments_and_capacity():
    gcr = make_gcr(fail_segment=2, fail_capacity=5)
    for ep in range(4):
        gcr.add_failed_episode(np.stack([np.full((16, 16, 3), 10 * ep + k, np.uint8) for k in range(4)]))
    assert [int(f[0, 0, 0]) for f in gcr.failures] == [13, 22, 23, 32, 33]  # last 2 of each, oldest dropped
    with pytest.raises(ValueError):
        gcr.add_failed_episode(np.zeros((3, 8, 8, 3), np.uint8))


def test_state_dict_round_trip_resumes_identically(tmp_path):
    a = make_gcr(seed=3)
    a.add_failed_episode(np.random.default_rng(4).integers(0, 256, (6, 16, 16, 3), dtype=np.uint8))
    a.update(1)
    torch.save(a.state_dict(), tmp_path / "gcr.pt")
    a.update(2)
    goals_a = a.sample_goals(3)

    b = make_gcr(seed=99)  # other initial weights and RNG: everything must come from the file
    b.load_state_dict(torch.load(tmp_path / "gcr.pt", weights_only=True))
    assert len(b.failures) == 4 and b.steps == 1
    np.testing.assert_array_equal(np.stack(b.failures), np.stack(a.failures))
    b.update(2)
    for (k, va), vb in zip(a.model.state_dict().items(), b.model.state_dict().values()):
        torch.testing.assert_close(va, vb, msg=k)
    np.testing.assert_array_equal(b.sample_goals(3), goals_a)
    with pytest.raises(ValueError, match="other settings"):
        make_gcr(fail_segment=7).load_state_dict(a.state_dict())


# ---------------------------------------------------------------- --reward-init
def test_load_reward_init_liv_layout_round_trip(tmp_path):
    src = ResNetEncoder(depth=50, layout="clip", width=8, image_size=64)
    with torch.no_grad():
        for p in src.parameters():
            p.normal_()
    # LIV's model.pt: DataParallel(LIV) keys, CLIP's text tower beside the image tower, fp16 weights.
    liv = {f"module.model.visual.{k}": (v.half() if v.ndim >= 2 else v) for k, v in src.state_dict().items()}
    liv |= {"module.model.transformer.resblocks.0.attn.in_proj_weight": torch.zeros(6, 2)}
    liv |= {
        "module.model.logit_scale": torch.tensor(1.0),
        "module.model.token_embedding.weight": torch.zeros(3, 2),
    }
    path = tmp_path / "model.pt"
    torch.save({"liv": liv, "optimizer": {"state": {}, "param_groups": []}, "global_step": 7}, path)

    dst = ResNetEncoder(depth=50, layout="clip", width=8, image_size=64)
    info = load_reward_init(dst, path)
    assert info == {
        "container": "liv",
        "prefix": "model.visual.",
        "loaded": len(src.state_dict()),
        "dropped": 3,
    }
    for (k, va), vb in zip(src.state_dict().items(), dst.state_dict().values()):
        want = va.half().float() if va.ndim >= 2 else va
        torch.testing.assert_close(vb, want.to(vb.dtype), msg=k)


@pytest.mark.parametrize("wrap", ["bare", "state_dict", "vip"])
def test_load_reward_init_torchvision_layouts(tmp_path, wrap):
    src = ResNetEncoder(depth=18, width=8, out_dim=32)
    with torch.no_grad():
        src.fc.weight.normal_()
    sd = src.state_dict()
    obj = {
        "bare": sd,
        "state_dict": {"state_dict": {f"module.{k}": v for k, v in sd.items()}, "epoch": 3},
        "vip": {"vip": {f"module.convnet.{k}": v for k, v in sd.items()}},  # VIP's model.pt layout
    }[wrap]
    torch.save(obj, tmp_path / "init.pt")
    dst = ResNetEncoder(depth=18, width=8, out_dim=32)
    load_reward_init(dst, tmp_path / "init.pt")
    for (k, va), vb in zip(sd.items(), dst.state_dict().values()):
        torch.testing.assert_close(va, vb, msg=k)


def test_load_reward_init_mismatch_is_one_clear_line(tmp_path):
    torch.save({"state_dict": ResNetEncoder(depth=18, width=8).state_dict()}, tmp_path / "r18.pt")
    with pytest.raises(RewardInitError) as err:
        load_reward_init(ResNetEncoder(depth=50, width=8), tmp_path / "r18.pt")
    msg = str(err.value)
    assert "\n" not in msg and "missing (layer1.0.conv3.weight" in msg and "mis-shaped (" in msg
    assert "unexpected" not in msg and "expected a torchvision-layout ResNet-50" in msg
    torch.save(ResNetEncoder(depth=18, width=8, out_dim=16).state_dict(), tmp_path / "fc.pt")
    with pytest.raises(RewardInitError, match=r": 2 unexpected \(fc.weight, fc.bias\); expected") as err:
        load_reward_init(ResNetEncoder(depth=18, width=8), tmp_path / "fc.pt")
    assert "no fc" in str(err.value)

    clip_sd = ResNetEncoder(depth=50, layout="clip", width=8, image_size=64).state_dict()
    torch.save({"liv": {f"module.model.visual.{k}": v for k, v in clip_sd.items()}}, tmp_path / "liv.pt")
    with pytest.raises(RewardInitError, match="use ResNetEncoder\\(depth=50, layout='clip'\\)"):
        load_reward_init(ResNetEncoder(depth=50, width=8), tmp_path / "liv.pt")
    with pytest.raises(RewardInitError, match="grid differs") as err:
        load_reward_init(ResNetEncoder(depth=50, layout="clip", width=8, image_size=96), tmp_path / "liv.pt")
    assert "\n" not in str(err.value)

    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(RewardInitError, match="not a torch tensor checkpoint"):
        load_reward_init(ResNetEncoder(depth=18, width=8), tmp_path / "junk.pt")
    with pytest.raises(RewardInitError, match="no such file"):
        load_reward_init(ResNetEncoder(depth=18, width=8), tmp_path / "missing.pt")


def test_reward_init_file_picks_the_encoder_layout(tmp_path):
    clip = ResNetEncoder(depth=50, layout="clip", width=8, image_size=64)
    torch.save(
        {"liv": {f"module.model.visual.{k}": v for k, v in clip.state_dict().items()}}, tmp_path / "l.pt"
    )
    state, info = gc.read_reward_init(tmp_path / "l.pt")
    model = gc.reward_encoder_for(state, depth=18, width=64)  # the file decides: LIV's tower, its grid
    assert (model.layout, model.depth, model.width, model.image_size) == ("clip", 50, 8, 64)
    load_reward_init(model, tmp_path / "l.pt", state, info)
    vip = ResNetEncoder(depth=18, width=8, out_dim=24)
    torch.save({"vip": {f"module.convnet.{k}": v for k, v in vip.state_dict().items()}}, tmp_path / "v.pt")
    model = gc.reward_encoder_for(gc.read_reward_init(tmp_path / "v.pt")[0], depth=18, width=8)
    assert (model.layout, model.out_dim) == ("torchvision", 24)
    assert gc.reward_encoder_for(None, depth=50, width=16).out_dim == 16 * 32  # from scratch: 2048 at 64


# ---------------------------------------------------------------- the recipe on the real pipeline
TINY_GCR = dict(reward_backbone="resnet18", reward_width=8, reward_batch_size=4, reward_pretrain_steps=3)


@pytest.fixture()
def recipe_parts(trained):
    base, ckpt = gc.load_base_policy(trained[0], task="lift")
    expert = gc.ExpertDemos(ckpt["meta"]["dataset"], "lift", None, base, ckpt["meta"]["render"])
    return base, expert


def test_defaults_resolve_for_paper_and_cpu_scale(recipe_parts, capsys):
    base, expert = recipe_parts
    args = gc.Args(task="lift", cpu_scale=True, reward_pretrain_steps=2)
    recipe = gc.RewardRecipe(args, 1, base, expert)
    assert (args.reward_backbone, args.reward_width, args.reward_lr) == ("resnet18", 16, 1e-4)
    assert recipe.gcr.steps == 2 and "GCR pretrain 2/2" in capsys.readouterr().out  # explicit flag wins
    assert gc.GCR_DEFAULTS["reward_backbone"] == "resnet50" and gc.GCR_DEFAULTS["reward_width"] == 64


def test_recipe_scales_expert_chunks_like_online_ones(recipe_parts):
    """Expert chunks store 10 r_sparse: the same scale as the online rewards 10 (r_sparse + dPhi)."""
    base, expert = recipe_parts
    recipe = gc.RewardRecipe(gc.Args(task="lift", **TINY_GCR), 1, base, expert)
    r = np.array([0.0, 1.0, 0.0, 1.0], np.float32)
    np.testing.assert_array_equal(recipe.expert_rewards(r), 10.0 * r)


def test_recipe_reward_goals_failures_and_resume(recipe_parts):
    base, expert = recipe_parts
    args = gc.Args(task="lift", fail_segment=2, **TINY_GCR)
    recipe = gc.RewardRecipe(args, 2, base, expert)
    assert recipe.gcr.steps == 3 and len(recipe.gcr.demos) == len(expert.names)  # pretrained at start-up
    finals = {d[-1].tobytes() for d in recipe.gcr.demos}
    rng = np.random.default_rng(0)
    frames = lambda: {"rgb": rng.integers(0, 256, (2, 2, 32, 32, 3), dtype=np.uint8)}  # noqa: E731
    obs = frames()
    recipe.reset(obs, np.array([True, True]))
    goal = recipe.goal.copy()
    assert all(g.tobytes() in finals for g in goal)
    nxt = frames()
    want = 10 * (
        np.array([1.0, 0.0]) + recipe.gcr.phi(nxt["rgb"][:, 0], goal) - recipe.gcr.phi(obs["rgb"][:, 0], goal)
    )
    r = recipe(nxt, np.array([1.0, 0.0]), np.array([True, False]), np.array([False, False]))
    np.testing.assert_allclose(r, want, rtol=1e-5, atol=1e-5)
    assert len(recipe.gcr.failures) == 0  # no episode ended in failure yet
    third = frames()
    recipe(third, np.zeros(2), np.array([False, False]), np.array([False, True]))  # env 1 times out
    assert len(recipe.gcr.failures) == 2  # its last fail_segment frames (chunk boundaries)
    np.testing.assert_array_equal(recipe.gcr.failures[-1], third["rgb"][1, 0])
    np.testing.assert_array_equal(recipe.gcr.failures[0], nxt["rgb"][1, 0])
    recipe.reset(third, np.array([False, True]))
    np.testing.assert_array_equal(recipe.goal[0], goal[0])  # the running episode keeps its goal
    np.testing.assert_array_equal(recipe.expert_rewards(np.array([0.0, 1.0])), [0.0, 10.0])
    stats = recipe.update(0, [0.0])
    assert recipe.gcr.steps == 4 and stats["gcr/neg"] > 0 and stats["gcr/failure_frames"] == 2

    again = gc.RewardRecipe(gc.Args(task="lift", fail_segment=2, resume="x", **TINY_GCR), 2, base, expert)
    assert again.gcr.steps == 0  # a resumed run does not pretrain again: the state comes from the file
    again.load_state_dict(recipe.state_dict())
    probe = frames()
    done = np.array([False, False])
    np.testing.assert_array_equal(
        again(probe, np.zeros(2), done, done), recipe(probe, np.zeros(2), done, done)
    )
    assert again.update(1, [])["gcr/loss"] == pytest.approx(recipe.update(1, [])["gcr/loss"])


def tiny_args(base_path, **kw):
    return gc.Args(**dict(
        task="lift", base_policy=str(base_path), num_envs=2, num_eval_envs=1, batch_size=8,
        updates_per_iteration=2, hidden_dim=32, num_critics=3, random_z_iterations=2, eval_every=0,
        eval_episodes=0, log_every=5, save_every=5, buffer_size=1000, expert_share_iterations=5,
        total_iterations=10, chunk_starts="per-chunk", base_action_cache=True, **TINY_GCR,
    ) | kw)  # fmt: skip


def test_smoke_run_of_gcr_on_lift_evaluates(trained, tmp_path, capsys):
    out = tmp_path / "gcr.pt"
    gc.train(tiny_args(trained[0], eval_episodes=1, output=str(out)))
    ckpt = torch.load(out, weights_only=False)
    assert ckpt["iteration"] == 10 and ckpt["meta"]["args"]["reward_backbone"] == "resnet18"
    assert ckpt["recipe"]["gcr"]["steps"] == 3 + 10  # offline steps + one online step per iteration
    assert ckpt["learner"]["critic_updates"] > 0
    rate = gc.evaluate_checkpoint(gc.Args(task="lift", evaluate=True, checkpoint=str(out), eval_episodes=1,
                                          num_eval_envs=1))  # fmt: skip
    assert "success rate: " in capsys.readouterr().out and 0.0 <= rate <= 1.0


def test_resumed_gcr_run_equals_uninterrupted_run(trained, tmp_path):
    a, b = tmp_path / "a.pt", tmp_path / "b.pt"
    gc.train(tiny_args(trained[0], output=str(a)))
    gc.train(tiny_args(trained[0], total_iterations=5, output=str(b)))
    gc.train(tiny_args(trained[0], output=str(b), resume=str(b)))
    ca, cb = torch.load(a, weights_only=False), torch.load(b, weights_only=False)
    ra, rb = read_rows(a), read_rows(b)
    np.testing.assert_array_equal(ra["rewards"], rb["rewards"])  # the learned rewards
    for k, v in ca["recipe"]["gcr"]["model"].items():
        assert torch.equal(v, cb["recipe"]["gcr"]["model"][k]), f"reward model {k} differs after resume"
    for k, v in ca["learner"]["actor"].items():
        assert torch.equal(v, cb["learner"]["actor"][k]), f"actor {k} differs after resume"


def test_gcr_train_loop_stores_timeouts_as_done(trained, tmp_path, short_lift):
    out = tmp_path / "gcr_short.pt"
    gc.train(tiny_args(trained[0], num_envs=1, total_iterations=12, output=str(out)))
    assert_timeouts_are_done(out, short_lift)


def test_defaults_are_the_papers():
    """GCR(SC) as the paper's appendix gives it: reward scale 10, VIP's discount 0.98, the base camera,
    and the DICE-RL backbone's defaults unchanged."""
    args = gc.Args(task="stack_three", device="cpu")
    assert (
        args.reward_scale == 10.0
        and args.vip_gamma == 0.98
        and gc.GCR_DEFAULTS["reward_backbone"] == "resnet50"
    )
    assert (args.num_critics, args.num_candidates, args.tau, args.n_step, args.gamma) == (
        10,
        16,
        0.01,
        5,
        0.99,
    )
