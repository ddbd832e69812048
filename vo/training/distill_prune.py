"""The student's starting point (:mod:`vo.training.distill`): a slimmer :class:`DepthNet`
whose every layer keeps the teacher's most important channels (:func:`prune_depth_net`:
batch-norm scale magnitudes in the encoder, weight norms in the decoder, one choice per
residual stream so the skips still add up)."""

from __future__ import annotations

import torch
from torch import nn

from vo.method.networks import BasicBlock, DepthNet


def _top(score: torch.Tensor, k: int) -> torch.Tensor:
    """Indices of the ``k`` largest entries of ``score``, in increasing index order."""
    return torch.sort(torch.topk(score, k).indices).values


def _copy_conv(dst: nn.Module, src: nn.Module, out_idx, in_idx, transposed: bool = False):
    w = src.weight.detach()
    w = w[in_idx][:, out_idx] if transposed else w[out_idx][:, in_idx]
    dst.weight.data.copy_(w)
    if src.bias is not None:
        dst.bias.data.copy_(src.bias.detach()[out_idx])


def _copy_bn(dst: nn.BatchNorm2d, src: nn.BatchNorm2d, idx) -> None:
    for name in ("weight", "bias", "running_mean", "running_var"):
        getattr(dst, name).data.copy_(getattr(src, name).detach()[idx])
    dst.num_batches_tracked.data.copy_(src.num_batches_tracked)


def _gamma(bn: nn.BatchNorm2d) -> torch.Tensor:
    return bn.weight.detach().abs()


def prune_depth_net(teacher: DepthNet, width: float,
                    decoder_width: float | None = None) -> DepthNet:
    """A :class:`DepthNet` of ``width`` (its decoder of ``decoder_width`` where given) whose
    every layer is a sub-layer of ``teacher``'s (at width 1 the encoder is the teacher's).

    Each residual stream (the stem with layer1, and layers 2, 3, 4) keeps the channels with the
    largest summed ``|gamma|`` of the batch norms that write into it; a block's inner channels
    the largest ``|gamma|`` of its first norm; each decoder conv the output channels of largest
    weight L2 norm. The inputs of every layer follow the choice of what feeds them (the
    decoder's skips take the encoder's streams, the upsampled-disparity channel is kept)."""
    dec = width if decoder_width is None else decoder_width
    if not (0.0 < width <= 1.0 and 0.0 < dec <= 1.0 and min(width, dec) < 1.0):
        raise ValueError(f"prune_depth_net: width {width!r} and decoder width {dec!r} must be "
                         f"in (0, 1], one of them below 1")
    act = "elu" if isinstance(teacher.upconvs[0][1], nn.ELU) else "relu"
    student = DepthNet(scales=teacher.scales, activation=act, width=width,
                       decoder_width=decoder_width)
    if width == 1.0:
        student.encoder.load_state_dict(teacher.encoder.state_dict())
        streams = [torch.arange(c) for c in student.encoder.channels[1:]]
    else:
        streams = _prune_encoder(teacher.encoder, student.encoder)
    # the encoder's outputs: f1 (stem), f2 (layer1) share streams[0]; f3..f5 streams 1..3
    _prune_decoder(teacher, student, [streams[0], streams[0], streams[1], streams[2],
                                      streams[3]])
    return student


def _prune_encoder(te, se) -> list[torch.Tensor]:
    """Copy the kept channels of encoder ``te`` into ``se``; the four streams' indices."""
    c = se.channels
    score = _gamma(te.bn1) + sum(_gamma(b.bn2) for b in te.layer1)
    streams = [_top(score, c[0])]  # stem and layer1 share one stream (identity shortcuts)
    for name, k in (("layer2", c[2]), ("layer3", c[3]), ("layer4", c[4])):
        layer = getattr(te, name)
        score = sum(_gamma(b.bn2) for b in layer) + _gamma(layer[0].downsample[1])
        streams.append(_top(score, k))
    _copy_conv(se.conv1, te.conv1, streams[0], torch.arange(3))
    _copy_bn(se.bn1, te.bn1, streams[0])
    stream_in = streams[0]
    for li, name in enumerate(("layer1", "layer2", "layer3", "layer4")):
        out = streams[li]
        for tb, sb in zip(getattr(te, name), getattr(se, name), strict=True):
            tb: BasicBlock
            inner = _top(_gamma(tb.bn1), sb.conv1.out_channels)
            _copy_conv(sb.conv1, tb.conv1, inner, stream_in)
            _copy_bn(sb.bn1, tb.bn1, inner)
            _copy_conv(sb.conv2, tb.conv2, out, inner)
            _copy_bn(sb.bn2, tb.bn2, out)
            if tb.downsample is not None:
                _copy_conv(sb.downsample[0], tb.downsample[0], out, stream_in)
                _copy_bn(sb.downsample[1], tb.downsample[1], out)
            stream_in = out
    return streams


def _prune_decoder(teacher: DepthNet, student: DepthNet, feat_idx: list) -> None:
    """Copy the kept channels of ``teacher``'s decoder and heads into ``student``'s, the skips'
    inputs following the encoder features' kept indices ``feat_idx`` (f1..f5)."""
    skip_idx = {4: feat_idx[3], 3: feat_idx[2], 2: feat_idx[1], 1: feat_idx[0], 0: None}
    skip_ch_t = {lvl: (0 if lvl == 0 else teacher.encoder.channels[lvl - 1])
                 for lvl in range(5)}
    prev = feat_idx[4]
    for i, level in enumerate(range(4, -1, -1)):
        tu, su = teacher.upconvs[i][0], student.upconvs[i][0]
        up = _top(tu.weight.detach().pow(2).sum(dim=(0, 2, 3)), su.out_channels)
        _copy_conv(su, tu, up, prev, transposed=True)
        ti, si = teacher.iconvs[i][0], student.iconvs[i][0]
        parts = [up]
        offset = tu.out_channels
        if skip_idx[level] is not None:
            parts.append(offset + skip_idx[level])
            offset += skip_ch_t[level]
        if ti.in_channels > offset:  # the upsampled coarser disparity
            parts.append(torch.arange(offset, ti.in_channels))
        out = _top(ti.weight.detach().pow(2).sum(dim=(1, 2, 3)), si.out_channels)
        _copy_conv(si, ti, out, torch.cat(parts))
        if str(level) in teacher.heads:
            _copy_conv(student.heads[str(level)], teacher.heads[str(level)], torch.arange(1), out)
        prev = out


__all__ = ["prune_depth_net"]
