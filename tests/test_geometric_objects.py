"""vo.inference.geometric_objects: an object's motion from its own masked corners and depth, on frames
ray-cast here (a textured background plane and a textured planar object, exact depth)."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from test_geometric import write_kitti_meta

from vo.inference.geometric import GeometricConfig, GeometricPose
from vo.inference.geometric_objects import (
    ObjectFrames,
    ObjectInfo,
    ObjectMotionConfig,
    ObjectStats,
    object_motion,
    object_point_motion,
)
from vo.inference.two_view import invert_T

W, H = 320, 160
K = np.array([[300.0, 0, W / 2 - 0.5], [0, 300.0, H / 2 - 0.5], [0, 0, 1]])
HALF = (2.0, 1.2)  # the object's half width and height (its plane z = 0)


def _rt(yaw_deg: float, t) -> np.ndarray:
    a = np.radians(yaw_deg)
    T = np.eye(4)
    T[:3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
    T[:3, 3] = t
    return T


def _texture(seed: int) -> np.ndarray:
    noise = np.random.default_rng(seed).uniform(0, 255, (256, 256)).astype(np.float32)
    return cv2.GaussianBlur(noise, (0, 0), 1.5)


TEX_BG, TEX_OBJ = _texture(1), _texture(2)


def _sample(tex: np.ndarray, x: np.ndarray, y: np.ndarray, per_unit: float) -> np.ndarray:
    u = (x * per_unit) % 250
    v = (y * per_unit) % 250
    return cv2.remap(tex, u.astype(np.float32), v.astype(np.float32), cv2.INTER_LINEAR)


def render(T_w_c: np.ndarray, T_w_o: np.ndarray | None, size=(W, H), K_=K):
    """(image uint8 (H, W), depth (H, W), object mask (H, W) bool) seen from camera T_w_c:
    the background plane z_w = 25 and the object's rectangle (its frame's z = 0 plane)."""
    w, h = size
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    d_c = np.stack([(u - K_[0, 2]) / K_[0, 0], (v - K_[1, 2]) / K_[1, 1], np.ones_like(u)], -1)
    o_w, d_w = T_w_c[:3, 3], d_c @ T_w_c[:3, :3].T
    lam = (25.0 - o_w[2]) / d_w[..., 2]
    hit = o_w + lam[..., None] * d_w
    image = _sample(TEX_BG, hit[..., 0] + 40, hit[..., 1] + 40, 8.0)
    depth, mask = lam.copy(), np.zeros((h, w), bool)
    if T_w_o is not None:
        T_o_w = invert_T(T_w_o)
        o_o, d_o = T_o_w[:3, :3] @ o_w + T_o_w[:3, 3], d_w @ T_o_w[:3, :3].T
        mu = -o_o[2] / d_o[..., 2]
        p = o_o + mu[..., None] * d_o
        mask = (mu > 0) & (mu < lam) & (np.abs(p[..., 0]) < HALF[0]) & (np.abs(p[..., 1]) < HALF[1])
        obj = _sample(TEX_OBJ, p[..., 0] + 5, p[..., 1] + 5, 20.0)
        image = np.where(mask, obj, image)
        depth = np.where(mask, mu, depth)
    return np.clip(image, 0, 255).astype(np.uint8), depth, mask


# the camera drives forward and turns a little; the object (10 m ahead, to the right)
# moves and turns on its own
CAM = [_rt(0.0, [0, 0, 0]), _rt(1.0, [0.05, 0.0, 1.0])]
OBJ = [_rt(0.0, [1.5, 0.2, 10.0]), _rt(4.0, [1.9, 0.15, 10.9])]


def _true_motion(k: int = 0) -> np.ndarray:
    """M_k in camera-k coordinates: inv(T_w_k) T_w_o(k+1) inv(T_w_o(k)) T_w_k."""
    return invert_T(CAM[k]) @ OBJ[k + 1] @ invert_T(OBJ[k]) @ CAM[k]


@pytest.fixture(scope="module")
def frames():
    return [render(c, o) for c, o in zip(CAM, OBJ)]


def _errors(M: np.ndarray, M_true: np.ndarray) -> tuple[float, float]:
    t_err = float(np.linalg.norm(M[:3, 3] - M_true[:3, 3]))
    c = (np.trace(M_true[:3, :3].T @ M[:3, :3]) - 1) / 2
    return t_err, float(np.degrees(np.arccos(np.clip(c, -1, 1))))


def test_known_object_motion_is_recovered(frames):
    """Exact depth, ego-motion known, a 1 m, 4 deg object motion: within 5 cm and 0.3 deg with
    the defaults (measured 4.1 cm, 0.23 deg: corners 1 px inside the silhouette, whose 7 px
    Lucas-Kanade window sees the background too), 1.5 cm and 0.1 deg with the mask shrunk by
    4 px (measured 1.2 cm, 0.07 deg; the defaults keep small objects, chosen on vo.synth)."""
    (im0, d0, m0), (im1, _, _) = frames
    T = invert_T(CAM[0]) @ CAM[1]
    M_true = _true_motion()
    # the network's guess: the object static (M = I) and its ego-motion 5 % short
    T_net = T.copy()
    T_net[:3, 3] *= 0.95
    for cfg, tol_t, tol_r in ((None, 0.05, 0.3), (ObjectMotionConfig(erode_px=4), 0.015, 0.1)):
        M, info = object_motion(ObjectFrames(im0, im1, d0, m0), K, T, np.eye(4), T_net_k_k1=T_net,
                                cfg=cfg)
        assert info.source == "geometric" and info.inliers >= 50, info
        t_err, r_err = _errors(M, M_true)
        assert t_err < tol_t and r_err < tol_r, (cfg, t_err, r_err)
        assert _errors(np.eye(4), M_true)[0] > 0.9  # the static guess is far off
    # the point transform alone: X_k+1 = P X_k
    P, _ = object_point_motion(im0, im1, d0, m0, K, None)
    np.testing.assert_allclose(P, invert_T(CAM[1]) @ OBJ[1] @ invert_T(OBJ[0]) @ CAM[0], atol=0.05)


def test_depth_at_the_network_size_is_mapped_to_native_pixels(frames):
    """The depth may come at the network's (smaller) size: 6 cm tolerance then."""
    (im0, _, m0), (im1, _, _) = frames
    d_small = render(CAM[0], OBJ[0], size=(W // 2, H // 2),
                     K_=np.array([[150.0, 0, W / 4 - 0.5], [0, 150.0, H / 4 - 0.5], [0, 0, 1]]))[1]
    T = invert_T(CAM[0]) @ CAM[1]
    M, info = object_motion(ObjectFrames(im0, im1, d_small, m0), K, T, np.eye(4))
    assert info.source == "geometric"
    assert _errors(M, _true_motion())[0] < 0.06


def test_too_few_corners_falls_back_to_the_network_and_is_counted(frames):
    (im0, d0, m0), (im1, _, _) = frames
    T = invert_T(CAM[0]) @ CAM[1]
    M_net = _rt(0.5, [0.1, 0.0, 0.2])
    tiny = np.zeros_like(m0)  # a far object: a few pixels
    v, u = np.argwhere(m0)[len(np.argwhere(m0)) // 2]
    tiny[v - 2:v + 2, u - 2:u + 2] = True
    flat = im0.copy()
    flat[m0] = 128  # an untextured object
    stats = ObjectStats()
    for image, mask in ((im0, tiny), (flat, m0), (im0, np.zeros_like(m0))):
        M, info = object_motion(ObjectFrames(image, im1, d0, mask), K, T, M_net)
        assert info.source == "network" and info.reason
        np.testing.assert_array_equal(M, M_net)
        stats.add(info)
    stats.add(ObjectInfo(source="geometric", tracked=80, inliers=70))
    out = stats.to_dict()
    assert (out["records"], out["geometric"], out["fallbacks"]) == (4, 1, 3)
    assert sum(out["fallback_reasons"].values()) == 3


def test_a_network_motion_that_fits_the_corners_is_kept(frames):
    """Where the network's motion reprojects the tracked corners within ``agree_px`` it is kept
    (counted as a fallback with its reason); a wrong one is replaced."""
    (im0, d0, m0), (im1, _, _) = frames
    T = invert_T(CAM[0]) @ CAM[1]
    M_true = _true_motion()
    M, info = object_motion(ObjectFrames(im0, im1, d0, m0), K, T, M_true)
    assert info.source == "network" and info.reason == "network's motion fits the corners"
    assert info.init_px < 0.5
    np.testing.assert_array_equal(M, M_true)
    M, info = object_motion(ObjectFrames(im0, im1, d0, m0), K, T, np.eye(4))
    assert info.source == "geometric" and info.init_px > 5


def test_ego_motion_is_unaffected_by_the_moving_object(frames):
    """With the object's mask left out, the ego-motion is that of the static scene (the same
    as with the object not there at all), though the object fills a good part of the image.
    PnP: the ray-cast background is one plane, degenerate for the essential matrix."""
    (im0, d0, m0), (im1, _, _) = frames
    assert m0.mean() > 0.15
    T = invert_T(CAM[0]) @ CAM[1]
    T_net = T.copy()
    T_net[:3, 3] *= 0.9
    # native-size Shi-Tomasi tracking: what is tested is the mask, not the tracker's resolution
    cfg = GeometricConfig(method="pnp", detector="gftt", track_width=0, max_corners=2000,
                          min_distance=8, lk_window=21, lk_levels=3)
    T_geo, info = GeometricPose(cfg).estimate(im0, im1, d0.astype(np.float32), K, T_net, m0)
    assert info.source != "network"
    (e0, de0, _), (e1, _, _) = render(CAM[0], None), render(CAM[1], None)
    T_empty, _ = GeometricPose(cfg).estimate(e0, e1, de0.astype(np.float32), K, T_net, None)
    T_all, _ = GeometricPose(cfg).estimate(
        im0, im1, d0.astype(np.float32), K, T_net, None)  # the object's corners kept
    err = {name: float(np.linalg.norm(T_est[:3, 3] - T[:3, 3]))
           for name, T_est in (("left out", T_geo), ("no object", T_empty), ("kept", T_all))}
    # measured 3.2 cm, 3.0 cm and 18.7 cm of a 1 m step (the background 25 m away)
    assert err["left out"] < 0.05 and abs(err["left out"] - err["no object"]) < 0.01, err
    assert err["kept"] > 2 * err["left out"], err  # the test can see the object's pull
    assert _errors(T_geo, T)[1] < 0.1


def _write_sequence(root: Path, n: int = 6) -> tuple[list, list]:
    """A KITTI-layout sequence of ray-cast frames with the object's instance masks."""
    seq = root / "sequences" / "obj"
    (seq / "image_2").mkdir(parents=True)
    (seq / "instances_2").mkdir()
    cams = [_rt(0.5 * i, [0.05 * i, 0, 1.0 * i]) for i in range(n)]
    objs = [_rt(2.0 * i, [1.5 + 0.3 * i, 0.2, 10.0 + 1.8 * i]) for i in range(n)]
    for i, (c, o) in enumerate(zip(cams, objs)):
        image, _, mask = render(c, o)
        cv2.imwrite(str(seq / "image_2" / f"{i:06d}.png"), np.repeat(image[..., None], 3, 2))
        cv2.imwrite(str(seq / "instances_2" / f"{i:06d}.png"), (mask * 3).astype(np.uint16))
    (seq / "instances_2" / "classes.json").write_text(json.dumps({"3": "car"}))
    write_kitti_meta(root, "obj", K, cams, cameras=("P0", "P2"), fmt=".6f")
    return cams, objs


@pytest.mark.parametrize("alignment", ["iou", "ids"])
def test_vo_run_object_motion_geometric(tmp_path, alignment):
    """The hook: every record written once its pair's ego-motion is, the same frames and ids
    as the network's records, the counts in run.json, and the ego-motion untouched (ids: the
    native masks' own ids; iou: the aligned masks of the network's size)."""
    from test_run import _tiny_checkpoint

    from vo.cli.run import main

    _write_sequence(tmp_path)
    ckpt = _tiny_checkpoint(tmp_path / "ck.safetensors")
    runs = {}
    for objects in ("net", "geometric"):
        out = tmp_path / objects
        assert main(["obj", "--data-root", str(tmp_path), "--checkpoint", str(ckpt), "--mode",
                     "motion", "--pose", "geometric", "--object-motion", objects, "--batch",
                     "2", "--id-alignment", alignment, "--out", str(out), "--no-eval"]) == 0
        recs = [json.loads(line) for line in (out / "objects.jsonl").read_text().splitlines()]
        runs[objects] = (recs, (out / "poses.txt").read_text(),
                         json.loads((out / "run.json").read_text())["object_motion"])
    (net, poses_net, om_net), (geo, poses_geo, om_geo) = runs["net"], runs["geometric"]
    assert poses_geo == poses_net
    assert [(r["frame"], r["id"]) for r in geo] == [(r["frame"], r["id"]) for r in net]
    assert [r["frame"] for r in geo] == [0, 1, 2, 3, 4]
    assert om_net == {"source": "net"}
    assert om_geo["source"] == "geometric" and om_geo["records"] == len(geo)
    assert om_geo["geometric"] + om_geo["fallbacks"] == len(geo)
    assert om_geo["geometric"] > 0  # measured 5 of 5: the composition M = T_k_k+1 @ P ran
    assert any(g["t"] != n["t"] for g, n in zip(geo, net))
    assert all(np.isfinite(r["t"]).all() and np.isfinite(r["r"]).all() for r in geo)


def _true_world_model(cams: list, objs: list):
    """A motion-mode Struct2Depth whose depth and ego-motion are the rendered scene's (each
    frame told apart by its image); its object-motion network keeps its random weights, so
    the network's object motions are wrong and the geometric ones have something to fix."""
    import torch

    from vo.method.config import ModelConfig
    from vo.method.model import Struct2Depth

    frames = [render(c, o) for c, o in zip(cams, objs)]
    images = torch.stack([torch.from_numpy(im.astype(np.float32) / 255) for im, _, _ in frames])
    depths = [torch.from_numpy(d.astype(np.float32)) for _, d, _ in frames]

    class TrueWorld(Struct2Depth):
        def _index(self, image) -> int:
            return int((images - image[0][None]).abs().mean((1, 2)).argmin())

        def predict_disparities(self, batch):
            disp = torch.stack([1.0 / depths[self._index(im)] for im in batch])[:, None]
            return [disp]

        def predict_depth(self, batch):
            return 1.0 / self.predict_disparities(batch)[0]

        def predict_ego_motion(self, batch, masks=None):
            def rel(a, b):
                return torch.from_numpy(invert_T(cams[a]) @ cams[b]).float()

            out = []
            for trip in batch:
                k = self._index(trip[1])
                out.append(torch.stack([rel(k - 1, k), rel(k, k + 1)]))
            return torch.stack(out)

    torch.manual_seed(0)
    return TrueWorld(ModelConfig(mode="motion")).eval()


def test_engine_object_motion_geometric_recovers_the_rendered_motion(tmp_path):
    """The hook against the truth: with the scene's own depth and ego-motion, each record of
    ``--object-motion geometric`` is near the rendered object's motion M_k (camera k): the
    first pair within the unit test's bounds (5 cm, 0.3 deg), every pair within a quarter of
    the network's random guess's error."""
    from vo.data import open_sequence
    from vo.inference.engine import run_sequence
    from vo.inference.options import (
        InferenceOptions,
        ObjectOptions,
        OutputOptions,
        PoseOptions,
        RunOptions,
    )
    from vo.method.geometry import se3_exp

    cams, objs = _write_sequence(tmp_path)
    model = _true_world_model(cams, objs)
    runs = {}
    for motion in ("net", "geometric"):
        run = run_sequence(open_sequence("obj", tmp_path), model, tmp_path / motion,
                           RunOptions(inference=InferenceOptions(size=(W, H), mode="motion",
                                                                 frames=(0, 6)),
                                      pose=PoseOptions(source="net"),
                                      objects=ObjectOptions(motion=motion),
                                      output=OutputOptions(progress=False)))
        runs[motion] = [json.loads(line) for line in
                        (run / "objects.jsonl").read_text().splitlines()]
    import torch

    def as_matrix(rec) -> np.ndarray:
        xi = torch.tensor([[*rec["t"], *rec["r"]]], dtype=torch.float64)
        M = se3_exp(xi)[0].numpy()
        M[:3, 3] = rec["t"]  # t is the translation itself (docs/run-directory.md)
        return M

    assert [r["frame"] for r in runs["geometric"]] == [0, 1, 2, 3, 4]
    for net, geo in zip(runs["net"], runs["geometric"]):
        k = geo["frame"]
        M_true = invert_T(cams[k]) @ objs[k + 1] @ invert_T(objs[k]) @ cams[k]
        t_err, r_err = _errors(as_matrix(geo), M_true)
        net_t, _ = _errors(as_matrix(net), M_true)
        # measured: 1.1 cm / 0.06 deg on frame 0 (the unit test's pair), then 0.10, 0.20,
        # 0.33, 0.13 m (0.5 to 1.5 deg) as the object recedes: what object_motion itself
        # gives on these frames; the random network is 1.86 to 1.90 m off on every one
        if k == 0:
            assert t_err < 0.05 and r_err < 0.3, (k, t_err, r_err)
        assert t_err < 0.45 and r_err < 2.0 and t_err < 0.25 * net_t, (k, t_err, r_err, net_t)


def test_object_motion_geometric_needs_a_motion_mode(tmp_path, capsys):
    from vo.cli.run import main

    _write_sequence(tmp_path, n=3)
    assert main(["obj", "--data-root", str(tmp_path), "--mode", "baseline", "--object-motion",
                 "geometric", "--out", str(tmp_path / "r"), "--no-eval"]) == 2
    assert "--object-motion geometric needs a motion mode" in capsys.readouterr().err
