"""Tests of vo.method.model and vo.method.config: the triplet pipeline, object-motion composition, gradients."""

import pytest
import torch
import torch.nn.functional as F

from vo.method import geometry as g
from vo.method.config import ConfigError, ModelConfig
from vo.method.model import Struct2Depth
from vo.method.reconstruction import (
    ObjectPixels,
    object_motions_in_camera_frames,
    reconstruct_middle,
)

H, W = 32, 64


def _K(B, W=W, H=H, f=40.0):
    K = torch.tensor([[f, 0.0, (W - 1) / 2], [0.0, f, (H - 1) / 2], [0.0, 0.0, 1.0]])
    return K.expand(B, 3, 3).clone()


def _batch(B=2, seed=0):
    gen = torch.Generator().manual_seed(seed)
    masks = torch.zeros(B, 3, H, W, dtype=torch.long)
    masks[:, :, 10:22, 18:34] = 1
    masks[0, 0, 4:12, 44:54] = 2
    masks[0, 1, 4:12, 46:56] = 2
    masks[0, 2, 4:12, 48:58] = 2
    classes = torch.tensor([[0, 3, -1], [0, -1, -1]])[:B]
    return {"images": torch.rand(B, 3, 3, H, W, generator=gen), "K": _K(B), "masks": masks,
            "instance_classes": classes}


# ------------------------------------------------------------------------------------- config


def test_config_round_trip_and_validation():
    cfg = ModelConfig(mode="motion", size_prior="global", motion_scaling="original")
    d = cfg.to_dict()
    assert ModelConfig.from_dict(d) == cfg
    assert cfg.motion_scales == (0.001, 0.001)
    assert ModelConfig().motion_scales == (0.001, 0.01)
    assert ModelConfig(motion_scaling="custom", translation_scale=0.01,
                       rotation_scale=0.1).motion_scales == (0.01, 0.1)
    with pytest.raises(ConfigError, match="unknown model configuration keys.*smoth_weight"):
        ModelConfig.from_dict({"smoth_weight": 0.1})
    with pytest.raises(ConfigError, match="mode"):
        ModelConfig(mode="both")
    with pytest.raises(ConfigError, match="smooth_weight"):
        ModelConfig(smooth_weight=-1)
    with pytest.raises(ConfigError, match="scales"):
        ModelConfig(scales=5)
    with pytest.raises(ConfigError, match="custom"):
        ModelConfig(translation_scale=0.1)
    with pytest.raises(ConfigError, match="class_names"):
        ModelConfig(num_classes=3)
    priors = ModelConfig().initial_height_priors()
    assert len(priors) == ModelConfig().num_classes
    assert priors[0] == pytest.approx(0.1)  # car, the original's global initial value
    assert priors[1] > priors[0] and priors[3] > priors[0]  # truck and person taller than car
    assert ModelConfig(size_prior="global").initial_height_priors() == [0.1]
    with pytest.raises(ConfigError, match="depth_normalisation"):
        ModelConfig(depth_normalisation="median")
    with pytest.raises(ConfigError, match="initial_disparity"):
        ModelConfig(initial_disparity=20.0)
    assert ModelConfig.from_dict(ModelConfig(initial_disparity=0.1).to_dict()).initial_disparity \
        == 0.1


@pytest.mark.parametrize("normalisation", ["none", "mean"])
def test_depth_normalisation_takes_the_global_scale_out_of_the_loss(normalisation):
    """With depth_normalisation='mean' multiplying every disparity by a constant changes
    neither predict_depth nor any loss term (the scale cannot drift to the sigmoid's ceiling);
    without it, it changes the photometric loss."""
    torch.manual_seed(0)
    model = Struct2Depth(ModelConfig(mode="motion", depth_normalisation=normalisation))
    model.eval()
    batch = _batch()
    disp = [torch.rand(2, 1, H >> s, W >> s) + 0.5 for s in range(4)]
    ego = torch.tensor([[0.02, 0.01, 0.3, 0.01, 0.02, 0.0],
                        [0.01, -0.02, 0.25, 0.0, -0.01, 0.01]]).expand(2, 2, 6)
    model.ego_net = _Fixed(ego)
    def scaled(c):
        return lambda images: [c * d for d in disp]

    results = []
    for c in (1.0, 3.0):
        model.depth_net.forward = scaled(c)
        with torch.no_grad():
            depth = model.predict_depth(batch["images"][:, 1])
            _, terms = model(batch)
        results.append((depth, terms))
    (d1, t1), (d3, t3) = results
    if normalisation == "mean":
        assert d1.mean(dim=(1, 2, 3)) == pytest.approx(torch.ones(2), abs=1e-5)
        assert torch.allclose(d1, d3, atol=1e-5)
        for k in ("l1", "ssim", "smoothness_raw", "size_raw"):
            assert t1[k].item() == pytest.approx(t3[k].item(), rel=1e-4, abs=1e-6), k
    else:
        assert torch.allclose(d1, 3 * d3, rtol=1e-5)
        assert abs(t1["l1"].item() - t3["l1"].item()) > 1e-3


# ----------------------------------------------------------------------- composition geometry


def _render(cam, obj, H=48, W=96, f=60.0, z_bg=8.0, z_obj=4.0, half=(1.0, 0.6)):
    """Ray-cast a textured background plane and a textured box face (axis-aligned cameras).

    cam, obj: world positions (3,) of the camera centre and of the box face centre."""
    K = _K(1, W, H, f)[0].double()
    pix = g.pixel_grid(H, W, torch.float64).view(3, -1)
    rays = torch.linalg.inv(K) @ pix  # z = 1
    lam_o = z_obj - cam[2]
    X_o = cam[:, None] + lam_o * rays
    lx, ly = X_o[0] - obj[0], X_o[1] - obj[1]
    hit = (lx.abs() < half[0]) & (ly.abs() < half[1])
    lam_b = z_bg - cam[2]
    X_b = cam[:, None] + lam_b * rays
    bg = torch.stack([0.5 + 0.2 * torch.sin(2.0 * X_b[0]) * torch.cos(1.5 * X_b[1]),
                      0.4 + 0.2 * torch.cos(1.7 * X_b[0] + 0.5),
                      0.5 + 0.2 * torch.sin(2.3 * X_b[1] + 0.3 * X_b[0])])
    ob = torch.stack([0.8 + 0.15 * torch.sin(4.0 * lx + 1.0),
                      0.2 + 0.15 * torch.cos(3.0 * ly) * torch.sin(2.0 * lx),
                      0.3 + 0.15 * torch.cos(5.0 * lx - 2.0 * ly)])
    image = torch.where(hit[None], ob, bg).view(3, H, W)
    depth = torch.where(hit, torch.full_like(lam_b, lam_o), torch.full_like(lam_b, lam_b))
    return image, depth.view(1, H, W), hit.view(H, W), K


def _translation(t):
    T = torch.eye(4, dtype=torch.float64)
    T[:3, 3] = torch.as_tensor(t, dtype=torch.float64)
    return T


def _erode(mask, kh, kw):
    m = mask[None, None].double()
    return (-F.max_pool2d(-m, (kh, kw), 1, (kh // 2, kw // 2)))[0, 0] > 0.5


@pytest.mark.parametrize("object_warp", ["composed", "double"])
def test_object_warp_composition_reconstructs_moving_box(object_warp):
    cams = [torch.tensor([-0.1, 0.0, -0.3]), torch.zeros(3), torch.tensor([0.12, 0.0, 0.3])]
    objs = [torch.tensor([-0.25, 0.2, 0.0]), torch.tensor([0.0, 0.2, 0.0]),
            torch.tensor([0.25, 0.2, 0.0])]
    frames = [_render(c.double(), o.double()) for c, o in zip(cams, objs)]
    K = frames[1][3][None]
    images = torch.stack([f[0] for f in frames])[None]  # 1, 3, 3, H, W
    depth = frames[1][1][None]
    masks = torch.stack([f[2] for f in frames])[None]  # 1, 3, H, W bool
    # ground truth in the model's conventions (camera k = world here: c_k = 0, no rotation)
    T_src_tgt = torch.stack([_translation(cams[1] - cams[0]),
                             _translation(cams[1] - cams[2])])[None]  # [T_k-1_k, T_k+1_k]
    O_gt = torch.stack([_translation(objs[0] - objs[1]), _translation(objs[2] - objs[1])])[None]
    Hh, Ww = depth.shape[-2:]

    sources = images[:, [0, 2]]
    ego_warped, warped_masks, valid = [], [], []
    for i in range(2):
        w, v = g.inverse_warp(torch.cat([sources[:, i], masks[:, [0, 2][i], None].double()], 1),
                              depth, T_src_tgt[:, i], K)
        ego_warped.append(w[:, :3])
        warped_masks.append(w[:, 3:] > 0.5)
        valid.append(v)
    ego_warped = torch.stack(ego_warped, 1)
    background = ((~masks[:, 1, None, None]) & ~torch.stack(warped_masks, 1)).double()
    target = images[0, 1]
    obj_mid = masks[:, 1]

    def recon_with(O):
        return reconstruct_middle(sources, ego_warped, background, depth, T_src_tgt, K,
                                  ObjectPixels(O, obj_mid, torch.tensor([0])), object_warp)[0]

    recon = recon_with(O_gt)
    still = recon_with(torch.eye(4, dtype=torch.float64).expand(1, 2, 4, 4))
    # object interior: for the double warp the object-moved point must land on the object in
    # the middle frame too (its depth is read there), hence a wider erosion along the motion
    inner = _erode(obj_mid[0], 3, 3 if object_warp == "composed" else 11)
    assert inner.sum() > 100
    for i in range(2):
        ok = inner & (valid[i][0, 0] > 0)
        err = (recon[i] - target).abs()[:, ok]
        err_still = (still[i] - target).abs()[:, ok]
        assert err.mean() < 0.01, (i, err.mean())
        assert err_still.mean() > 5 * err.mean()
        # static background, away from the box and its old positions
        bg = _erode(background[0, i, 0] > 0, 5, 5) & (valid[i][0, 0] > 0)
        assert bg.sum() > 0.5 * Hh * Ww
        assert (recon[i] - target).abs()[:, bg].mean() < 0.01


def test_object_motions_in_camera_frames_matches_run_directory_definition():
    gen = torch.Generator().manual_seed(0)

    def rand_T():
        xi = torch.cat([torch.randn(1, 3, generator=gen, dtype=torch.float64),
                        0.3 * torch.randn(1, 3, generator=gen, dtype=torch.float64)], -1)
        return g.se3_exp(xi)[0]

    T_w_c = [rand_T() for _ in range(3)]  # cameras k-1, k, k+1
    T_w_o = [rand_T() for _ in range(3)]  # the object at the same times
    inv = torch.linalg.inv
    # O_s: object at time k -> time s, in camera-k coordinates
    O = torch.stack([inv(T_w_c[1]) @ T_w_o[s] @ inv(T_w_o[1]) @ T_w_c[1] for s in (0, 2)])
    ego = torch.stack([inv(T_w_c[0]) @ T_w_c[1], inv(T_w_c[1]) @ T_w_c[2]])
    got = object_motions_in_camera_frames(O[None, None], ego[None])[0, 0]
    # docs/run-directory.md: M_k = T_k_w @ T_w_o(k+1) @ inv(T_w_o(k)) @ T_w_k
    M_prev = inv(T_w_c[0]) @ T_w_o[1] @ inv(T_w_o[0]) @ T_w_c[0]
    M_k = inv(T_w_c[1]) @ T_w_o[2] @ inv(T_w_o[1]) @ T_w_c[1]
    assert torch.allclose(got[0], M_prev, atol=1e-10)
    assert torch.allclose(got[1], M_k, atol=1e-10)
    # and O is what reconstructs: a source camera sees object points at T_s_k @ O_s @ X
    X = torch.tensor([0.3, -0.2, 5.0, 1.0], dtype=torch.float64)  # on the object at time k
    X_obj = inv(T_w_o[1]) @ T_w_c[1] @ X  # object-fixed coordinates
    for i, s in enumerate((0, 2)):
        seen = inv(T_w_c[s]) @ T_w_o[s] @ X_obj
        T_s_k = inv(T_w_c[s]) @ T_w_c[1]
        assert torch.allclose(T_s_k @ O[i] @ X, seen, atol=1e-10)
    with pytest.raises(ValueError, match="2, 4, 4"):
        object_motions_in_camera_frames(torch.eye(4)[None], ego)


# ------------------------------------------------------------------------------------- model


@pytest.fixture(scope="module")
def motion_model():
    torch.manual_seed(0)
    return Struct2Depth(ModelConfig(mode="motion"))


def test_forward_terms_and_gradients_reach_everything(motion_model):
    model = motion_model.train()
    model.zero_grad()
    loss, terms = model(_batch())
    for key in ("photometric", "smoothness", "size", "total", "l1", "ssim"):
        assert key in terms and terms[key].dim() == 0 and torch.isfinite(terms[key])
    assert torch.allclose(terms["total"],
                          terms["photometric"] + terms["smoothness"] + terms["size"])
    assert terms["size"] > 0
    loss.backward()
    for name in ("depth_net", "ego_net", "object_net"):
        grads = [p.grad for p in getattr(model, name).parameters() if p.grad is not None]
        assert grads and sum(gr.abs().sum() for gr in grads) > 0, name
    pg = model.height_priors.grad
    assert pg is not None and pg[0] != 0 and pg[3] != 0  # the car and person instances
    assert pg[1] == 0  # no truck in the batch


def test_baseline_mode_forward_and_scales():
    torch.manual_seed(1)
    for up in (True, False):
        model = Struct2Depth(ModelConfig(mode="baseline", depth_upsampling=up))
        loss, terms = model({"images": torch.rand(2, 3, 3, H, W), "K": _K(2)})
        assert terms["size"] == 0 and torch.isfinite(loss)
        if up:
            loss.backward()
            assert model.ego_net.head.weight.grad.abs().sum() > 0
            assert model.object_net.head.weight.grad is None  # not used in baseline
    with pytest.raises(ValueError, match="masks"):
        Struct2Depth(ModelConfig(mode="motion"))({"images": torch.rand(1, 3, 3, H, W),
                                                  "K": _K(1)})


def test_motion_mode_without_instances(motion_model):
    b = _batch()
    b["masks"].zero_()
    b["instance_classes"].fill_(-1)
    loss, terms = motion_model(b)
    assert terms["size"] == 0 and torch.isfinite(loss)


def test_static_mask_hides_objects_from_ego_net(motion_model):
    model = motion_model.eval()
    b = _batch(seed=3)
    changed = b["images"].clone()
    inside = (b["masks"] > 0).any(1)  # B, H, W: anywhere an object is in some frame
    changed = torch.where(inside[:, None, None], torch.rand_like(changed), changed)
    with torch.no_grad():
        e1 = model.predict_ego_motion(b["images"], b["masks"])
        e2 = model.predict_ego_motion(changed, b["masks"])
        e3 = model.predict_ego_motion(changed)
        e4 = model.predict_ego_motion(b["images"])
    assert e1.shape == (2, 2, 4, 4)
    assert torch.allclose(e1, e2, atol=1e-7)
    assert not torch.allclose(e3, e4, atol=1e-7)


def test_predictions_shapes_and_eval_batch_invariance(motion_model):
    model = motion_model.eval()
    b = _batch()
    with torch.no_grad():
        depth = model.predict_depth(b["images"][:, 1])
        assert depth.shape == (2, 1, H, W) and bool((depth > 0).all())
        single = model.predict_depth(b["images"][:1, 1])
        assert torch.allclose(single, depth[:1], atol=1e-5)
        ego = model.predict_ego_motion(b["images"], b["masks"])
        om = model.predict_object_motions(b["images"], depth, ego, b["K"], b["masks"])
        assert om.transforms.shape == (2, 2, 2, 4, 4)
        assert om.ids.tolist() == [1, 2]
        assert om.present.tolist() == [[True, True], [True, False]]
        assert torch.equal(om.transforms[1, 1], torch.eye(4).expand(2, 4, 4))
        camk = object_motions_in_camera_frames(om.transforms, ego)
        camk = torch.where(om.present[:, :, None, None, None], camk, torch.eye(4))
        assert camk.shape == (2, 2, 2, 4, 4)
        assert torch.allclose(camk[0, 0, 1], om.transforms[0, 0, 1])
        R = camk[..., :3, :3]
        assert torch.allclose(R @ R.transpose(-1, -2), torch.eye(3).expand_as(R), atol=1e-5)


def test_loss_weights_override(motion_model):
    model = motion_model.train()
    b = _batch()
    torch.manual_seed(0)
    with model.loss_weights(smooth=0.0, size=0.0):
        assert model.config.smooth_weight == 0.0
        _, terms = model(b)
    assert terms["smoothness"] == 0 and terms["size"] == 0
    assert model.config.smooth_weight == 0.04 and model.config.size_weight == 0.0005
    with pytest.raises(ValueError, match="unknown"), model.loss_weights(smoothness=0.1):
        pass


class _Fixed(torch.nn.Module):
    """Stands in for a network: returns fixed outputs (ground truth), whatever the input."""

    def __init__(self, out, per_input=False):
        super().__init__()
        self.out = out
        self.per_input = per_input
        self.rotation = "euler"

    def forward(self, x, masks=None):
        if self.per_input:
            return self.out.expand(x.shape[0], *self.out.shape[1:])
        return self.out

    def transforms(self, vectors):
        return _motion_transforms(vectors)


def _motion_transforms(vectors):
    B = vectors.shape[0]
    return g.motion_vector_to_matrix(vectors.reshape(B * 2, 6)).view(B, 2, 4, 4)


def test_end_to_end_conventions_with_ground_truth_networks():
    """Ground-truth depth, ego-motion and object motion in place of the networks: the pipeline's
    frame conventions must make the photometric loss small, and swapping them must not."""
    cams = [torch.tensor([-0.3, 0.05, -0.1]), torch.zeros(3), torch.tensor([0.1, 0.0, 0.3])]
    objs = [torch.tensor([-0.25, 0.2, 0.0]), torch.tensor([0.0, 0.2, 0.0]),
            torch.tensor([0.25, 0.2, 0.0])]
    frames = [_render(c.double(), o.double()) for c, o in zip(cams, objs)]
    batch = {"images": torch.stack([f[0] for f in frames])[None].float(),
             "K": frames[1][3][None].float(),
             "masks": torch.stack([f[2] for f in frames])[None].long(),
             "instance_classes": torch.tensor([[0, -1]])}
    disp = 1.0 / frames[1][1][None].float()
    # ego vectors: [T_k-1_k, T_k_k+1] translations (no rotation)
    ego_vec = torch.zeros(1, 2, 6)
    ego_vec[0, 0, :3] = cams[1] - cams[0]
    ego_vec[0, 1, :3] = cams[2] - cams[1]
    # object vectors read like ego ones: vector 0 -> O_k-1, vector 1 -> inv(O_k+1)
    obj_vec = torch.zeros(1, 2, 6)
    obj_vec[0, 0, :3] = objs[0] - objs[1]
    obj_vec[0, 1, :3] = -(objs[2] - objs[1])

    def loss_of(mode, ego, obj):
        model = Struct2Depth(ModelConfig(mode=mode, scales=1))
        model.depth_net = _Fixed([disp])
        model.ego_net = _Fixed(ego)
        model.object_net = _Fixed(obj, per_input=True)
        return model(batch)[1]["l1"].item()

    good_motion = loss_of("motion", ego_vec, obj_vec)
    good_baseline = loss_of("baseline", ego_vec, obj_vec)
    # (what remains is out-of-view and occluded pixels: the loss has no validity mask)
    assert good_motion < 0.012
    assert good_baseline > 1.4 * good_motion  # the box moves: only motion mode explains it
    assert loss_of("motion", ego_vec.flip(1), obj_vec) > 3 * good_motion  # swapped pairs
    assert loss_of("motion", -ego_vec, obj_vec) > 3 * good_motion  # inverted ego-motion
    assert loss_of("motion", ego_vec, -obj_vec) > 1.5 * good_motion  # inverted object motion


def _euler_vec(T):
    """(6,) [t, euler angles] of a 4x4 motion, the ego and object nets' output convention."""
    return torch.cat([T[:3, 3], g.matrix_to_euler(T[None, :3, :3])[0]])


def _tracked_instances(seq, k, T_w_o):
    """Instances seen in frames k-1, k, k+1 with ground-truth poses at k: their ids and the
    (3, H, W) int64 masks renumbered 1..n in that order."""
    import numpy as np

    raw = [seq.read_mask(j).astype(np.int64) for j in (k - 1, k, k + 1)]
    ids = [i for i in np.unique(raw[1]) if i > 0 and (k, i) in T_w_o
           and all((r == i).any() for r in raw)]
    masks = np.zeros((3, *raw[1].shape), np.int64)
    for n, i in enumerate(ids, 1):
        for f in range(3):
            masks[f][raw[f] == i] = n
    return ids, masks


def _lead_street_triplet(tmp_path):
    """A vo-synth "lead" street's triplet around k = 2 as the model's batch, with the ground
    truth as network outputs: (batch, depth (H, W), ego vectors (2, 6), object vectors
    (n, 2, 6), masks (3, H, W), index of the moving car among the instances)."""
    import numpy as np

    from vo.data import open_sequence
    from vo.synth import generate

    generate("gt", data_root=tmp_path, frames=5, seed=3, size=(416, 128), scenario="lead")
    seq = open_sequence("gt", data_root=tmp_path)
    k = 2
    P = torch.tensor(seq.poses)
    T_w_o = {(o.frame, o.id): torch.tensor(o.T_w_o) for o in seq.objects()}
    inv = torch.linalg.inv
    ids, masks = _tracked_instances(seq, k, T_w_o)
    # object motions O_s (time k -> s, camera-k coordinates) as the object net's vectors
    O = [[inv(P[k]) @ T_w_o[(s, i)] @ inv(T_w_o[(k, i)]) @ P[k] for s in (k - 1, k + 1)]
         for i in ids]
    moving = int(np.argmax([float(o[1][:3, 3].norm()) for o in O]))  # the lead car
    obj_vec = torch.stack([torch.stack([_euler_vec(o[0]), _euler_vec(inv(o[1]))]) for o in O])
    ego_vec = torch.stack([_euler_vec(inv(P[k - 1]) @ P[k]), _euler_vec(inv(P[k]) @ P[k + 1])])
    depth = torch.from_numpy(seq.read_depth(k)).double()
    depth[depth <= 0] = 1000.0  # sky
    images = torch.stack([torch.from_numpy(seq.read_image(j)).permute(2, 0, 1).double() / 255
                          for j in (k - 1, k, k + 1)])
    classes = torch.full((1, len(ids)), 0)
    batch = {"images": images[None], "K": torch.tensor(seq.K_native)[None],
             "masks": torch.from_numpy(masks)[None], "instance_classes": classes}
    return batch, depth, ego_vec, obj_vec, masks, moving


def _photometric_error(batch, depth, ego_vec, obj, lead_mask):
    """Mean min-over-sources photometric error of the model fed ``depth``, ``ego_vec`` and
    object vectors ``obj``: over the ``lead_mask`` pixels (H, W) and over the whole image."""
    captured = []
    model = Struct2Depth(ModelConfig(mode="motion", scales=1)).double()
    model.depth_net = _Fixed([1.0 / depth[None, None]])
    model.ego_net = _Fixed(ego_vec[None])

    class _Objects(_Fixed):
        def forward(self, x, masks=None):
            return self.out

    model.object_net = _Objects(obj)
    import vo.method.model as vm

    original = vm.min_over_sources
    vm.min_over_sources = lambda e: captured.append(original(e)) or captured[-1]
    try:
        model(batch)
    finally:
        vm.min_over_sources = original
    err = captured[0][0].mean(0)
    return err[torch.from_numpy(lead_mask)].mean().item(), err.mean().item()


def test_ground_truth_of_synthetic_street_explains_the_moving_car(tmp_path):
    """vo-synth ground truth (depth, poses, object poses) through the readers and this model's
    conventions: the lead car is reconstructed far better with its object motion than without,
    i.e. synth, readers and model agree on every frame convention."""
    batch, depth, ego_vec, obj_vec, masks, moving = _lead_street_triplet(tmp_path)
    lead = masks[1] == moving + 1
    with_motion, overall_with = _photometric_error(batch, depth, ego_vec, obj_vec, lead)
    without, overall_without = _photometric_error(batch, depth, ego_vec,
                                                  torch.zeros_like(obj_vec), lead)
    assert with_motion < 0.6 * without, (with_motion, without)
    assert overall_with < overall_without
    assert overall_with < 0.02  # ground truth explains the whole image
