"""monodepth2's auto-masking option (ModelConfig.auto_mask; off in the paper's recipe)."""

from __future__ import annotations

import torch

from vo.method.config import ModelConfig
from vo.method.losses import auto_mask, masked_mean
from vo.method.model import Struct2Depth

H, W = 32, 64


def test_auto_mask_keeps_pixels_the_warp_explains_better():
    reproj = torch.tensor([0.1, 0.5, 0.3]).view(1, 1, 1, 1, 3).expand(2, 1, 1, 1, 3)
    identity = torch.tensor([0.2, 0.4, 0.3]).view(1, 1, 1, 1, 3).expand(2, 1, 1, 1, 3)
    assert auto_mask(reproj, identity).flatten().tolist() == [1.0, 0.0, 0.0]  # ties are dropped
    x = torch.tensor([1.0, 2.0, 3.0]).view(1, 1, 1, 3)
    assert float(masked_mean(x, torch.tensor([1.0, 0.0, 1.0]).view(1, 1, 1, 3))) == 2.0
    assert float(masked_mean(x, torch.zeros(1, 1, 1, 3))) == 0.0


def _batch(static: bool):
    gen = torch.Generator().manual_seed(0)
    frame = torch.rand(1, 3, H, W + 8, generator=gen)
    shifts = (0, 0, 0) if static else (0, 4, 8)
    images = torch.stack([frame[..., s:s + W] for s in shifts], dim=1)
    K = torch.tensor([[40.0, 0, (W - 1) / 2], [0, 40.0, (H - 1) / 2], [0, 0, 1]])[None]
    return {"images": images, "K": K}


def test_static_triplet_contributes_no_photometric_loss_with_auto_mask():
    torch.manual_seed(0)
    masked = Struct2Depth(ModelConfig(auto_mask=True))
    plain = Struct2Depth(ModelConfig())
    plain.load_state_dict(masked.state_dict())
    _, t_static = masked(_batch(static=True))
    # identical frames: the unwarped sources explain every pixel exactly -> all masked out
    assert float(t_static["photometric"].detach()) == 0.0
    _, t_moving = masked(_batch(static=False))
    _, t_plain = plain(_batch(static=False))
    assert float(t_moving["photometric"].detach()) > 0.0
    # the paper's loss (no mask) is unchanged by the option's existence
    assert float(t_plain["photometric"].detach()) > 0.0
    _, t_plain_static = plain(_batch(static=True))
    assert float(t_plain_static["photometric"].detach()) > 0.0


def test_each_sample_is_masked_against_its_own_frames():
    """The unwarped sources' error compares sample b's sources with sample b's target: four
    different static triplets in one batch (the shipped batch size) are all masked out."""
    torch.manual_seed(0)
    a = _batch(static=True)
    scenes = [a["images"], a["images"].flip(-1), a["images"].flip(-2), a["images"].roll(9, -1)]
    batch = {"images": torch.cat(scenes), "K": a["K"].expand(4, 3, 3)}
    _, terms = Struct2Depth(ModelConfig(auto_mask=True))(batch)
    assert float(terms["photometric"].detach()) == 0.0
