"""monodepth2's depth and pose networks for a same-process speed comparison (bench only).

monodepth2 (PyPI ``monodepth2``, installed with ``pip install --no-deps monodepth2``; the
``bench`` extra) imports ``torchvision.models`` for its ResNet. Where torchvision is not
installed (this project's CPU torch ships without it, and PyPI's torchvision pins a CUDA
torch), :func:`install_torchvision_standin` puts a minimal ``torchvision.models`` in
``sys.modules``: torchvision's ResNet layout (``conv1 bn1 relu maxpool layer1..4``,
``_make_layer``, ``BasicBlock``), which is all monodepth2's encoder uses; random weights (speed
does not depend on them, and nothing is downloaded).

:func:`monodepth2_nets` builds the nets monodepth2 runs per frame: the ResNet-18 depth encoder
and its decoder (4 scales) on one frame, and the pose encoder on a frame pair (6 channels) with
its decoder.
"""

from __future__ import annotations

import sys
import types

import torch
from torch import nn

from vo.method.networks import BasicBlock


class _BasicBlock(BasicBlock):
    """torchvision's ``BasicBlock(inplanes, planes, stride, downsample)``: the toolkit's block
    (the same layers under the same names), which builds the 1x1 projection shortcut
    torchvision's ``_make_layer`` would pass in."""

    expansion = 1

    def __init__(self, inplanes, planes, stride=1, downsample=None):
        super().__init__(inplanes, planes, stride)


class _ResNet(nn.Module):
    def __init__(self, block, layers, num_classes=1000):
        super().__init__()
        self.inplanes = 64
        self.conv1 = nn.Conv2d(3, 64, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        self.layer1 = self._make_layer(block, 64, layers[0])
        self.layer2 = self._make_layer(block, 128, layers[1], stride=2)
        self.layer3 = self._make_layer(block, 256, layers[2], stride=2)
        self.layer4 = self._make_layer(block, 512, layers[3], stride=2)
        self.avgpool = nn.AdaptiveAvgPool2d(1)
        self.fc = nn.Linear(512 * block.expansion, num_classes)

    def _make_layer(self, block, planes, blocks, stride=1):
        layers = [block(self.inplanes, planes, stride)]  # it builds its own shortcut
        self.inplanes = planes * block.expansion
        layers += [block(self.inplanes, planes) for _ in range(1, blocks)]
        return nn.Sequential(*layers)


def install_torchvision_standin() -> bool:
    """Make ``import torchvision.models`` work; False when the real torchvision loads."""
    try:
        import torchvision.models  # noqa: F401

        return False
    except Exception:  # noqa: BLE001, S110  (absent or broken: either way, the stand-in)
        pass
    tv = types.ModuleType("torchvision")
    models = types.ModuleType("torchvision.models")
    resnet = types.ModuleType("torchvision.models.resnet")
    resnet.BasicBlock, resnet.Bottleneck, resnet.model_urls = _BasicBlock, None, {}

    def resnet18(pretrained=False, **kwargs):
        if pretrained:
            raise RuntimeError("stand-in torchvision: no pretrained weights")
        return _ResNet(_BasicBlock, [2, 2, 2, 2])

    def unavailable(*a, **k):
        raise RuntimeError("stand-in torchvision: only resnet18")

    models.ResNet, models.resnet = _ResNet, resnet
    models.resnet18 = resnet18
    models.resnet34 = models.resnet50 = models.resnet101 = models.resnet152 = unavailable
    tv.models = models
    sys.modules.update({"torchvision": tv, "torchvision.models": models,
                        "torchvision.models.resnet": resnet})
    return True


def monodepth2_nets():
    """(depth_encoder, depth_decoder, pose_encoder, pose_decoder), eval mode, random weights."""
    standin = install_torchvision_standin()
    from networks import DepthDecoder, PoseDecoder, ResnetEncoder  # monodepth2's package

    enc = ResnetEncoder(18, False)
    dec = DepthDecoder(enc.num_ch_enc, scales=range(4))
    penc = ResnetEncoder(18, False, num_input_images=2)
    pdec = PoseDecoder(penc.num_ch_enc, num_input_features=1, num_frames_to_predict_for=2)
    nets = tuple(m.eval() for m in (enc, dec, penc, pdec))
    return nets, standin


@torch.no_grad()
def monodepth2_frame(nets, frame: torch.Tensor, pair: torch.Tensor):
    """What monodepth2 computes per frame of a video: depth of one frame, pose of one pair."""
    enc, dec, penc, pdec = nets
    disp = dec(enc(frame))[("disp", 0)]
    axisangle, translation = pdec([penc(pair)])
    return disp, axisangle, translation
