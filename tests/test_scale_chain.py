"""One unit per run (vo.inference.scale): per-frame depth units chained into one trajectory.

The decisive test feeds ground truth through the real run engine: a stand-in model returns
vo-synth's exact depth multiplied by a different random factor per frame (each frame in its own
unit, as a mean-normalised network's), with every triplet's translations in its middle frame's
unit. Without chaining the full-trajectory Sim(3) ATE is large; with it ~0, with the ratio
chain alone and anchored to the camera height.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from eval.align import align_trajectory
from vo.data import open_sequence, read_kitti_poses
from vo.data.preprocess import Preprocess
from vo.inference.scale import (
    ScaleChain,
    ground_height,
    pair_scale_ratio,
    sample_stride,
    warped_depth_ratio,
)


def _synth(tmp_path: Path, frames: int = 24, seed: int = 3):
    from vo.synth import generate

    generate("chain", tmp_path, frames=frames, seed=seed, scenario="static", size=(208, 64))
    return open_sequence("chain", tmp_path)


class PerFrameUnitModel:
    """Stands in for a mean-normalised network: exact depth and motion, each in its own unit.

    Frames are recognised by their preprocessed pixels. Frame k's depth is ``f_k`` times the
    ground truth (so its unit is ``1 / f_k`` metres), the translations of the triplet centred at
    c are in frame c's unit (metres times ``f_c``).
    """

    class _Cfg:
        depth_normalisation = "mean"

    def __init__(self, seq, size, factors):
        pre = Preprocess(size, seq.native_size)
        self.config = self._Cfg()
        self.images = [torch.from_numpy(pre.image(seq.read_image(j))).permute(2, 0, 1).float()
                       / 255.0 for j in range(len(seq))]
        depth = [pre.depth(seq.read_depth(j)) for j in range(len(seq))]
        # sky (no depth) gets a far value, as a network would give it
        self.depth = [np.where(d > 0, d, 300.0).astype(np.float32) for d in depth]
        self.poses = seq.poses
        self.f = factors

    def _frame(self, image: torch.Tensor) -> int:
        for j, im in enumerate(self.images):
            if torch.equal(im, image.cpu()):
                return j
        raise AssertionError("unknown frame")

    def predict_depth(self, images: torch.Tensor) -> torch.Tensor:
        out = [torch.from_numpy(self.depth[self._frame(im)] * self.f[self._frame(im)])[None]
               for im in images]
        return torch.stack(out)

    def predict_ego_motion(self, images: torch.Tensor, masks=None) -> torch.Tensor:
        out = []
        for trip in images:
            c = self._frame(trip[1])
            P = self.poses
            T = np.stack([np.linalg.inv(P[c - 1]) @ P[c], np.linalg.inv(P[c]) @ P[c + 1]])
            T[:, :3, 3] *= self.f[c]
            out.append(torch.from_numpy(T).float())
        return torch.stack(out)


def _ate_sim3(gt: np.ndarray, pred: np.ndarray) -> float:
    aligned = align_trajectory(gt, pred, "sim3")
    return float(np.sqrt(np.mean(np.sum((aligned[:, :3, 3] - gt[:, :3, 3]) ** 2, axis=1))))


@pytest.mark.parametrize("pair_motion", ["mean", "forward"])
def test_run_chains_per_frame_units_into_one_trajectory(tmp_path, pair_motion):
    from vo.inference.engine import run_sequence
    from vo.inference.options import (
        InferenceOptions,
        OutputOptions,
        PoseOptions,
        RunOptions,
        ScaleOptions,
    )

    seq = _synth(tmp_path)
    n = len(seq)
    rng = np.random.default_rng(0)
    factors = np.exp(rng.uniform(np.log(0.3), np.log(3.0), n))
    model = PerFrameUnitModel(seq, (208, 64), factors)
    gt = seq.poses
    path_len = float(np.sum(np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1)))

    runs = {}
    for chain in ("ground", "depth", "none"):
        out = run_sequence(seq, model, tmp_path / f"run-{chain}",
                           RunOptions(inference=InferenceOptions(size=(208, 64)),
                                      scale=ScaleOptions(chain=chain),
                                      pose=PoseOptions(pair_motion=pair_motion),
                                      output=OutputOptions(progress=False)))
        runs[chain] = out
    pred = read_kitti_poses(runs["depth"] / "poses.txt")
    unchained = read_kitti_poses(runs["none"] / "poses.txt")
    ate = _ate_sim3(gt, pred)
    ate_none = _ate_sim3(gt, unchained)
    assert ate < 0.005 * path_len, (ate, path_len)
    assert ate_none > 20 * ate  # the chaining is what makes it consistent
    ground = read_kitti_poses(runs["ground"] / "poses.txt")
    assert _ate_sim3(gt, ground) < 0.005 * path_len
    g_manifest = json.loads((runs["ground"] / "run.json").read_text())
    assert g_manifest["units"]["scale_chain"] == "ground"
    assert g_manifest["scale_chain"]["ground_heights_found"] == n  # the road in every frame

    # depth maps in the same unit: frame k's written depth / GT is one constant (1 / f_0 scale)
    manifest = json.loads((runs["depth"] / "run.json").read_text())
    assert manifest["units"]["scale_chain"] == "depth"
    assert "frame 0" in manifest["units"]["depth"]
    ratios = []
    for k in (0, n // 2, n - 1):
        d = np.load(runs["depth"] / "depth" / f"{k:06d}.npy")
        valid = model.depth[k] < 299
        ratios.append(float(np.median(d[valid] / model.depth[k][valid])))
    assert np.allclose(ratios, factors[0], rtol=0.01), (ratios, factors[0])
    # the global unit is the first frame's: translations come out in metres * f_0
    scale = np.linalg.norm(pred[-1, :3, 3]) / np.linalg.norm(gt[-1, :3, 3])
    assert scale == pytest.approx(factors[0], rel=0.01)


def test_warped_ratio_is_the_unit_ratio():
    """A plane at 10 m seen from two cameras 1 m apart: depth in units 2 m and 0.5 m."""
    H, W = 32, 48
    K = np.array([[40.0, 0, W / 2 - 0.5], [0, 40.0, H / 2 - 0.5], [0, 0, 1]])
    T_0_1 = np.eye(4)
    T_0_1[2, 3] = 1.0  # camera 1 is 1 m ahead
    z0 = np.full((H, W), 10.0)
    z1 = np.full((H, W), 9.0)
    d0, d1 = z0 / 2.0, z1 / 0.5   # units u0 = 2 m, u1 = 0.5 m
    T_unit0 = T_0_1.copy()
    T_unit0[:3, 3] /= 2.0
    T_unit1 = T_0_1.copy()
    T_unit1[:3, 3] /= 0.5
    r_fwd = warped_depth_ratio(d0, d1, np.linalg.inv(T_unit0), K)
    assert r_fwd == pytest.approx(0.5 / 2.0, rel=1e-9)
    assert pair_scale_ratio(d0, d1, K, T_unit0, None) == pytest.approx(0.25, rel=1e-9)
    assert pair_scale_ratio(d0, d1, K, None, T_unit1) == pytest.approx(0.25, rel=1e-9)
    assert pair_scale_ratio(d0, d1, K, T_unit0, T_unit1) == pytest.approx(0.25, rel=1e-9)


def test_no_overlap_falls_back_to_one_and_is_counted():
    H, W = 16, 16
    K = np.array([[10.0, 0, 7.5], [0, 10.0, 7.5], [0, 0, 1]])
    T = np.eye(4)
    T[0, 3] = 1e3  # everything leaves the image
    chain = ScaleChain(K)
    chain.start(np.ones((H, W)))
    assert chain.step(np.ones((H, W)) * 3, T_fwd=T) == 1.0
    assert chain.summary()["fallbacks"] == 1
    off = ScaleChain(K, enabled=False)
    off.start(np.ones((H, W)))
    assert off.step(np.ones((H, W)) * 3, T_fwd=np.eye(4)) == 1.0
    assert math.isclose(ScaleChain(K).start(np.ones((H, W))), 1.0)


def test_vo_run_warns_when_the_chain_moves_the_unit_a_lot(tmp_path, capsys):
    from vo.cli.run_report import warn_scale_drift

    run = tmp_path / "r"
    run.mkdir()
    for drift, warned in ((7.2, True), (1.3, False)):
        (run / "run.json").write_text(json.dumps({"format": "vo-run", "version": 1, "scale_chain": {
            "enabled": True, "pairs": 50, "final_scale": 1 / drift, "scale_range": drift}}))
        warn_scale_drift(run)
        err = capsys.readouterr().err
        assert ("--scale-chain ground" in err and "none" in err) == warned, err
    chain = ScaleChain(np.eye(3))
    chain.start(np.ones((4, 4)))
    chain.ratios, chain.scale = [0.5, 4.0], 2.0
    assert chain.summary()["scale_range"] == pytest.approx(4.0)


def test_subsampled_ratio_is_the_full_images_median():
    """The chain's median over every 2nd row and column at 416x128 is the all-pixel median
    (within 0.3 %) on a structured, noisy scene with a real forward-and-turning motion."""
    import torch

    from vo.method.geometry import se3_exp

    H, W = 128, 416
    assert sample_stride(H, W) == 2 and sample_stride(64, 208) == 1
    rng = np.random.default_rng(3)
    K = np.array([[0.58 * W, 0, W / 2], [0, 1.92 * H, H / 2], [0, 0, 1]])
    v, u = np.mgrid[0:H, 0:W]
    road = np.where(v > H / 2, 1.65 * K[1, 1] / np.maximum(v - H / 2, 1), 80.0)
    walls = 4.0 + 2.0 * np.abs(np.sin(u / 37.0)) + 20.0 * (np.abs(u - W / 2) < W / 6)
    z0 = np.minimum(road, walls) * np.exp(rng.normal(0, 0.05, (H, W)))
    T = se3_exp(torch.tensor([[0.02, 0.01, 0.9, 0.0, 0.03, 0.0]], dtype=torch.float64))[0]
    T = T.numpy()
    # destination depth: frame 0's geometry warped (forward-map, nearest) plus its own noise
    ratio_true = 0.7
    X = np.linalg.inv(K) @ np.stack([u.ravel(), v.ravel(), np.ones(H * W)]) * z0.ravel()
    Y = T[:3, :3] @ X + T[:3, 3:4]
    pj = K @ Y
    uu, vv = np.rint(pj[0] / pj[2]).astype(int), np.rint(pj[1] / pj[2]).astype(int)
    z1 = np.full((H, W), 50.0)
    ok = (Y[2] > 0.1) & (uu >= 0) & (uu < W) & (vv >= 0) & (vv < H)
    z1[vv[ok], uu[ok]] = Y[2][ok]
    z1 *= np.exp(rng.normal(0, 0.05, (H, W)))
    full = warped_depth_ratio(z0, z1 / ratio_true, T, K, stride=1)
    sub = warped_depth_ratio(z0, z1 / ratio_true, T, K)
    assert full == pytest.approx(ratio_true, rel=0.03)
    assert sub == pytest.approx(full, rel=0.003)
    assert warped_depth_ratio(z0, z1, T, K, stride=1) != warped_depth_ratio(z0, z1, T, K, stride=3)


def _road(H=128, W=416, h=1.65, pitch=0.0, noise=0.0, seed=0):
    """Depth of a flat road ``h`` below the camera (pitched by ``pitch`` rad) under 60 m of
    far background, and K."""
    K = np.array([[0.58 * W, 0, W / 2], [0, 1.92 * H, H / 2], [0, 0, 1]])
    v, _u = np.mgrid[0:H, 0:W]
    ry = (v - K[1, 2]) / K[1, 1]
    # ray (x, y, 1) meets the plane y cos(p) - z sin(p) = h (pitched road)
    denom = ry * np.cos(pitch) - np.sin(pitch)
    z = np.where(denom > 1e-3, h / np.maximum(denom, 1e-3), 60.0)
    z = np.minimum(z, 60.0)
    if noise:
        z = z * np.exp(np.random.default_rng(seed).normal(0, noise, z.shape))
    return z, K


def test_ground_height_finds_the_road_and_scales_with_depth():
    z, K = _road()
    assert ground_height(z, K) == pytest.approx(1.65, rel=0.01)
    assert ground_height(z * 0.3, K) == pytest.approx(0.3 * 1.65, rel=0.01)  # unit follows depth
    noisy, _ = _road(noise=0.05, seed=1)
    assert ground_height(noisy, K) == pytest.approx(1.65, rel=0.05)
    pitched, _ = _road(pitch=0.1)  # a 6 degree slope is still a road
    assert ground_height(pitched, K) == pytest.approx(1.65, rel=0.05)
    # an exact plane (no noise): its height exactly, up to float64 rounding
    assert ground_height(z, K) == pytest.approx(1.65, rel=1e-9)


def test_ground_height_refuses_what_is_not_a_road():
    H, W = 128, 416
    K = np.array([[0.58 * W, 0, W / 2], [0, 1.92 * H, H / 2], [0, 0, 1]])
    wall = np.full((H, W), 5.0)  # fronto-parallel: its normal is the optical axis
    assert ground_height(wall, K) is None
    clutter = np.exp(np.random.default_rng(2).uniform(0, 4, (H, W)))
    assert ground_height(clutter, K) is None
    steep, _ = _road(pitch=0.8)  # 46 degrees: not level
    assert ground_height(steep, K) is None
    assert ground_height(np.zeros((H, W)), K) is None


def test_ground_anchor_stops_the_drift_of_a_biased_ratio(monkeypatch):
    """A ratio chain low by 1 % a pair (the bias of an inconsistent network) shrinks the unit
    to 0.37 over 100 frames; anchored to the camera height the scale stays within a few %
    (the anchor's fixed point: (1 - a) log(0.99) / a per frame, -4 % at a = 0.2), and with no
    road in view it is the chain again."""
    import vo.inference.scale

    z, K = _road(H=64, W=208)
    monkeypatch.setattr(vo.inference.scale, "pair_scale_ratio", lambda *a, **k: 0.99)
    plain, anchored = ScaleChain(K), ScaleChain(K, ground_anchor=0.2)
    last = {}
    for chain in (plain, anchored):
        chain.start(z)
        for _ in range(100):
            last[chain] = chain.step(z, T_fwd=np.eye(4))  # what the engine scales frames by
    fixed_point = math.exp(0.8 * math.log(0.99) / 0.2)
    assert last[plain] == pytest.approx(0.99 ** 100, rel=1e-9)
    assert plain.scale == pytest.approx(0.99 ** 100, rel=1e-9)
    assert last[anchored] == pytest.approx(fixed_point, rel=0.02)
    assert anchored.scale == pytest.approx(fixed_point, rel=0.02)
    assert anchored.summary()["ground_heights_found"] == 101
    blind = ScaleChain(K, ground_anchor=0.2)
    blind.start(np.full((64, 208), 5.0))
    for _ in range(10):
        blind.step(np.full((64, 208), 5.0), T_fwd=np.eye(4))
    assert blind.scale == pytest.approx(0.99 ** 10) and blind.summary()["ground_height"] is None
    with pytest.raises(ValueError, match="ground_anchor"):
        ScaleChain(K, ground_anchor=1.5)


def test_camera_height_makes_the_run_metric(tmp_path):
    """Ground truth in per-frame units through the real engine with --camera-height 1.65 (the
    synthetic camera's): depth and trajectory come out in metres, no alignment needed."""
    from vo.inference.engine import run_sequence
    from vo.inference.options import (
        InferenceOptions,
        OutputOptions,
        RunOptions,
        ScaleOptions,
    )

    seq = _synth(tmp_path, frames=16)
    n = len(seq)
    factors = np.exp(np.random.default_rng(1).uniform(np.log(0.3), np.log(3.0), n))
    model = PerFrameUnitModel(seq, (208, 64), factors)
    run = run_sequence(seq, model, tmp_path / "metric",
                       RunOptions(inference=InferenceOptions(size=(208, 64)),
                                  scale=ScaleOptions(camera_height=1.65),
                                  output=OutputOptions(progress=False)))
    manifest = json.loads((run / "run.json").read_text())
    units = manifest["units"]
    assert units["metric"] is True and units["camera_height"] == 1.65
    assert units["metric_from_frame"] == 0 and units["length"].startswith("metres")
    assert manifest["scale_chain"]["ground_height_median"] == pytest.approx(1.65, rel=0.02)
    gt = seq.poses
    pred = read_kitti_poses(run / "poses.txt")
    path_len = float(np.sum(np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1)))
    err = np.linalg.norm(pred[:, :3, 3] - gt[:, :3, 3], axis=1).max()
    assert err < 0.02 * path_len, (err, path_len)  # metres as they are, no Sim(3)
    for k in (0, n // 2, n - 1):
        d = np.load(run / "depth" / f"{k:06d}.npy").astype(np.float64)
        valid = model.depth[k] < 299
        assert np.median(d[valid] / model.depth[k][valid]) == pytest.approx(1.0, rel=0.02)
    # the same run without it is in frame 0's unit (metres * f_0)
    plain = run_sequence(seq, model, tmp_path / "plain",
                         RunOptions(inference=InferenceOptions(size=(208, 64)),
                                    output=OutputOptions(progress=False)))
    assert json.loads((plain / "run.json").read_text())["units"]["metric"] is False
    scale = (np.linalg.norm(read_kitti_poses(plain / "poses.txt")[-1, :3, 3])
             / np.linalg.norm(pred[-1, :3, 3]))
    assert scale == pytest.approx(factors[0], rel=0.03)


def test_camera_height_sets_the_first_unit_and_needs_a_road(monkeypatch):
    import vo.inference.scale

    z, K = _road(H=64, W=208)  # a road 1.65 below the camera, in a unit of 1 / 0.3 m
    monkeypatch.setattr(vo.inference.scale, "pair_scale_ratio", lambda *a, **k: 1.0)
    chain = ScaleChain(K, ground_anchor=0.2, camera_height=1.2)
    assert chain.start(0.3 * z) == pytest.approx(1.2 / (0.3 * 1.65), rel=0.01)
    # ratio 1 and the road still 1.2 in the run's unit: the unit stays metres
    assert chain.step(0.3 * z, T_fwd=np.eye(4)) == pytest.approx(1.2 / (0.3 * 1.65),
                                                                  rel=0.01)
    s = chain.summary()
    assert s["camera_height"] == 1.2 and s["first_plane_index"] == 0
    assert s["ground_height_median"] == pytest.approx(1.2, rel=0.01)
    # no road in the first frames: they keep frame 0's unit, then the anchor pulls to metres
    late = ScaleChain(K, ground_anchor=0.2, camera_height=1.2)
    assert late.start(np.full((64, 208), 5.0)) == 1.0
    late.step(np.full((64, 208), 5.0), T_fwd=np.eye(4))
    for _ in range(60):
        late.step(0.3 * z, T_fwd=np.eye(4))
    assert late.summary()["first_plane_index"] == 2
    assert late.scale == pytest.approx(1.2 / (0.3 * 1.65), rel=0.01)
    for bad in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="camera_height"):
            ScaleChain(K, ground_anchor=0.2, camera_height=bad)
    with pytest.raises(ValueError, match="ground-anchored"):
        ScaleChain(K, ground_anchor=0.0, camera_height=1.65)


@pytest.mark.parametrize("args, message", [
    (["--camera-height", "0"], "--camera-height must be"),
    (["--camera-height", "-1.65"], "--camera-height must be"),
    (["--camera-height", "nan"], "--camera-height must be"),
    (["--camera-height", "165"], "--camera-height must be"),
    (["--camera-height", "1.65", "--scale-chain", "depth"], "needs --scale-chain ground"),
])
def test_bad_camera_height_is_refused_with_exit_2(tmp_path, capsys, args, message):
    from vo.cli.run import main

    out = tmp_path / "never"
    assert main(["demo", "--data-root", str(tmp_path / "data"), "--out", str(out), *args]) == 2
    assert message in capsys.readouterr().err
    assert not out.exists() and not (tmp_path / "data").exists()  # refused before anything
