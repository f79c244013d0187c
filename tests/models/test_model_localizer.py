"""The heatmap localizer (models/perception/localizer.py) on a synthetic task: it must learn where two
coloured squares are, to a fraction of its 4-px grid, and when one is missing."""

import numpy as np
import pytest
import torch

from divla_drake.models.perception.localizer import HeatmapLocalizer, localizer_loss

SIZE, SQUARE = 64, 6
COLOURS = np.array([[230, 40, 40], [40, 60, 230]], np.uint8)


def _batch(rng, n):
    """n images of a grey table with each square present with probability 0.8; its centre in
    [0, 1]^2 (NaN: absent), and its 'rotation' label: a constant per identity."""
    images = np.full((n, 1, 3, SIZE, SIZE), 110, np.uint8)
    uv = np.full((n, 1, 2, 2), np.nan, np.float32)
    for i in range(n):
        for m in range(2):
            if rng.random() < 0.8:
                x, y = rng.integers(0, SIZE - SQUARE, 2)
                images[i, 0, :, y:y + SQUARE, x:x + SQUARE] = COLOURS[m][:, None, None]
                uv[i, 0, m] = [(x + SQUARE / 2) / SIZE, (y + SQUARE / 2) / SIZE]
    rot = np.zeros((n, 1, 2, 6), np.float32)
    rot[:, :, 0, 0] = rot[:, :, 1, 4] = 1.0
    return torch.from_numpy(images), torch.from_numpy(uv), torch.from_numpy(rot)


def test_outputs_and_bad_input():
    net = HeatmapLocalizer(3, 2, width=8)
    out = net(torch.zeros(2, 2, 3, 64, 96, dtype=torch.uint8))
    assert out["logits"].shape == (2, 2, 3, 16 * 24 + 1)
    assert out["uv"].shape == (2, 2, 3, 2) and out["rot"].shape == (2, 2, 3, 6)
    assert ((out["visible"] > 0) & (out["visible"] < 1)).all()
    assert ((out["uv"] >= 0) & (out["uv"] <= 1)).all()
    with pytest.raises(ValueError, match="expected 2 views"):
        net(torch.zeros(1, 3, 3, 64, 64, dtype=torch.uint8))
    with pytest.raises(ValueError, match="multiple of 32"):
        net(torch.zeros(1, 2, 3, 60, 64, dtype=torch.uint8))


@pytest.mark.slow
def test_it_learns_where_each_square_is_below_its_grid_and_when_one_is_missing():
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    net = HeatmapLocalizer(2, 1, width=16)
    opt = torch.optim.AdamW(net.parameters(), lr=3e-3)
    for _ in range(250):
        images, uv, rot = _batch(rng, 16)
        loss = localizer_loss(net(images), uv, rot)["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
    net.eval()
    images, uv, rot = _batch(np.random.default_rng(1), 64)
    with torch.no_grad():
        out = net(images)
    seen = ~torch.isnan(uv[..., 0])
    err_px = (out["uv"][seen] - uv[seen]).norm(dim=-1) * SIZE
    assert err_px.median() < 1.5, err_px.median()  # the grid cell is 4 px
    assert ((out["visible"] > 0.5) == seen).float().mean() > 0.95
    assert (out["rot"][seen] - rot[seen]).abs().mean() < 0.1


def test_the_inference_copy_folds_the_batch_norms_and_gives_the_same_outputs():
    from divla_drake.models.perception.category_encoder import CategoryEncoder
    from divla_drake.models.perception.localizer import inference_copy

    torch.manual_seed(0)
    images = torch.randint(0, 256, (2, 3, 3, 64, 64), dtype=torch.uint8)
    for net in (HeatmapLocalizer(2, 3, width=8), CategoryEncoder(4, 3, 3, width=8, feat_dim=4, tokens_per_view=3)):
        net.train()
        for _ in range(3):  # running statistics far from the initial (0, 1)
            net(images)
        net.eval()
        fast = inference_copy(net)
        assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in fast.modules())
        assert any(isinstance(m, torch.nn.BatchNorm2d) for m in net.modules())  # the original keeps them
        with torch.no_grad():
            ref, out = net(images), fast(images)
        for k in ref:
            torch.testing.assert_close(out[k], ref[k], rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(fast.tokens(images), net.tokens(images), rtol=1e-4, atol=1e-4)
