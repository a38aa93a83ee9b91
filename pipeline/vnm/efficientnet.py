"""EfficientNet (B0 family) with the exact module/parameter layout of ``efficientnet_pytorch`` 0.7.1.

Own implementation, so that an official NoMaD ``nomad.pth`` (whose encoders are
``EfficientNet.from_name("efficientnet-b0")`` with every BatchNorm replaced by GroupNorm) loads strictly:
``_conv_stem``, ``_bn0``, ``_blocks.N.{_expand_conv, _bn0, _depthwise_conv, _bn1, _se_reduce, _se_expand,
_project_conv, _bn2}``, ``_conv_head``, ``_bn1``, ``_fc``. Normalisation layers are GroupNorm(C // 16, C) as
in NoMaD (``replace_bn_with_gn``, 16 features per group), with at least one group for narrow CPU variants.

Convolutions use TensorFlow "SAME" padding computed from the input size; for the even input sizes NoMaD
uses, this equals ``efficientnet_pytorch``'s static padding (computed for 224 px).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

# (kernel, stride, expand_ratio, in_filters, out_filters, repeats) of EfficientNet-B0, se_ratio 0.25.
B0_BLOCKS: tuple[tuple[int, int, int, int, int, int], ...] = (
    (3, 1, 1, 32, 16, 1),
    (3, 2, 6, 16, 24, 2),
    (5, 2, 6, 24, 40, 2),
    (3, 2, 6, 40, 80, 3),
    (5, 1, 6, 80, 112, 3),
    (5, 2, 6, 112, 192, 4),
    (3, 1, 6, 192, 320, 1),
)
SE_RATIO = 0.25
DEPTH_DIVISOR = 8
FEATURES_PER_GROUP = 16


def round_filters(filters: int, width_coefficient: float) -> int:
    """Channel count scaled by the width coefficient, rounded like
    ``efficientnet_pytorch.utils.round_filters``.

    Args:
        filters: base channel count.
        width_coefficient: width multiplier (1.0 for B0).

    Returns:
        The scaled channel count, a multiple of 8.
    """
    if width_coefficient == 1.0:
        return filters
    scaled = filters * width_coefficient
    new = max(DEPTH_DIVISOR, int(scaled + DEPTH_DIVISOR / 2) // DEPTH_DIVISOR * DEPTH_DIVISOR)
    if new < 0.9 * scaled:
        new += DEPTH_DIVISOR
    return int(new)


def round_repeats(repeats: int, depth_coefficient: float) -> int:
    """Block repeat count scaled by the depth coefficient (ceil), like ``efficientnet_pytorch``."""
    return int(math.ceil(depth_coefficient * repeats))


def group_norm(channels: int) -> nn.GroupNorm:
    """NoMaD's BatchNorm replacement: GroupNorm(C // 16, C).

    For narrow variants the group count is lowered to the nearest divisor of C (at least 1); for every
    B0 layer C // 16 already divides C, so the official layout is unchanged.
    """
    groups = max(1, channels // FEATURES_PER_GROUP)
    while channels % groups:
        groups -= 1
    return nn.GroupNorm(groups, channels)


class SameConv2d(nn.Conv2d):
    """``nn.Conv2d`` with TensorFlow-style "SAME" padding (parameter names ``weight``/``bias`` unchanged)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Pad so that out = ceil(in / stride), then convolve.

        Args:
            x: (B, C_in, H, W).

        Returns:
            (B, C_out, ceil(H / s), ceil(W / s)).
        """
        ih, iw = x.shape[-2:]
        kh, kw = self.weight.shape[-2:]
        sh, sw = self.stride
        dh, dw = self.dilation
        oh, ow = math.ceil(ih / sh), math.ceil(iw / sw)
        pad_h = max((oh - 1) * sh + (kh - 1) * dh + 1 - ih, 0)
        pad_w = max((ow - 1) * sw + (kw - 1) * dw + 1 - iw, 0)
        if pad_h > 0 or pad_w > 0:
            x = F.pad(x, [pad_w // 2, pad_w - pad_w // 2, pad_h // 2, pad_h - pad_h // 2])
        return F.conv2d(x, self.weight, self.bias, self.stride, 0, self.dilation, self.groups)


@dataclass(frozen=True)
class BlockArgs:
    """Arguments of one MBConv block."""

    kernel_size: int
    stride: int
    expand_ratio: int
    input_filters: int
    output_filters: int


class MBConvBlock(nn.Module):
    """Mobile inverted bottleneck block with squeeze-excitation
    (``efficientnet_pytorch.model.MBConvBlock``)."""

    def __init__(self, args: BlockArgs) -> None:
        """Build the block.

        Args:
            args: kernel, stride, expansion and channel counts.
        """
        super().__init__()
        self.args = args
        inp = args.input_filters
        oup = inp * args.expand_ratio
        if args.expand_ratio != 1:
            self._expand_conv = SameConv2d(inp, oup, 1, bias=False)
            self._bn0 = group_norm(oup)
        self._depthwise_conv = SameConv2d(
            oup, oup, args.kernel_size, stride=args.stride, groups=oup, bias=False
        )
        self._bn1 = group_norm(oup)
        squeezed = max(1, int(inp * SE_RATIO))
        self._se_reduce = SameConv2d(oup, squeezed, 1)
        self._se_expand = SameConv2d(squeezed, oup, 1)
        self._project_conv = SameConv2d(oup, args.output_filters, 1, bias=False)
        self._bn2 = group_norm(args.output_filters)

    def forward(self, inputs: torch.Tensor, drop_connect_rate: float = 0.0) -> torch.Tensor:
        """Apply the block.

        Args:
            inputs: (B, C_in, H, W).
            drop_connect_rate: stochastic-depth probability (training only, identity-skip blocks only).

        Returns:
            (B, C_out, H / stride, W / stride).
        """
        x = inputs
        if self.args.expand_ratio != 1:
            x = F.silu(self._bn0(self._expand_conv(x)))
        x = F.silu(self._bn1(self._depthwise_conv(x)))
        sq = F.adaptive_avg_pool2d(x, 1)
        sq = self._se_expand(F.silu(self._se_reduce(sq)))
        x = torch.sigmoid(sq) * x
        x = self._bn2(self._project_conv(x))
        if self.args.stride == 1 and self.args.input_filters == self.args.output_filters:
            if drop_connect_rate > 0.0 and self.training:
                keep = 1.0 - drop_connect_rate
                mask = torch.floor(keep + torch.rand(x.shape[0], 1, 1, 1, dtype=x.dtype, device=x.device))
                x = x / keep * mask
            x = x + inputs
        return x


class EfficientNet(nn.Module):
    """EfficientNet-B0-family backbone with GroupNorm, in ``efficientnet_pytorch`` key layout."""

    def __init__(
        self,
        in_channels: int = 3,
        width_coefficient: float = 1.0,
        depth_coefficient: float = 1.0,
        num_classes: int = 1000,
        dropout_rate: float = 0.2,
        drop_connect_rate: float = 0.2,
    ) -> None:
        """Build the network.

        Args:
            in_channels: input image channels (3 for the obs encoder, 6 for the obs+goal encoder).
            width_coefficient: channel multiplier (1.0 = B0).
            depth_coefficient: repeat multiplier (1.0 = B0).
            num_classes: output size of the (unused by NoMaD, but stored) ``_fc`` classifier.
            dropout_rate: dropout before ``_fc`` (NoMaD applies ``_dropout`` to pooled features).
            drop_connect_rate: maximum stochastic-depth rate, scaled by block index.
        """
        super().__init__()
        stem = round_filters(32, width_coefficient)
        self._conv_stem = SameConv2d(in_channels, stem, 3, stride=2, bias=False)
        self._bn0 = group_norm(stem)
        blocks: list[MBConvBlock] = []
        for k, s, e, i, o, r in B0_BLOCKS:
            inp, out = round_filters(i, width_coefficient), round_filters(o, width_coefficient)
            blocks.append(MBConvBlock(BlockArgs(k, s, e, inp, out)))
            for _ in range(round_repeats(r, depth_coefficient) - 1):
                blocks.append(MBConvBlock(BlockArgs(k, 1, e, out, out)))
        self._blocks = nn.ModuleList(blocks)
        head_in = blocks[-1].args.output_filters
        self.out_features = round_filters(1280, width_coefficient)
        self._conv_head = SameConv2d(head_in, self.out_features, 1, bias=False)
        self._bn1 = group_norm(self.out_features)
        self._avg_pooling = nn.AdaptiveAvgPool2d(1)
        self._dropout = nn.Dropout(dropout_rate)
        self._fc = nn.Linear(self.out_features, num_classes)
        self.drop_connect_rate = drop_connect_rate

    def extract_features(self, x: torch.Tensor) -> torch.Tensor:
        """Backbone features before pooling.

        Args:
            x: (B, in_channels, H, W) normalised images.

        Returns:
            (B, out_features, ceil(H / 32), ceil(W / 32)).
        """
        # channels_last: same values, ~1.5-3x faster oneDNN depthwise convolutions on CPU (measured).
        x = x.contiguous(memory_format=torch.channels_last)
        x = F.silu(self._bn0(self._conv_stem(x)))
        n = len(self._blocks)
        for idx, block in enumerate(self._blocks):
            x = block(x, drop_connect_rate=self.drop_connect_rate * idx / n)
        return F.silu(self._bn1(self._conv_head(x)))

    def pooled_features(self, x: torch.Tensor) -> torch.Tensor:
        """Features as NoMaD uses them: extract, average-pool, flatten, dropout.

        Args:
            x: (B, in_channels, H, W).

        Returns:
            (B, out_features).
        """
        return self._dropout(self._avg_pooling(self.extract_features(x)).flatten(1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Classifier forward (kept for completeness; NoMaD uses :meth:`pooled_features`).

        Args:
            x: (B, in_channels, H, W).

        Returns:
            (B, num_classes) logits.
        """
        return self._fc(self.pooled_features(x))
