"""hire_dice_rl.py: the transformers encoders against the reference ones (tests/encoder_reference.py) and
their loading rules, the HiRE potential against a slow float64 reference, buffers, and the PBRS identity."""

import dataclasses
import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

import encoder_reference as er
import hire_dice_rl as hp
from conftest import assert_timeouts_are_done
from hire_dice_rl import (
    EncoderWeightsMissing,
    FeatureFIFO,
    HirePotential,
    PixelPatches,
    PositiveBuffer,
    RandomEncoderWeightsWarning,
    encode_states,
    flatten_features,
    hire_potential,
    interpolate_pos_embed,
    load_encoder,
    log_mean_exp,
    offline_frame_indices,
    sampled_hire_potential,
    shaped_reward,
    similarity,
)

torch.set_num_threads(1)


def paper(**over) -> dict:
    """hire_potential's hyperparameters at the paper's values (kappa- = lambda kappa+), with overrides."""
    kw = {**dict(kappa_pos=10.0, contrast_weight=0.9, pos_online_weight=0.5), **over}
    kw.setdefault("kappa_neg", kw["contrast_weight"] * kw["kappa_pos"])
    return kw


def modes(**over) -> dict:
    """HirePotential's arguments: the paper's values, mode hire, exact expectation, 2 cameras."""
    kw = dict(paper(), reward_mode="hire", ref_samples=0, num_cameras=2, goal=None, seed=0)
    kw.update(over)
    return kw


def randomize_(model: torch.nn.Module, seed: int, scale: float = 0.05) -> dict:
    """Fill every tensor of the state dict with fresh random values (so a load is visible); returns it."""
    g = torch.Generator().manual_seed(seed)
    state = {}
    for k, v in model.state_dict().items():
        r = torch.randn(v.shape, generator=g, dtype=torch.float32)
        if k.endswith("gamma"):
            r = 0.5 + 0.2 * r  # LayerScale large enough that every block matters
        elif any(n in k for n in ("norm", "layernorm")) and k.endswith("weight"):
            r = 1.0 + 0.1 * r
        else:
            r = scale * r
        state[k] = r.to(v.dtype)
    model.load_state_dict(state, strict=True)
    return state


# ---------------------------------------------------------------- the transformers encoders
def reference_folder(kind, path, seed=0):
    """A transformers model folder (save_pretrained) holding the reference encoder's random weights, at
    the paper's architecture -> (folder, the reference model)."""
    import transformers

    if kind == "dinov2":
        ref = er.DinoV2().eval()
        model = transformers.Dinov2Model(transformers.Dinov2Config(**hp.HUB_ENCODERS["dinov2_vits14"][2]))
        model.load_state_dict(er.to_transformers_dinov2(randomize_(ref, seed)), strict=True)
    else:
        ref = er.SiglipViT().eval()
        model = transformers.SiglipVisionModel(
            transformers.SiglipVisionConfig(**hp.HUB_ENCODERS["siglip_vitb16"][2])
        )
        model.load_state_dict(er.to_transformers_siglip(randomize_(ref, seed)), strict=True)
    model.save_pretrained(path)
    return path, ref


def test_transformers_dinov2_equals_the_reference_with_the_table_resized_once(tmp_path):
    """Dinov2Model from a folder gives the reference's patch tokens exactly at 224 px; left to resize its
    position table itself (size=, at every call) it would not."""
    import transformers

    folder, ref = reference_folder("dinov2", tmp_path / "dinov2")
    enc = load_encoder("dinov2_vits14", weights=str(folder))
    assert enc.weights_source == str(folder) and not enc.training
    assert not any(p.requires_grad for p in enc.parameters())
    img = torch.randint(0, 256, (2, 96, 80, 3), dtype=torch.uint8, generator=torch.Generator().manual_seed(1))
    with torch.inference_mode():
        x = ref.preprocess(img)
        out, want = enc.encode(img), ref(x)
        assert out.shape == (2, 256, 384)
        torch.testing.assert_close(out, want, rtol=0, atol=0)
        own = transformers.Dinov2Model.from_pretrained(folder).eval()(pixel_values=x).last_hidden_state[:, 1:]
        assert (own - want).abs().max() > 1e-3


def test_transformers_siglip_equals_the_reference(tmp_path):
    folder, ref = reference_folder("siglip", tmp_path / "siglip")
    enc = load_encoder("siglip_vitb16", weights=str(folder))
    img = torch.randint(0, 256, (1, 96, 96, 3), dtype=torch.uint8, generator=torch.Generator().manual_seed(6))
    with torch.inference_mode():
        out = enc.encode(img)
        assert out.shape == (1, 196, 768)
        torch.testing.assert_close(out, ref(ref.preprocess(img)), rtol=0, atol=0)


def test_hub_cache_is_read_without_a_download(tmp_path, monkeypatch):
    """weights=None: the model from the Hugging Face cache (its snapshot layout), no network needed."""
    import huggingface_hub.constants

    repo = tmp_path / "hub" / "models--facebook--dinov2-small"
    reference_folder("dinov2", repo / "snapshots" / "0123abc", seed=3)
    (repo / "refs").mkdir()
    (repo / "refs" / "main").write_text("0123abc")
    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_CACHE", str(tmp_path / "hub"))
    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_OFFLINE", True)
    enc = load_encoder("dinov2_vits14")
    assert enc.weights_source == "facebook/dinov2-small"
    folder_enc = load_encoder("dinov2_vits14", weights=str(repo / "snapshots" / "0123abc"))
    for a, b in zip(enc.parameters(), folder_enc.parameters()):
        assert torch.equal(a, b)


def test_missing_weights_offline_gives_one_clear_line(tmp_path, monkeypatch):
    import huggingface_hub.constants

    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_CACHE", str(tmp_path / "empty"))
    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_OFFLINE", True)
    for name, repo in (
        ("dinov2_vits14", "facebook/dinov2-small"),
        ("siglip_vitb16", "google/siglip-base-patch16-224"),
    ):
        with pytest.raises(EncoderWeightsMissing) as err:
            load_encoder(name)
        msg = str(err.value)
        assert "\n" not in msg and repo in msg and "--encoder-weights" in msg and "huggingface-cli" in msg


def test_a_damaged_or_foreign_folder_is_refused_in_one_line(tmp_path):
    import safetensors.torch

    folder, _ = reference_folder("dinov2", tmp_path / "damaged")
    state = safetensors.torch.load_file(folder / "model.safetensors")
    del state["layernorm.bias"]
    safetensors.torch.save_file(state, folder / "model.safetensors", metadata={"format": "pt"})
    with pytest.raises(hp.EncoderWeightsError, match="layernorm.bias"):
        load_encoder("dinov2_vits14", weights=str(folder))
    with pytest.raises(hp.EncoderWeightsError, match="does not hold siglip_vitb16's weights: architecture"):
        load_encoder("siglip_vitb16", weights=str(reference_folder("dinov2", tmp_path / "dino")[0]))
    (tmp_path / "file.pt").write_bytes(b"")
    with pytest.raises(hp.EncoderWeightsError, match="not a readable dinov2_vits14 model folder"):
        load_encoder("dinov2_vits14", weights=str(tmp_path / "file.pt"))


def test_random_weights_only_when_asked_and_loudly():
    with pytest.warns(RandomEncoderWeightsWarning, match="RANDOM WEIGHTS"):
        model = load_encoder("dinov2_vits14", weights="random")
    assert model.weights_source.startswith("random")
    assert not any(p.requires_grad for p in model.parameters())


def test_preprocess_resize_and_imagenet_normalisation():
    with pytest.warns(RandomEncoderWeightsWarning):
        model = load_encoder("dinov2_vits14", weights="random")
    img = torch.zeros(2, 96, 80, 3, dtype=torch.uint8)
    img[..., 0], img[..., 1], img[..., 2] = 255, 128, 0
    x = model.preprocess(img)
    assert x.shape == (2, 3, 224, 224)
    expect = [(1.0 - 0.485) / 0.229, (128 / 255 - 0.456) / 0.224, (0.0 - 0.406) / 0.225]
    for c in range(3):
        torch.testing.assert_close(x[:, c], torch.full((2, 224, 224), expect[c]), rtol=0, atol=1e-5)
    assert model.encode(img).shape == (2, 256, 384)
    bf16 = model.encode(img, amp_bf16=True)  # bf16 autocast: float32 out, close to the float32 features
    assert bf16.dtype == torch.float32
    assert F.cosine_similarity(bf16, model.encode(img), dim=-1).min() > 0.99


def test_pos_embed_interpolation_is_dinov2_offset_bicubic():
    pos = torch.randn(1, 1370, 384, generator=torch.Generator().manual_seed(1))
    out = interpolate_pos_embed(pos, 16, 16)
    grid = pos[:, 1:].reshape(1, 37, 37, 384).permute(0, 3, 1, 2)
    ref = F.interpolate(grid, scale_factor=(16.1 / 37, 16.1 / 37), mode="bicubic", antialias=False)
    ref = ref.permute(0, 2, 3, 1).reshape(1, 256, 384)
    assert out.shape == (1, 257, 384)
    assert torch.equal(out[:, :1], pos[:, :1])
    assert torch.equal(out[:, 1:], ref)
    by_size = F.interpolate(grid, size=(16, 16), mode="bicubic", antialias=False).permute(0, 2, 3, 1)
    assert (out[:, 1:] - by_size.reshape(1, 256, 384)).abs().max() > 1e-2  # size= is NOT DINOv2
    assert interpolate_pos_embed(pos, 37, 37) is pos  # native grid: untouched
    assert interpolate_pos_embed(pos, 16, 20).shape == (1, 1 + 16 * 20, 384)  # rows, then columns


# ---------------------------------------------------------------- PixelPatches


def test_pixel_patches_layout():
    enc = PixelPatches()
    g = torch.Generator().manual_seed(8)
    x = torch.rand(2, 3, 224, 224, generator=g)
    tok = enc(x)
    assert tok.shape == (2, 256, 588) and enc.embed_dim == 588 and enc.num_patches == 256
    torch.testing.assert_close(tok.mean(-1), torch.zeros(2, 256), rtol=0, atol=1e-6)
    r, c = 3, 11  # patch (row 3, column 11) is token 3 * 16 + 11, its values channel-major
    block = x[1, :, 14 * r : 14 * r + 14, 14 * c : 14 * c + 14].reshape(-1)
    torch.testing.assert_close(tok[1, r * 16 + c], block - block.mean())
    torch.testing.assert_close(enc(x + 0.1), tok, rtol=0, atol=1e-5)  # brightness offset removed
    img = torch.randint(0, 256, (2, 64, 64, 3), dtype=torch.uint8, generator=g)
    assert enc.encode(img).shape == (2, 256, 588)


def test_encode_states_flattens_cameras():
    enc = PixelPatches(image_size=56)  # 4 x 4 patches
    rgb = torch.randint(
        0, 256, (3, 2, 32, 32, 3), dtype=torch.uint8, generator=torch.Generator().manual_seed(9)
    )
    x = encode_states(enc, rgb, batch_size=4)
    assert x.shape == (3, 2 * 16 * 588) and x.dtype == torch.bfloat16
    tokens = torch.stack([enc.encode(rgb[:, c]) for c in range(2)], dim=1)
    assert torch.equal(x, flatten_features(tokens))


# ---------------------------------------------------------------- HiRE potential


def random_tokens(n, c, p, d, gen, shared, spread=1.0):
    """Tokens sharing a per-(camera, patch) component, so cosine similarities spread over ~[0.2, 0.9]."""
    noise = torch.randn(n, c, p, d, generator=gen)
    mix = spread * torch.rand(n, 1, 1, 1, generator=gen)
    return shared + mix * noise


def ref_sim64(a, b):
    """sim(s, g) in float64 from raw tokens [C, P, D]: mean over cameras and patches of the cosine."""
    a, b = a.double(), b.double()
    return (F.normalize(a, dim=-1) * F.normalize(b, dim=-1)).sum(-1).mean().item()


def ref_potential64(s, off, on, neg, kappa_pos, lam, kappa_neg, rho):
    """Eq. 5 for one state, looping over references in float64 (the slow, obvious reference)."""

    def mean_exp(buf, kappa):
        return sum(math.exp(kappa * ref_sim64(s, g)) for g in buf) / len(buf)

    if len(on) and len(off):
        lp = math.log((1 - rho) * mean_exp(off, kappa_pos) + rho * mean_exp(on, kappa_pos)) / kappa_pos
    elif len(off) or len(on):
        lp = math.log(mean_exp(off if len(off) else on, kappa_pos)) / kappa_pos
    else:
        lp = 0.0
    ln = math.log(mean_exp(neg, kappa_neg)) / kappa_neg if len(neg) else 0.0
    return lp - lam * ln


@pytest.mark.parametrize(
    "n_off,n_on,n_neg,lam,kappa_neg,rho",
    [
        (13, 0, 0, 0.9, None, 0.5),
        (9, 4, 0, 0.9, None, 0.5),
        (7, 3, 11, 0.9, None, 0.5),
        (20, 1, 5, 0.3, 1.0, 0.5),
        (0, 6, 2, 0.1, None, 0.5),
        (9, 4, 3, 0.9, None, 0.85),  # rho away from 0.5: the mixture's two weights are not interchangeable
        (6, 8, 3, 0.3, None, 0.1),
    ],
)
def test_potential_matches_float64_loop(n_off, n_on, n_neg, lam, kappa_neg, rho):
    gen = torch.Generator().manual_seed(n_off * 100 + n_on * 10 + n_neg)
    c, p, d = 2, 6, 16
    shared = torch.randn(1, c, p, d, generator=gen)
    s, off, on, neg = (random_tokens(k, c, p, d, gen, shared) for k in (5, n_off, n_on, n_neg))
    kn = lam * 10.0 if kappa_neg is None else kappa_neg  # the paper's kappa- = lambda kappa+ unless given
    phi = hire_potential(
        *map(flatten_features, (s, off, on, neg)),
        kappa_pos=10.0,
        contrast_weight=lam,
        kappa_neg=kn,
        pos_online_weight=rho,
    )
    ref = torch.tensor(
        [ref_potential64(s[i], off, on, neg, 10.0, lam, kn, rho) for i in range(5)], dtype=torch.float64
    )
    assert phi.shape == (5,) and phi.dtype == torch.float32
    torch.testing.assert_close(phi.double(), ref, rtol=0, atol=1e-3)
    # The similarities really spread (else the test would not see a wrong weighting).
    sims = similarity(flatten_features(s), flatten_features(torch.cat([off, on])))
    assert sims.max() - sims.min() > 0.3


def test_similarity_is_one_product_in_blocks():
    gen = torch.Generator().manual_seed(10)
    shared = torch.randn(1, 2, 8, 12, generator=gen)
    x = flatten_features(random_tokens(6, 2, 8, 12, gen, shared))
    refs = flatten_features(random_tokens(37, 2, 8, 12, gen, shared))
    full = similarity(x, refs)
    torch.testing.assert_close(full.double(), x.double() @ refs.double().T, rtol=0, atol=1e-5)
    assert similarity(x, refs[:0]).shape == (6, 0)


def test_kappa_to_infinity_is_max_minus_lambda_max():
    gen = torch.Generator().manual_seed(11)
    shared = torch.randn(1, 2, 6, 16, generator=gen)
    s, pos, neg = (random_tokens(k, 2, 6, 16, gen, shared) for k in (7, 30, 12))
    x, fp, fn = flatten_features(s), flatten_features(pos), flatten_features(neg)
    phi = hire_potential(x, fp[:20], fp[20:], fn, **paper(kappa_pos=1e5))
    max_pos = torch.tensor([[max(ref_sim64(s[i], g) for g in pos)] for i in range(7)], dtype=torch.float64)
    max_neg = torch.tensor([[max(ref_sim64(s[i], g) for g in neg)] for i in range(7)], dtype=torch.float64)
    limit = (max_pos - 0.9 * max_neg)[:, 0]
    torch.testing.assert_close(phi.double(), limit, rtol=0, atol=1e-3)
    # ...while at kappa = 10 log-mean-exp is clearly below the max (the smooth version the paper uses).
    smooth = hire_potential(x, fp[:20], fp[20:], None, **paper())
    assert (smooth.double() < max_pos[:, 0] - 0.02).all()


def test_kappa_neg_defaults_to_lambda_kappa_pos_and_mixture_weight():
    gen = torch.Generator().manual_seed(12)
    shared = torch.randn(1, 2, 4, 8, generator=gen)
    x, off, on, neg = (flatten_features(random_tokens(k, 2, 4, 8, gen, shared)) for k in (4, 9, 3, 5))
    base = hire_potential(x, off, on, neg, **paper(contrast_weight=0.3))
    assert torch.equal(base, hire_potential(x, off, on, neg, **paper(contrast_weight=0.3, kappa_neg=3.0)))
    assert not torch.allclose(
        base, hire_potential(x, off, on, neg, **paper(contrast_weight=0.3, kappa_neg=10.0))
    )
    # Empty online part: plain log-mean-exp over the offline part (rho is not applied).
    empty = on[:0]
    torch.testing.assert_close(
        hire_potential(x, off, empty, None, **paper()), log_mean_exp(similarity(x, off), 10.0)
    )
    # rho = 0.5 weights the parts equally, whatever their sizes: duplicating the online rows changes nothing.
    torch.testing.assert_close(
        hire_potential(x, off, torch.cat([on, on]), neg, **paper()),
        hire_potential(x, off, on, neg, **paper()),
    )
    # ...but adding them to the offline part does.
    assert not torch.allclose(
        hire_potential(x, torch.cat([off, on]), empty, neg, **paper()),
        hire_potential(x, off, on, neg, **paper()),
    )
    # rho = 1 before the first success: B+ is B+_off alone (not an empty mixture, whose potential is 0)
    torch.testing.assert_close(
        hire_potential(x, off, empty, None, **paper(pos_online_weight=1.0)),
        log_mean_exp(similarity(x, off), 10.0),
    )
    torch.testing.assert_close(  # ...and once B+_on is non-empty, rho = 1 is B+_on alone
        hire_potential(x, off, on, None, **paper(pos_online_weight=1.0)),
        log_mean_exp(similarity(x, on), 10.0),
    )


def trap_tokens(gen, n_obj=4, n_arm=4, d=64):
    """A 2-camera scene of 16 patches: 8 background, n_obj 'object' and n_arm 'arm' patches (n_obj + n_arm = 8).

    Patch contents are random directions (near-orthogonal in d = 64), so the similarity of two frames is
    about the fraction of patches they share; `noise` blurs a frame.
    """
    assert n_obj + n_arm == 8
    bg = torch.randn(2, 8, d, generator=gen)
    obj = {k: torch.randn(2, n_obj, d, generator=gen) for k in ("start", "grasped", "placed", "dropped")}
    arm = {k: torch.randn(2, n_arm, d, generator=gen) for k in ("start", "reaching", "at_pick", "at_place")}

    def frame(o, a, noise=0.0):
        t = torch.cat([bg, obj[o], arm[a]], dim=1)
        return t + noise * torch.randn(t.shape, generator=gen)

    return frame


def test_trap_state_raw_similarity_wrong_hire_right():
    """Sec. 3.2 regime (2): a trap that looks like the goal ranks above real progress under raw similarity."""
    gen = torch.Generator().manual_seed(13)
    frame = trap_tokens(gen)
    goal = frame("placed", "at_place")  # g*: last frame of the first demo
    success_state = frame("grasped", "at_pick", 0.3)  # grasped the object: real progress, looks unlike g*
    trap_state = frame("dropped", "at_place", 0.3)  # dropped it, arm over the target: looks like g*
    # B+_off: demo frames (start, grasp, goal); B-: terminal frames of failures (dropped object, arm at place).
    demos = [frame("start", "start", 0.3), frame("grasped", "at_pick", 0.3), frame("placed", "at_place", 0.1)]
    demos = torch.stack(demos * 3 + [goal])
    failures = torch.stack([frame("dropped", "at_place", 0.3) for _ in range(6)])
    x = flatten_features(torch.stack([success_state, trap_state]))
    raw = similarity(x, flatten_features(goal[None]))[:, 0]
    phi = hire_potential(
        x, flatten_features(demos), flatten_features(demos[:0]), flatten_features(failures), **paper()
    )
    assert raw[1] > raw[0] + 0.1  # raw similarity prefers the trap
    assert phi[0] > phi[1] + 0.1  # HiRE prefers the real progress


def test_trap_needs_the_failure_buffer():
    """A near-goal failure that even the success buffer scores higher; only the B- term corrects it."""
    gen = torch.Generator().manual_seed(14)
    frame = trap_tokens(gen, n_obj=2, n_arm=6)  # a small object: dropping it changes few patches
    demos = [frame("start", "start", 0.2), frame("grasped", "at_pick", 0.2), frame("placed", "at_place")]
    progress = frame("grasped", "reaching", 0.2)  # object grasped, arm on its way: shares 10 / 16 patches
    trap = frame("dropped", "at_place", 0.2)  # shares background and arm with the goal: 14 / 16 patches
    failures = [frame("dropped", "at_place", 0.2) for _ in range(8)]
    x = flatten_features(torch.stack([progress, trap]))
    b_pos, b_neg = flatten_features(torch.stack(demos)), flatten_features(torch.stack(failures))
    pos_only = hire_potential(x, b_pos, b_pos[:0], None, **paper())
    full = hire_potential(x, b_pos, b_pos[:0], b_neg, **paper())
    assert pos_only[1] > pos_only[0] + 0.1  # attraction alone is fooled
    assert full[0] > full[1] + 0.1  # repulsion from the failures fixes the ranking


def test_sampled_variant_is_per_camera_without_log_k():
    gen = torch.Generator().manual_seed(15)
    c, p, d = 2, 4, 16
    shared = torch.randn(1, c, p, d, generator=gen)
    s = random_tokens(3, c, p, d, gen, shared)
    a, b, neg_row = random_tokens(3, c, p, d, gen, shared)
    # Offline: 3 copies of a, online: 2 copies of b, B-: 4 copies of neg_row. With K = 12 and rho = 0.5 the
    # draw is 6 + 6 whichever rows are drawn, so the release's formula is known in closed form.
    x = flatten_features(s)
    off, on = flatten_features(a.expand(3, -1, -1, -1)), flatten_features(b.expand(2, -1, -1, -1))
    neg = flatten_features(neg_row.expand(4, -1, -1, -1))
    phi = sampled_hire_potential(
        x,
        off,
        on,
        neg,
        12,
        c,
        kappa_pos=10.0,
        contrast_weight=0.3,
        pos_online_weight=0.5,
        rng=torch.Generator().manual_seed(0),
    )

    def cam_sim(u, v, cam):
        return (
            (F.normalize(u[cam].double(), dim=-1) * F.normalize(v[cam].double(), dim=-1))
            .sum(-1)
            .mean()
            .item()
        )

    ref = []
    for i in range(3):
        per_cam = []
        for cam in range(c):
            lp = (
                math.log(6 * math.exp(10 * cam_sim(s[i], a, cam)) + 6 * math.exp(10 * cam_sim(s[i], b, cam)))
                / 10
            )
            ln = math.log(12 * math.exp(10 * cam_sim(s[i], neg_row, cam))) / 10  # kappa_pos again, no -log K
            per_cam.append(lp - 0.3 * ln)
        ref.append(sum(per_cam) / c)
    torch.testing.assert_close(phi.double(), torch.tensor(ref, dtype=torch.float64), rtol=0, atol=1e-3)


def test_sampled_variant_averages_camera_potentials_and_is_noisy():
    gen = torch.Generator().manual_seed(16)
    c, p, d = 2, 4, 16
    s = torch.randn(1, c, p, d, generator=gen)
    # Reference A matches s in camera 0 only, reference B in camera 1 only.
    ref_a = torch.stack([s[0, 0], torch.randn(p, d, generator=gen)])
    ref_b = torch.stack([torch.randn(p, d, generator=gen), s[0, 1]])
    x, refs = flatten_features(s), flatten_features(torch.stack([ref_a, ref_b]))
    g = torch.Generator().manual_seed(0)
    sampled = sampled_hire_potential(
        x, refs, refs[:0], None, 64, c, kappa_pos=1e4, contrast_weight=0.9, pos_online_weight=0.5, rng=g
    )
    exact = hire_potential(x, refs, refs[:0], None, **paper(kappa_pos=1e4))
    # Per camera the best reference matches exactly (sim 1); camera-averaged first, each scores about 0.5.
    assert abs(sampled.item() - 1.0) < 2e-3 and exact.item() < 0.7
    sampled_kw = dict(kappa_pos=10.0, contrast_weight=0.9, pos_online_weight=0.5)
    many = torch.stack(
        [sampled_hire_potential(x, refs, refs[:0], None, 2, c, **sampled_kw, rng=g) for _ in range(20)]
    )
    assert many.std() > 1e-3  # references redrawn at every call: Phi is noisy


# ---------------------------------------------------------------- buffers


def test_fifo_order_capacity_and_state_dict():
    fifo = FeatureFIFO(capacity=4, dim=3)
    rows = torch.arange(30, dtype=torch.float32).reshape(10, 3)
    fifo.add(rows[:2])
    assert len(fifo) == 2 and torch.equal(fifo.ordered().float(), rows[:2])
    fifo.add(rows[2:5])  # wraps: 1..4 remain
    assert len(fifo) == 4 and torch.equal(fifo.ordered().float(), rows[1:5])
    assert fifo.data.dtype == torch.bfloat16 and fifo.features().shape == (4, 3)
    fifo.add(rows[5:10])  # one batch larger than the capacity: only its newest 4 rows survive
    assert torch.equal(fifo.ordered().float(), rows[6:10]) and fifo.total_added == 10
    fifo.add(rows[0])
    state = fifo.state_dict()
    other = FeatureFIFO(capacity=4, dim=3)
    other.load_state_dict(state)
    assert torch.equal(other.ordered(), fifo.ordered()) and other.total_added == 11
    other.add(rows[1])  # the restored buffer continues the same FIFO order
    fifo.add(rows[1])
    assert torch.equal(other.ordered(), fifo.ordered())
    assert torch.equal(
        torch.sort(fifo.features().float(), dim=0)[0], torch.sort(fifo.ordered().float(), dim=0)[0]
    )
    with pytest.raises(AssertionError):
        FeatureFIFO(capacity=5, dim=3).load_state_dict(state)


def test_offline_frame_indices():
    assert offline_frame_indices([12, 11, 1]) == [
        (0, 0),
        (0, 5),
        (0, 10),
        (0, 11),
        (1, 0),
        (1, 5),
        (1, 10),
        (2, 0),
    ]
    pairs = offline_frame_indices([200] * 150, max_refs=4096)  # 150 * 41 = 6150 candidates
    assert len(pairs) == 4096 and len(set(pairs)) == 4096
    assert pairs[0] == (0, 0) and pairs[-1] == (149, 199)
    per_demo = np.bincount([dmo for dmo, _ in pairs])
    assert per_demo.min() >= 26 and per_demo.max() <= 29  # every demo keeps about 4096 / 150 frames


def test_positive_buffer_and_potential_modes():
    gen = torch.Generator().manual_seed(17)
    shared = torch.randn(1, 2, 4, 8, generator=gen)
    x, off, on, neg = (flatten_features(random_tokens(k, 2, 4, 8, gen, shared)) for k in (5, 6, 3, 4))
    pos_buffer, neg_buffer = PositiveBuffer(off, online_capacity=2), FeatureFIFO(8, off.shape[1])
    pos_buffer.add_online(on)  # capacity 2: rows 1, 2 remain
    neg_buffer.add(neg)
    assert len(pos_buffer) == 8
    phi = HirePotential(pos_buffer, neg_buffer, **modes())
    torch.testing.assert_close(phi(x), hire_potential(x, off, on[1:], neg, **paper()))
    pos_only = HirePotential(pos_buffer, neg_buffer, **modes(reward_mode="positive-only"))
    torch.testing.assert_close(pos_only(x), hire_potential(x, off, on[1:], None, **paper()))
    raw = HirePotential(pos_buffer, neg_buffer, **modes(reward_mode="raw-similarity", goal=off[-1]))
    torch.testing.assert_close(raw(x), similarity(x, off[-1:])[:, 0])
    sampled = HirePotential(pos_buffer, neg_buffer, **modes(ref_samples=12, seed=3))
    assert sampled(x).shape == (5,)
    resumed = HirePotential(
        PositiveBuffer(off, 2), FeatureFIFO(8, off.shape[1]), **modes(ref_samples=12, seed=99)
    )
    resumed.load_state_dict(sampled.state_dict())
    assert torch.equal(resumed(x), sampled(x))  # same buffers, same RNG: the same draw
    restored = PositiveBuffer(off, online_capacity=2)
    restored.load_state_dict(pos_buffer.state_dict())
    assert torch.equal(restored.online.ordered(), pos_buffer.online.ordered())
    with pytest.raises(AssertionError):
        PositiveBuffer(off[:3], online_capacity=2).load_state_dict(pos_buffer.state_dict())


# ---------------------------------------------------------------- shaping


def test_shaping_telescopes_over_an_episode():
    """Chunk-level PBRS: with r_k = r_sparse_k + (w/T_a)(gamma (1 - done_k) phi_{k+1} - phi_k), k = 0..K-1,
    and done only on the last chunk (the episode's end, Phi = 0 there),

    sum_k gamma^k r_k = sum_k gamma^k r_sparse_k + (w/T_a) sum_{k<K-1} (gamma^{k+1} phi_{k+1} - gamma^k phi_k)
                        - (w/T_a) gamma^{K-1} phi_{K-1}
                      = sum_k gamma^k r_sparse_k - (w/T_a) phi_0;
    with done = 0 throughout (the literal Eq. 6, --terminal-potential keep): + (w/T_a) gamma^K phi_K.
    """
    gen = torch.Generator().manual_seed(18)
    for episode_len, success in ((7, True), (25, False)):
        phi = torch.randn(episode_len + 1, generator=gen, dtype=torch.float64)  # Phi(s_0) .. Phi(s_K)
        r_sparse, done = (
            torch.zeros(episode_len, dtype=torch.float64),
            torch.zeros(episode_len, dtype=torch.float64),
        )
        r_sparse[-1], done[-1] = float(success), 1.0
        w, gamma, t_a = 0.7, 0.99, 8
        disc = gamma ** torch.arange(episode_len, dtype=torch.float64)
        sparse_return = (disc * r_sparse).sum()
        r = shaped_reward(r_sparse, phi[:-1], phi[1:], done, w / t_a, gamma, "hire")
        torch.testing.assert_close((disc * r).sum(), sparse_return - (w / t_a) * phi[0], rtol=0, atol=1e-12)
        keep = shaped_reward(r_sparse, phi[:-1], phi[1:], 0.0, w / t_a, gamma, "hire")
        rhs = sparse_return + (w / t_a) * (gamma**episode_len * phi[-1] - phi[0])
        torch.testing.assert_close((disc * keep).sum(), rhs, rtol=0, atol=1e-12)
        torch.testing.assert_close(r[:-1], keep[:-1])  # only the last chunk differs
        no_pbrs = shaped_reward(r_sparse, phi[:-1], phi[1:], done, w / t_a, gamma, "no-pbrs")
        torch.testing.assert_close(no_pbrs, r_sparse + (w / t_a) * phi[1:])
        assert abs((disc * no_pbrs).sum() - rhs) > 1e-3  # direct addition does not telescope


def test_the_end_state_cannot_buy_return_so_the_sparse_optimum_stays_optimal():
    """Two failed episodes from the same start, one ending where it looks like success (high Phi), one far
    from it: with Phi(end) = 0 their shaped returns are equal, as their sparse returns are (0); the literal
    Eq. 6 pays the first one (w/T_a) gamma^K (Phi_high - Phi_low) more, a reward for looking successful."""
    w, gamma, t_a, k = 1.0, 0.99, 8, 12
    disc = gamma ** torch.arange(k, dtype=torch.float64)
    start = torch.linspace(-0.5, 0.1, k, dtype=torch.float64)
    done = torch.zeros(k, dtype=torch.float64)
    done[-1] = 1.0
    returns = {}
    for end in (0.9, -0.8):
        phi = torch.cat([start, torch.tensor([end], dtype=torch.float64)])
        for mode, d in (("zero", done), ("keep", 0.0)):
            r = shaped_reward(
                torch.zeros(k, dtype=torch.float64), phi[:-1], phi[1:], d, w / t_a, gamma, "hire"
            )
            returns[mode, end] = float((disc * r).sum())
    assert returns["zero", 0.9] == pytest.approx(returns["zero", -0.8], abs=1e-12)
    assert returns["keep", 0.9] - returns["keep", -0.8] == pytest.approx(w / t_a * gamma**k * 1.7, abs=1e-12)


def test_shaped_reward_modes_and_w_dense():
    assert shaped_reward(1.0, 0.2, 0.5, 0.0, 0.1, 0.99, "hire") == pytest.approx(
        1.0 + 0.1 * (0.99 * 0.5 - 0.2)
    )
    assert shaped_reward(1.0, 0.2, 0.5, 1.0, 0.1, 0.99, "hire") == pytest.approx(1.0 - 0.1 * 0.2)
    assert shaped_reward(0.0, 0.2, 0.5, 0.0, 0.1, 0.99, "positive-only") == pytest.approx(
        0.1 * (0.99 * 0.5 - 0.2)
    )
    assert shaped_reward(0.0, 0.2, 0.5, 1.0, 0.1, 0.99, "raw-similarity") == pytest.approx(0.1 * 0.5)
    with pytest.raises(ValueError, match="sparse"):
        shaped_reward(0.0, 0.2, 0.5, 0.0, 0.1, 0.99, "sparse")


# ---------------------------------------------------------------- the recipe on the real pipeline
@pytest.fixture()
def recipe_parts(trained, tmp_path):
    base, ckpt = hp.load_base_policy(trained[0], task="lift")
    expert = hp.ExpertDemos(ckpt["meta"]["dataset"], "lift", None, base, ckpt["meta"]["render"])
    args = hp.fill_task_defaults(
        hp.Args(
            task="lift",
            encoder="pixel_patches",
            feature_cache=str(tmp_path / "cache"),
            chunk_starts="per-chunk",
        )
    )
    return args, base, expert


def test_recipe_buffers_shaping_and_resume(recipe_parts, capsys, tmp_path):
    args, base, expert = recipe_parts
    recipe = hp.RewardRecipe(
        dataclasses.replace(args, terminal_potential="zero", shaping_scale="appendix"), 2, base, expert
    )
    assert args.contrast_weight == 0.9 and len(recipe.pos_buffer.offline) == 10  # 45 frames: 0, 5, .., 40, 44
    rng = np.random.default_rng(0)
    frames = lambda: {"rgb": rng.integers(0, 256, (2, 2, 32, 32, 3), dtype=np.uint8)}  # noqa: E731
    obs = frames()
    recipe.reset(obs, np.array([True, True]))
    phi0 = recipe.phi.clone()
    nxt = frames()
    phi1 = recipe.potential(recipe.encode(nxt["rgb"]))  # with the buffers before this chunk's frames enter
    r = recipe(nxt, np.array([1.0, 0.0]), np.array([True, False]), np.array([False, True]))
    # both episodes end (a success, a timeout): the end state's potential is 0, r = r_sparse - Phi(s_t) / T_a
    np.testing.assert_allclose(r, np.array([1.0, 0.0]) - phi0.numpy() / 8, rtol=1e-5, atol=1e-6)
    assert np.abs(phi1.numpy()).min() > 1e-3  # so the literal Eq. 6 would have differed
    keep = hp.RewardRecipe(args, 2, base, expert)  # the defaults: the release's magnitude, Phi(s_T) kept
    keep.reset(obs, np.array([True, True]))
    r_keep = keep(nxt, np.array([1.0, 0.0]), np.array([True, False]), np.array([False, True]))
    c, g = hp.shaping_constants("release", args.gamma, 8, args.n_step)
    assert (c, g) == (pytest.approx(33 / 40), pytest.approx(0.99**8))
    expected = hp.shaped_reward(torch.tensor([1.0, 0.0]), phi0, phi1, 0.0, c, g, "hire")
    np.testing.assert_allclose(r_keep, expected.numpy(), rtol=1e-5, atol=1e-6)
    assert len(recipe.pos_buffer.online) == 1 and len(recipe.neg_buffer) == 1  # success -> B+, timeout -> B-
    assert recipe.update(0, [1.0, 0.0, 0.0, 0.0])["hire/w_dense"] == pytest.approx(0.75)
    assert recipe.update(0, [])["hire/w_dense"] == 1.0
    writer = _NullWriter(tmp_path)
    recipe.on_evaluation([nxt["rgb"][0], obs["rgb"][0]], True, writer, 0, [])  # no episode endings given
    png = tmp_path / "hire_reward_landscape_0.png"  # the landscape figure, beside the run's checkpoint
    assert writer.images == ["hire/reward_landscape"] and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert len(recipe.pos_buffer.online) == 1 and len(recipe.neg_buffer) == 1
    again = hp.RewardRecipe(args, 2, base, expert)  # offline references now come from the cache
    assert "from the cache" in capsys.readouterr().out
    again.load_state_dict(recipe.state_dict())
    probe = recipe.encode(frames()["rgb"])
    torch.testing.assert_close(again.potential(probe), recipe.potential(probe))
    torch.testing.assert_close(again.phi, recipe.phi)


def test_base_resnet_encoder_is_the_base_policys_trunks(recipe_parts):
    """--encoder base_resnet: each camera's tokens are that camera's own trunk feature cells (normalised as
    every encoder's), the base policy is shared and untouched, and the weights digest follows its weights."""
    args, base, expert = recipe_parts
    args.encoder = "base_resnet"
    recipe = hp.RewardRecipe(args, 2, base, expert)
    assert recipe.encoder.per_camera[0].trunk is base.encoders[0].backbone
    rgb = torch.randint(0, 256, (3, 2, 32, 32, 3), dtype=torch.uint8)
    x = recipe.encode(rgb)
    with torch.no_grad():
        cells = []
        for c in (0, 1):  # the policy's own evaluation crop and scaling, then its ResNet trunk
            camera = base.encoders[c].eval()
            cells.append(camera.backbone(camera.preprocess(rgb[:, c].permute(0, 3, 1, 2).float())))
        cells = [cell.flatten(2).transpose(1, 2) for cell in cells]
    expected = hp.flatten_features(torch.stack(cells, dim=1))
    torch.testing.assert_close(x.float(), expected.float(), atol=2e-3, rtol=0)
    assert recipe.potential(x).shape == (3,)
    source = recipe.encoder.weights_source
    with torch.no_grad():
        base.encoders[1].backbone[0].weight.add_(1.0)  # a retrained base policy: another digest
    assert hp.load_encoder("base_resnet", base=base).weights_source != source
    with pytest.raises(hp.EncoderWeightsError, match="drop --encoder-weights"):
        hp.load_encoder("base_resnet", "w.pt", base=base)


class _NullWriter:
    def __init__(self, log_dir):
        self.log_dir, self.images = str(log_dir), []

    def add_image(self, tag, img, step, dataformats):
        assert img.ndim == 3 and img.shape[2] == 3 and img.dtype == np.uint8
        self.images.append(tag)


def test_expert_chunks_keep_the_sparse_reward(recipe_parts):
    args, base, expert = recipe_parts
    recipe = hp.RewardRecipe(args, 1, base, expert)
    r = np.array([0.0, 0.0, 1.0], np.float32)
    np.testing.assert_array_equal(recipe.expert_rewards(r), r)


@pytest.mark.parametrize("encoder", ["pixel_patches", "base_resnet"])
def test_smoke_run_of_hire_on_lift(trained, tmp_path, encoder):
    out = tmp_path / "hire.pt"
    args = hp.Args(
        task="lift", base_policy=str(trained[0]), num_envs=2, num_eval_envs=1, batch_size=8,
        updates_per_iteration=2, hidden_dim=32, num_critics=3, random_z_iterations=2, eval_every=0,
        eval_episodes=1, log_every=5, buffer_size=1000, expert_share_iterations=5, total_iterations=10,
        encoder=encoder, feature_cache=str(tmp_path / "cache"), output=str(out),
    )  # fmt: skip
    hp.train(args)
    ckpt = torch.load(out, weights_only=False)
    assert ckpt["iteration"] == 10 and ckpt["meta"]["args"]["encoder"] == encoder
    # the paper-scale default, every-step chunk starts: Phi of each of the 2 envs' 8 lanes
    assert ckpt["recipe"]["phi"].shape == (2 * hp.CHUNK,) and ckpt["learner"]["critic_updates"] > 0


def test_hire_train_loop_stores_timeouts_as_done(trained, tmp_path, short_lift):
    out = tmp_path / "hire_short.pt"
    args = hp.Args(
        task="lift", base_policy=str(trained[0]), num_envs=1, num_eval_envs=1, batch_size=8,
        updates_per_iteration=1, hidden_dim=16, num_critics=2, random_z_iterations=2, eval_every=0,
        eval_episodes=0, buffer_size=1000, expert_share_iterations=5, total_iterations=12,
        encoder="pixel_patches", feature_cache=str(tmp_path / "cache"), output=str(out), chunk_starts="per-chunk",
        base_action_cache=True, log_dir=str(tmp_path / "tb"), log_every=1,
    )  # fmt: skip
    hp.train(args)
    assert_timeouts_are_done(out, short_lift)
    # w_dense = 1 - the success rate of the last 100 training episodes, read back from the run's log
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(tmp_path / "tb"), size_guidance={"scalars": 0})
    acc.Reload()
    w_dense, success = (
        np.array([e.value for e in acc.Scalars(t)]) for t in ("hire/w_dense", "charts/train_success_rate")
    )
    assert len(w_dense) == 12 and np.allclose(w_dense, 1 - success)
