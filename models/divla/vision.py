"""Built-in image encoder: a ViT shared across camera views plus a perceiver resampler.

Paper §3.1: "we applied the shared SigLIP visual backbone to each view and subsequently
concatenated the resulting visual tokens", after "a Transformer" turns each view's dense features
into a fixed number N of visual embeddings. Here the ViT is small and trained from scratch (no
download), and the resampler is a few layers of N learned queries cross-attending to the patches.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .configuration import BackboneConfig


def images_to_float(images: torch.Tensor) -> torch.Tensor:
    """uint8 images in [0, 255] or float images in [0, 1] -> float32 in [0, 1]; shape kept."""
    if images.dtype == torch.uint8:
        return images.float() / 255.0
    if not images.is_floating_point():
        raise TypeError(f"images must be uint8 or float, got {images.dtype}")
    return images.float()


def crop_size(h: int, w: int, area: float) -> tuple[int, int]:
    """Side lengths of a crop of ``area`` of an (h, w) view, as training and inference take it."""
    return max(1, round(h * area ** 0.5)), max(1, round(w * area ** 0.5))


def center_crop_views(images: torch.Tensor, area: float) -> torch.Tensor:
    """The centre crop of ``area`` of every view, resized back to its size: the inference-time
    twin of training's random crop (``divla_drake.data.dataset.augment_views``), with the same crop
    side rounding and bilinear resize, and uint8 rounding for uint8 input.

    Args:
        images: (..., 3, H, W) uint8 or float.
        area: fraction of the view's area to keep, in (0, 1]; 1 returns ``images`` itself.

    Returns:
        the same shape and dtype.
    """
    if not 0 < area <= 1:
        raise ValueError(f"crop {area=} must be in (0, 1]")
    if area == 1:
        return images
    h, w = images.shape[-2:]
    ch, cw = crop_size(h, w, area)
    top, left = (h - ch) // 2, (w - cw) // 2
    crop = images[..., top:top + ch, left:left + cw]
    lead = crop.shape[:-3]
    x = F.interpolate(crop.reshape(-1, *crop.shape[-3:]).float(), size=(h, w), mode="bilinear",
                      align_corners=False).reshape(*lead, -1, h, w)
    if images.dtype == torch.uint8:
        return x.clamp_(0, 255).round_().to(torch.uint8)
    return x.to(images.dtype)


def resize_views(images: torch.Tensor, size: int) -> torch.Tensor:
    """Resizes every view to ``size`` x ``size``.

    Args:
        images: (B, V, 3, H, W) float in [0, 1].
        size: output side length.

    Returns:
        (B * V, 3, size, size) float.
    """
    b, v, c, h, w = images.shape
    flat = images.reshape(b * v, c, h, w)
    if (h, w) == (size, size):
        return flat
    # antialias avoids aliasing when a 224 px render is shrunk to the tiny model's 96 px.
    return F.interpolate(
        flat, size=(size, size), mode="bilinear", align_corners=False, antialias=True
    )


class SpatialSoftmax(nn.Module):
    """K learned keypoints of a feature map: the softmax-weighted mean (x, y) of each of K maps.

    Levine et al. 2016, and robomimic's / Diffusion Policy's image encoder: the expected
    coordinates are sub-pixel and explicit, so where a thing is need not be decoded from a
    patch's content. Returns (N, 2K) coordinates in [-1, 1].
    """

    def __init__(self, in_channels: int, num_keypoints: int):
        super().__init__()
        self.proj = nn.Conv2d(in_channels, num_keypoints, kernel_size=1)
        self.log_temperature = nn.Parameter(torch.zeros(()))

    def forward(self, feats: torch.Tensor) -> torch.Tensor:
        maps = self.proj(feats)  # (N, K, h, w)
        n, k, h, w = maps.shape
        attn = torch.softmax(maps.flatten(2) / self.log_temperature.exp(), dim=-1)
        ys, xs = torch.meshgrid(
            torch.linspace(-1, 1, h, device=feats.device, dtype=attn.dtype),
            torch.linspace(-1, 1, w, device=feats.device, dtype=attn.dtype),
            indexing="ij",
        )
        x = (attn * xs.reshape(1, 1, -1)).sum(-1)
        y = (attn * ys.reshape(1, 1, -1)).sum(-1)
        return torch.stack([x, y], dim=-1).reshape(n, 2 * k)


class ConvStem(nn.Module):
    """Early convolutions instead of one linear patch projection (Xiao et al. 2021).

    log2(patch_size) stride-2 3x3 convs with GroupNorm and ReLU reach the patch grid. With
    ``num_keypoints`` > 0, a spatial softmax over the map one stride finer than the patches
    (12x12 at 96 px with 16 px patches) adds one token of K keypoint coordinates.
    """

    def __init__(self, patch_size: int, width: int, num_keypoints: int):
        super().__init__()
        n = patch_size.bit_length() - 1
        chans = [3] + [min(width, 32 * 2**i) for i in range(n - 1)] + [width]
        layers = []
        for i in range(n):
            layers.append(nn.Sequential(
                nn.Conv2d(chans[i], chans[i + 1], 3, stride=2, padding=1, bias=False),
                nn.GroupNorm(min(8, chans[i + 1]), chans[i + 1]),
                nn.ReLU(inplace=True),
            ))  # fmt: skip
        self.layers = nn.ModuleList(layers)
        self.keypoints = SpatialSoftmax(chans[-2], num_keypoints) if num_keypoints else None
        self.keypoint_embed = nn.Linear(2 * num_keypoints, width) if num_keypoints else None

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """(N, 3, S, S) -> patch map (N, width, S/p, S/p) and keypoint token (N, 1, width) or None."""
        for layer in self.layers[:-1]:
            x = layer(x)
        kp = None
        if self.keypoints is not None:
            kp = self.keypoint_embed(self.keypoints(x)).unsqueeze(1)
        return self.layers[-1](x), kp


class ViT(nn.Module):
    """A plain pre-LN Vision Transformer without a class token (all patch tokens are kept).

    ``stem="conv"`` replaces the linear patch projection by :class:`ConvStem`, whose keypoint
    token (if any) joins the patch tokens with its own position embedding.
    """

    def __init__(
        self,
        image_size: int,
        patch_size: int,
        width: int,
        depth: int,
        heads: int,
        mlp_ratio: int,
        dropout: float,
        stem: str = "patch",
        num_keypoints: int = 0,
    ):
        super().__init__()
        if stem == "conv":
            self.patch_embed = ConvStem(patch_size, width, num_keypoints)
        else:
            self.patch_embed = nn.Conv2d(3, width, kernel_size=patch_size, stride=patch_size)
        n_tokens = (image_size // patch_size) ** 2 + (1 if num_keypoints else 0)
        self.pos_embed = nn.Parameter(torch.randn(1, n_tokens, width) * 0.02)
        layer = nn.TransformerEncoderLayer(
            width,
            heads,
            width * mlp_ratio,
            dropout,
            activation="gelu",
            batch_first=True,
            norm_first=True,
        )
        self.blocks = nn.TransformerEncoder(layer, depth, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(width)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: (N, 3, S, S) normalized images -> (N, P, width) patch features."""
        if isinstance(self.patch_embed, ConvStem):
            x, kp = self.patch_embed(x)
            x = x.flatten(2).transpose(1, 2)  # (N, P, width)
            if kp is not None:
                x = torch.cat([x, kp], dim=1)
        else:
            x = self.patch_embed(x).flatten(2).transpose(1, 2)
        return self.norm(self.blocks(x + self.pos_embed))


class PerceiverResampler(nn.Module):
    """N learned queries cross-attend to a view's patch features (Flamingo/Perceiver style)."""

    def __init__(
        self,
        num_queries: int,
        in_dim: int,
        width: int,
        depth: int,
        heads: int,
        mlp_ratio: int,
        dropout: float,
    ):
        super().__init__()
        self.queries = nn.Parameter(torch.randn(1, num_queries, width) * 0.02)
        self.in_proj = nn.Linear(in_dim, width)
        layer = nn.TransformerDecoderLayer(
            width,
            heads,
            width * mlp_ratio,
            dropout,
            activation="gelu",
            batch_first=True,
            norm_first=True,
        )
        self.layers = nn.TransformerDecoder(layer, depth)
        self.norm = nn.LayerNorm(width)

    def forward(self, feats: torch.Tensor) -> torch.Tensor:
        """feats: (N, P, in_dim) -> (N, num_queries, width)."""
        memory = self.in_proj(feats)
        q = self.queries.expand(feats.shape[0], -1, -1)
        return self.norm(self.layers(q, memory))


class VisionEncoder(nn.Module):
    """Multi-view encoder: shared ViT -> resampler (or a projection of every patch) -> N tokens
    per view, concatenated.

    A learned per-view embedding is added so the LM can tell the cameras apart after
    concatenation (the views share all encoder weights).
    """

    # SigLIP's normalization (mean = std = 0.5): maps [0, 1] to [-1, 1].
    MEAN = 0.5
    STD = 0.5

    def __init__(self, cfg: BackboneConfig, num_views: int, out_dim: int):
        super().__init__()
        self.image_size = cfg.internal_image_size
        self.num_views = num_views
        self.num_tokens = cfg.num_visual_tokens
        self.vit = ViT(
            cfg.internal_image_size,
            cfg.vit_patch_size,
            cfg.vit_width,
            cfg.vit_depth,
            cfg.vit_heads,
            cfg.mlp_ratio,
            cfg.dropout,
            stem=cfg.vit_stem,
            num_keypoints=cfg.num_keypoints,
        )
        heads = max(1, out_dim // 64)
        if cfg.visual_tokens == "patches":
            self.resampler = None
            self.patch_proj = nn.Sequential(nn.Linear(cfg.vit_width, out_dim), nn.LayerNorm(out_dim))
        else:
            self.resampler = PerceiverResampler(
                cfg.num_visual_tokens,
                cfg.vit_width,
                out_dim,
                cfg.resampler_depth,
                heads,
                cfg.mlp_ratio,
                cfg.dropout,
            )
        self.view_embed = nn.Parameter(torch.randn(1, num_views, 1, out_dim) * 0.02)

    def forward(self, images: torch.Tensor, *, return_patches: bool = False):
        """Encodes all views.

        Args:
            images: (B, V, 3, H, W) uint8 or float in [0, 1]; any H, W (resized internally).
            return_patches: also return the ViT's patch features (vision pretraining's dense
                target reads them).

        Returns:
            (B, V * N, out_dim) visual tokens, view-major (all of view 0, then view 1, ...); with
            ``return_patches``, also (B, V, P, vit_width) patch features (row-major grid, then
            the keypoint token if the stem has one).
        """
        b, v = images.shape[:2]
        if v != self.num_views:
            raise ValueError(f"expected {self.num_views} camera views, got {v}")
        x = resize_views(images_to_float(images), self.image_size)
        x = (x - self.MEAN) / self.STD
        patches = self.vit(x)
        # (B * V, N, out_dim)
        tokens = self.patch_proj(patches) if self.resampler is None else self.resampler(patches)
        tokens = tokens.reshape(b, v, self.num_tokens, -1) + self.view_embed
        tokens = tokens.reshape(b, v * self.num_tokens, -1)
        return (tokens, patches.reshape(b, v, *patches.shape[1:])) if return_patches else tokens
