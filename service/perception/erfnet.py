"""Bayesian ERFNet (Romera et al. 2018) with MC-dropout layers (Rückin et al.).

The architecture follows the authors' reference PyTorch implementation:
downsampler blocks (strided 3x3 conv concatenated with a 2x2 max-pool), factorised
non-bottleneck-1D residual blocks and a transposed-convolution decoder. Unlike the
original (which uses small, stage-dependent dropout rates and none in the decoder),
*every* non-bottleneck-1D block ends with ``Dropout2d(dropout_p)`` so that the network
can be sampled with MC dropout at test time.

Inputs are float32 ``[N, 3, H, W]`` in ``[0, 1]``. The encoder halves the resolution
three times, so ``H`` and ``W`` are padded (edge replication) up to a multiple of 8
internally and the logits are cropped back to ``[N, K, H, W]``.

Weights and activations are channels-last (NHWC) inside the network: on CPU, oneDNN's
convolutions, batch norm and ReLU run several times faster on it than on NCHW (measured in
``benchmarks/training_floor.py``); inputs may come in either layout and the logits leave it
contiguous NCHW, so no caller sees the difference.

The network is built as one flat sequence of blocks (``ERFNet.blocks``) so that MC
inference (``service.perception.mc_dropout``) can split it at the first dropout layer:
everything before that layer is deterministic and only has to run once per image.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn.functional as F
from torch import nn

__all__ = [
    "WIDTHS",
    "DownsamplerBlock",
    "ERFNet",
    "NonBottleneck1D",
    "UpsamplerBlock",
    "Width",
    "WidthSpec",
    "build_model",
]

Width = Literal["full", "lite", "tiny"]

# BatchNorm epsilon of the reference implementation (not PyTorch's default 1e-5).
_BN_EPS = 1e-3
# Total downsampling factor of the encoder; inputs must be multiples of it internally.
STRIDE = 8


@dataclass(frozen=True)
class WidthSpec:
    """Shape of one ERFNet variant.

    channels: feature channels after the 1st, 2nd and 3rd downsampler (1/2, 1/4, 1/8).
    stage1_blocks: number of non-bottleneck-1D blocks at 1/4 resolution.
    stage2_dilations: dilation of each non-bottleneck-1D block at 1/8 resolution.
    decoder_blocks: non-bottleneck-1D blocks after the 1st and 2nd upsampler.
    """

    channels: tuple[int, int, int]
    stage1_blocks: int
    stage2_dilations: tuple[int, ...]
    decoder_blocks: tuple[int, int]
    description: str


WIDTHS: dict[str, WidthSpec] = {
    # The published network: ~2.06 M parameters, ~16 GFLOP per 400x400 forward pass.
    "full": WidthSpec(
        channels=(16, 64, 128),
        stage1_blocks=5,
        stage2_dilations=(2, 4, 8, 16, 2, 4, 8, 16),
        decoder_blocks=(2, 2),
        description="ERFNet as published (16/64/128 channels, 5 + 8 encoder blocks), ~2.06 M",
    ),
    # Half the channels and about half the blocks: ~16x cheaper, for CPU-only profiles.
    "lite": WidthSpec(
        channels=(8, 32, 64),
        stage1_blocks=3,
        stage2_dilations=(2, 4, 8, 16),
        decoder_blocks=(1, 1),
        description="CPU profile (8/32/64 channels, 3 + 4 encoder blocks, 1 + 1 decoder)",
    ),
    # Only large enough to exercise every code path in unit tests.
    "tiny": WidthSpec(
        channels=(4, 8, 16),
        stage1_blocks=1,
        stage2_dilations=(2, 4),
        decoder_blocks=(1, 1),
        description="unit tests (4/8/16 channels, 1 + 2 encoder blocks, 1 + 1 decoder)",
    ),
}


class DownsamplerBlock(nn.Module):
    """Strided 3x3 conv (``out - in`` channels) concatenated with a max-pool of the input."""

    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__()
        if out_channels <= in_channels:
            raise ValueError("a downsampler must increase the channel count")
        self.conv = nn.Conv2d(
            in_channels, out_channels - in_channels, 3, stride=2, padding=1, bias=True
        )
        self.pool = nn.MaxPool2d(2, stride=2)
        self.bn = nn.BatchNorm2d(out_channels, eps=_BN_EPS)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(self.bn(torch.cat([self.conv(x), self.pool(x)], 1)))


class NonBottleneck1D(nn.Module):
    """Residual block of two factorised (3x1 then 1x3) convolution pairs, dropout at the end.

    ``branch`` (everything up to the dropout) and ``merge`` (dropout, residual add, ReLU)
    are exposed separately so MC inference can cache the deterministic part.
    """

    def __init__(self, channels: int, dropout_p: float, dilation: int = 1) -> None:
        super().__init__()
        self.conv3x1_1 = nn.Conv2d(channels, channels, (3, 1), padding=(1, 0), bias=True)
        self.conv1x3_1 = nn.Conv2d(channels, channels, (1, 3), padding=(0, 1), bias=True)
        self.bn1 = nn.BatchNorm2d(channels, eps=_BN_EPS)
        self.conv3x1_2 = nn.Conv2d(
            channels,
            channels,
            (3, 1),
            padding=(dilation, 0),
            dilation=(dilation, 1),
            bias=True,
        )
        self.conv1x3_2 = nn.Conv2d(
            channels,
            channels,
            (1, 3),
            padding=(0, dilation),
            dilation=(1, dilation),
            bias=True,
        )
        self.bn2 = nn.BatchNorm2d(channels, eps=_BN_EPS)
        self.dropout = nn.Dropout2d(dropout_p)

    def branch(self, x: torch.Tensor) -> torch.Tensor:
        """The residual branch before dropout (deterministic in eval mode)."""
        out = F.relu(self.conv3x1_1(x))
        out = F.relu(self.bn1(self.conv1x3_1(out)))
        out = F.relu(self.conv3x1_2(out))
        result: torch.Tensor = self.bn2(self.conv1x3_2(out))
        return result

    def merge(self, branch: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """Dropout on the branch, residual add and ReLU."""
        return F.relu(self.dropout(branch) + x)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.merge(self.branch(x), x)


class UpsamplerBlock(nn.Module):
    """3x3 transposed conv with stride 2 (exact 2x upsampling), BN, ReLU."""

    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__()
        self.conv = nn.ConvTranspose2d(
            in_channels, out_channels, 3, stride=2, padding=1, output_padding=1, bias=True
        )
        self.bn = nn.BatchNorm2d(out_channels, eps=_BN_EPS)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(self.bn(self.conv(x)))


class ERFNet(nn.Module):
    """Bayesian ERFNet: ``forward(x [N,3,H,W] in [0,1]) -> logits [N,num_classes,H,W]``."""

    def __init__(
        self,
        num_classes: int = 7,
        width: Width = "full",
        dropout_p: float = 0.5,
    ) -> None:
        super().__init__()
        if width not in WIDTHS:
            raise ValueError(f"unknown ERFNet width {width!r}; expected one of {sorted(WIDTHS)}")
        if not 0.0 <= dropout_p < 1.0:
            raise ValueError(f"dropout_p must be in [0, 1), got {dropout_p}")
        if num_classes < 1:
            raise ValueError(f"num_classes must be positive, got {num_classes}")
        spec = WIDTHS[width]
        c1, c2, c3 = spec.channels
        self.num_classes = num_classes
        self.width: Width = width
        self.dropout_p = dropout_p

        encoder: list[nn.Module] = [DownsamplerBlock(3, c1), DownsamplerBlock(c1, c2)]
        encoder += [NonBottleneck1D(c2, dropout_p, 1) for _ in range(spec.stage1_blocks)]
        encoder.append(DownsamplerBlock(c2, c3))
        encoder += [NonBottleneck1D(c3, dropout_p, d) for d in spec.stage2_dilations]
        self.encoder = nn.Sequential(*encoder)

        decoder: list[nn.Module] = [UpsamplerBlock(c3, c2)]
        decoder += [NonBottleneck1D(c2, dropout_p, 1) for _ in range(spec.decoder_blocks[0])]
        decoder.append(UpsamplerBlock(c2, c1))
        decoder += [NonBottleneck1D(c1, dropout_p, 1) for _ in range(spec.decoder_blocks[1])]
        self.decoder = nn.Sequential(*decoder)

        # 2x2 stride-2 transposed conv back to the input resolution, as in the reference.
        self.output_conv = nn.ConvTranspose2d(c1, num_classes, 2, stride=2, bias=True)
        self.to(memory_format=torch.channels_last)  # type: ignore[call-overload]  # stubs lack it

    @property
    def blocks(self) -> list[nn.Module]:
        """Encoder and decoder blocks in execution order (without ``output_conv``)."""
        return [*self.encoder, *self.decoder]

    @staticmethod
    def pad_input(x: torch.Tensor) -> torch.Tensor:
        """Replicate-pad ``x`` on the bottom/right up to a multiple of ``STRIDE``."""
        if x.dim() != 4 or x.shape[1] != 3:
            raise ValueError(f"expected input [N,3,H,W], got {tuple(x.shape)}")
        h, w = x.shape[-2:]
        pad_h, pad_w = (-h) % STRIDE, (-w) % STRIDE
        if pad_h or pad_w:
            x = F.pad(x, (0, pad_w, 0, pad_h), mode="replicate")
        return x

    def head(self, x: torch.Tensor, out_hw: tuple[int, int]) -> torch.Tensor:
        """Output convolution and crop to the original ``(H, W)``."""
        logits: torch.Tensor = self.output_conv(x)
        return logits[..., : out_hw[0], : out_hw[1]].contiguous()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out_hw = (int(x.shape[-2]), int(x.shape[-1]))
        out = self.pad_input(x).contiguous(memory_format=torch.channels_last)
        out = self.encoder(out)
        out = self.decoder(out)
        return self.head(out, out_hw)


def build_model(width: Width = "full", num_classes: int = 7, dropout_p: float = 0.5) -> ERFNet:
    """Construct an :class:`ERFNet` variant (PyTorch default initialisation)."""
    return ERFNet(num_classes=num_classes, width=width, dropout_p=dropout_p)
