"""SC-SfMLearner's depth consistency (vo.method.losses.depth_consistency_loss, vo.method.geometry.warp_depth)
and its option in the model (model.depth_consistency_weight)."""

from __future__ import annotations

import pytest
import torch

from vo.method.config import ModelConfig
from vo.method.geometry import se3_exp, warp_depth
from vo.method.losses import depth_consistency_loss
from vo.method.model import Struct2Depth

H, W = 24, 40


def _K(B: int = 1) -> torch.Tensor:
    K = torch.tensor([[30.0, 0.0, 19.5], [0.0, 30.0, 11.5], [0.0, 0.0, 1.0]],
                     dtype=torch.float64)
    return K.expand(B, 3, 3).clone()


def _plane_depth(n: torch.Tensor, d: float, K: torch.Tensor) -> torch.Tensor:
    """Depth (1, 1, H, W) of the plane n . X = d seen by a camera with intrinsics K (1, 3, 3):
    D(p) = d / (n . K^-1 p)."""
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float64),
                          torch.arange(W, dtype=torch.float64), indexing="ij")
    rays = torch.linalg.inv(K[0]) @ torch.stack([u, v, torch.ones_like(u)]).view(3, -1)
    return (d / (n @ rays)).view(1, 1, H, W)


def _consistent_pair():
    """A tilted plane seen from k and from s = T_s_k (rotation + translation): both depths
    exact, so the pair is consistent."""
    K = _K()
    n = torch.tensor([0.0, -0.4, 1.0], dtype=torch.float64)
    n = n / n.norm()
    d = 8.0
    T_s_k = se3_exp(torch.tensor([[0.2, -0.05, -0.6, 0.01, -0.03, 0.005]],
                                 dtype=torch.float64))
    R, t = T_s_k[0, :3, :3], T_s_k[0, :3, 3]
    n_s = R @ n
    d_s = d + float(n_s @ t)
    return _plane_depth(n, d, K), _plane_depth(n_s, d_s, K), T_s_k, K


def test_consistent_depths_give_zero_and_inconsistent_more():
    D_k, D_s, T, K = _consistent_pair()
    computed, sampled, valid = warp_depth(D_k, D_s, T, K)
    assert computed.shape == sampled.shape == valid.shape == (1, 1, H, W)
    assert 0.5 < float(valid.mean()) < 1.0  # the motion moves part of the view outside
    loss, diff = depth_consistency_loss(computed, sampled, valid)
    assert float(loss) < 1e-4, float(loss)  # bilinear reading of a curved depth map only
    assert diff.shape == (1, 1, H, W) and float(diff[valid == 0].abs().max()) == 0.0
    # a wrong source depth (a bump), a wrong motion, a wrong scale: each is inconsistent
    bump = D_s * (1 + 0.3 * torch.exp(-((torch.arange(W) - 20.0) ** 2) / 20.0))
    assert float(depth_consistency_loss(*warp_depth(D_k, bump, T, K))[0]) > 1e-2
    T_wrong = T.clone()
    T_wrong[0, 2, 3] += 0.8
    assert float(depth_consistency_loss(*warp_depth(D_k, D_s, T_wrong, K))[0]) > 1e-2
    scaled = warp_depth(D_k, 2.5 * D_s, T, K)
    assert float(depth_consistency_loss(*scaled)[0]) > 0.1
    # align_scale (mean-normalised depth): a per-image scale of the source does not count,
    # its structure still does
    assert float(depth_consistency_loss(*scaled, align_scale=True)[0]) < 1e-4
    assert float(depth_consistency_loss(*warp_depth(D_k, 2.5 * bump, T, K),
                                        align_scale=True)[0]) > 1e-2


def test_gradients_reach_both_depths_and_the_motion():
    D_k, D_s, _T, K = _consistent_pair()
    D_k = (D_k * 1.1).requires_grad_()
    D_s = D_s.clone().requires_grad_()
    xi = torch.tensor([[0.2, -0.05, -0.6, 0.01, -0.03, 0.005]], dtype=torch.float64,
                      requires_grad=True)
    for align in (False, True):
        loss, _ = depth_consistency_loss(*warp_depth(D_k, D_s, se3_exp(xi), K),
                                         align_scale=align)
        g = torch.autograd.grad(loss, (D_k, D_s, xi))
        for grad in g:
            assert torch.isfinite(grad).all() and float(grad.abs().sum()) > 0


def test_shapes_are_checked():
    a = torch.ones(2, 1, 4, 5)
    with pytest.raises(ValueError, match="computed and sampled"):
        depth_consistency_loss(a, torch.ones(2, 1, 4, 6))
    with pytest.raises(ValueError, match="valid"):
        depth_consistency_loss(a, a, torch.ones(2, 1, 4, 4))
    with pytest.raises(ValueError, match="depth_source"):
        warp_depth(a, torch.ones(2, 1, 5, 5), torch.eye(4).expand(2, 4, 4), _K(2).float())
    loss, _ = depth_consistency_loss(a, a, torch.zeros_like(a))
    assert float(loss) == 0.0


@pytest.mark.parametrize("normalisation", ["mean", "none"])
def test_model_option_adds_the_term_and_trains(normalisation):
    torch.manual_seed(0)
    B = 2
    images = torch.rand(B, 3, 3, 32, 64)
    batch = {"images": images, "K": _K(B).float()}
    plain = Struct2Depth(ModelConfig(depth_normalisation=normalisation))
    _, terms = plain(batch)
    assert "consistency" not in terms
    model = Struct2Depth(ModelConfig(depth_normalisation=normalisation,
                                     depth_consistency_weight=0.1))
    loss, terms = model(batch)
    raw = float(terms["consistency_raw"].detach())
    assert raw > 0
    assert float(terms["consistency"].detach()) == pytest.approx(0.1 * raw)
    assert float(terms["total"].detach()) == pytest.approx(float(loss.detach()))
    loss.backward()
    grads = [p.grad for p in model.depth_net.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)
    with pytest.raises(Exception, match="depth_consistency_weight"):
        ModelConfig(depth_consistency_weight=-1.0)
