"""The reference encoders of tests/encoder_reference.py (the hand-written DINOv2 and SigLIP that the library
models are checked against): the official checkpoints' layouts, and forwards written out once more here."""

import math

import pytest
import torch
import torch.nn.functional as F
from encoder_reference import DinoV2, SiglipViT

torch.set_num_threads(1)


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


def test_siglip_official_layout():
    state = SiglipViT().state_dict()
    assert len(state) == 208 and sum(v.numel() for v in state.values()) == 92_884_224
    assert tuple(state["embeddings.patch_embedding.weight"].shape) == (768, 3, 16, 16)
    assert tuple(state["embeddings.position_embedding.weight"].shape) == (196, 768)
    assert tuple(state["head.attention.in_proj_weight"].shape) == (3 * 768, 768)
    assert tuple(state["head.probe"].shape) == (1, 1, 768)
