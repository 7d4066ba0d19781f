"""The hand-written DINOv2 ViT-S/14 and SigLIP ViT-B/16 of earlier versions of hire_dice_rl.py, kept as the
independent reference the transformers models that the scripts load are checked against
(tests/test_hire_dice_rl.py): written from the papers' and the official code's descriptions, state-dict
compatible with the official `dinov2_vits14_pretrain.pth` and the vision tower of SigLIP's `model.safetensors`.
`to_transformers_dinov2` / `to_transformers_siglip` map their weights onto the transformers models' names."""

import torch
import torch.nn as nn
import torch.nn.functional as F

from hire_dice_rl import IMAGENET_MEAN, IMAGENET_STD, FrozenPatchEncoder, interpolate_pos_embed


class DinoPatchEmbed(nn.Module):
    """Conv2d stride 14: [B, 3, H, W] -> [B, (H/14)*(W/14), D], patches in row-major order."""

    def __init__(self, patch_size, embed_dim):
        super().__init__()
        self.patch_size = patch_size
        self.proj = nn.Conv2d(3, embed_dim, kernel_size=patch_size, stride=patch_size)

    def forward(self, x):
        assert x.shape[-2] % self.patch_size == 0 and x.shape[-1] % self.patch_size == 0, x.shape
        return self.proj(x).flatten(2).transpose(1, 2)


class DinoAttention(nn.Module):
    """Fused-qkv multi-head self-attention: [B, N, D] -> [B, N, D]."""

    def __init__(self, dim, num_heads):
        super().__init__()
        self.num_heads = num_heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x):
        b, n, d = x.shape
        # DINOv2's layout: (B, N, 3, heads, head_dim) -> q, k, v in that order.
        qkv = self.qkv(x).reshape(b, n, 3, self.num_heads, d // self.num_heads).permute(2, 0, 3, 1, 4)
        q, k, v = qkv.unbind(0)
        x = F.scaled_dot_product_attention(q, k, v)  # scale head_dim^-0.5, as DINOv2
        return self.proj(x.transpose(1, 2).reshape(b, n, d))


class LayerScale(nn.Module):
    """Per-channel learned scale `gamma` [D] on a residual branch (DINOv2's `ls1` / `ls2`)."""

    def __init__(self, dim, init_value=1e-5):
        super().__init__()
        self.gamma = nn.Parameter(torch.full((dim,), init_value))

    def forward(self, x):
        return x * self.gamma


class DinoMlp(nn.Module):
    """fc1 -> exact (erf) GELU -> fc2: [B, N, D] -> [B, N, D]."""

    def __init__(self, dim, hidden):
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x):
        return self.fc2(F.gelu(self.fc1(x)))


class DinoBlock(nn.Module):
    """Pre-norm block with LayerScale: x + ls1(attn(norm1(x))), then x + ls2(mlp(norm2(x)))."""

    def __init__(self, dim, num_heads, mlp_ratio):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=1e-6)
        self.attn = DinoAttention(dim, num_heads)
        self.ls1 = LayerScale(dim)
        self.norm2 = nn.LayerNorm(dim, eps=1e-6)
        self.mlp = DinoMlp(dim, dim * mlp_ratio)
        self.ls2 = LayerScale(dim)

    def forward(self, x):
        x = x + self.ls1(self.attn(self.norm1(x)))
        return x + self.ls2(self.mlp(self.norm2(x)))


class DinoV2(FrozenPatchEncoder):
    """DINOv2 ViT-S/14 (`dinov2_vits14`), state-dict compatible with `dinov2_vits14_pretrain.pth`.

    175 keys, 22,056,576 parameters (the official checkpoint); no register tokens. `mask_token` is unused at
    inference but present so that the official checkpoint loads with strict=True.
    forward(x: [B, 3, H, W] ImageNet-normalised, H, W multiples of 14) -> x_norm_patchtokens
    [B, (H/14)*(W/14), 384]: every token after the final norm, CLS removed; [B, 256, 384] at 224 px.
    """

    def __init__(
        self,
        embed_dim=384,
        depth=12,
        num_heads=6,
        mlp_ratio=4,
        patch_size=14,
        pretrain_size=518,
        image_size=224,
    ):
        super().__init__(IMAGENET_MEAN, IMAGENET_STD, "bilinear")
        self.image_size, self.patch_size, self.embed_dim = image_size, patch_size, embed_dim
        grid = self.pos_grid = pretrain_size // patch_size  # 37 for the 518 px pretraining resolution
        self.cls_token = nn.Parameter(torch.zeros(1, 1, embed_dim))
        self.pos_embed = nn.Parameter(torch.zeros(1, 1 + grid * grid, embed_dim))
        self.mask_token = nn.Parameter(torch.zeros(1, embed_dim))
        self.patch_embed = DinoPatchEmbed(patch_size, embed_dim)
        self.blocks = nn.ModuleList([DinoBlock(embed_dim, num_heads, mlp_ratio) for _ in range(depth)])
        self.norm = nn.LayerNorm(embed_dim, eps=1e-6)
        self.reset_parameters()

    def reset_parameters(self):
        """DINOv2-style random init (only used with weights="random"; real runs load the checkpoint)."""
        nn.init.trunc_normal_(self.pos_embed, std=0.02)
        nn.init.normal_(self.cls_token, std=1e-6)
        nn.init.zeros_(self.mask_token)
        for mod in self.modules():
            if isinstance(mod, nn.Linear):
                nn.init.trunc_normal_(mod.weight, std=0.02)
                nn.init.zeros_(mod.bias)

    def forward(self, x):
        h0, w0 = x.shape[-2] // self.patch_size, x.shape[-1] // self.patch_size
        tokens = self.patch_embed(x)
        # As DINOv2: joining the float32 CLS token promotes the tokens to float32 (so under bf16 autocast
        # the residual stream stays float32), then pos_embed is added after the CLS token is joined on.
        tokens = torch.cat((self.cls_token.expand(tokens.shape[0], -1, -1), tokens), dim=1)
        tokens = tokens + interpolate_pos_embed(self.pos_embed, h0, w0).to(tokens.dtype)
        for block in self.blocks:
            tokens = block(tokens)
        return self.norm(tokens)[:, 1:]


class SiglipEmbeddings(nn.Module):
    """Patch conv (stride 16) + learned position embedding: [B, 3, 224, 224] -> [B, 196, 768]."""

    def __init__(self, embed_dim, patch_size, num_patches):
        super().__init__()
        self.patch_embedding = nn.Conv2d(3, embed_dim, kernel_size=patch_size, stride=patch_size)
        self.position_embedding = nn.Embedding(num_patches, embed_dim)

    def forward(self, x):
        tokens = self.patch_embedding(x).flatten(2).transpose(1, 2)
        assert tokens.shape[1] == self.position_embedding.num_embeddings, "SigLIP runs at 224 px only"
        return tokens + self.position_embedding.weight.to(tokens.dtype)


class SiglipAttention(nn.Module):
    """Multi-head attention with separate q/k/v/out projections: [B, N, D] -> [B, N, D]."""

    def __init__(self, dim, num_heads):
        super().__init__()
        self.num_heads = num_heads
        self.q_proj, self.k_proj = nn.Linear(dim, dim), nn.Linear(dim, dim)
        self.v_proj, self.out_proj = nn.Linear(dim, dim), nn.Linear(dim, dim)

    def forward(self, x):
        b, n, d = x.shape

        def heads(t):  # [B, N, D] -> [B, heads, N, head_dim]
            return t.reshape(b, n, self.num_heads, d // self.num_heads).transpose(1, 2)

        out = F.scaled_dot_product_attention(
            heads(self.q_proj(x)), heads(self.k_proj(x)), heads(self.v_proj(x))
        )
        return self.out_proj(out.transpose(1, 2).reshape(b, n, d))


class SiglipMlp(nn.Module):
    """fc1 -> tanh-approximate GELU -> fc2 (SigLIP's `gelu_pytorch_tanh`)."""

    def __init__(self, dim, hidden):
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x):
        return self.fc2(F.gelu(self.fc1(x), approximate="tanh"))


class SiglipLayer(nn.Module):
    """Pre-norm encoder layer without LayerScale: [B, N, D] -> [B, N, D]."""

    def __init__(self, dim, num_heads, mlp_dim):
        super().__init__()
        self.layer_norm1 = nn.LayerNorm(dim, eps=1e-6)
        self.self_attn = SiglipAttention(dim, num_heads)
        self.layer_norm2 = nn.LayerNorm(dim, eps=1e-6)
        self.mlp = SiglipMlp(dim, mlp_dim)

    def forward(self, x):
        x = x + self.self_attn(self.layer_norm1(x))
        return x + self.mlp(self.layer_norm2(x))


class SiglipEncoder(nn.Module):
    """The stack of layers, under the checkpoint's name `encoder.layers.N`."""

    def __init__(self, dim, depth, num_heads, mlp_dim):
        super().__init__()
        self.layers = nn.ModuleList([SiglipLayer(dim, num_heads, mlp_dim) for _ in range(depth)])

    def forward(self, x):
        for layer in self.layers:
            x = layer(x)
        return x


class SiglipMapHead(nn.Module):
    """Multi-head attention pooling (MAP): [B, N, D] tokens -> [B, D] pooled vector.

    Not used by HiRE (which compares patch tokens), but part of the checkpoint's vision tower, so it is
    needed for a strict load and gives the pooled embedding for free.
    """

    def __init__(self, dim, num_heads, mlp_dim):
        super().__init__()
        self.probe = nn.Parameter(torch.randn(1, 1, dim) * 0.02)
        self.attention = nn.MultiheadAttention(dim, num_heads, batch_first=True)
        self.layernorm = nn.LayerNorm(dim, eps=1e-6)
        self.mlp = SiglipMlp(dim, mlp_dim)

    def forward(self, x):
        probe = self.probe.expand(x.shape[0], -1, -1).to(x.dtype)
        pooled = self.attention(probe, x, x, need_weights=False)[0]
        pooled = pooled + self.mlp(self.layernorm(pooled))
        return pooled[:, 0]


class SiglipViT(FrozenPatchEncoder):
    """SigLIP / SigLIP 2 ViT-B/16 vision tower at 224 px (`google/siglip-base-patch16-224`).

    State dict = the checkpoint's `vision_model.*` keys without that prefix: 208 keys, 92,884,224
    parameters (the official checkpoint). forward(x: [B, 3, 224, 224], mean/std 0.5) -> patch tokens [B, 196, 768]
    (`post_layernorm` on every token; there is no CLS token). `pooled(x)` -> [B, 768] (MAP head).
    """

    def __init__(
        self,
        embed_dim=768,
        depth=12,
        num_heads=12,
        mlp_dim=3072,
        patch_size=16,
        image_size=224,
    ):
        # SigLIP's processor: bicubic resize to 224 x 224 without crop, mean 0.5, std 0.5.
        super().__init__((0.5, 0.5, 0.5), (0.5, 0.5, 0.5), "bicubic")
        self.image_size, self.patch_size, self.embed_dim = image_size, patch_size, embed_dim
        self.embeddings = SiglipEmbeddings(embed_dim, patch_size, (image_size // patch_size) ** 2)
        self.encoder = SiglipEncoder(embed_dim, depth, num_heads, mlp_dim)
        self.post_layernorm = nn.LayerNorm(embed_dim, eps=1e-6)
        self.head = SiglipMapHead(embed_dim, num_heads, mlp_dim)

    def forward(self, x):
        return self.post_layernorm(self.encoder(self.embeddings(x)))

    def pooled(self, x):
        return self.head(self(x))


def to_transformers_dinov2(state):
    """The official DINOv2 layout (DinoV2's state dict) -> transformers' Dinov2Model names (fused qkv split)."""
    out = {
        "embeddings.cls_token": state["cls_token"],
        "embeddings.mask_token": state["mask_token"],
        "embeddings.position_embeddings": state["pos_embed"],
        "embeddings.patch_embeddings.projection.weight": state["patch_embed.proj.weight"],
        "embeddings.patch_embeddings.projection.bias": state["patch_embed.proj.bias"],
        "layernorm.weight": state["norm.weight"],
        "layernorm.bias": state["norm.bias"],
    }
    depth = 1 + max(int(k.split(".")[1]) for k in state if k.startswith("blocks."))
    for i in range(depth):
        b, h = f"blocks.{i}.", f"encoder.layer.{i}."
        pairs = [("norm1", "norm1"), ("norm2", "norm2"), ("mlp.fc1", "mlp.fc1"), ("mlp.fc2", "mlp.fc2")]
        for a, c in pairs + [("attn.proj", "attention.o_proj")]:
            for k in ("weight", "bias"):
                out[f"{h}{c}.{k}"] = state[f"{b}{a}.{k}"]
        for k in ("weight", "bias"):
            for name, part in zip(("q_proj", "k_proj", "v_proj"), state[f"{b}attn.qkv.{k}"].chunk(3)):
                out[f"{h}attention.{name}.{k}"] = part
        out[f"{h}layer_scale1.lambda1"] = state[f"{b}ls1.gamma"]
        out[f"{h}layer_scale2.lambda1"] = state[f"{b}ls2.gamma"]
    return out


def to_transformers_siglip(state):
    """SiglipViT's state dict (the checkpoint's vision tower without its prefix) -> SiglipVisionModel's: the
    same names (the checkpoint's `vision_model.` prefix is what from_pretrained strips)."""
    return dict(state)
