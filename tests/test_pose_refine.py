"""vo.inference.pose_refine: direct photometric refinement of a pair's motion on known depth, and its
vo-run hook (--pose-refine)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from vo.inference.pose_refine import PoseRefineConfig, pair_photometric_loss, refine_pair_pose
from vo.method.geometry import (
    GeometryShapeError,
    inverse_warp,
    invert,
    pixel_grid,
    se3_exp,
    se3_log,
)

H, W = 48, 144

#: the true motion T_k_k+1: mostly forward, a little of every component
TRUE = [0.02, -0.01, 0.6, 0.004, 0.01, -0.003]
#: the initial pose's error (right-multiplied onto the true one): 0.1 in translation (a sixth
#: of the motion), 0.3 degrees in rotation
PERTURBATION = [0.05, 0.03, -0.08, 0.003, -0.004, 0.002]


def _K() -> torch.Tensor:
    return torch.tensor([[0.9 * W, 0.0, W / 2 - 0.5], [0.0, 0.9 * W, H / 2 - 0.5],
                         [0.0, 0.0, 1.0]], dtype=torch.float64)


def _scene_depth(T_c_k: torch.Tensor) -> torch.Tensor:
    """Exact depth (H, W) seen from camera c of a scene of two planes given in camera k
    (``n . X = d``): a road 1.5 below the camera and a slanted wall ahead; ``T_c_k`` maps
    camera k's points into camera c."""
    K = _K()
    rays = torch.linalg.inv(K) @ pixel_grid(H, W, torch.float64).view(3, -1)
    R, t = T_c_k[:3, :3], T_c_k[:3, 3]
    zs = []
    for n, d in ((torch.tensor([0.0, -1.0, 0.0]), -1.5), (torch.tensor([0.2, 0.0, -1.0]), -9.0)):
        n_c = R @ n.double()        # the plane in camera c: n_c . X_c = d + n_c . t
        z = (d + n_c @ t) / (n_c @ rays)
        zs.append(torch.where(z > 0, z, torch.full_like(z, float("inf"))))
    return torch.stack(zs).min(0).values.view(H, W)


def _pair(true=TRUE, seed=0):
    """(image_k, image_k1, depth_k, K, T_k_k1): frame k a smooth random texture, frame k+1
    rendered from it with the exact depth of camera k+1 and the known motion."""
    g = torch.Generator().manual_seed(seed)
    coarse, fine = (F.interpolate(torch.rand(1, 3, H // f, W // f, generator=g), size=(H, W),
                                  mode="bicubic", align_corners=False) for f in (6, 3))
    image_k = (0.6 * coarse + 0.4 * fine).clamp(0, 1).float()
    T = se3_exp(torch.tensor([true], dtype=torch.float64))[0]
    depth_k1 = _scene_depth(invert(T[None])[0])
    # frame k+1 sees camera-k pixels at T_k_k1 X_k1: it is frame k inverse-warped by T_k_k1
    image_k1, _ = inverse_warp(image_k, depth_k1[None, None].float(), T[None].float(),
                               _K()[None].float())
    return image_k, image_k1, _scene_depth(torch.eye(4, dtype=torch.float64)).float(), \
        _K().float(), T


def _errors(T: torch.Tensor, T_true: torch.Tensor) -> tuple[float, float]:
    e = se3_log(invert(T_true[None]) @ T[None].double())[0]
    return float(e[:3].norm()), float(e[3:].norm())


def _loss(image_k, image_k1, depth, K, T_k_k1) -> float:
    warped, valid = inverse_warp(image_k1, depth[None, None], invert(T_k_k1[None]).float(), K[None])
    return float(pair_photometric_loss(image_k, warped, valid))


def test_warp_convention_true_pose_is_the_minimum():
    """The refinement's warp takes T_k+1_k (frame k+1 sampled at frame k's pixels): at the
    true pose the photometric loss is far below that of the perturbed and the inverted one."""
    image_k, image_k1, depth, K, T = _pair()
    at_true = _loss(image_k, image_k1, depth, K, T)
    perturbed = T @ se3_exp(torch.tensor([PERTURBATION], dtype=torch.float64))[0]
    assert at_true < 0.5 * _loss(image_k, image_k1, depth, K, perturbed)
    assert at_true < 0.5 * _loss(image_k, image_k1, depth, K, invert(T[None])[0])


@pytest.mark.parametrize("method,steps,levels,tol_t,tol_r", [
    ("gn", 10, 1, 0.005, 0.0005),
    ("gn", 5, 2, 0.005, 0.0005),
    ("adam", 30, 1, 0.06, 0.0053),  # Adam: far slower to converge (kept for comparison)
])
def test_recovers_the_true_pose_from_a_perturbed_one(method, steps, levels, tol_t, tol_r):
    image_k, image_k1, depth, K, T_true = _pair()
    T0 = T_true @ se3_exp(torch.tensor([PERTURBATION], dtype=torch.float64))[0]
    t0, r0 = _errors(T0, T_true)
    T, info = refine_pair_pose(image_k, image_k1, depth, K, T0, PoseRefineConfig(
        steps=steps, method=method, levels=levels, lr=3e-3))
    t1, r1 = _errors(T, T_true)
    assert info.improved and info.reason == "" and info.loss_final < info.loss_initial
    assert T.shape == (4, 4) and T.dtype == torch.float64
    # GN: 0.1 -> below 0.005 in translation (0.8 % of the motion), 0.3 -> below 0.03 degrees
    assert t1 < tol_t < t0 and r1 < tol_r < r0, (t0, r0, t1, r1)


def test_rotation_only_keeps_the_translation():
    """dof="so3": the rotation is refined, camera k+1's position in camera k is kept exactly."""
    image_k, image_k1, depth, K, T_true = _pair()
    T0 = T_true @ se3_exp(torch.tensor([[0, 0, 0, 0.003, -0.004, 0.002]], dtype=torch.float64))[0]
    T, info = refine_pair_pose(image_k, image_k1, depth, K, T0,
                               PoseRefineConfig(steps=5, dof="so3"))
    assert info.improved
    torch.testing.assert_close(T[:3, 3], T0[:3, 3], rtol=0, atol=1e-12)
    assert _errors(T, T_true)[1] < 0.2 * _errors(T0, T_true)[1]


def test_never_returns_a_pose_of_higher_loss():
    """Unrelated images (no motion explains them): whatever it returns has no higher loss
    than the initial pose; where it finds nothing better it returns the initial pose itself."""
    image_k, _, depth, K, T_true = _pair()
    g = torch.Generator().manual_seed(7)
    noise = torch.rand(1, 3, H, W, generator=g)
    for image_k1 in (noise, image_k):
        T, info = refine_pair_pose(image_k, image_k1, depth, K, T_true, PoseRefineConfig(steps=5))
        before = _loss(image_k, image_k1, depth, K, T_true)
        after = _loss(image_k, image_k1, depth, K, T)
        assert after <= before + 1e-7
        if not info.improved:
            assert info.reason == "loss did not decrease"
            assert torch.equal(T, T_true)


def test_flat_images_keep_the_initial_pose():
    """No texture, no gradient: the normal equations are singular; the pose is kept."""
    img = torch.full((1, 3, H, W), 0.5)
    T0 = se3_exp(torch.tensor([TRUE], dtype=torch.float64))[0]
    T, info = refine_pair_pose(img, img, torch.full((H, W), 5.0), _K().float(), T0,
                               PoseRefineConfig(steps=3))
    assert not info.improved and torch.equal(T, T0)


def test_steps_zero_and_too_little_overlap():
    image_k, image_k1, depth, K, T = _pair()
    T_out, info = refine_pair_pose(image_k, image_k1, depth, K, T, PoseRefineConfig(steps=0))
    assert torch.equal(T_out, T) and info.reason == "no steps"
    far = T.clone()
    far[0, 3] = 100.0  # every pixel lands outside frame k+1
    T_out, info = refine_pair_pose(image_k, image_k1, depth, K, far, PoseRefineConfig(steps=3))
    assert torch.equal(T_out, far) and info.reason == "too few valid pixels"


def test_mask_and_bad_depth_pixels_are_not_used():
    """Invalid depths (0, NaN) and masked-out pixels never enter the loss: refining with half
    the depth map destroyed but masked still recovers the pose."""
    image_k, image_k1, depth, K, T_true = _pair()
    bad = depth.clone()
    bad[:, : W // 3] = float("nan")
    bad[:, W // 3: W // 2] = 0.0
    mask = torch.ones(H, W, dtype=torch.bool)
    mask[: H // 4] = False
    T0 = T_true @ se3_exp(torch.tensor([PERTURBATION], dtype=torch.float64))[0]
    T, info = refine_pair_pose(image_k, image_k1, bad, K, T0, PoseRefineConfig(steps=10), mask=mask)
    t1, r1 = _errors(T, T_true)
    assert info.improved and t1 < 0.01 and r1 < 0.001


@pytest.mark.parametrize("arg,value,message", [
    ("image_k1", torch.zeros(1, 3, H, W + 1), "image_k1 must have shape (1, 3, 48, 144)"),
    ("depth_k", torch.zeros(H, W - 1),
     "depth_k must have shape (48, 144) or (1, 1, 48, 144), got (48, 143)"),
    ("K", torch.eye(4), "K must have shape (3, 3) or (1, 3, 3), got (4, 4)"),
    ("T_k_k1_init", torch.eye(3), "T_k_k1_init must have shape (4, 4) or (1, 4, 4), got (3, 3)"),
    ("mask", torch.ones(H, 3, dtype=torch.bool), "mask must have shape (48, 144), got (48, 3)"),
])
def test_shape_errors_are_named(arg, value, message):
    image_k, image_k1, depth, K, T = _pair()
    kwargs = {"image_k": image_k, "image_k1": image_k1, "depth_k": depth, "K": K,
              "T_k_k1_init": T, arg: value}
    with pytest.raises(GeometryShapeError) as exc:
        refine_pair_pose(**kwargs)
    assert message in str(exc.value)
    with pytest.raises(GeometryShapeError, match=r"image_k must have shape \(1, C, H, W\)"):
        refine_pair_pose(image_k[0], image_k1, depth, K, T)
    with pytest.raises(ValueError, match="method must be one of gn, adam"):
        refine_pair_pose(image_k, image_k1, depth, K, T, PoseRefineConfig(method="lbfgs"))
    with pytest.raises(ValueError, match="dof must be one of se3, so3"):
        refine_pair_pose(image_k, image_k1, depth, K, T, PoseRefineConfig(dof="xyz"))


def test_adam_gradients_reach_the_pose():
    """The loss is differentiable in the six pose parameters (Adam's path)."""
    image_k, image_k1, depth, K, T = _pair()
    xi = torch.zeros(1, 6, dtype=torch.float64, requires_grad=True)
    T_k1_k = se3_exp(xi) @ invert(T[None] @ se3_exp(torch.tensor([PERTURBATION],
                                                                  dtype=torch.float64)))
    warped, valid = inverse_warp(image_k1, depth[None, None], T_k1_k.float(), K[None])
    pair_photometric_loss(image_k, warped, valid).backward()
    assert xi.grad is not None and torch.isfinite(xi.grad).all() and xi.grad.abs().sum() > 0


@pytest.mark.parametrize("batch", [1, 3])
def test_vo_run_hook_records_the_refinement(tmp_path, batch):
    """--pose-refine in the engine: frames k, k+1 and k's depth are at hand when each pair is
    emitted (any batch), run.json counts the pairs; on flat frames every pair keeps the
    network's motion, so the trajectory stays the ground truth."""
    from test_run import GroundTruthModel, write_coded_sequence

    from vo.data import open_sequence, read_kitti_poses
    from vo.inference.engine import run_sequence
    from vo.inference.options import InferenceOptions, OutputOptions, PoseOptions, RunOptions

    gt = write_coded_sequence(tmp_path, "c", 8)
    run = run_sequence(open_sequence("c", tmp_path), GroundTruthModel(gt), tmp_path / "run",
                       RunOptions(inference=InferenceOptions(size=(32, 16), frames=(1, 8),
                                                             batch=batch),
                                  pose=PoseOptions(refine_steps=2),
                                  output=OutputOptions(progress=False)))
    refine = json.loads((run / "run.json").read_text())["pose"]["refine"]
    assert refine["steps"] == 2 and refine["pairs"] == 6
    assert refine["improved"] + refine["kept"] == 6 and refine["kept"] == 6
    np.testing.assert_allclose(read_kitti_poses(run / "poses.txt"),
                               np.linalg.inv(gt[1]) @ gt[1:8], atol=2e-5)


def test_vo_run_refuses_negative_steps(capsys):
    from vo.cli.run import main

    assert main(["04", "--pose-refine", "-1"]) == 2
    assert "--pose-refine" in capsys.readouterr().err


def test_typed_refine_options_reach_the_solver(tmp_path):
    """PoseOptions.refine_options (a PoseRefineOptions) is what each pair is solved with:
    run.json records its method, levels, stride and dof."""
    from test_run import GroundTruthModel, write_coded_sequence

    from vo.data import open_sequence
    from vo.inference.engine import run_sequence
    from vo.inference.options import (
        InferenceOptions,
        OutputOptions,
        PoseOptions,
        PoseRefineOptions,
        RunOptions,
    )

    gt = write_coded_sequence(tmp_path, "c", 6)
    how = PoseRefineOptions(dof="so3", method="adam", levels=2, stride=3)
    run = run_sequence(open_sequence("c", tmp_path), GroundTruthModel(gt), tmp_path / "run",
                       RunOptions(inference=InferenceOptions(size=(32, 16), frames=(1, 6)),
                                  pose=PoseOptions(refine_steps=1, refine_options=how),
                                  output=OutputOptions(progress=False)))
    refine = json.loads((run / "run.json").read_text())["pose"]["refine"]
    assert (refine["method"], refine["levels"], refine["pairs"]) == ("adam", 2, 4)
    assert refine["options"] == {"stride": 3, "dof": "so3"}
    assert PoseOptions().refine_options == PoseRefineOptions(dof="se3", method="gn", levels=1,
                                                             stride=2)


class _WallModel(torch.nn.Module):
    """Stands in for the networks on :func:`_write_wall_sequence`'s frames: the wall's exact
    depth, and each pair's true motion with its sideways step ``stretch`` times too long."""

    def __init__(self, frames: list[np.ndarray], poses: np.ndarray, depth: float,
                 stretch: float):
        super().__init__()
        self.frames = torch.stack([torch.from_numpy(f).permute(2, 0, 1) for f in frames])
        self.poses, self.depth, self.stretch = torch.tensor(poses), depth, stretch
        self.dummy = torch.nn.Parameter(torch.zeros(1))

    def _index(self, image: torch.Tensor) -> int:
        return int((self.frames - image[None]).abs().mean((1, 2, 3)).argmin())

    def predict_depth(self, images):
        return torch.full_like(images[:, :1], self.depth) + self.dummy

    def _motion(self, a: int, b: int) -> torch.Tensor:
        T = torch.linalg.inv(self.poses[a]) @ self.poses[b]
        T[0, 3] *= self.stretch
        return T

    def predict_ego_motion(self, images, masks=None):
        out = []
        for trip in images:
            k = self._index(trip[1])
            out.append(torch.stack([self._motion(k - 1, k), self._motion(k, k + 1)]))
        return torch.stack(out).float()


def _write_wall_sequence(root, name: str, n: int, size=(96, 48), depth=5.0, step=0.25):
    """A textured wall ``depth`` ahead, the camera stepping ``step`` to the right a frame: frame
    i is the texture moved by ``f * x_i / depth`` pixels (exact for a fronto-parallel plane)."""
    import cv2

    W_, H_ = size
    f = 0.9 * W_
    g = np.random.default_rng(3)
    pad = int(f * step * n / depth) + 8
    tex = sum(cv2.resize(g.random((H_ // s, (W_ + pad) // s)), (W_ + pad, H_),
                         interpolation=cv2.INTER_CUBIC) * w for s, w in ((6, 0.6), (3, 0.4)))
    tex = np.clip(tex, 0, 1).astype(np.float32)
    seq = root / "sequences" / name
    (seq / "image_2").mkdir(parents=True)
    frames, poses = [], []
    u, v = np.meshgrid(np.arange(W_, dtype=np.float32), np.arange(H_, dtype=np.float32))
    for i in range(n):
        shifted = cv2.remap(tex, u + np.float32(f * step * i / depth), v, cv2.INTER_LINEAR)
        img = (np.repeat(shifted[..., None], 3, 2) * 255).round().astype(np.uint8)
        cv2.imwrite(str(seq / "image_2" / f"{i:06d}.png"), img)
        frames.append(img[..., ::-1].astype(np.float32) / 255)
        T = np.eye(4)
        T[0, 3] = step * i
        poses.append(T)
    P = f"{f} 0 {W_ / 2 - 0.5} 0 0 {f} {H_ / 2 - 0.5} 0 0 0 1 0"
    (seq / "calib.txt").write_text(f"P0: {P}\nP2: {P}\n")
    (seq / "times.txt").write_text("".join(f"{0.1 * i:e}\n" for i in range(n)))
    (root / "poses").mkdir(exist_ok=True)
    (root / "poses" / f"{name}.txt").write_text(
        "".join(" ".join(f"{x:.12e}" for x in p[:3].reshape(-1)) + "\n" for p in poses))
    return frames, np.array(poses)


def test_vo_run_hook_changes_a_pair_the_network_got_wrong(tmp_path):
    """--pose-refine in the engine on textured frames whose network motion is off (each
    sideways step 40 % too long): the refinement must change those pairs, and the refined
    trajectory lands near the ground truth the network's misses."""
    from vo.data import open_sequence, read_kitti_poses
    from vo.inference.engine import run_sequence
    from vo.inference.options import InferenceOptions, OutputOptions, PoseOptions, RunOptions

    frames, gt = _write_wall_sequence(tmp_path, "w", 6)
    model = _WallModel(frames, gt, depth=5.0, stretch=1.4)

    def run(steps: int, out: str):
        return run_sequence(open_sequence("w", tmp_path), model, tmp_path / out,
                            RunOptions(inference=InferenceOptions(size=(96, 48), frames=(1, 5)),
                                       pose=PoseOptions(source="net", refine_steps=steps),
                                       output=OutputOptions(progress=False)))

    plain, refined = run(0, "plain"), run(10, "refined")
    summary = json.loads((refined / "run.json").read_text())["pose"]["refine"]
    assert summary["pairs"] == 3 and summary["improved"] == 3 and summary["kept"] == 0
    want = (np.linalg.inv(gt[1]) @ gt[1:5])[:, :3, 3]
    err = {k: np.abs(read_kitti_poses(r / "poses.txt")[:, :3, 3] - want).max()
           for k, r in (("plain", plain), ("refined", refined))}
    assert err["plain"] > 0.25  # three steps of 0.25 m, each 0.1 m too long: 0.3 m
    assert err["refined"] < 0.1 * err["plain"], err  # measured: 0.007 m against 0.300 m
