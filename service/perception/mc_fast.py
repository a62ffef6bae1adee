"""The fast MC-dropout path for ERFNet: a compiled inference plan (see mc_dropout's docstring).

BN folded into the convolutions, channels-last, the deterministic prefix run once, dropout
masks drawn with nn.Dropout2d's RNG calls, statistics accumulated in place.
"""

from __future__ import annotations

import threading
import weakref
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from service.perception.erfnet import (
    DownsamplerBlock,
    ERFNet,
    NonBottleneck1D,
    UpsamplerBlock,
)
from service.perception.hardware import model_device
from service.perception.mc_stats import Accumulator, MCResult

__all__ = ["fast_predict"]


@dataclass(frozen=True)
class _Conv:
    """A convolution (or transposed convolution) with any following BN folded in."""

    weight: torch.Tensor
    bias: torch.Tensor
    stride: tuple[int, int]
    padding: tuple[int, int]
    dilation: tuple[int, int]
    transposed: bool
    output_padding: tuple[int, int]

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        if self.transposed:
            return F.conv_transpose2d(
                x,
                self.weight,
                self.bias,
                self.stride,
                self.padding,
                self.output_padding,
                1,
                self.dilation,
            )
        return F.conv2d(x, self.weight, self.bias, self.stride, self.padding, self.dilation)


def _pair(v: object) -> tuple[int, int]:
    if isinstance(v, tuple):
        return (int(v[0]), int(v[1]))
    if isinstance(v, int):
        return (v, v)
    raise TypeError(f"unexpected conv parameter {v!r}")


def _bn_affine(bn: nn.BatchNorm2d) -> tuple[torch.Tensor, torch.Tensor]:
    if bn.running_mean is None or bn.running_var is None:
        raise ValueError("batch norm without running statistics cannot be folded")
    weight = bn.weight if bn.weight is not None else torch.ones_like(bn.running_var)
    bias = bn.bias if bn.bias is not None else torch.zeros_like(bn.running_mean)
    scale = weight / torch.sqrt(bn.running_var + bn.eps)
    return scale, bias - bn.running_mean * scale


def _fold(
    conv: nn.Conv2d | nn.ConvTranspose2d,
    bn: nn.BatchNorm2d | None,
    dtype: torch.dtype,
    out_slice: slice = slice(None),
) -> _Conv:
    if conv.groups != 1:
        raise ValueError("grouped convolutions are not used by ERFNet")
    transposed = isinstance(conv, nn.ConvTranspose2d)
    weight = conv.weight.detach().float()
    bias = (
        conv.bias.detach().float()
        if conv.bias is not None
        else torch.zeros(weight.shape[1 if transposed else 0], device=weight.device)
    )
    if bn is not None:
        scale, shift = (t.detach().float()[out_slice] for t in _bn_affine(bn))
        # Output channels are dim 0 of a Conv2d weight but dim 1 of a ConvTranspose2d.
        shape = (1, -1, 1, 1) if transposed else (-1, 1, 1, 1)
        weight = weight * scale.reshape(shape)
        bias = bias * scale + shift
    output_padding = _pair(conv.output_padding) if transposed else (0, 0)
    padding = conv.padding
    if isinstance(padding, str):
        raise ValueError("string padding is not used by ERFNet")
    return _Conv(
        weight=weight.to(dtype).contiguous(memory_format=torch.channels_last),
        bias=bias.to(dtype),
        stride=_pair(conv.stride),
        padding=_pair(padding),
        dilation=_pair(conv.dilation),
        transposed=transposed,
        output_padding=output_padding,
    )


@dataclass(frozen=True)
class _Down:
    conv: _Conv
    pool_scale: torch.Tensor
    pool_shift: torch.Tensor

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        pooled = F.max_pool2d(x, 2, 2)
        # BN of the pooled channels is a per-channel affine map applied after the pool.
        pooled = torch.addcmul(self.pool_shift, pooled, self.pool_scale)
        return torch.cat([self.conv(x), pooled], 1).relu_()


@dataclass(frozen=True)
class _NonBottleneck:
    c1: _Conv
    c2: _Conv
    c3: _Conv
    c4: _Conv
    p: float
    channels: int

    def branch(self, x: torch.Tensor) -> torch.Tensor:
        out = self.c1(x).relu_()
        out = self.c2(out).relu_()
        out = self.c3(out).relu_()
        return self.c4(out)


def merge_samples(branch: torch.Tensor, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """The first dropout block's output for ``c = len(mask) // n`` samples at once: ``relu(x +
    branch * mask)`` with ``x`` and ``branch`` [n,C,H,W] broadcast over the samples (never
    copied per sample) and ``mask`` [c·n,C,1,1], written sample-major into one channels-last
    [c·n,C,H,W] tensor. (``Tensor.repeat`` would copy both inputs and return NCHW, so the first
    layers after the split ran on the wrong memory format.)"""
    n, channels, height, width = (int(v) for v in x.shape)
    c = int(mask.shape[0]) // n
    out = torch.empty(
        (c * n, channels, height, width),
        dtype=x.dtype,
        device=x.device,
        memory_format=torch.channels_last,
    )
    torch.addcmul(
        x.unsqueeze(0),
        branch.unsqueeze(0),
        mask.view(c, n, channels, 1, 1),
        out=out.view(c, n, channels, height, width),
    )
    return out.relu_()


@dataclass(frozen=True)
class _Up:
    conv: _Conv

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv(x).relu_()


_Step = _Down | _NonBottleneck | _Up


@dataclass(frozen=True)
class _Plan:
    steps: tuple[_Step, ...]
    head: _Conv
    dtype: torch.dtype
    first_dropout: int | None  # index into steps of the first stochastic block


def _compile_plan(model: ERFNet, dtype: torch.dtype) -> _Plan:
    steps: list[_Step] = []
    first_dropout: int | None = None
    for block in model.blocks:
        if isinstance(block, DownsamplerBlock):
            n_conv = block.conv.out_channels
            scale, shift = _bn_affine(block.bn)
            steps.append(
                _Down(
                    conv=_fold(block.conv, block.bn, dtype, slice(0, n_conv)),
                    pool_scale=scale.detach()[n_conv:].reshape(1, -1, 1, 1).to(dtype),
                    pool_shift=shift.detach()[n_conv:].reshape(1, -1, 1, 1).to(dtype),
                )
            )
        elif isinstance(block, NonBottleneck1D):
            p = float(block.dropout.p)
            if p > 0 and first_dropout is None:
                first_dropout = len(steps)
            steps.append(
                _NonBottleneck(
                    c1=_fold(block.conv3x1_1, None, dtype),
                    c2=_fold(block.conv1x3_1, block.bn1, dtype),
                    c3=_fold(block.conv3x1_2, None, dtype),
                    c4=_fold(block.conv1x3_2, block.bn2, dtype),
                    p=p,
                    channels=block.conv1x3_2.out_channels,
                )
            )
        elif isinstance(block, UpsamplerBlock):
            steps.append(_Up(_fold(block.conv, block.bn, dtype)))
        else:
            raise TypeError(f"unexpected ERFNet block {type(block).__name__}")
    return _Plan(tuple(steps), _fold(model.output_conv, None, dtype), dtype, first_dropout)


def _state_key(model: nn.Module) -> tuple[tuple[int, int, int], ...]:
    # Tensor version counters change on every in-place update (optimizer steps,
    # load_state_dict), data pointers on reassignment: together they detect staleness.
    tensors = [*model.parameters(), *model.buffers()]
    return tuple((id(t), t.data_ptr(), t._version) for t in tensors)


_plan_lock = threading.Lock()
_plan_cache: weakref.WeakKeyDictionary[nn.Module, dict[torch.dtype, tuple[object, _Plan]]] = (
    weakref.WeakKeyDictionary()
)


def _get_plan(model: ERFNet, dtype: torch.dtype) -> _Plan:
    """The model's inference plan, rebuilt only when its weights have changed."""
    key = (_state_key(model), model_device(model))
    with _plan_lock:
        cached = _plan_cache.get(model, {}).get(dtype)
        if cached is not None and cached[0] == key:
            return cached[1]
    with torch.no_grad():
        plan = _compile_plan(model, dtype)
    with _plan_lock:
        _plan_cache.setdefault(model, {})[dtype] = (key, plan)
    return plan


Generators = torch.Generator | list[torch.Generator] | None

# Samples per batched call: as many as keep (samples x images x cells at the first dropout's
# resolution) under this: 2 samples of a 400² frame (100 x 100 cells there) a call, every
# sample of a frame up to 200² at once. Fewer per call leaves the cores idle between small
# calls, more spill the caches; `benchmarks/perception.py --floor-only --sweep` measures the
# choice against the batched floor (benchmarks/README.md has the figures).
_SAMPLE_PIXELS = 2 * 100 * 100


def samples_per_call(samples: int, cells: int) -> int:
    """How many MC samples one batched call of the layers after the first dropout runs, for
    ``cells`` = images x cells at that layer's resolution (bounds memory and working set)."""
    return max(1, min(samples, _SAMPLE_PIXELS // max(1, cells)))


def _dropout_mask(
    n: int, channels: int, p: float, device: torch.device, generator: Generators
) -> torch.Tensor:
    # Same shape, dtype and RNG calls as ATen's feature dropout (empty -> bernoulli_ ->
    # div_), so that seeded runs reproduce nn.Dropout2d's masks exactly. A list holds one
    # generator per image: image i of a batch gets the masks it would get alone.
    mask = torch.empty((n, channels, 1, 1), dtype=torch.float32, device=device)
    if isinstance(generator, list):
        for i, gen in enumerate(generator):
            mask[i : i + 1].bernoulli_(1.0 - p, generator=gen)
        return mask.div_(1.0 - p)
    return mask.bernoulli_(1.0 - p, generator=generator).div_(1.0 - p)


def fast_predict(
    model: ERFNet,
    x: torch.Tensor,
    samples: int,
    bf16: bool,
    generator: Generators,
) -> MCResult:
    dtype = torch.bfloat16 if bf16 else torch.float32
    plan = _get_plan(model, dtype)
    out_hw = (int(x.shape[-2]), int(x.shape[-1]))
    n = int(x.shape[0])
    acc = Accumulator()
    with torch.inference_mode():
        h = ERFNet.pad_input(x).to(dtype=dtype, memory_format=torch.channels_last)
        first = plan.first_dropout if samples > 1 else None
        if first is None:
            # Deterministic network (p = 0 or a single sample): one pass, MI = 0.
            for step in plan.steps:
                h = _run_step(step, h, None, stochastic=False)
            acc.add(plan.head(h)[..., : out_hw[0], : out_hw[1]])
            return acc.result()

        for step in plan.steps[:first]:
            h = _run_step(step, h, None, stochastic=False)
        split = plan.steps[first]
        assert isinstance(split, _NonBottleneck)
        suffix = plan.steps[first + 1 :]
        # Every mask up front, sample by sample and layer by layer: the very RNG calls (and so
        # the masks) of running the samples one after another, as nn.Dropout2d would.
        dropped = [split] + [s for s in suffix if isinstance(s, _NonBottleneck) and s.p > 0]
        masks = [
            [_dropout_mask(n, b.channels, b.p, x.device, generator).to(dtype) for b in dropped]
            for _ in range(samples)
        ]
        skip = h
        cached_branch = split.branch(skip)
        # The samples run batched (chunked to bound memory): the layers after the first
        # dropout at batch T are the floor of MC dropout, and a loop of small calls costs 4x
        # it on a busy 2-core machine (each op's thread sync); see samples_per_call.
        chunk = samples_per_call(samples, n * int(h.shape[-2] * h.shape[-1]))
        for s0 in range(0, samples, chunk):
            group = masks[s0 : s0 + chunk]
            c = len(group)
            layer_masks = [torch.cat([m[i] for m in group]) for i in range(len(dropped))]
            h = merge_samples(cached_branch, skip, layer_masks[0])
            k = 1
            for step in suffix:
                if isinstance(step, _NonBottleneck) and step.p > 0:
                    branch = step.branch(h)
                    h = branch.mul_(layer_masks[k]).add_(h).relu_()
                    k += 1
                else:
                    h = _run_step(step, h, None, stochastic=False)
            logits = plan.head(h)[..., : out_hw[0], : out_hw[1]]
            for i in range(c):
                acc.add(logits[i * n : (i + 1) * n])
    return acc.result()


def _run_step(
    step: _Step, h: torch.Tensor, generator: Generators, stochastic: bool
) -> torch.Tensor:
    if isinstance(step, _NonBottleneck):
        branch = step.branch(h)
        if step.p == 0 or not stochastic:
            return branch.add_(h).relu_()
        mask = _dropout_mask(h.shape[0], step.channels, step.p, h.device, generator)
        # The branch is a fresh tensor here, so it can be overwritten in place.
        return branch.mul_(mask.to(branch.dtype)).add_(h).relu_()
    return step(h)
