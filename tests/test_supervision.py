"""Supervised terms against synthetic ground truth (vo.method.supervision) and their data (with_gt)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from vo.data import open_sequence
from vo.data.dataset import TripletDataset, TripletOptions, mirror_transform
from vo.method.config import ModelConfig
from vo.method.model import Struct2Depth
from vo.method.supervision import (
    Supervision,
    pose_loss,
    scale_invariant_depth_loss,
)


def _transforms(n: int, seed: int = 0) -> torch.Tensor:
    from vo.method.geometry import se3_exp

    gen = torch.Generator().manual_seed(seed)
    return se3_exp(0.1 * torch.randn(n * 2, 6, generator=gen, dtype=torch.float64)).view(n, 2, 4, 4)


def test_depth_loss_is_scale_invariant_and_gives_the_scale():
    gen = torch.Generator().manual_seed(0)
    gt = 1 + 20 * torch.rand(3, 1, 8, 12, generator=gen, dtype=torch.float64)
    gt[0, 0, :2] = 0  # no depth there
    pred = gt * torch.tensor([0.1, 2.0, 7.0], dtype=torch.float64).view(3, 1, 1, 1)
    pred = torch.where(gt > 0, pred, torch.full_like(pred, 5.0))
    loss, scale, used = scale_invariant_depth_loss(pred, gt, lam=1.0)
    assert float(loss) == pytest.approx(0.0, abs=1e-12)
    assert scale.tolist() == pytest.approx([0.1, 2.0, 7.0], rel=1e-9)
    assert used.all()
    distorted = pred * (1 + 0.3 * torch.rand(pred.shape, generator=gen, dtype=torch.float64))
    assert float(scale_invariant_depth_loss(distorted, gt, lam=1.0)[0]) > 1e-3
    # an image without ground truth neither contributes nor gets a scale
    none = torch.zeros_like(gt)
    loss, scale, used = scale_invariant_depth_loss(pred, none)
    assert float(loss) == 0.0 and not used.any() and torch.equal(scale, torch.ones(3,
                                                                                 dtype=scale.dtype))
    valid = torch.tensor([True, False, True])
    _, _, used = scale_invariant_depth_loss(pred, gt, valid)
    assert used.tolist() == [True, False, True]


def test_pose_loss_zero_in_the_predictions_unit():
    gt = _transforms(4)
    pred = gt.clone()
    scale = torch.tensor([0.5, 1.0, 2.0, 3.0], dtype=torch.float64)
    pred[..., :3, 3] *= scale[:, None, None]
    valid = torch.ones(4, dtype=torch.bool)
    assert float(pose_loss(pred, gt, scale, valid)) == pytest.approx(0.0, abs=1e-12)
    assert float(pose_loss(pred, gt, torch.ones(4, dtype=torch.float64), valid)) > 1e-3
    wrong = pred.clone()
    wrong[1, 0, :3, :3] = _transforms(1, seed=5)[0, 0, :3, :3]
    assert float(pose_loss(wrong, gt, scale, valid)) > 1e-3
    assert float(pose_loss(wrong, gt, scale, torch.tensor([1, 0, 1, 1]).bool())) == \
        pytest.approx(0.0, abs=1e-12)
    assert float(pose_loss(wrong, gt, scale, torch.zeros(4, dtype=torch.bool))) == 0.0


def test_mirror_transform_is_the_motion_in_the_flipped_image():
    T = _transforms(1)[0, 0].numpy()
    M = mirror_transform(T)
    p = np.array([1.0, 2.0, 5.0, 1.0])
    flip = np.diag([-1.0, 1.0, 1.0, 1.0])
    assert np.allclose(M @ (flip @ p), flip @ (T @ p))
    assert np.allclose(mirror_transform(torch.from_numpy(T)).numpy(), M)


def test_supervision_config_is_validated():
    assert not Supervision.from_dict(None).active
    assert Supervision.from_dict({"depth": 1}).active
    with pytest.raises(ValueError, match="supervision.ego"):
        Supervision.from_dict({"ego": -1})
    with pytest.raises(ValueError, match="unknown keys"):
        Supervision.from_dict({"dpeth": 1})


@pytest.fixture(scope="module")
def synth_seq(tmp_path_factory):
    from vo.synth import generate

    root = tmp_path_factory.mktemp("sup")
    generate("sup", root, frames=6, seed=4, scenario="traffic", size=(128, 64))
    return open_sequence("sup", root)


def test_dataset_ground_truth_matches_the_poses(synth_seq):
    seq = synth_seq
    ds = TripletDataset([seq], TripletOptions(size=(128, 64), with_gt=True, id_alignment="ids"))
    item = ds[1]  # centre frame 2
    P = seq.poses
    expected = np.stack([np.linalg.inv(P[1]) @ P[2], np.linalg.inv(P[2]) @ P[3]])
    assert np.allclose(item["ego_gt"].numpy(), expected, atol=1e-5)
    assert bool(item["gt_valid"])
    assert item["depth_gt"].shape == (1, 64, 128) and float(item["depth_gt"].max()) > 0
    # object motions: O_s moves the object's points at k (camera-k coords) to where they are
    # at s, still in camera-k coordinates
    objs = {(o.frame, o.id): o.T_w_o for o in seq.objects()}
    masks = item["masks"].numpy()
    ids_mid = [j for j in range(1, 9) if (masks[1] == j).any()]
    assert item["objects_gt_valid"][[j - 1 for j in ids_mid]].any()
    raw = [seq.read_mask(f) for f in (1, 2, 3)]
    from vo.data.dataset import class_index
    from vo.data.instances import keep_common_ids, renumber

    _, _, order = renumber(keep_common_ids(raw), {i: class_index(c) for i, c in
                                                  seq.class_map.items()}, 8)
    checked = 0
    for j, oid in enumerate(order):
        if not bool(item["objects_gt_valid"][j]):
            continue
        O_next = item["objects_gt"][j, 1].double().numpy()
        centre_w = objs[(2, oid)][:, 3]
        centre_k = np.linalg.inv(P[2]) @ centre_w
        moved_w = objs[(3, oid)][:, 3]
        assert np.allclose(O_next @ centre_k, np.linalg.inv(P[2]) @ moved_w, atol=1e-4)
        checked += 1
    assert checked >= 1


def test_dataset_flip_mirrors_the_motions(synth_seq):
    ds = TripletDataset([synth_seq], TripletOptions(size=(128, 64), with_gt=True, augment=True))
    plain = TripletDataset([synth_seq], TripletOptions(size=(128, 64), with_gt=True))
    flipped_any = False
    for i in range(len(ds)):
        a, b = ds[i], plain[i]
        if torch.allclose(a["K"][0, 2], b["K"][0, 2]):
            assert torch.allclose(a["ego_gt"], b["ego_gt"])
        else:
            flipped_any = True
            assert torch.allclose(a["ego_gt"], mirror_transform(b["ego_gt"]))
    for epoch in range(1, 6):
        if flipped_any:
            break
        ds.set_epoch(epoch)
        flipped_any = any(not torch.allclose(ds[i]["K"][0, 2], plain[i]["K"][0, 2])
                          for i in range(len(ds)))
    assert flipped_any


def test_supervised_training_step_reduces_the_supervised_terms(synth_seq):
    from torch.utils.data import default_collate

    torch.manual_seed(0)
    ds = TripletDataset([synth_seq],
                        TripletOptions(size=(64, 32), with_gt=True, id_alignment="ids"))
    batch = default_collate([ds[i] for i in range(len(ds))])
    model = Struct2Depth(ModelConfig(mode="motion", depth_normalisation="mean",
                                     initial_disparity=0.1, activation="elu",
                                     motion_scaling="custom", translation_scale=0.01,
                                     rotation_scale=0.01))
    sup = Supervision(depth=1.0, ego=10.0, objects=5.0)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    first = None
    for _ in range(8):
        loss, terms = model(batch, supervision=sup)
        if first is None:
            first = {k: float(terms[k].detach()) for k in ("sup_depth", "sup_ego", "sup_objects")}
        opt.zero_grad()
        loss.backward()
        opt.step()
    _, terms = model(batch, supervision=sup)
    last = {k: float(terms[k]) for k in first}
    assert first["sup_depth"] > 0 and first["sup_ego"] > 0 and first["sup_objects"] > 0
    assert last["sup_depth"] < 0.9 * first["sup_depth"], (first, last)
    assert last["sup_ego"] < 0.9 * first["sup_ego"], (first, last)
    # without supervision the terms are absent and the loss is the paper's
    _, plain = model(batch)
    assert "sup_depth" not in plain
    with pytest.raises(ValueError, match="with_gt"):
        model({k: v for k, v in batch.items() if k != "ego_gt"}, supervision=sup)


def _resolved(argv):
    from vo.cli.train import build_parser, config_from_flags

    return config_from_flags(build_parser().parse_args(argv))[0]


def test_vo_train_supervised_stage_then_init_stage(synth_seq, tmp_path):
    """Stage 1 with the supervision section logs the supervised terms; stage 2 starts from its
    weights with --init (and a fresh optimiser), self-supervised."""
    import io
    import json as _json

    from vo.method.checkpoint import model_state_from, read_checkpoint
    from vo.method.config import ConfigError
    from vo.training.trainer import train

    root = str(synth_seq.path.parent.parent)
    common = ["--data-root", root, "--sequences", "sup", "--size", "64x32", "--batch", "2",
              "--device", "cpu", "--log-every", "1", "--mode", "motion"]
    cfg1 = _resolved([*common, "--out", str(tmp_path / "s1"), "--steps", "2",
                      "--set", "supervision.depth=1", "--set", "supervision.ego=10"])
    torch.set_num_threads(1)
    train(cfg1, stream=io.StringIO())
    log = [_json.loads(line) for line in (tmp_path / "s1" / "metrics.jsonl").open()]
    assert {"sup_depth", "sup_ego"} <= set(log[-1]) and log[-1]["sup_depth"] > 0
    s1 = model_state_from(read_checkpoint(tmp_path / "s1" / "last.safetensors")[0])

    cfg2 = _resolved([*common, "--out", str(tmp_path / "s2"), "--steps", "1", "--lr", "1e-12",
                      "--init", str(tmp_path / "s1" / "last.safetensors")])
    assert cfg2["train"]["init"].endswith("last.safetensors")
    train(cfg2, stream=io.StringIO())
    log2 = [_json.loads(line) for line in (tmp_path / "s2" / "metrics.jsonl").open()]
    assert "sup_depth" not in log2[-1]
    s2 = model_state_from(read_checkpoint(tmp_path / "s2" / "last.safetensors")[0])
    w = "depth_net.heads.0.weight"
    assert torch.allclose(s1[w], s2[w], atol=1e-6)  # started from stage 1 (lr ~0)
    cfg3 = _resolved([*common, "--out", str(tmp_path / "s3"), "--steps", "1", "--lr", "1e-12"])
    train(cfg3, stream=io.StringIO())
    s3 = model_state_from(read_checkpoint(tmp_path / "s3" / "last.safetensors")[0])
    assert not torch.allclose(s1[w], s3[w], atol=1e-6)  # without --init: fresh weights
    with pytest.raises(ConfigError, match="--init"):
        _resolved([*common, "--out", str(tmp_path / "s4"), "--init", str(tmp_path / "none")])
    with pytest.raises(ConfigError, match="supervision.depth"):
        _resolved([*common, "--out", str(tmp_path / "s5"), "--set", "supervision.depth=-1"])
