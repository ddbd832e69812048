"""Tests of vo.method.geometry: SE(3) algebra, intrinsics, projection and the inverse warp."""

import math

import pytest
import torch

from vo.method import geometry as g


def _random_rotvec(n, max_angle=3.0, seed=0):
    gen = torch.Generator().manual_seed(seed)
    axis = torch.randn(n, 3, generator=gen, dtype=torch.float64)
    axis = axis / axis.norm(dim=-1, keepdim=True)
    angle = torch.rand(n, 1, generator=gen, dtype=torch.float64) * max_angle
    return axis * angle


def test_so3_exp_is_rotation_and_log_round_trips():
    r = _random_rotvec(64)
    R = g.so3_exp(r)
    eye = torch.eye(3, dtype=torch.float64).expand(64, 3, 3)
    assert torch.allclose(R @ R.transpose(1, 2), eye, atol=1e-12)
    assert torch.allclose(torch.linalg.det(R), torch.ones(64, dtype=torch.float64), atol=1e-12)
    assert torch.allclose(g.so3_log(R), r, atol=1e-9)


def test_so3_small_and_near_pi_angles():
    r = torch.tensor([[0.0, 0.0, 0.0], [1e-9, -2e-9, 0.0], [1e-4, 0.0, 0.0],
                      [0.0, math.pi - 1e-4, 0.0], [0.0, 0.0, math.pi - 1e-3]],
                     dtype=torch.float64)
    assert torch.allclose(g.so3_log(g.so3_exp(r)), r, atol=1e-7)
    # exp at zero: finite gradient equal to the skew generators
    r0 = torch.zeros(1, 3, dtype=torch.float64, requires_grad=True)
    g.so3_exp(r0)[0, 2, 1].backward()
    assert torch.allclose(r0.grad, torch.tensor([[1.0, 0.0, 0.0]], dtype=torch.float64))


def test_so3_exp_matches_matrix_exponential():
    r = _random_rotvec(8, seed=3)
    expected = torch.linalg.matrix_exp(g.skew(r))
    assert torch.allclose(g.so3_exp(r), expected, atol=1e-12)


def test_se3_round_trip_compose_invert():
    r = _random_rotvec(16, seed=1)
    t = torch.randn(16, 3, dtype=torch.float64)
    xi = torch.cat([t, r], dim=-1)
    T = g.se3_exp(xi)
    assert torch.allclose(T[:, :3, 3], t)
    assert torch.allclose(g.se3_log(T), xi, atol=1e-9)
    eye = torch.eye(4, dtype=torch.float64).expand(16, 4, 4)
    assert torch.allclose(g.compose(T, g.invert(T)), eye, atol=1e-12)
    assert torch.allclose(g.invert(T), torch.linalg.inv(T), atol=1e-12)
    # p_a = T_a_b p_b, chained
    T2 = g.se3_exp(torch.cat([torch.randn(16, 3, dtype=torch.float64), _random_rotvec(16)], -1))
    p = torch.randn(16, 4, 1, dtype=torch.float64)
    p[:, 3] = 1
    assert torch.allclose(g.compose(T, T2) @ p, T @ (T2 @ p), atol=1e-12)


def test_euler_is_rx_ry_rz_and_inverts():
    a = torch.tensor([[0.3, -0.2, 0.5]], dtype=torch.float64)
    rx = g.so3_exp(torch.tensor([[0.3, 0.0, 0.0]], dtype=torch.float64))
    ry = g.so3_exp(torch.tensor([[0.0, -0.2, 0.0]], dtype=torch.float64))
    rz = g.so3_exp(torch.tensor([[0.0, 0.0, 0.5]], dtype=torch.float64))
    assert torch.allclose(g.euler_to_matrix(a), rx @ ry @ rz, atol=1e-12)
    angles = torch.rand(32, 3, dtype=torch.float64) * 2 - 1
    assert torch.allclose(g.matrix_to_euler(g.euler_to_matrix(angles)), angles, atol=1e-10)
    T = g.motion_vector_to_matrix(torch.cat([torch.ones(1, 3, dtype=torch.float64), a], -1))
    assert torch.allclose(T[:, :3, :3], rx @ ry @ rz)
    with pytest.raises(ValueError, match="rotation"):
        g.motion_vector_to_matrix(torch.zeros(1, 6), rotation="quaternion")


def test_intrinsics_scaling():
    K = torch.tensor([[[700.0, 0.0, 600.0], [0.0, 710.0, 180.0], [0.0, 0.0, 1.0]]])
    Kp = g.resize_intrinsics(K, 0.5, 0.25, half_pixel=False)
    assert torch.allclose(Kp[0], torch.tensor([[350.0, 0, 300], [0, 177.5, 45], [0, 0, 1]]))
    Kh = g.resize_intrinsics(K, 0.5, 0.5)
    # pixel centre 0 of the new image covers old pixels 0 and 1, i.e. old coordinate 0.5
    assert Kh[0, 0, 2].item() == pytest.approx(0.5 * 600.5 - 0.5)
    Kc = g.crop_intrinsics(K, 10, 20)
    assert Kc[0, 0, 2].item() == 590 and Kc[0, 1, 2].item() == 160
    K2 = g.pyramid_intrinsics(K, 2)
    assert torch.allclose(K2, g.resize_intrinsics(g.resize_intrinsics(K, 0.5, 0.5), 0.5, 0.5))
    assert torch.equal(g.pyramid_intrinsics(K, 0), K)
    with pytest.raises(ValueError):
        g.pyramid_intrinsics(K, -1)


def _K(B=1, W=64, H=32, f=40.0, dtype=torch.float32):
    K = torch.tensor([[f, 0.0, (W - 1) / 2], [0.0, f, (H - 1) / 2], [0.0, 0.0, 1.0]], dtype=dtype)
    return K.expand(B, 3, 3).clone()


def test_backproject_project_round_trip():
    B, H, W = 2, 8, 12
    K = _K(B, W, H)
    depth = torch.rand(B, 1, H, W) * 10 + 1
    pts = g.backproject(depth, torch.linalg.inv(K))
    assert pts.shape == (B, 3, H, W)
    assert torch.allclose(pts[:, 2:3], depth)
    pix, z = g.project(pts, K, return_depth=True)
    grid = g.pixel_grid(H, W)[:2].expand(B, 2, H, W)
    assert torch.allclose(pix, grid, atol=1e-4)
    assert torch.allclose(z, depth)
    flat = g.backproject(depth, torch.linalg.inv(K), flat=True)
    assert flat.shape == (B, 3, H * W)
    assert g.project(flat, K).shape == (B, 2, H * W)


def _texture(H, W, B=1, dtype=torch.float32):
    gen = torch.Generator().manual_seed(0)
    return torch.rand(B, 3, H, W, generator=gen, dtype=dtype)


def test_identity_warp_is_exact_no_op():
    B, H, W = 2, 128, 416  # the training size, where grid_sample would round by ~1e-5
    src = _texture(H, W, B)
    depth = torch.rand(B, 1, H, W) * 20 + 0.5
    T = torch.eye(4).expand(B, 4, 4)
    # the displacement itself is exactly zero (not a ~1e-15 residual that rounding absorbs
    # on some CPUs only), so the no-op below holds on every CPU
    M, Kt = g._motion_in_pixels(_K(B, W, H), T, torch.float32)
    assert torch.equal(M, torch.zeros_like(M)) and torch.equal(Kt, torch.zeros_like(Kt))
    warped, valid = g.inverse_warp(src, depth, T, _K(B, W, H))
    assert torch.equal(warped, src)
    assert bool((valid == 1).all())


def test_validity_at_the_border_does_not_depend_on_the_last_bit():
    # A pixel-centre coordinate one rounding error outside the image (what an identity warp's
    # matmul gives on some CPUs) is still inside; half a pixel outside is not. Values unchanged.
    B, H, W, f, Z = 1, 8, 12, 30.0, 5.0
    src = _texture(H, W)
    depth = torch.full((B, 1, H, W), Z)
    for sign in (-1.0, 1.0):
        for axis in (0, 1):
            T = torch.eye(4).unsqueeze(0)
            T[0, axis, 3] = sign * 1e-6 * Z / f  # ~1e-6 px: rounding, not motion
            warped, valid = g.inverse_warp(src, depth, T, _K(B, W, H, f))
            assert bool((valid == 1).all()), (sign, axis)
            assert torch.allclose(warped, src, atol=1e-5)
            T[0, axis, 3] = sign * 0.5 * Z / f  # half a pixel: the edge row/column is outside
            _, valid = g.inverse_warp(src, depth, T, _K(B, W, H, f))
            assert not bool((valid == 1).all()), (sign, axis)


def test_plane_translation_integer_shift():
    # fronto-parallel plane at depth Z; target->source moves points by +tx, so pixel u of the
    # target shows source pixel u + f tx / Z.
    B, H, W, f, Z = 1, 16, 40, 30.0, 5.0
    src = _texture(H, W)
    shift = 3
    T = torch.eye(4).unsqueeze(0)
    T[0, 0, 3] = shift * Z / f
    warped, valid = g.inverse_warp(src, torch.full((B, 1, H, W), Z), T, _K(B, W, H, f))
    assert torch.allclose(warped[..., : W - shift], src[..., shift:], atol=1e-5)
    assert bool((valid[..., : W - shift] == 1).all()) and bool((valid[..., W - shift:] == 0).all())
    assert warped[..., W - shift + 1:].abs().max() == 0  # zero padding outside


def test_plane_forward_motion_analytic():
    # Texture linear in (u, v) is reproduced exactly by bilinear sampling at any position.
    H, W, f, Z, tz = 24, 48, 30.0, 4.0, 1.0
    K = _K(1, W, H, f, torch.float64)
    grid = g.pixel_grid(H, W, torch.float64)

    def tex(u, v):
        return torch.stack([0.01 * u + 0.02 * v, 0.5 - 0.005 * u, 0.03 * v], dim=0)[None]

    src = tex(grid[0], grid[1])
    T = torch.eye(4, dtype=torch.float64).unsqueeze(0)
    T[0, 2, 3] = tz  # source camera is tz behind: the plane looks smaller there
    T[0, 0, 3] = 0.3
    warped, valid = g.inverse_warp(src, torch.full((1, 1, H, W), Z, dtype=torch.float64), T, K)
    cx, cy = (W - 1) / 2, (H - 1) / 2
    u_s = cx + ((grid[0] - cx) * Z / f + 0.3) * f / (Z + tz)
    v_s = cy + (grid[1] - cy) * Z / (Z + tz)
    expected = tex(u_s, v_s)
    inside = valid[0, 0] > 0
    assert inside.sum() > 0.5 * H * W
    assert torch.allclose(warped[0][:, inside], expected[0][:, inside], atol=1e-10)
    exp_inside = (u_s >= 0) & (u_s <= W - 1) & (v_s >= 0) & (v_s <= H - 1)
    assert torch.equal(inside, exp_inside)


def test_valid_mask_negative_depth():
    H, W = 8, 8
    T = torch.eye(4).unsqueeze(0)
    T[0, 2, 3] = -10.0  # everything ends up behind the source camera
    _, valid = g.inverse_warp(_texture(H, W), torch.ones(1, 1, H, W), T, _K(1, W, H))
    assert valid.sum() == 0


def test_gradients_reach_depth_and_pose():
    H, W = 5, 6
    K = _K(1, W, H, 4.0, torch.float64)
    gen = torch.Generator().manual_seed(1)
    src = torch.rand(1, 2, H, W, generator=gen, dtype=torch.float64)
    depth = (torch.rand(1, 1, H, W, generator=gen, dtype=torch.float64) + 3).requires_grad_()
    xi = torch.tensor([[0.05, -0.03, 0.1, 0.01, 0.02, -0.015]], dtype=torch.float64,
                      requires_grad=True)

    def fn(d, x):
        return g.inverse_warp(src, d, g.se3_exp(x), K, padding="border")[0]

    assert torch.autograd.gradcheck(fn, (depth, xi), eps=1e-6, atol=1e-5)
    assert torch.autograd.gradcheck(lambda x: g.motion_vector_to_matrix(x), (xi,))
    assert torch.autograd.gradcheck(lambda x: g.se3_log(g.se3_exp(x)), (xi,))


def test_shape_errors_name_the_shape():
    with pytest.raises(ValueError, match=r"\(2, 5\)"):
        g.se3_exp(torch.zeros(2, 5))
    with pytest.raises(ValueError, match=r"\(3, 3\)"):
        g.invert(torch.zeros(3, 3))
    with pytest.raises(ValueError, match=r"\(1, 3, 8, 8\)"):
        g.inverse_warp(torch.zeros(1, 3, 8, 8), torch.zeros(1, 3, 8, 8), torch.eye(4)[None],
                       _K(1, 8, 8))
    with pytest.raises(ValueError, match="T_src_tgt"):
        g.inverse_warp(torch.zeros(2, 3, 8, 8), torch.ones(2, 1, 8, 8), torch.eye(4)[None],
                       _K(2, 8, 8))
    with pytest.raises(ValueError, match=r"\(2, 4\)"):
        g.project(torch.zeros(2, 4), _K(2))
    with pytest.raises(ValueError, match="depth"):
        g.backproject(torch.zeros(1, 8, 8), _K(1))


def test_bilinear_sample_matches_grid_sample():
    import torch.nn.functional as F

    B, C, H, W = 2, 3, 9, 13
    img = _texture(H, W, B, torch.float64)[:, :C]
    gen = torch.Generator().manual_seed(5)
    u = torch.rand(B, 50, generator=gen, dtype=torch.float64) * (W + 3) - 2
    v = torch.rand(B, 50, generator=gen, dtype=torch.float64) * (H + 3) - 2
    grid = torch.stack([2 * u / (W - 1) - 1, 2 * v / (H - 1) - 1], -1)[:, None]
    for pad in ("zeros", "border"):
        ref = F.grid_sample(img, grid, align_corners=True, padding_mode=pad)[:, :, 0]
        assert torch.allclose(g.bilinear_sample(img, u, v, pad), ref, atol=1e-12)
    with pytest.raises(ValueError, match="padding"):
        g.bilinear_sample(img, u, v, "reflection")


def test_pixel_warp_equals_dense_warp_at_those_pixels():
    B, H, W = 2, 10, 14
    gen = torch.Generator().manual_seed(8)
    src = torch.rand(B, 3, H, W, generator=gen, dtype=torch.float64)
    depth = torch.rand(B, 1, H, W, generator=gen, dtype=torch.float64) + 2
    T = g.se3_exp(0.1 * torch.randn(B, 6, generator=gen, dtype=torch.float64))
    K = _K(B, W, H, 12.0, torch.float64)
    b = torch.tensor([0, 0, 1, 1, 1, 0])
    q = torch.tensor([0, 17, 139, 5, 77, 139])
    for pad in ("zeros", "border"):
        dense, _ = g.inverse_warp(src, depth, T, K, padding=pad)
        vals = g.inverse_warp_pixels(src, depth, b, q, T[b], K, padding=pad)
        assert vals.shape == (6, 3)
        assert torch.allclose(vals, dense.flatten(2)[b, :, q], atol=1e-12)


def test_non_finite_coordinates_sample_as_outside_the_image():
    """A NaN / inf pixel coordinate (from a NaN depth or motion) reads 0 (zeros padding) or the
    border, never an arbitrary index (it raised 'index -9223372036854775773 is out of bounds')."""
    from vo.method.geometry import bilinear_sample

    image = torch.arange(12.0).view(1, 1, 3, 4) + 1
    u = torch.tensor([[float("nan"), float("inf"), -float("inf"), 1.0]])
    v = torch.tensor([[1.0, 1.0, 1.0, float("nan")]])
    out = bilinear_sample(image, u, v)
    assert torch.isfinite(out).all() and out.abs().sum() == 0
    border = bilinear_sample(image, u, v, padding="border")
    assert torch.isfinite(border).all()
