"""Where each object is, read from the visual tokens: the head of vision pretraining.

Not in the paper. DiVLA keeps its vision encoder frozen (paper §3.1, a pretrained SigLIP); the
built-in encoder has no pretrained weights here, and learning to localize objects through the
diffusion loss alone did not happen in our budgets (docs/experiments/image_divla.md). So the encoder
can first be trained on the simulator's ground truth: one learned query per object identity
cross-attends to the encoder's tokens and predicts whether that object is in the workspace and
its normalized position(s) (pretraining asks for two: in the world, and in the gripper's frame,
which is what a grasp needs). The head is dropped after pretraining; only the encoder is kept.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class ObjectQueryHead(nn.Module):
    """Per identity: a presence logit and ``n_pos`` normalized coordinates from the visual tokens."""

    def __init__(self, num_objects: int, width: int, *, n_pos: int = 3, depth: int = 2, heads: int = 4):
        super().__init__()
        if num_objects < 1:
            raise ValueError(f"{num_objects=} must be >= 1")
        self.queries = nn.Parameter(torch.randn(1, num_objects, width) * 0.02)
        layer = nn.TransformerDecoderLayer(width, heads, 4 * width, 0.0, activation="gelu",
                                           batch_first=True, norm_first=True)
        self.layers = nn.TransformerDecoder(layer, depth)
        self.norm = nn.LayerNorm(width)
        self.out = nn.Linear(width, 1 + n_pos)

    def forward(self, tokens: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """tokens: (B, T, width) -> presence logits (B, M) and positions (B, M, n_pos)."""
        q = self.queries.expand(tokens.shape[0], -1, -1)
        y = self.out(self.norm(self.layers(q, tokens)))
        return y[..., 0], y[..., 1:]


def object_loss(logits: torch.Tensor, xyz: torch.Tensor, present: torch.Tensor,
                target_xyz: torch.Tensor) -> dict[str, torch.Tensor]:
    """BCE on presence plus smooth-L1 on the positions of the objects that are present.

    Args:
        logits: (B, M); xyz, target_xyz: (B, M, n_pos) normalized; present: (B, M) bool.
    """
    bce = F.binary_cross_entropy_with_logits(logits, present.float())
    mask = present.unsqueeze(-1).expand_as(xyz)
    if mask.any():
        pos = F.smooth_l1_loss(xyz[mask], target_xyz[mask], beta=0.05)
    else:
        pos = xyz.sum() * 0.0
    return {"loss": bce + 10.0 * pos, "presence": bce, "position": pos}


class PatchHead(nn.Module):
    """Per ViT patch: which identity's centre falls in it (M + 1 classes, M = none) and where in
    the patch (2 offsets in [0, 1] after a sigmoid). A local target: every patch feature gets its
    own gradient, without a query having to learn where to look first."""

    def __init__(self, num_objects: int, width: int):
        super().__init__()
        self.num_objects = num_objects
        self.out = nn.Linear(width, num_objects + 3)

    def forward(self, patches: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """patches: (..., P, width) -> class logits (..., P, M + 1), offsets (..., P, 2)."""
        y = self.out(patches)
        return y[..., :self.num_objects + 1], torch.sigmoid(y[..., self.num_objects + 1:])


def patch_loss(logits: torch.Tensor, offsets: torch.Tensor, classes: torch.Tensor,
               target_offsets: torch.Tensor, *, background_weight: float = 0.1) -> dict:
    """Cross-entropy over the patches (the many empty ones down-weighted) plus L1 offsets on the
    patches that hold an object centre.

    Args:
        logits: (..., P, M + 1); offsets, target_offsets: (..., P, 2); classes: (..., P) int.
    """
    m = logits.shape[-1] - 1
    weight = torch.ones(m + 1, device=logits.device)
    weight[m] = background_weight
    ce = F.cross_entropy(logits.reshape(-1, m + 1), classes.reshape(-1), weight=weight)
    pos = classes != m
    off = (F.l1_loss(offsets[pos], target_offsets[pos]) if pos.any() else offsets.sum() * 0.0)
    return {"loss": ce + off, "patch_ce": ce, "patch_offset": off}
