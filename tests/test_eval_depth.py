"""Depth metrics on hand-computed cases and every supported file layout."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from eval.cli import main
from eval.depth import compute_errors, crop_mask, evaluate_depth, evaluate_image
from eval.errors import EvalInputError


def test_compute_errors_hand_computed():
    gt = np.array([2.0, 4.0, 8.0])
    pred = np.array([1.0, 2.0, 4.0])
    m = compute_errors(gt, pred)
    assert m["abs_rel"] == pytest.approx(0.5)
    assert m["sq_rel"] == pytest.approx((1 / 2 + 4 / 4 + 16 / 8) / 3)
    assert m["rmse"] == pytest.approx(np.sqrt(21 / 3))
    assert m["rmse_log"] == pytest.approx(np.log(2))
    assert (m["a1"], m["a2"], m["a3"]) == (0.0, 0.0, 0.0)          # ratio 2 > 1.25^3 = 1.953
    m = compute_errors(np.array([1.0, 1.0, 1.0, 1.0]), np.array([1.2, 1.5, 1.9, 2.5]))
    assert (m["a1"], m["a2"], m["a3"]) == (0.25, 0.5, 0.75)


def test_masking_median_scaling_and_cap():
    gt = np.array([[2.0, 4.0], [0.0, 8.0]])                        # 0 = no measurement
    pred = np.array([[1.0, 2.0], [5.0, 4.0]])
    m, ratio = evaluate_image(gt, pred, crop=None, scaling="none")
    assert m["abs_rel"] == pytest.approx(0.5) and ratio == 1.0
    m, ratio = evaluate_image(gt, pred, crop=None, scaling="median")
    assert ratio == pytest.approx(2.0) and m["abs_rel"] == pytest.approx(0.0) and m["a1"] == 1.0
    m, _ = evaluate_image(gt, pred, cap=5.0, crop=None, scaling="none")   # 8 m excluded
    assert m["abs_rel"] == pytest.approx(0.5) and m["rmse"] == pytest.approx(np.sqrt(5 / 2))
    # The prediction is clamped to the cap after scaling.
    m, _ = evaluate_image(np.array([[4.0]]), np.array([[100.0]]), cap=80, crop=None, scaling="none")
    assert m["abs_rel"] == pytest.approx(76 / 4)
    assert evaluate_image(np.zeros((2, 2)), pred, crop=None) is None


def test_crops():
    garg = crop_mask(100, 200, "garg")
    assert garg.sum() == (99 - 40) * (192 - 7)
    assert garg[40, 7] and not garg[39, 7] and not garg[40, 6]
    assert crop_mask(100, 200, "eigen")[33, 7] and not crop_mask(100, 200, "eigen")[32, 7]
    with pytest.raises(EvalInputError):
        crop_mask(10, 10, "fancy")


def test_prediction_is_resized_bilinearly_to_gt():
    gt = np.full((8, 12), 10.0)
    pred = np.tile(np.linspace(5, 15, 6, dtype=np.float32), (4, 1))
    m, _ = evaluate_image(gt, pred, crop=None, scaling="none")
    up = cv2.resize(pred, (12, 8), interpolation=cv2.INTER_LINEAR)
    assert m["abs_rel"] == pytest.approx(np.mean(np.abs(10 - up) / 10), rel=1e-6)


def _scene(rng, n=3, h=12, w=20):
    gts, preds = [], []
    for _ in range(n):
        gt = rng.uniform(2, 60, (h, w)).astype(np.float32)
        gt[rng.random((h, w)) < 0.5] = 0.0                          # sparse
        gt = np.round(gt * 256) / 256                               # representable in 16-bit PNG
        pred = np.where(gt > 0, gt, 30.0) * rng.uniform(0.8, 1.2, (h, w))
        gts.append(gt)
        preds.append((0.1 * pred).astype(np.float16))               # network units
    return gts, preds


def test_file_layouts_agree(tmp_path):
    rng = np.random.default_rng(0)
    gts, preds = _scene(rng)
    png_dir, npy_dir, run = tmp_path / "gt_png", tmp_path / "gt_npy", tmp_path / "run"
    for d in (png_dir, npy_dir, run / "depth"):
        d.mkdir(parents=True)
    (run / "run.json").write_text(json.dumps({"format": "vo-run", "version": 1}))
    for i, (g, p) in enumerate(zip(gts, preds)):
        frame = 5 + i
        cv2.imwrite(str(png_dir / f"{frame:010d}.png"), np.round(g * 256).astype(np.uint16))
        np.save(npy_dir / f"{frame:06d}.npy", g)
        np.save(run / "depth" / f"{frame:06d}.npy", p)
    np.savez(tmp_path / "eigen_gt.npz", names=np.array([f"{5 + i:06d}" for i in range(3)]),
             **{f"depth_{i:04d}": g for i, g in enumerate(gts)})
    np.savez(tmp_path / "pred_stack.npz", pred=np.stack(preds))
    ref = [evaluate_image(g, p, crop="garg") for g, p in zip(gts, preds)]
    expected = np.mean([r[0]["abs_rel"] for r in ref])              # per image, then averaged
    for gt_src in (png_dir, npy_dir, tmp_path / "eigen_gt.npz"):
        for pred_src in (run, run / "depth", tmp_path / "pred_stack.npz"):
            res = evaluate_depth(gt_src, pred_src, crop="garg")
            assert res["count"] == 3
            assert res["abs_rel"] == pytest.approx(expected, rel=1e-5), (gt_src, pred_src)
    assert res["scale_median"] == pytest.approx(10.0, rel=0.1)


def test_depth_errors(tmp_path):
    gt_dir = tmp_path / "gt"
    gt_dir.mkdir()
    cv2.imwrite(str(gt_dir / "000001.png"), np.full((4, 4), 2560, np.uint16))
    cv2.imwrite(str(gt_dir / "000002.png"), np.full((4, 4), 2560, np.uint16))
    pred = tmp_path / "pred"
    pred.mkdir()
    np.save(pred / "000001.npy", np.ones((4, 4), np.float32))
    with pytest.raises(EvalInputError, match="no prediction for 1 of 2"):
        evaluate_depth(gt_dir, pred, crop=None)
    np.save(pred / "000002.npy", np.full((4, 4), np.nan, np.float32))
    with pytest.raises(EvalInputError, match="NaN"):
        evaluate_depth(gt_dir, pred, crop=None)
    cv2.imwrite(str(gt_dir / "000002.png"), np.full((4, 4), 10, np.uint8))
    with pytest.raises(EvalInputError, match="16-bit"):
        evaluate_depth(gt_dir, pred, crop=None)


def test_cli_depth_json(tmp_path, capsys):
    rng = np.random.default_rng(1)
    gts, preds = _scene(rng, n=2)
    np.savez(tmp_path / "gt.npz", names=np.array(["a", "b"]), depth_0000=gts[0], depth_0001=gts[1])
    np.savez(tmp_path / "pred.npz", names=np.array(["b", "a"]), depth=np.stack([preds[1], preds[0]]))
    assert main(["depth", "--gt", str(tmp_path / "gt.npz"), "--pred", str(tmp_path / "pred.npz"),
                 "--cap", "50", "--crop", "none", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    exp = np.mean([evaluate_image(g, p, cap=50, crop=None)[0]["rmse"] for g, p in zip(gts, preds)])
    assert out["rmse"] == pytest.approx(exp, rel=1e-6)
    assert {"abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3", "count"} <= set(out)


def test_a_raw_drive_run_scores_against_its_drives_eigen_split_lines(tmp_path, capsys):
    # vo-prep eigen-gt names maps by split line; a run of one raw drive names its depth files
    # by run frame, with the drive's image number of each in run.json source_frames
    rng = np.random.default_rng(2)
    gts, preds = _scene(rng)
    run = tmp_path / "run"
    (run / "depth").mkdir(parents=True)
    (run / "run.json").write_text(json.dumps({
        "format": "vo-run", "version": 1, "sequence": "2011_09_26_drive_0009_sync_02",
        "first_frame": 2, "source_frames": [10, 15, 20, 25]}))
    for k, p in zip((2, 3, 5), preds):   # run frames 2, 3, 5 = drive frames 10, 15, 25
        np.save(run / "depth" / f"{k:06d}.npy", p)
    d9, d2 = "2011_09_26/2011_09_26_drive_0009_sync", "2011_09_26/2011_09_26_drive_0002_sync"
    names = [f"{d2} 15 l", f"{d9} 10 l", f"{d9} 15 l", f"{d9} 15 r", f"{d9} 25 l"]
    maps = [gts[0], gts[0], gts[1], gts[1], gts[2]]
    np.savez(tmp_path / "gt.npz", names=np.array(names),
             **{f"depth_{i:04d}": g for i, g in enumerate(maps)})
    res = evaluate_depth(tmp_path / "gt.npz", run, crop="garg")
    expected = np.mean([evaluate_image(g, p, crop="garg")[0]["abs_rel"]
                        for g, p in zip(gts, preds)])
    assert res["count"] == 3 and res["not_paired"] == 2
    assert res["abs_rel"] == pytest.approx(expected, rel=1e-5)
    assert main(["depth", "--gt", str(tmp_path / "gt.npz"), "--pred", str(run)]) == 0
    assert "2 ground-truth maps of other drives not scored" in capsys.readouterr().out
    # a frame of the run's drive and side without a prediction is still an error
    (run / "depth" / "000005.npy").unlink()
    with pytest.raises(EvalInputError, match="no prediction for 1 of 3"):
        evaluate_depth(tmp_path / "gt.npz", run, crop="garg")
    # ground truth of other drives only
    np.savez(tmp_path / "other.npz", names=np.array([f"{d2} 15 l"]), depth_0000=gts[0])
    with pytest.raises(EvalInputError, match="no ground-truth map of 2011_09_26_drive_0009_sync"):
        evaluate_depth(tmp_path / "other.npz", run, crop="garg")
