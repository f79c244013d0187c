"""Where each object is in each view, at pixel precision: a heatmap localizer.

Not in the paper, and not DiVLA's architecture: the perception stage of a two-stage camera
baseline (divla_drake/perception/localizer.py). The privileged policy sorts >50% of `seen` from true object
poses, loses a fifth of that at 2 cm of error and three fifths at 4 cm (docs/experiments/privileged.md,
"how precise perception must be"), and the ViT encoders tried so far localize to ~10 cm. A token or a query
per 16-px patch is too coarse for that; a fully convolutional net that keeps a 4-px grid is not.

Per view and object identity it predicts a distribution over the cells of a (H/4 x W/4) grid
plus one "not in this view" class, a sub-cell offset per cell, and the object's rotation in the
camera's frame per cell. The image point is the expectation over the cells (integral
regression, Sun et al. 2018), so an L1 loss on it trains the distribution and the offsets
together and the estimate is not quantized to the grid; the rotation is read with the same
weights. Pure torch: no simulator needed to train or test it.
"""

from __future__ import annotations

import copy

import torch
import torch.nn.functional as F
from torch import nn

STRIDE = 4  # output grid cell, input pixels
ROT_DIM = 6  # default: the first two columns of the rotation matrix (Zhou et al. 2019)


def _block(c_in: int, c_out: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False), nn.BatchNorm2d(c_out), nn.ReLU(inplace=True))


class ConvPyramid(nn.Module):
    """The fully convolutional trunk: images (B, V, 3, H, W) uint8 -> a (2w) feature map on the
    4-px grid (a small feature pyramid, top-down) and the /32 context. The view's one-hot enters
    as constant channels: one net serves the fixed and the wrist cameras, whose images look
    nothing alike."""

    def __init__(self, num_views: int, width: int):
        super().__init__()
        self.num_views, self.width = num_views, width
        w = width
        self.stem = nn.Sequential(_block(3 + num_views, w // 2, 2), _block(w // 2, w, 2), _block(w, w))  # /4
        self.down1 = nn.Sequential(_block(w, 2 * w, 2), _block(2 * w, 2 * w))  # /8
        self.down2 = nn.Sequential(_block(2 * w, 4 * w, 2), _block(4 * w, 4 * w))  # /16
        self.down3 = nn.Sequential(_block(4 * w, 4 * w, 2), _block(4 * w, 4 * w))  # /32: context
        self.lat2 = nn.Conv2d(4 * w, 2 * w, 1)
        self.lat1 = nn.Conv2d(2 * w, 2 * w, 1)
        self.lat0 = nn.Conv2d(w, 2 * w, 1)
        self.top = nn.Conv2d(4 * w, 2 * w, 1)
        self.fuse = nn.Sequential(_block(2 * w, 2 * w), _block(2 * w, 2 * w))

    def pyramid(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B*V, 2w, H/4, W/4) features and the (B*V, 4w, H/32, W/32) context."""
        b, v, _, h, w_ = images.shape
        if v != self.num_views:
            raise ValueError(f"expected {self.num_views} views, got {v}")
        if h % 32 or w_ % 32:
            raise ValueError(f"image size {h}x{w_} must be a multiple of 32")
        x = images.reshape(b * v, 3, h, w_).float() / 127.5 - 1.0
        onehot = torch.eye(v, device=x.device, dtype=x.dtype).repeat(b, 1)[:, :, None, None]
        x = torch.cat([x, onehot.expand(-1, -1, h, w_)], 1)
        f0 = self.stem(x)
        f1 = self.down1(f0)
        f2 = self.down2(f1)
        f3 = self.down3(f2)
        y = self.top(f3)
        y = F.interpolate(y, size=f2.shape[-2:], mode="nearest") + self.lat2(f2)
        y = F.interpolate(y, size=f1.shape[-2:], mode="nearest") + self.lat1(f1)
        y = F.interpolate(y, size=f0.shape[-2:], mode="nearest") + self.lat0(f0)
        return self.fuse(y), f3


def inference_copy(net: nn.Module) -> nn.Module:
    """A frozen copy of a conv net for CPU inference: every Conv2d-BatchNorm2d pair of a block
    folded into one conv, the weights channels-last (oneDNN's faster layout on a CPU). The same
    outputs up to float rounding (~3e-6 on the pixel DiVLA's tokens), ~1.5x faster on this
    2-core machine (issue #38); ``net`` itself keeps its batch norms (training, state dicts)."""
    from torch.nn.utils.fusion import fuse_conv_bn_eval

    out = copy.deepcopy(net).eval().requires_grad_(False)
    for seq in [m for m in out.modules() if isinstance(m, nn.Sequential)]:
        for i in range(len(seq) - 1):
            if isinstance(seq[i], nn.Conv2d) and isinstance(seq[i + 1], nn.BatchNorm2d):
                seq[i], seq[i + 1] = fuse_conv_bn_eval(seq[i], seq[i + 1]), nn.Identity()
    return out.to(memory_format=torch.channels_last)


class HeatmapLocalizer(ConvPyramid):
    """Images (B, V, 3, H, W) uint8 -> per view and identity: logits over the grid cells and
    "absent", image points in [0, 1]^2 and camera-frame rotation features (``rot_dim`` of them: the
    labels say what they mean)."""

    def __init__(self, num_objects: int, num_views: int, width: int = 32, rot_dim: int = ROT_DIM):
        if num_objects < 1 or num_views < 1:
            raise ValueError(f"{num_objects=} and {num_views=} must be >= 1")
        super().__init__(num_views, width)
        self.num_objects, self.rot_dim = num_objects, rot_dim
        w, m = width, num_objects
        self.heat = nn.Conv2d(2 * w, m, 1)
        self.offset = nn.Conv2d(2 * w, 2 * m, 1)
        self.rot = nn.Conv2d(2 * w, rot_dim * m, 1)
        self.absent = nn.Linear(4 * w, m)  # from the pooled context: is this identity in view?

    def forward(self, images: torch.Tensor) -> dict[str, torch.Tensor]:
        b, v = images.shape[:2]
        y, f3 = self.pyramid(images)
        gh, gw = y.shape[-2:]
        m = self.num_objects
        cells = self.heat(y).flatten(2)  # (BV, M, P)
        absent = self.absent(f3.mean((2, 3)))[..., None]  # (BV, M, 1)
        logits = torch.cat([cells, absent], -1)
        offset = torch.tanh(self.offset(y)).reshape(b * v, m, 2, gh * gw) * 0.5 + 0.5  # in the cell
        rot = self.rot(y).reshape(b * v, m, self.rot_dim, gh * gw)
        p = torch.softmax(cells, -1)  # where, given that it is in view
        iy, ix = torch.meshgrid(torch.arange(gh, device=y.device), torch.arange(gw, device=y.device), indexing="ij")
        u = ((ix.reshape(-1) + offset[:, :, 0]) * p).sum(-1) / gw
        v_ = ((iy.reshape(-1) + offset[:, :, 1]) * p).sum(-1) / gh
        out = {"logits": logits, "uv": torch.stack([u, v_], -1), "rot": (rot * p[:, :, None]).sum(-1),
               "visible": 1 - torch.softmax(logits, -1)[..., -1]}
        return {k: t.reshape(b, v, m, *t.shape[2:]) for k, t in out.items()}


def localizer_loss(out: dict, uv: torch.Tensor, rot: torch.Tensor, *, rot_weight: float = 0.2) -> dict:
    """Cross-entropy on the cell (or "absent"), L1 on the image point in grid cells and L2 on the
    rotation, the last two where the object is in view.

    Args:
        out: :meth:`HeatmapLocalizer.forward`'s output.
        uv: (B, V, M, 2) true image points in [0, 1], NaN where not in view.
        rot: (B, V, M, rot_dim) true camera-frame rotation features.
    """
    logits = out["logits"]
    p = logits.shape[-1] - 1
    gh = gw = int(round(p ** 0.5))
    if gh * gw != p:
        raise ValueError(f"the loss assumes a square grid; got {p} cells")
    seen = ~torch.isnan(uv[..., 0])
    uv0 = torch.nan_to_num(uv)
    cell = (uv0[..., 1] * gh).long().clamp(0, gh - 1) * gw + (uv0[..., 0] * gw).long().clamp(0, gw - 1)
    target = torch.where(seen, cell, torch.full_like(cell, p))
    ce = F.cross_entropy(logits.reshape(-1, p + 1), target.reshape(-1))
    if seen.any():
        point = (out["uv"][seen] - uv0[seen]).abs().mul(gw).sum(-1).mean()
        rotation = (out["rot"][seen] - rot[seen]).pow(2).sum(-1).mean()
    else:
        point = rotation = out["uv"].sum() * 0.0
    return {"loss": ce + point + rot_weight * rotation, "ce": ce, "point": point, "rotation": rotation}
