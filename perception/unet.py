"""A small 2D U-Net for binary bone segmentation of B-mode frames.

Four encoder levels (two 3x3 conv + batch norm + ReLU each, 2x2 max pooling between),
a bottleneck, and four decoder levels (2x2 transposed-conv upsampling, concatenation
with the encoder's skip, two 3x3 convs), then a 1x1 conv to one logit per pixel.
Input height and width must be multiples of 16.
"""

from __future__ import annotations

import copy

import torch
from torch import nn
from torch.nn.utils.fusion import fuse_conv_bn_eval


def _block(c_in: int, c_out: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, 3, padding=1, bias=False), nn.BatchNorm2d(c_out),
        nn.ReLU(inplace=True),
        nn.Conv2d(c_out, c_out, 3, padding=1, bias=False), nn.BatchNorm2d(c_out),
        nn.ReLU(inplace=True),
    )


class UNet(nn.Module):
    """U-Net with ``levels`` encoder/decoder levels and skip connections.

    Args:
        base: channels of the first level; level i has ``base * 2**i``.
        levels: encoder (and decoder) levels; the bottleneck sits below the last.
        in_channels: image channels (1 for B-mode).

    ``forward(x)``: (B, in_channels, H, W) float in [0, 1] -> (B, 1, H, W) logits.
    """

    def __init__(self, base: int = 8, levels: int = 4, in_channels: int = 1) -> None:
        super().__init__()
        if base < 1 or levels < 1 or in_channels < 1:
            raise ValueError(f"base, levels, in_channels must be >= 1, got {base}, {levels}, "
                             f"{in_channels}")
        self.config = {"base": base, "levels": levels, "in_channels": in_channels}
        widths = [base * 2**i for i in range(levels + 1)]
        self.down = nn.ModuleList()
        c = in_channels
        for w in widths[:-1]:
            self.down.append(_block(c, w))
            c = w
        self.bottleneck = _block(widths[-2], widths[-1])
        self.up = nn.ModuleList()
        self.dec = nn.ModuleList()
        for w_hi, w in zip(widths[:0:-1], widths[-2::-1], strict=True):
            self.up.append(nn.ConvTranspose2d(w_hi, w, 2, stride=2))
            self.dec.append(_block(2 * w, w))
        self.head = nn.Conv2d(widths[0], 1, 1)
        self.pool = nn.MaxPool2d(2)

    @property
    def multiple(self) -> int:
        """Input sizes must be divisible by this."""
        return 2 ** self.config["levels"]

    def fused(self) -> UNet:
        """An inference copy with each batch norm folded into its convolution.

        Same outputs as ``self.eval()`` (to float rounding), one memory pass fewer per
        layer; the copy is in eval mode and must not be trained.
        """
        net = copy.deepcopy(self).eval()
        for block in [*net.down, net.bottleneck, *net.dec]:
            for i in (0, 3):
                block[i] = fuse_conv_bn_eval(block[i], block[i + 1])
                block[i + 1] = nn.Identity()
        return net

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        skips = []
        for block in self.down:
            x = block(x)
            skips.append(x)
            x = self.pool(x)
        x = self.bottleneck(x)
        for up, dec, skip in zip(self.up, self.dec, reversed(skips), strict=True):
            x = dec(torch.cat([up(x), skip], dim=1))
        return self.head(x)
