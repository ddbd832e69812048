"""Tests of vo.method.losses on hand-made cases."""

import pytest
import torch

from vo.method.losses import (
    box3,
    l1_error,
    mask_heights,
    min_over_sources,
    size_constraint_loss,
    smoothness_loss,
    ssim_error,
)


def _img(seed=0, B=2, C=3, H=16, W=24):
    return torch.rand(B, C, H, W, generator=torch.Generator().manual_seed(seed))


def test_ssim_identical_is_zero_and_shapes():
    x = _img()
    e = ssim_error(x, x.clone())
    assert e.shape == (2, 3, 14, 22)
    assert e.abs().max() < 1e-5
    const = torch.full((1, 3, 8, 8), 0.3)
    assert ssim_error(const, const).abs().max() < 1e-6
    far = ssim_error(x, 1 - x)
    assert far.mean() > 0.3 and far.max() <= 1.0 and far.min() >= 0.0
    # more noise, more dissimilarity
    noisy1 = (x + 0.05 * _img(1)).clamp(0, 1)
    noisy2 = (x + 0.3 * _img(1)).clamp(0, 1)
    assert ssim_error(x, noisy1).mean() < ssim_error(x, noisy2).mean()
    with pytest.raises(ValueError, match=r"\(2, 3, 16, 24\)"):
        ssim_error(x, x[:, :1])


def test_ssim_matches_direct_formula_on_one_window():
    x = _img(2, 1, 1, 3, 3).double()
    y = _img(3, 1, 1, 3, 3).double()
    mx, my = x.mean(), y.mean()
    vx, vy = (x * x).mean() - mx ** 2, (y * y).mean() - my ** 2
    cxy = (x * y).mean() - mx * my
    c1, c2 = 0.01 ** 2, 0.03 ** 2
    s = (2 * mx * my + c1) * (2 * cxy + c2) / ((mx ** 2 + my ** 2 + c1) * (vx + vy + c2))
    assert ssim_error(x, y).item() == pytest.approx(((1 - s) / 2).item(), rel=1e-9)


def test_box3_is_a_valid_3x3_mean_with_its_gradient():
    """box3 == avg_pool2d(x, 3, 1) (values and gradients, to float rounding), on odd sizes and
    on a 5-D stack; the gradient of its sum counts how many windows hold each pixel."""
    x = _img(4, 2, 3, 7, 10).double().requires_grad_(True)
    ref = torch.nn.functional.avg_pool2d(x, 3, 1)
    out = box3(x)
    assert out.shape == (2, 3, 5, 8)
    assert torch.allclose(out, ref, atol=1e-12)
    (g,) = torch.autograd.grad(out.sum(), x)
    (g_ref,) = torch.autograd.grad(ref.sum(), x)
    assert torch.allclose(g, g_ref, atol=1e-12)
    assert g[0, 0, 0, 0].item() == pytest.approx(1 / 9) and g[0, 0, 3, 4].item() == pytest.approx(1.0)
    five = _img(5, 4, 3, 6, 9).view(2, 2, 3, 6, 9)
    assert torch.allclose(box3(five).flatten(0, 1),
                          torch.nn.functional.avg_pool2d(five.flatten(0, 1), 3, 1), atol=1e-6)


def test_l1_and_min_over_sources():
    t = torch.zeros(1, 1, 2, 2)
    a = torch.tensor([[[[0.1, -0.5], [0.2, 0.0]]]])
    assert torch.allclose(l1_error(a, t), a.abs())
    # source A is right on the left column, source B on the right column
    target = _img(4, 1, 3, 8, 8)
    rec_a = target.clone()
    rec_a[..., 4:] = 1 - rec_a[..., 4:]
    rec_b = target.clone()
    rec_b[..., :4] = 1 - rec_b[..., :4]
    errs = torch.stack([l1_error(rec_a, target), l1_error(rec_b, target)])
    best = min_over_sources(errs)
    assert best.shape == (1, 3, 8, 8)
    assert best.abs().max() == 0
    assert l1_error(rec_a, target).mean() > 0.1
    with pytest.raises(ValueError, match="S, B, C, H, W"):
        min_over_sources(errs[0])


def test_smoothness_zero_on_constant_and_edge_aware():
    img = _img(5, 1, 3, 16, 16)
    assert smoothness_loss(torch.full((1, 1, 16, 16), 2.5), img).item() == 0.0
    disp = torch.ones(1, 1, 16, 16)
    disp[..., 8:] = 3.0  # a disparity step between columns 7 and 8
    flat = torch.full((1, 3, 16, 16), 0.5)
    edge = flat.clone()
    edge[..., 8:] = 1.0  # an image edge at the same place
    far_edge = flat.clone()
    far_edge[..., 3:] = 1.0  # an image edge elsewhere
    at_edge = smoothness_loss(disp, edge)
    assert at_edge < smoothness_loss(disp, flat)
    assert at_edge < smoothness_loss(disp, far_edge)
    # mean normalisation: the scale of disparity does not matter
    assert torch.allclose(smoothness_loss(10 * disp, flat), smoothness_loss(disp, flat))
    # hand value: one step of normalised height 2/2 = 1 over 15 horizontal pairs per row
    expected = (2.0 / 2.0) / 15.0
    assert smoothness_loss(disp, flat).item() == pytest.approx(expected, rel=1e-6)
    with pytest.raises(ValueError, match="disparity"):
        smoothness_loss(torch.ones(1, 2, 16, 16), img)


def test_mask_heights():
    m = torch.zeros(1, 3, 10, 10, dtype=torch.bool)
    m[0, 0, 2:7, 3] = True  # rows 2..6
    m[0, 1, 4, 1:9] = True  # one row
    assert mask_heights(m).tolist() == [[5.0, 1.0, 0.0]]


def test_size_loss_zero_when_depth_matches_prior():
    B, M, H, W = 2, 2, 12, 16
    masks = torch.zeros(B, M, H, W, dtype=torch.bool)
    masks[0, 0, 2:6, 2:5] = True  # height 4
    masks[1, 0, 1:9, 8:12] = True  # height 8
    masks[1, 1, 9:11, 0:3] = True  # height 2
    prior = torch.tensor([[1.5, 0.1], [1.5, 0.4]])
    fy = torch.tensor([20.0, 10.0])
    depth = torch.rand(B, 1, H, W) + 1.0
    heights = mask_heights(masks)
    approx = fy[:, None] * prior / heights.clamp_min(1)
    for b in range(B):
        for j in range(M):
            depth[b, 0][masks[b, j]] = approx[b, j]
    loss, per = size_constraint_loss(depth, masks, prior, fy)
    assert loss.abs().item() < 1e-6
    assert per.shape == (B, M)
    # off by +1 on one instance: error 1 / mean(depth) averaged over the 3 valid instances
    depth2 = depth.clone()
    depth2[0, 0][masks[0, 0]] += 1.0
    loss2, per2 = size_constraint_loss(depth2, masks, prior, fy)
    assert per2[0, 0].item() == pytest.approx(1.0 / depth2[0].mean().item(), rel=1e-5)
    assert loss2.item() == pytest.approx(per2[0, 0].item() / 3, rel=1e-5)
    # invariant to the global scale of depth and prior together
    loss3, _ = size_constraint_loss(5 * depth2, masks, 5 * prior, fy)
    assert loss3.item() == pytest.approx(loss2.item(), rel=1e-5)


def test_size_loss_gradients_and_empty():
    B, M, H, W = 1, 2, 8, 8
    masks = torch.zeros(B, M, H, W, dtype=torch.bool)
    masks[0, 0, 2:5, 2:5] = True
    prior = torch.tensor([[0.1, 0.2]], requires_grad=True)
    depth = torch.full((B, 1, H, W), 2.0, requires_grad=True)
    loss, per = size_constraint_loss(depth, masks, prior, torch.tensor([30.0]))
    loss.backward()
    assert prior.grad[0, 0] != 0 and prior.grad[0, 1] == 0  # empty mask: no say
    assert depth.grad.abs().sum() > 0
    assert per[0, 1] == 0
    none, _ = size_constraint_loss(depth, torch.zeros_like(masks), prior, torch.tensor([30.0]))
    assert none.item() == 0.0
    with pytest.raises(ValueError, match="heights_prior"):
        size_constraint_loss(depth, masks, prior[:, :1], torch.tensor([30.0]))
