"""The frozen vision encoder of the pixel DiVLA: category keypoints as image tokens (issue #36).

It stands where the paper's frozen, pretrained SigLIP stands, pretrained here in simulation on
the recorded ground truth. A fully convolutional net over each view (the localizer's trunk,
models/perception/localizer.py) predicts on a 4-px grid, per **category** (toy car, knit glove,
stuffed toy, hex key; not per identity, so an unseen instance of a known category is still
found), a centre heatmap (CenterNet, Zhou et al. 2019), a sub-cell offset and a feature vector.
Training adds two heads on the feature, the object's colour and its yaw in the camera's frame,
so the feature says what the language model must name and how the gripper must turn.

Its output is a small set of **image tokens** per view: the K strongest heatmap peaks (after a
3x3 non-maximum suppression), each as (u, v, score, the category scores, the feature). These are
image-plane keypoints with what they look like, not object poses: nothing here knows the cameras
or the world, and the tokens of the three views are not matched to one another. Pure torch.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .localizer import ConvPyramid


class CategoryEncoder(ConvPyramid):
    """Images (B, V, 3, H, W) uint8 -> per view: category heatmap logits (C, H/4, W/4), offsets
    (2, .) and features (F, .); :meth:`tokens` reads the image tokens from them."""

    def __init__(self, num_categories: int, num_colours: int, num_views: int, *, width: int = 32,
                 feat_dim: int = 16, tokens_per_view: int = 6, rot_dim: int = 4):
        if min(num_categories, num_colours, num_views, feat_dim, tokens_per_view) < 1:
            raise ValueError(f"{num_categories=}, {num_colours=}, {num_views=}, {feat_dim=} and "
                             f"{tokens_per_view=} must be >= 1")
        super().__init__(num_views, width)
        self.num_categories, self.feat_dim, self.tokens_per_view = num_categories, feat_dim, tokens_per_view
        w = width
        self.heat = nn.Conv2d(2 * w, num_categories, 1)
        nn.init.constant_(self.heat.bias, -2.19)  # CenterNet's prior: sigmoid = 0.1
        self.offset = nn.Conv2d(2 * w, 2, 1)
        self.feat = nn.Conv2d(2 * w, feat_dim, 1)
        # Training-only heads on the feature: what it must carry.
        self.colour = nn.Linear(feat_dim, num_colours)
        self.rot = nn.Linear(feat_dim, rot_dim)

    @property
    def token_dim(self) -> int:
        return 3 + self.num_categories + self.feat_dim

    def forward(self, images: torch.Tensor) -> dict[str, torch.Tensor]:
        y, _ = self.pyramid(images)
        return {"heat": self.heat(y), "offset": torch.sigmoid(self.offset(y)), "feat": self.feat(y)}

    @torch.no_grad()
    def tokens(self, images: torch.Tensor) -> torch.Tensor:
        """(B, V, K, token_dim) image tokens, strongest first per view: (u, v) in [0, 1] of the
        view, the peak's score, the C category scores, the F-dim feature (layer-normalized)."""
        out = self.forward(images)
        return read_tokens(out, self.tokens_per_view).reshape(images.shape[0], self.num_views,
                                                              self.tokens_per_view, -1)


def read_tokens(out: dict, k: int) -> torch.Tensor:
    """(BV, K, 3 + C + F) tokens from :meth:`CategoryEncoder.forward`'s output."""
    heat = torch.sigmoid(out["heat"])  # (BV, C, gh, gw)
    bv, c, gh, gw = heat.shape
    score = heat.max(1).values
    peak = score * (F.max_pool2d(score[:, None], 3, 1, 1)[:, 0] == score)  # 3x3 non-maximum suppression
    top, idx = peak.flatten(1).topk(k, dim=1)  # (BV, K)
    iy, ix = idx // gw, idx % gw
    offset = out["offset"].flatten(2).gather(2, idx[:, None].expand(-1, 2, -1))  # (BV, 2, K)
    uv = torch.stack([(ix + offset[:, 0]) / gw, (iy + offset[:, 1]) / gh], -1)
    cats = heat.flatten(2).gather(2, idx[:, None].expand(-1, c, -1)).transpose(1, 2)
    feat = out["feat"].flatten(2)
    feat = feat.gather(2, idx[:, None].expand(-1, feat.shape[1], -1)).transpose(1, 2)
    return torch.cat([uv, top[..., None], cats, F.layer_norm(feat, feat.shape[-1:])], -1)


def encoder_loss(model: CategoryEncoder, out: dict, target: dict, *, aux_weight: float = 0.5) -> dict:
    """CenterNet's focal loss on the category heatmaps, L1 on the sub-cell offset, and
    cross-entropy on the colour and L2 on the yaw features, read at each object's cell.

    Args:
        out: :meth:`CategoryEncoder.forward` on B*V views.
        target: ``heat`` (BV, C, gh, gw) Gaussian peaks in [0, 1]; per visible object ``view``
            (N,) the flat view index, ``cell`` (N,) the flat cell, ``offset`` (N, 2) in [0, 1),
            ``colour`` (N,) class index, ``rot`` (N, rot_dim).
    """
    logits, gt = out["heat"].float(), target["heat"]
    p = torch.sigmoid(logits).clamp(1e-4, 1 - 1e-4)
    pos = gt.eq(1.0).float()
    n_pos = pos.sum().clamp(min=1.0)
    focal = -(pos * (1 - p) ** 2 * torch.log(p)
              + (1 - pos) * (1 - gt) ** 4 * p ** 2 * torch.log(1 - p)).sum() / n_pos
    view, cell = target["view"], target["cell"]
    if len(view):
        offset = out["offset"].flatten(2)[view, :, cell]
        feat = out["feat"].flatten(2)[view, :, cell]
        off = (offset - target["offset"]).abs().sum(-1).mean()
        colour = F.cross_entropy(model.colour(feat), target["colour"])
        rot = (model.rot(feat) - target["rot"]).pow(2).sum(-1).mean()
    else:
        off = colour = rot = logits.sum() * 0.0
    return {"loss": focal + off + aux_weight * (colour + rot), "focal": focal, "offset": off,
            "colour": colour, "rot": rot}
