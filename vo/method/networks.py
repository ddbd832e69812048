"""The three networks of struct2depth: depth (ResNet-18 U-Net), ego-motion and object motion.

Every network takes images in [0, 1] and applies the ImageNet normalisation itself, so training,
inference and refinement can never disagree about it (the original skipped it at inference).
Batch norm follows ``module.train()`` / ``module.eval()``: in eval mode it uses running
statistics and a sample's output does not depend on the rest of its batch.

No torchvision here: the ResNet-18 is written out, with torchvision's parameter names so that an
ImageNet state dict saved from torchvision loads with :meth:`ResNet18Encoder.load_pretrained`.
"""

from __future__ import annotations

import os
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from vo.method.geometry import motion_vector_to_matrix

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

__all__ = [
    "IMAGENET_MEAN",
    "IMAGENET_STD",
    "DepthNet",
    "MotionNet",
    "PretrainedWeightsError",
    "ResNet18Encoder",
    "load_pretrained_encoder",
    "scaled_channels",
]


def scaled_channels(channels: int, width: float) -> int:
    """``channels`` times the width multiplier ``width``, a multiple of 8 (at least 8) below
    full width: the vector width of the CPU kernels. ``width=1`` keeps ``channels``."""
    if width == 1.0:
        return channels
    return max(8, round(channels * width / 8.0) * 8)


class PretrainedWeightsError(ValueError):
    """A pretrained-weights file is missing, unreadable or does not fit the encoder."""


class _Normalise(nn.Module):
    """ImageNet normalisation of (B, 3k, H, W) stacks of k frames in [0, 1]."""

    def __init__(self) -> None:
        super().__init__()
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1),
                             persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1),
                             persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        k = x.shape[1] // 3
        return (x - self.mean.repeat(1, k, 1, 1)) / self.std.repeat(1, k, 1, 1)


# -------------------------------------------------------------------------------------- ResNet


class BasicBlock(nn.Module):
    """ResNet basic block: two 3x3 convs with batch norm, identity or 1x1 projection shortcut."""

    def __init__(self, in_ch: int, out_ch: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_ch, out_ch, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(out_ch)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(out_ch, out_ch, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(out_ch)
        self.downsample = None
        if stride != 1 or in_ch != out_ch:
            self.downsample = nn.Sequential(nn.Conv2d(in_ch, out_ch, 1, stride, bias=False),
                                            nn.BatchNorm2d(out_ch))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


class ResNet18Encoder(nn.Module):
    """ResNet-18 (He et al. 2016) feature pyramid, parameter names as torchvision's.

    Input: normalised images (B, 3, H, W). Output: five feature maps, channels 64, 64, 128, 256,
    512 at strides 2, 4, 8, 16, 32 (times ``width``, see :func:`scaled_channels`: a slimmer
    encoder of the same topology for a distilled depth net, :mod:`vo.training.distill`).
    """

    channels = (64, 64, 128, 256, 512)

    def __init__(self, width: float = 1.0) -> None:
        super().__init__()
        c = tuple(scaled_channels(ch, width) for ch in ResNet18Encoder.channels)
        self.channels = c  # this instance's; the class attribute is the full-width ResNet-18's
        self.conv1 = nn.Conv2d(3, c[0], 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(c[0])
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        self.layer1 = nn.Sequential(BasicBlock(c[0], c[1]), BasicBlock(c[1], c[1]))
        self.layer2 = nn.Sequential(BasicBlock(c[1], c[2], 2), BasicBlock(c[2], c[2]))
        self.layer3 = nn.Sequential(BasicBlock(c[2], c[3], 2), BasicBlock(c[3], c[3]))
        self.layer4 = nn.Sequential(BasicBlock(c[3], c[4], 2), BasicBlock(c[4], c[4]))
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        f1 = self.relu(self.bn1(self.conv1(x)))
        f2 = self.layer1(self.maxpool(f1))
        f3 = self.layer2(f2)
        f4 = self.layer3(f3)
        f5 = self.layer4(f4)
        return [f1, f2, f3, f4, f5]

    def load_pretrained(self, path: str | os.PathLike) -> None:
        """Load an ImageNet ResNet-18 state dict (torchvision key names) from a local file.

        ``.safetensors`` files are read with safetensors; anything else with
        ``torch.load(weights_only=True)`` (never unpickling code). The classifier (``fc.*``) is
        ignored; a ``state_dict`` / ``model`` wrapper and a ``module.`` prefix are unwrapped. Any
        other missing, unexpected or mis-shaped key raises :class:`PretrainedWeightsError`
        naming the file.
        """
        path = Path(path)
        if not path.is_file():
            raise PretrainedWeightsError(f"pretrained encoder weights not found: {path}")
        try:
            if path.suffix == ".safetensors":
                from safetensors.torch import load_file

                state = load_file(str(path))
            else:
                state = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as exc:
            raise PretrainedWeightsError(
                f"{path}: cannot read as a safetensors file or a weights-only torch state dict "
                f"({exc})") from exc
        for wrapper in ("state_dict", "model"):
            if isinstance(state, dict) and isinstance(state.get(wrapper), dict):
                state = state[wrapper]
        if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor)
                                                  for v in state.values()):
            raise PretrainedWeightsError(f"{path}: expected a dict of tensors (a state dict)")
        state = {k.removeprefix("module."): v for k, v in state.items()
                 if not k.removeprefix("module.").startswith("fc.")}
        own = self.state_dict()
        missing = sorted(set(own) - set(state))
        unexpected = sorted(set(state) - set(own))
        wrong = sorted(k for k in set(own) & set(state) if own[k].shape != state[k].shape)
        if missing or unexpected or wrong:
            detail = []
            if missing:
                detail.append(f"missing {len(missing)} keys, e.g. {missing[:3]}")
            if unexpected:
                detail.append(f"unexpected {len(unexpected)} keys, e.g. {unexpected[:3]}")
            if wrong:
                k = wrong[0]
                detail.append(f"shape mismatch at {k}: file {tuple(state[k].shape)}, "
                              f"encoder {tuple(own[k].shape)}")
            raise PretrainedWeightsError(
                f"{path}: not a torchvision-style ResNet-18 state dict: " + "; ".join(detail))
        self.load_state_dict({k: v.to(own[k].dtype) for k, v in state.items()})


# ------------------------------------------------------------------------------------ DepthNet


class DepthNet(nn.Module):
    """struct2depth's depth network: ResNet-18 encoder and a U-Net decoder with skips.

    Decoder (per the original): at each level a 3x3 transposed conv x2 (filters 256, 128, 64,
    32, 16), resize to the skip, concatenation with the skip (and the upsampled coarser
    disparity), a 3x3 conv with ``activation``. Disparity heads on the 4 finest levels,
    ``disp = 10 * sigmoid(x) + 0.01``, ``depth = 1 / disp``.

    forward(images (B, 3, H, W) in [0, 1]) -> list of ``scales`` disparities, finest first:
    ``disp[s]`` has shape (B, 1, ceil(H / 2**s), ceil(W / 2**s)). H and W must be multiples of
    32 for the skips to line up without resizing (other sizes work, with resizing).
    ``initial_disparity``: None (PyTorch's default init of the heads: disparity about 5 at
    the start), or the disparity the heads' bias starts at. ``width``: every encoder and
    decoder channel count times it (:func:`scaled_channels`; 1 = the paper's network, 0.5 =
    the distilled student of :mod:`vo.training.distill`, a quarter of the arithmetic);
    ``decoder_width``: the decoder's alone where given (a full-width encoder, a slim decoder).
    """

    filters = (16, 32, 64, 128, 256)

    def __init__(self, scales: int = 4, activation: str = "relu",
                 initial_disparity: float | None = None, width: float = 1.0,
                 decoder_width: float | None = None) -> None:
        super().__init__()
        if not 1 <= scales <= 4:
            raise ValueError(f"DepthNet supports 1..4 disparity scales, got {scales}")
        if not 0.0 < width <= 1.0:
            raise ValueError(f"DepthNet width must be in (0, 1], got {width!r}")
        if decoder_width is not None and not 0.0 < decoder_width <= 1.0:
            raise ValueError(f"DepthNet decoder_width must be in (0, 1], got {decoder_width!r}")
        if activation not in ("relu", "elu"):
            raise ValueError(f"activation must be 'relu' or 'elu', got {activation!r}")
        self.scales = scales
        self.width = width
        self.decoder_width = width if decoder_width is None else decoder_width
        self.normalise = _Normalise()
        self.encoder = ResNet18Encoder(width)
        act = nn.ReLU if activation == "relu" else nn.ELU
        skip_ch = (0,) + self.encoder.channels[:4]  # skips at strides 1, 2, 4, 8, 16
        self.filters = tuple(scaled_channels(f, self.decoder_width) for f in DepthNet.filters)
        self.upconvs = nn.ModuleList()
        self.iconvs = nn.ModuleList()
        self.heads = nn.ModuleDict()
        in_ch = self.encoder.channels[4]
        for level in range(4, -1, -1):  # output stride 2**level
            out_ch = self.filters[level]
            self.upconvs.append(nn.Sequential(
                nn.ConvTranspose2d(in_ch, out_ch, 3, 2, 1, output_padding=1), act()))
            extra = 1 if level < 3 and level + 1 < scales else 0  # upsampled coarser disparity
            self.iconvs.append(nn.Sequential(
                nn.Conv2d(out_ch + skip_ch[level] + extra, out_ch, 3, 1, 1), act()))
            if level < scales:
                self.heads[str(level)] = nn.Conv2d(out_ch, 1, 3, 1, 1)
            in_ch = out_ch
        if initial_disparity is not None:
            # Start the heads where 10 * sigmoid(x) + 0.01 is near-exponential in x (low end),
            # not at sigmoid(0) = 0.5 (disparity 5), where it is halfway to saturation.
            if not 0.01 < initial_disparity < 10.01:
                raise ValueError(f"initial_disparity must be in (0.01, 10.01), got "
                                 f"{initial_disparity!r}")
            p = (initial_disparity - 0.01) / 10.0
            for head in self.heads.values():
                nn.init.constant_(head.bias, float(torch.logit(torch.tensor(p))))

    def forward(self, images: torch.Tensor) -> list[torch.Tensor]:
        if images.dim() != 4 or images.shape[1] != 3:
            raise ValueError(f"DepthNet expects images (B, 3, H, W), got {tuple(images.shape)}")
        return self.decode(self.encoder(self.normalise(images)), images.shape[-2:])

    def decode(self, feats: list[torch.Tensor], size) -> list[torch.Tensor]:
        """The disparities (finest first) of the encoder's features ``feats`` for images of
        ``size`` (H, W): the decoder and heads alone (a student that shares its teacher's
        encoder is trained on features computed once for both)."""
        H, W = size
        skips = [None] + feats[:4]
        x = feats[4]
        disps: dict[int, torch.Tensor] = {}
        for i, level in enumerate(range(4, -1, -1)):
            x = self.upconvs[i](x)
            size = (H, W) if level == 0 else skips[level].shape[-2:]
            if x.shape[-2:] != size:
                x = F.interpolate(x, size=size, mode="bilinear", align_corners=False)
            parts = [x] if skips[level] is None else [x, skips[level]]
            if level + 1 in disps:
                parts.append(F.interpolate(disps[level + 1], size=size, mode="bilinear",
                                           align_corners=False))
            x = self.iconvs[i](torch.cat(parts, 1))
            if str(level) in self.heads:
                disps[level] = 10.0 * torch.sigmoid(self.heads[str(level)](x)) + 0.01
        return [disps[s] for s in range(self.scales)]

    def load_pretrained_encoder(self, path: str | os.PathLike) -> None:
        """See :meth:`ResNet18Encoder.load_pretrained`."""
        self.encoder.load_pretrained(path)


def load_pretrained_encoder(depth_net: DepthNet, path: str | os.PathLike) -> None:
    """Load a local ImageNet ResNet-18 state dict into ``depth_net``'s encoder."""
    depth_net.load_pretrained_encoder(path)


# ----------------------------------------------------------------------------------- MotionNet


class MotionNet(nn.Module):
    """struct2depth's ego-motion / object-motion network (the two have separate instances).

    Input: the 3 frames (k-1, k, k+1) stacked to 9 channels, each ImageNet-normalised, then
    multiplied by ``masks`` when given (the static-scene mask for ego-motion, an instance's warped
    masks for object motion; masked pixels become 0 in normalised space, as in the original).
    Seven stride-2 convs (16@7x7, 32@5x5, 64@3x3, 128@3x3, 256@3x3 x3) with ReLU and no norm, a
    1x1 conv to 12 channels, spatial mean, reshape to 2 vectors ``[tx ty tz rx ry rz]``, then
    the output scaling (translation ``translation_scale``, rotation ``rotation_scale``; the
    original applied 0.001 to all six through an indexing bug, the intended values are 0.001
    and 0.01).

    forward(frames (B, 3, 3, H, W) in [0, 1], masks None | (B, 1, H, W) | (B, 3, 1, H, W))
    -> vectors (B, 2, 6): vector 0 for the pair (k-1, k), vector 1 for (k, k+1).
    :meth:`transforms` turns them into (B, 2, 4, 4).
    """

    channels = ((16, 7), (32, 5), (64, 3), (128, 3), (256, 3), (256, 3), (256, 3))

    def __init__(self, translation_scale: float = 0.001, rotation_scale: float = 0.01,
                 rotation: str = "euler") -> None:
        super().__init__()
        if rotation not in ("euler", "axis_angle"):
            raise ValueError(f"rotation must be 'euler' or 'axis_angle', got {rotation!r}")
        self.rotation = rotation
        self.normalise = _Normalise()
        layers: list[nn.Module] = []
        in_ch = 9
        for out_ch, k in self.channels:
            layers += [nn.Conv2d(in_ch, out_ch, k, 2, k // 2), nn.ReLU(inplace=True)]
            in_ch = out_ch
        self.convs = nn.Sequential(*layers)
        # He initialisation keeps the activations' scale through the seven unnormalised
        # conv + ReLU layers. PyTorch's default shrinks it about 2.4x per layer, so the head saw
        # features ~1e-3 of its input's scale and the net's output did not depend on the frames:
        # it learned a constant motion and the depth net, given no parallax signal, went flat.
        for layer in layers:
            if isinstance(layer, nn.Conv2d):
                nn.init.kaiming_normal_(layer.weight, mode="fan_in", nonlinearity="relu")
                nn.init.zeros_(layer.bias)
        self.head = nn.Conv2d(in_ch, 12, 1)
        self.register_buffer("scale", torch.tensor([translation_scale] * 3
                                                   + [rotation_scale] * 3), persistent=False)

    def forward(self, frames: torch.Tensor, masks: torch.Tensor | None = None) -> torch.Tensor:
        if frames.dim() != 5 or frames.shape[1:3] != (3, 3):
            raise ValueError(f"MotionNet expects frames (B, 3, 3, H, W), got "
                             f"{tuple(frames.shape)}")
        B, _, _, H, W = frames.shape
        x = self.normalise(frames.reshape(B, 9, H, W)).view(B, 3, 3, H, W)
        if masks is not None:
            if masks.dim() == 4:
                masks = masks[:, None]
            if masks.shape not in ((B, 1, 1, H, W), (B, 3, 1, H, W)):
                raise ValueError(f"masks must be (B, 1, H, W) or (B, 3, 1, H, W) with B={B}, "
                                 f"H={H}, W={W}, got {tuple(masks.shape)}")
            x = x * masks.to(x.dtype)
        x = self.head(self.convs(x.reshape(B, 9, H, W))).mean(dim=(2, 3))
        return x.view(B, 2, 6) * self.scale

    def transforms(self, vectors: torch.Tensor) -> torch.Tensor:
        """(B, 2, 6) network vectors -> (B, 2, 4, 4) with this net's rotation parameterisation."""
        B = vectors.shape[0]
        return motion_vector_to_matrix(vectors.reshape(B * 2, 6), self.rotation).view(B, 2, 4, 4)
