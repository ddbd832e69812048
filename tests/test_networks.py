"""Tests of vo.method.networks: shapes, output ranges, batch-norm eval invariance, pretrained loading."""

import pytest
import torch

from vo.method.networks import DepthNet, MotionNet, PretrainedWeightsError, ResNet18Encoder


@pytest.fixture(scope="module")
def depth_net():
    torch.manual_seed(0)
    return DepthNet()


def test_depth_shapes_and_range(depth_net):
    x = torch.rand(2, 3, 32, 64)
    disps = depth_net.train()(x)
    assert [tuple(d.shape) for d in disps] == [(2, 1, 32, 64), (2, 1, 16, 32), (2, 1, 8, 16),
                                               (2, 1, 4, 8)]
    for d in disps:
        assert bool((d > 0.01).all()) and bool((d < 10.01).all())
    # sizes that are not multiples of 32 still give the full-resolution finest scale
    assert depth_net(torch.rand(1, 3, 40, 72))[0].shape == (1, 1, 40, 72)
    with pytest.raises(ValueError, match=r"\(2, 1, 32, 64\)"):
        depth_net(torch.rand(2, 1, 32, 64))


def test_depth_eval_is_batch_size_invariant(depth_net):
    torch.manual_seed(1)
    depth_net.train()
    for _ in range(2):  # move the running statistics away from their initial values
        depth_net(torch.rand(4, 3, 32, 64))
    depth_net.eval()
    x = torch.rand(3, 3, 32, 64)
    with torch.no_grad():
        alone = depth_net(x[:1])[0]
        batched = depth_net(x)[0][:1]
        other = depth_net(torch.cat([x[:1], torch.zeros(5, 3, 32, 64)]))[0][:1]
    assert torch.allclose(alone, batched, atol=1e-5)
    assert torch.allclose(alone, other, atol=1e-5)
    # whereas training-mode batch norm depends on the batch (the original's inference bug)
    depth_net.train()
    with torch.no_grad():
        assert not torch.allclose(depth_net(x[:2])[0][:1], depth_net(x)[0][:1], atol=1e-4)


def test_normalisation_is_inside(depth_net):
    # A constant image equal to the ImageNet mean is all zeros after normalisation, so it must
    # give the same output as the encoder fed zeros directly.
    depth_net.eval()
    mean = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1).expand(1, 3, 32, 64)
    with torch.no_grad():
        feats = depth_net.encoder(torch.zeros(1, 3, 32, 64))
        feats_mean = depth_net.encoder(depth_net.normalise(mean))
    assert torch.allclose(feats[-1], feats_mean[-1], atol=1e-5)


def _torchvision_like_state(seed=0):
    torch.manual_seed(seed)
    state = dict(ResNet18Encoder().state_dict())
    state["fc.weight"] = torch.randn(1000, 512)
    state["fc.bias"] = torch.randn(1000)
    return state


def test_load_pretrained_encoder_pt_and_safetensors(tmp_path, depth_net):
    from safetensors.torch import save_file

    state = _torchvision_like_state()
    pt = tmp_path / "resnet18.pth"
    torch.save(state, pt)
    net = DepthNet()
    net.load_pretrained_encoder(pt)
    assert torch.equal(net.encoder.layer3[1].conv2.weight, state["layer3.1.conv2.weight"])
    st = tmp_path / "resnet18.safetensors"
    save_file({k: v.contiguous() for k, v in state.items()}, str(st))
    net2 = ResNet18Encoder()
    net2.load_pretrained(st)
    assert torch.equal(net2.bn1.running_var, state["bn1.running_var"])


def test_load_pretrained_encoder_errors(tmp_path):
    net = ResNet18Encoder()
    with pytest.raises(PretrainedWeightsError, match="not found"):
        net.load_pretrained(tmp_path / "nope.pth")
    state = _torchvision_like_state()
    del state["layer4.1.bn2.weight"]
    bad = tmp_path / "missing.pth"
    torch.save(state, bad)
    with pytest.raises(PretrainedWeightsError, match=r"missing.pth.*layer4.1.bn2.weight"):
        net.load_pretrained(bad)
    state = _torchvision_like_state()
    state["conv1.weight"] = torch.zeros(64, 4, 7, 7)
    bad2 = tmp_path / "shape.pth"
    torch.save(state, bad2)
    with pytest.raises(PretrainedWeightsError, match="shape mismatch at conv1.weight"):
        net.load_pretrained(bad2)
    junk = tmp_path / "junk.pth"
    junk.write_bytes(b"not a checkpoint")
    with pytest.raises(PretrainedWeightsError, match="junk.pth"):
        net.load_pretrained(junk)


def test_motion_net_shapes_scaling_and_masks():
    torch.manual_seed(0)
    intended = MotionNet()
    original = MotionNet(translation_scale=0.001, rotation_scale=0.001)
    original.load_state_dict(intended.state_dict())
    frames = torch.rand(2, 3, 3, 32, 64)
    v_int = intended(frames)
    v_orig = original(frames)
    assert v_int.shape == (2, 2, 6)
    assert torch.allclose(v_int[..., :3], v_orig[..., :3])
    assert torch.allclose(v_int[..., 3:], 10 * v_orig[..., 3:])
    # fully masked input carries no information about the frames
    zeros = torch.zeros(2, 1, 32, 64)
    assert torch.allclose(intended(frames, zeros), intended(torch.rand_like(frames), zeros))
    per_frame = torch.ones(2, 3, 1, 32, 64)
    assert torch.allclose(intended(frames, per_frame), v_int)
    with pytest.raises(ValueError, match="masks"):
        intended(frames, torch.ones(2, 32, 64, 1))
    with pytest.raises(ValueError, match=r"\(2, 9, 32, 64\)"):
        intended(torch.rand(2, 9, 32, 64))
    T = intended.transforms(torch.zeros(2, 2, 6))
    assert torch.equal(T, torch.eye(4).expand(2, 2, 4, 4))
    with pytest.raises(ValueError, match="rotation"):
        MotionNet(rotation="quat")


def test_motion_net_output_depends_on_the_frames_at_initialisation():
    """Regression: with PyTorch's default init the seven unnormalised conv layers shrank the
    features ~2.4x each, the output was the head's bias whatever the frames, and training
    learned one constant motion. He init keeps the raw outputs input-dependent."""
    torch.manual_seed(0)
    net = MotionNet(translation_scale=1.0, rotation_scale=1.0)
    frames = torch.rand(8, 3, 3, 64, 128)
    with torch.no_grad():
        raw = net(frames)
    spread = raw.std(dim=0).mean().item()
    assert spread > 0.01, f"raw motion outputs barely depend on the input (std {spread:.2e})"


def test_depth_net_initial_disparity():
    torch.manual_seed(0)
    net = DepthNet(scales=4, initial_disparity=0.1).eval()
    with torch.no_grad():
        disps = net(torch.rand(2, 3, 64, 128))
    for d in disps:  # the bias sets it; the heads' random weights spread it around that
        assert 0.03 < d.mean().item() < 0.3
    for bad in (0.01, 10.5, -1.0):
        with pytest.raises(ValueError, match="initial_disparity"):
            DepthNet(initial_disparity=bad)
