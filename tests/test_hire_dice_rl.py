"""hire_dice_rl.py: encoders (layout, strict loads, reference forwards), safetensors, loading rules,
the HiRE potential against a slow float64 reference, buffers, and the PBRS identity.

"""

import dataclasses
import json
import math
import struct
import urllib.error

import numpy as np
import pytest
import torch
import torch.nn.functional as F

import hire_dice_rl as hp
from conftest import assert_timeouts_are_done
from hire_dice_rl import (
    DinoV2,
    EncoderWeightsMissing,
    FeatureFIFO,
    HirePotential,
    PixelPatches,
    PositiveBuffer,
    RandomEncoderWeightsWarning,
    SiglipViT,
    encode_states,
    flatten_features,
    hire_potential,
    interpolate_pos_embed,
    load_encoder,
    log_mean_exp,
    offline_frame_indices,
    read_safetensors,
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


def write_safetensors(tensors: dict[str, torch.Tensor], path, metadata: dict | None = None):
    """Write {name: tensor} as a .safetensors file (header padded with spaces to 8-byte alignment).

    Test-only: the scripts read safetensors (SigLIP's official format) but never write it."""
    names = {v: k for k, v in hp.SAFETENSORS_DTYPES.items()}
    header, blobs, offset = {}, [], 0
    for name in sorted(tensors):
        t = tensors[name].detach().cpu().contiguous()
        blob = t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b""
        header[name] = {
            "dtype": names[t.dtype],
            "shape": list(t.shape),
            "data_offsets": [offset, offset + len(blob)],
        }
        blobs.append(blob)
        offset += len(blob)
    if metadata:
        header["__metadata__"] = {str(k): str(v) for k, v in metadata.items()}
    text = json.dumps(header, separators=(",", ":")).encode()
    text += b" " * (-len(text) % 8)
    with open(path, "wb") as f:
        f.write(struct.pack("<Q", len(text)))
        f.write(text)
        for blob in blobs:
            f.write(blob)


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


# ---------------------------------------------------------------- DINOv2


def expected_dinov2_shapes() -> dict:
    """The official dinov2_vits14_pretrain.pth layout, written out from its documented key list."""
    d, h = 384, 1536
    shapes = {
        "cls_token": (1, 1, d),
        "pos_embed": (1, 1370, d),
        "mask_token": (1, d),
        "patch_embed.proj.weight": (d, 3, 14, 14),
        "patch_embed.proj.bias": (d,),
        "norm.weight": (d,),
        "norm.bias": (d,),
    }
    for i in range(12):
        b = f"blocks.{i}."
        for n in ("norm1", "norm2"):
            shapes[b + n + ".weight"], shapes[b + n + ".bias"] = (d,), (d,)
        shapes[b + "attn.qkv.weight"], shapes[b + "attn.qkv.bias"] = (3 * d, d), (3 * d,)
        shapes[b + "attn.proj.weight"], shapes[b + "attn.proj.bias"] = (d, d), (d,)
        shapes[b + "ls1.gamma"], shapes[b + "ls2.gamma"] = (d,), (d,)
        shapes[b + "mlp.fc1.weight"], shapes[b + "mlp.fc1.bias"] = (h, d), (h,)
        shapes[b + "mlp.fc2.weight"], shapes[b + "mlp.fc2.bias"] = (d, h), (d,)
    return shapes


def test_dinov2_official_layout():
    state = DinoV2().state_dict()
    assert {k: tuple(v.shape) for k, v in state.items()} == expected_dinov2_shapes()
    assert len(state) == 175
    assert sum(v.numel() for v in state.values()) == 22_056_576


def test_dinov2_strict_load_cache_and_download(tmp_path, monkeypatch):
    """Random official-format weights load strictly from an explicit path, the hub cache and a download."""
    src = DinoV2()
    state = randomize_(src, seed=0)
    ckpt = tmp_path / "given" / "dinov2_vits14_pretrain.pth"
    ckpt.parent.mkdir()
    torch.save(state, ckpt)

    model = load_encoder("dinov2_vits14", weights=str(ckpt))
    assert model.weights_source == str(ckpt) and not model.training
    loaded = model.state_dict()
    assert loaded.keys() == state.keys() and all(torch.equal(loaded[k], state[k]) for k in state)
    x = torch.randn(1, 3, 224, 224)
    with torch.inference_mode():
        out = model(x)
        assert out.shape == (1, 256, 384)
        assert torch.equal(out, src.eval()(x))
    # x_norm_patchtokens: the final LayerNorm output (zero mean per token before the affine part).
    assert torch.isfinite(out).all()

    # Cache: torch.hub.get_dir()/checkpoints/<official file name>; the download must not be tried.
    hub = tmp_path / "hub"
    monkeypatch.setattr(torch.hub, "get_dir", lambda: str(hub))
    (hub / "checkpoints").mkdir(parents=True)
    (hub / "checkpoints" / "dinov2_vits14_pretrain.pth").write_bytes(ckpt.read_bytes())

    def no_download(url, dst):
        raise AssertionError("download attempted although the file is cached")

    monkeypatch.setattr(hp, "_download", no_download)
    model = load_encoder("dinov2_vits14")
    assert model.weights_source == str(hub / "checkpoints" / "dinov2_vits14_pretrain.pth")
    assert torch.equal(model.state_dict()["pos_embed"], state["pos_embed"])

    # Download (a file:// URL stands in for the official one): lands in the cache, then loads.
    (hub / "checkpoints" / "dinov2_vits14_pretrain.pth").unlink()
    monkeypatch.undo()
    monkeypatch.setattr(torch.hub, "get_dir", lambda: str(hub))
    monkeypatch.setitem(
        hp.ENCODER_WEIGHTS, "dinov2_vits14", (ckpt.as_uri(), "dinov2_vits14_pretrain.pth", "")
    )
    model = load_encoder("dinov2_vits14")
    assert (hub / "checkpoints" / "dinov2_vits14_pretrain.pth").is_file()
    assert not list((hub / "checkpoints").glob("*.partial"))
    assert torch.equal(model.state_dict()["blocks.11.mlp.fc2.weight"], state["blocks.11.mlp.fc2.weight"])

    # strict=True: a checkpoint missing mask_token (e.g. a truncated export) is refused.
    del state["mask_token"]
    torch.save(state, ckpt)
    with pytest.raises(hp.EncoderWeightsError, match="mask_token"):
        load_encoder("dinov2_vits14", weights=str(ckpt))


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


def manual_layer_norm(x, w, b, eps=1e-6):
    mu = x.mean(-1, keepdim=True)
    var = ((x - mu) ** 2).mean(-1, keepdim=True)
    return (x - mu) / torch.sqrt(var + eps) * w + b


def manual_attention(q, k, v):
    """q [B, H, Nq, d], k, v [B, H, N, d] -> [B, H, Nq, d], written out."""
    att = torch.softmax(q @ k.transpose(-1, -2) / math.sqrt(q.shape[-1]), dim=-1)
    return att @ v


def manual_patches(x, weight, bias, patch):
    """Conv2d with stride = kernel as unfold + matmul: [B, 3, H, W] -> [B, L, D], row-major patches."""
    cols = F.unfold(x, kernel_size=patch, stride=patch)  # [B, 3*p*p, L]
    return (weight.reshape(weight.shape[0], -1) @ cols).transpose(1, 2) + bias


def manual_dinov2(s, x, heads, depth, patch=14):
    """DINOv2 forward written out from the official architecture, independent of the module code."""
    b = x.shape[0]
    h0, w0 = x.shape[-2] // patch, x.shape[-1] // patch
    t = manual_patches(x, s["patch_embed.proj.weight"], s["patch_embed.proj.bias"], patch)
    t = torch.cat([s["cls_token"].expand(b, -1, -1), t], dim=1)
    pos = s["pos_embed"]
    if (h0, w0) != (37, 37):
        grid = pos[:, 1:].float().reshape(1, 37, 37, -1).permute(0, 3, 1, 2)  # DINOv2 resizes in float32
        grid = F.interpolate(
            grid, scale_factor=((h0 + 0.1) / 37, (w0 + 0.1) / 37), mode="bicubic", antialias=False
        )
        pos = torch.cat([pos[:, :1], grid.permute(0, 2, 3, 1).reshape(1, h0 * w0, -1).to(pos.dtype)], dim=1)
    t = t + pos
    n, d = t.shape[1], t.shape[2]
    for i in range(depth):
        p = f"blocks.{i}."
        y = manual_layer_norm(t, s[p + "norm1.weight"], s[p + "norm1.bias"])
        qkv = (y @ s[p + "attn.qkv.weight"].T + s[p + "attn.qkv.bias"]).reshape(b, n, 3, heads, d // heads)
        q, k, v = (qkv[:, :, j].transpose(1, 2) for j in range(3))
        o = manual_attention(q, k, v).transpose(1, 2).reshape(b, n, d)
        t = t + s[p + "ls1.gamma"] * (o @ s[p + "attn.proj.weight"].T + s[p + "attn.proj.bias"])
        y = manual_layer_norm(t, s[p + "norm2.weight"], s[p + "norm2.bias"])
        y = y @ s[p + "mlp.fc1.weight"].T + s[p + "mlp.fc1.bias"]
        y = 0.5 * y * (1 + torch.erf(y / math.sqrt(2)))  # exact GELU
        t = t + s[p + "ls2.gamma"] * (y @ s[p + "mlp.fc2.weight"].T + s[p + "mlp.fc2.bias"])
    return manual_layer_norm(t, s["norm.weight"], s["norm.bias"])[:, 1:]


@pytest.mark.parametrize("size", [(28, 42), (518, 518)])
def test_dinov2_matches_written_out_forward(size):
    model = DinoV2(embed_dim=32, depth=2, num_heads=2).double().eval()
    state = {k: v.double() for k, v in randomize_(model, seed=2, scale=0.3).items()}
    model.load_state_dict(state)
    x = torch.randn(2, 3, *size, dtype=torch.float64, generator=torch.Generator().manual_seed(3))
    with torch.inference_mode():
        out = model(x)
    ref = manual_dinov2(state, x, heads=2, depth=2)
    assert out.shape == (2, (size[0] // 14) * (size[1] // 14), 32)
    torch.testing.assert_close(out, ref, rtol=0, atol=1e-10)


def test_dinov2_preprocess_resize_and_imagenet_normalisation():
    model = DinoV2(embed_dim=32, depth=1, num_heads=2)
    img = torch.zeros(2, 96, 80, 3, dtype=torch.uint8)
    img[..., 0], img[..., 1], img[..., 2] = 255, 128, 0
    x = model.preprocess(img)
    assert x.shape == (2, 3, 224, 224)
    expect = [(1.0 - 0.485) / 0.229, (128 / 255 - 0.456) / 0.224, (0.0 - 0.406) / 0.225]
    for c in range(3):
        torch.testing.assert_close(x[:, c], torch.full((2, 224, 224), expect[c]), rtol=0, atol=1e-5)
    assert model.encode(img).shape == (2, 256, 32)
    bf16 = model.encode(img, amp_bf16=True)  # bf16 autocast: float32 out, close to the float32 features
    assert bf16.dtype == torch.float32
    assert F.cosine_similarity(bf16, model.encode(img), dim=-1).min() > 0.99


# ---------------------------------------------------------------- SigLIP


def manual_siglip(s, x, heads, depth, patch):
    """SigLIP vision tower written out (tanh GELU, separate q/k/v, MAP head): -> tokens, pooled."""
    b = x.shape[0]
    t = manual_patches(x, s["embeddings.patch_embedding.weight"], s["embeddings.patch_embedding.bias"], patch)
    t = t + s["embeddings.position_embedding.weight"]
    n, d = t.shape[1], t.shape[2]

    def split(v, m):
        return v.reshape(b, m, heads, d // heads).transpose(1, 2)

    def mlp(y, p):
        y = y @ s[p + "fc1.weight"].T + s[p + "fc1.bias"]
        y = 0.5 * y * (1 + torch.tanh(math.sqrt(2 / math.pi) * (y + 0.044715 * y**3)))
        return y @ s[p + "fc2.weight"].T + s[p + "fc2.bias"]

    for i in range(depth):
        p = f"encoder.layers.{i}."
        y = manual_layer_norm(t, s[p + "layer_norm1.weight"], s[p + "layer_norm1.bias"])
        q, k, v = (
            split(y @ s[p + f"self_attn.{j}_proj.weight"].T + s[p + f"self_attn.{j}_proj.bias"], n)
            for j in "qkv"
        )
        o = manual_attention(q, k, v).transpose(1, 2).reshape(b, n, d)
        t = t + o @ s[p + "self_attn.out_proj.weight"].T + s[p + "self_attn.out_proj.bias"]
        y = manual_layer_norm(t, s[p + "layer_norm2.weight"], s[p + "layer_norm2.bias"])
        t = t + mlp(y, p + "mlp.")
    tokens = manual_layer_norm(t, s["post_layernorm.weight"], s["post_layernorm.bias"])
    wq, wk, wv = s["head.attention.in_proj_weight"].chunk(3)
    bq, bk, bv = s["head.attention.in_proj_bias"].chunk(3)
    q = split(s["head.probe"].expand(b, -1, -1) @ wq.T + bq, 1)
    o = (
        manual_attention(q, split(tokens @ wk.T + bk, n), split(tokens @ wv.T + bv, n))
        .transpose(1, 2)
        .reshape(b, 1, d)
    )
    o = o @ s["head.attention.out_proj.weight"].T + s["head.attention.out_proj.bias"]
    o = o + mlp(manual_layer_norm(o, s["head.layernorm.weight"], s["head.layernorm.bias"]), "head.mlp.")
    return tokens, o[:, 0]


def test_siglip_matches_written_out_forward():
    model = (
        SiglipViT(embed_dim=32, depth=2, num_heads=4, mlp_dim=64, patch_size=16, image_size=64)
        .double()
        .eval()
    )
    state = {k: v.double() for k, v in randomize_(model, seed=4, scale=0.3).items()}
    model.load_state_dict(state)
    x = torch.randn(2, 3, 64, 64, dtype=torch.float64, generator=torch.Generator().manual_seed(5))
    with torch.inference_mode():
        tokens, pooled = model(x), model.pooled(x)
    ref_tokens, ref_pooled = manual_siglip(state, x, heads=4, depth=2, patch=16)
    torch.testing.assert_close(tokens, ref_tokens, rtol=0, atol=1e-10)
    torch.testing.assert_close(pooled, ref_pooled, rtol=0, atol=1e-10)


def test_siglip_strict_load_from_official_safetensors_layout(tmp_path):
    src = SiglipViT()
    state = src.state_dict()
    assert len(state) == 208 and sum(v.numel() for v in state.values()) == 92_884_224
    assert tuple(state["embeddings.patch_embedding.weight"].shape) == (768, 3, 16, 16)
    assert tuple(state["embeddings.position_embedding.weight"].shape) == (196, 768)
    assert tuple(state["head.attention.in_proj_weight"].shape) == (3 * 768, 768)
    assert tuple(state["head.probe"].shape) == (1, 1, 768)
    # model.safetensors of google/siglip-base-patch16-224: vision keys prefixed, beside the text tower.
    file = {"vision_model." + k: v for k, v in state.items()}
    file["text_model.embeddings.token_embedding.weight"] = torch.randn(10, 768)
    file["logit_scale"], file["logit_bias"] = torch.ones(1), torch.zeros(1)
    path = tmp_path / "model.safetensors"
    write_safetensors(file, path, metadata={"format": "pt"})
    model = load_encoder("siglip_vitb16", weights=str(path))
    loaded = model.state_dict()
    assert all(torch.equal(loaded[k], state[k]) for k in state)
    img = torch.randint(0, 256, (1, 96, 96, 3), dtype=torch.uint8, generator=torch.Generator().manual_seed(6))
    out = model.encode(img)
    assert out.shape == (1, 196, 768)
    with torch.inference_mode():
        torch.testing.assert_close(out, src.eval()(src.preprocess(img)), rtol=0, atol=0)
    # A file without the vision tower's head is refused by the strict load.
    del file["vision_model.head.probe"]
    write_safetensors(file, path)
    with pytest.raises(hp.EncoderWeightsError, match="head.probe"):
        load_encoder("siglip_vitb16", weights=str(path))


# ---------------------------------------------------------------- safetensors


def test_safetensors_round_trip(tmp_path):
    g = torch.Generator().manual_seed(7)
    tensors = {
        "a.f32": torch.randn(3, 5, generator=g),
        "b.f16": torch.randn(7, generator=g).half(),
        "c.bf16": torch.randn(2, 3, 4, generator=g).bfloat16(),
        "d.i64": torch.arange(-5, 6),
        "e.u8": torch.randint(0, 256, (9,), dtype=torch.uint8, generator=g),
        "f.bool": torch.tensor([True, False, True]),
        "g.scalar": torch.tensor(3.5, dtype=torch.float64),
        "h.empty": torch.zeros(0, 4),
        "i.strided": torch.randn(4, 6, generator=g).T,  # non-contiguous input
    }
    path = tmp_path / "x.safetensors"
    write_safetensors(tensors, path, metadata={"format": "pt"})
    raw = path.read_bytes()
    (n,) = struct.unpack("<Q", raw[:8])
    assert (8 + n) % 8 == 0  # data starts 8-byte aligned
    header = json.loads(raw[8 : 8 + n])
    assert header["__metadata__"] == {"format": "pt"}
    assert header["c.bf16"]["dtype"] == "BF16" and header["c.bf16"]["shape"] == [2, 3, 4]
    back = read_safetensors(path)
    assert back.keys() == tensors.keys()
    for k, v in tensors.items():
        assert back[k].dtype == v.dtype and back[k].shape == v.shape and torch.equal(back[k], v), k


def test_safetensors_reads_a_hand_built_file(tmp_path):
    """Bytes laid out by hand from the format description, independent of write_safetensors."""
    a = np.array([[1.5, -2.0], [0.25, 8.0]], dtype="<f4")
    b = np.array([7, -1, 3], dtype="<i8")
    header = {
        "b": {"dtype": "I64", "shape": [3], "data_offsets": [16, 40]},
        "a": {"dtype": "F32", "shape": [2, 2], "data_offsets": [0, 16]},
    }
    text = json.dumps(header).encode()
    path = tmp_path / "hand.safetensors"
    path.write_bytes(struct.pack("<Q", len(text)) + text + a.tobytes() + b.tobytes())
    back = read_safetensors(path)
    assert torch.equal(back["a"], torch.from_numpy(a)) and torch.equal(back["b"], torch.from_numpy(b))
    path.write_bytes(struct.pack("<Q", len(text)) + text + a.tobytes())  # truncated data
    with pytest.raises(ValueError, match="offsets"):
        read_safetensors(path)


# ---------------------------------------------------------------- loading rules


def test_missing_weights_offline_gives_one_clear_line(tmp_path, monkeypatch):
    monkeypatch.setattr(torch.hub, "get_dir", lambda: str(tmp_path / "hub"))
    monkeypatch.setenv("HF_HOME", str(tmp_path / "hf"))
    monkeypatch.delenv("HF_HUB_CACHE", raising=False)

    def offline(url, dst):
        raise urllib.error.URLError("[Errno -3] Temporary failure in name resolution")

    monkeypatch.setattr(hp, "_download", offline)
    with pytest.raises(EncoderWeightsMissing) as err:
        load_encoder("dinov2_vits14")
    msg = str(err.value)
    dst = tmp_path / "hub" / "checkpoints" / "dinov2_vits14_pretrain.pth"
    assert "\n" not in msg
    assert "https://dl.fbaipublicfiles.com/dinov2/dinov2_vits14/dinov2_vits14_pretrain.pth" in msg
    assert str(dst) in msg and "name resolution" in msg and "--encoder-weights" in msg
    with pytest.raises(EncoderWeightsMissing, match="siglip-base-patch16-224"):
        load_encoder("siglip_vitb16", download=False)
    with pytest.raises(EncoderWeightsMissing, match="no such file"):
        load_encoder("dinov2_vits14", weights=str(tmp_path / "nope.pth"))


def test_random_weights_only_when_asked_and_loudly():
    with pytest.warns(RandomEncoderWeightsWarning, match="RANDOM WEIGHTS"):
        model = load_encoder("dinov2_vits14", weights="random")
    assert model.weights_source.startswith("random")
    assert not any(p.requires_grad for p in model.parameters())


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
        generator=torch.Generator().manual_seed(0),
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
        x, refs, refs[:0], None, 64, c, kappa_pos=1e4, contrast_weight=0.9, pos_online_weight=0.5, generator=g
    )
    exact = hire_potential(x, refs, refs[:0], None, **paper(kappa_pos=1e4))
    # Per camera the best reference matches exactly (sim 1); camera-averaged first, each scores about 0.5.
    assert abs(sampled.item() - 1.0) < 2e-3 and exact.item() < 0.7
    sampled_kw = dict(kappa_pos=10.0, contrast_weight=0.9, pos_online_weight=0.5)
    many = torch.stack(
        [sampled_hire_potential(x, refs, refs[:0], None, 2, c, **sampled_kw, generator=g) for _ in range(20)]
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
    assert recipe.encoder.per_camera[0].trunk is base.encoders[0].trunk
    rgb = torch.randint(0, 256, (3, 2, 32, 32, 3), dtype=torch.uint8)
    x = recipe.encode(rgb)
    with torch.no_grad():
        cells = [
            base.encoders[c].trunk(base.preprocess(rgb)[:, c]).flatten(2).transpose(1, 2) for c in (0, 1)
        ]
    expected = hp.flatten_features(torch.stack(cells, dim=1))
    torch.testing.assert_close(x.float(), expected.float(), atol=2e-3, rtol=0)
    assert recipe.potential(x).shape == (3,)
    source = recipe.encoder.weights_source
    with torch.no_grad():
        base.encoders[1].trunk.stem[0].weight.add_(1.0)  # a retrained base policy: another digest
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
        eval_episodes=0, log_every=5, buffer_size=1000, expert_share_iterations=5, total_iterations=12,
        encoder="pixel_patches", feature_cache=str(tmp_path / "cache"), output=str(out), chunk_starts="per-chunk",
        base_action_cache=True,
    )  # fmt: skip
    hp.train(args)
    assert_timeouts_are_done(out, short_lift)
