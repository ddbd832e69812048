"""The refinement guards fire where they must and only there (vo.inference.refine).

The collapse guard reads the depth net's *raw* disparity: with mean-normalised depth, 1 / depth
is ~1 whatever the network does, so a guard on it could never fire.
"""

from __future__ import annotations

import json

import pytest
import torch

from vo.inference.frames import TripletPredictor
from vo.inference.refine import DISPARITY_CEILING, RefineConfig, Refiner
from vo.method.config import ModelConfig
from vo.method.model import Struct2Depth

H, W = 32, 64


def _batch():
    gen = torch.Generator().manual_seed(0)
    K = torch.tensor([[40.0, 0, (W - 1) / 2], [0, 40.0, (H - 1) / 2], [0, 0, 1]])[None]
    return {"images": torch.rand(1, 3, 3, H, W, generator=gen), "K": K,
            "masks": torch.zeros(1, 3, H, W, dtype=torch.long),
            "instance_classes": torch.full((1, 8), -1)}


def _ego(t: float) -> torch.Tensor:
    T = torch.eye(4).repeat(1, 2, 1, 1)
    T[..., 2, 3] = t
    return T


def test_collapse_guard_on_raw_disparity():
    cfg = RefineConfig()
    saturated = torch.full((1, 1, H, W), DISPARITY_CEILING * 0.99)
    healthy = torch.full((1, 1, H, W), 0.5)
    assert Refiner.collapsed(saturated, 1.0, 1.0, cfg)
    assert not Refiner.collapsed(healthy, 1.0, 1.0, cfg)
    # vanished motion trips it, a tenth and more does not
    assert Refiner.collapsed(healthy, 0.05, 1.0, cfg)
    assert not Refiner.collapsed(healthy, 0.2, 1.0, cfg)


def test_predictor_gives_raw_disparity_not_normalised_inverse_depth():
    """Force the disparity to its ceiling everywhere: the raw disparity shows it, while the
    mean-normalised inverse depth stays ~1 (which the old guard read)."""
    model = Struct2Depth(ModelConfig(depth_normalisation="mean")).eval()
    for head in model.depth_net.modules():
        if isinstance(head, torch.nn.Conv2d) and head.out_channels == 1:
            torch.nn.init.zeros_(head.weight)
            torch.nn.init.constant_(head.bias, 20.0)  # sigmoid ~ 1: disparity at 10.01
    with torch.no_grad():
        out = TripletPredictor(False)(model, _batch())
    assert float(out["disparity"].min()) > 0.95 * DISPARITY_CEILING
    assert float(out["inverse_depth"].mean()) == pytest.approx(1.0, rel=1e-3)
    assert Refiner.collapsed(out["disparity"], 1.0, 1.0, RefineConfig())


class _Scripted:
    """A predictor whose base and refined outputs are given (the refinement steps still run)."""

    def __init__(self, base: dict, refined: dict):
        self.calls = [base, refined]

    def __call__(self, model, batch):
        return self.calls.pop(0)


@pytest.mark.parametrize("refined_t, disparity, expected", [
    (0.5, 0.5, "refined"),                       # healthy: kept
    (0.5, DISPARITY_CEILING, "collapse"),        # saturated disparity
    (0.01, 0.5, "collapse"),                     # translation vanished (< 0.1 x base)
    (0.0005, 0.5, "collapse"),
])
def test_refine_and_predict_decisions(refined_t, disparity, expected):
    model = Struct2Depth(ModelConfig(depth_normalisation="mean"))
    refiner = Refiner(model, RefineConfig(steps=1))
    base = {"ego": _ego(0.5), "disparity": torch.full((1, 1, H, W), 0.5),
            "inverse_depth": torch.ones(1, 1, H, W)}
    refined = {"ego": _ego(refined_t), "disparity": torch.full((1, 1, H, W), disparity),
               "inverse_depth": torch.ones(1, 1, H, W)}
    out = refiner.refine_and_predict(_batch(), _Scripted(base, refined))
    assert out["reason"] == expected
    assert out["refined"] == (expected == "refined")
    if expected != "refined":
        assert out["ego"] is base["ego"] or torch.equal(out["ego"], base["ego"])


def test_small_motion_guard_relative_to_depth():
    """|t| / median depth below the threshold keeps the unrefined prediction; above, not."""
    cfg = RefineConfig(min_translation=0.001)
    # translation 0.01 with median depth 100 -> 1e-4 < 1e-3: small
    small = {"ego": _ego(0.01), "inverse_depth": torch.full((1, 1, H, W), 0.01),
             "disparity": torch.full((1, 1, H, W), 0.5)}
    big = {"ego": _ego(0.01), "inverse_depth": torch.full((1, 1, H, W), 1.0),
           "disparity": torch.full((1, 1, H, W), 0.5)}
    assert Refiner.translation_measure(small, cfg) < cfg.min_translation
    assert Refiner.translation_measure(big, cfg) > cfg.min_translation
    model = Struct2Depth(ModelConfig(depth_normalisation="mean"))
    refiner = Refiner(model, RefineConfig(steps=1, min_translation=0.001))
    base = {"ego": _ego(0.012), "inverse_depth": torch.full((1, 1, H, W), 0.01),
            "disparity": torch.full((1, 1, H, W), 0.5)}
    out = refiner.refine_and_predict(_batch(), _Scripted(base, small))
    assert out["reason"] == "small motion"
    assert refiner.stats.kept_unrefined_small_motion == 1


@pytest.mark.parametrize("continuous", [False, True])
def test_a_refined_run_leaves_the_callers_model_as_it_came(tmp_path, continuous):
    """Continuous refinement carries adapted weights from triplet to triplet; after the run the
    model must be the trained one again (a second run, or an evaluation, would use it)."""
    from tests.test_run import write_coded_sequence
    from vo.data import open_sequence
    from vo.inference.engine import run_sequence
    from vo.inference.options import InferenceOptions, OutputOptions, RunOptions

    write_coded_sequence(tmp_path, "r", 6, size=(64, 32))
    torch.manual_seed(0)
    model = Struct2Depth(ModelConfig(depth_normalisation="mean")).eval()
    trained = {k: v.clone() for k, v in model.state_dict().items()}
    run_sequence(open_sequence("r", tmp_path), model, tmp_path / "run",
                 RunOptions(inference=InferenceOptions(mode="refine", size=(64, 32),
                                                       refine=RefineConfig(steps=2, continuous=continuous, continuous_steps=2, lr=1e-2, min_translation=0.0, collapse_translation_ratio=0.0, collapse_disp_fraction=1.1)),
                            output=OutputOptions(progress=False)))  # every triplet kept
    stats = json.loads((tmp_path / "run" / "run.json").read_text())["refinement"]
    # every triplet adapted (so the weights did move during the run) and none kept unrefined:
    # the restore below is tested, not vacuous (no collapse is possible in this set-up)
    assert stats["triplets"] == 4 and stats["kept_unrefined_small_motion"] == 0
    assert stats["steps_taken"] - stats["skipped_nonfinite"] >= stats["triplets"]
    assert all(torch.equal(v, trained[k]) for k, v in model.state_dict().items())


def test_a_non_finite_gradient_skips_the_step_and_keeps_the_weights():
    """One NaN gradient (what a bf16 overflow in one pixel's warp gives) must not reach Adam,
    which would put NaN into every weight it updates; finite steps still apply."""
    torch.manual_seed(0)
    model = Struct2Depth(ModelConfig(depth_normalisation="mean")).eval()
    refiner = Refiner(model, RefineConfig(steps=2, lr=1e-2))
    before = {k: v.clone() for k, v in model.state_dict().items()}
    param = next(model.ego_net.parameters())
    handle = param.register_hook(lambda g: torch.full_like(g, float("nan")))
    losses = refiner.adapt(_batch(), steps=2)
    handle.remove()
    assert losses == [] and refiner.stats.skipped_nonfinite == 2
    assert all(torch.equal(v, before[k]) for k, v in model.state_dict().items())
    assert all(torch.isfinite(p).all() for p in model.parameters())
    assert len(refiner.adapt(_batch(), steps=1)) == 1 and refiner.stats.skipped_nonfinite == 2
    assert any(not torch.equal(v, before[k]) for k, v in model.state_dict().items())
