"""Monte-Carlo dropout inference: mean softmax and mutual-information uncertainty.

Two implementations with the same statistics:

* the *plain* path (``fast=False``, and any model that is not an :class:`ERFNet`):
  batch norm in eval mode, only dropout layers in training mode, the whole network run
  ``samples`` times. This is the reference.
* the *fast* path (ERFNet only). It never touches the model's train/eval flags (the
  registry shares one model between request threads), and instead runs a compiled
  inference plan derived from the model's weights:

  - batch norm folded into the preceding convolution (eval-mode BN is an affine map),
    which removes a full read/write of every activation per BN layer;
  - channels-last activations and weights (oneDNN's preferred layout on CPU);
  - the network is split at the first dropout layer: the prefix (downsamplers and the
    first residual branch) is deterministic and runs once per image, only the suffix
    runs ``samples`` times; samples are looped over rather than replicated into the
    batch, which keeps the working set small;
  - dropout masks are drawn explicitly, in the same order and with the same RNG calls
    as ``nn.Dropout2d``, so a seed gives the plain path's masks bit for bit;
  - the running mean of the probabilities and of the per-sample entropy are
    accumulated in place (fp32, whatever the compute dtype);
  - optional bfloat16 weights/activations where the hardware has native bf16 (CPU
    AMX or AVX512-BF16, CUDA compute capability >= 8); softmax and entropy stay fp32.

Mutual information (BALD) is ``H[E_t p_t] - E_t H[p_t]`` in nats; it is zero for a
single sample or without dropout, and lies in ``[0, log K]``.
"""

from __future__ import annotations

import contextlib
import functools
import math
import threading
import weakref
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
import torch
import torch.nn.functional as F
from torch import nn

from service.perception.erfnet import (
    DownsamplerBlock,
    ERFNet,
    NonBottleneck1D,
    UpsamplerBlock,
)

__all__ = [
    "MCResult",
    "bf16_supported",
    "images_to_tensor",
    "mc_predict",
    "mutual_information",
    "predict_image",
]

ImageInput = torch.Tensor | npt.NDArray[np.uint8]


@dataclass(frozen=True)
class MCResult:
    """MC-dropout prediction.

    probs: ``[N, K, H, W]`` float32, mean softmax over the samples.
    uncertainty: ``[N, H, W]`` float32, mutual information in nats.
    """

    probs: torch.Tensor
    uncertainty: torch.Tensor


# --------------------------------------------------------------------------- hardware


@functools.cache
def _cpu_flags() -> frozenset[str]:
    try:
        with open("/proc/cpuinfo", encoding="ascii", errors="replace") as fh:
            for line in fh:
                if line.startswith("flags"):
                    return frozenset(line.split(":", 1)[1].split())
    except OSError:
        pass
    return frozenset()


@functools.cache
def _cpu_has_native_bf16() -> bool:
    # get_cpu_capability() reports "AMX" only for AMX parts (AVX512-BF16 shows as plain
    # "AVX512"), so the kernel's flag list is the authoritative source on Linux.
    capability = torch.backends.cpu.get_cpu_capability().upper()
    if "AMX" in capability:
        return True
    flags = _cpu_flags()
    return bool(flags & {"amx_bf16", "avx512_bf16"})


def bf16_supported(device: torch.device | str = "cpu") -> bool:
    """True where bfloat16 matrix maths runs natively (not emulated) on ``device``."""
    dev = torch.device(device)
    if dev.type == "cuda":
        return torch.cuda.is_available() and torch.cuda.is_bf16_supported(including_emulation=False)
    if dev.type == "cpu":
        return _cpu_has_native_bf16()
    return False


# --------------------------------------------------------------------------- inputs


def images_to_tensor(images: ImageInput, device: torch.device) -> torch.Tensor:
    """Normalise input images to float32 ``[N, 3, H, W]`` in ``[0, 1]`` on ``device``.

    Accepts uint8 numpy ``HxWx3`` / ``NxHxWx3`` (RGB) or tensors ``[3,H,W]`` /
    ``[N,3,H,W]`` (uint8 is scaled by 1/255, floating point is taken as is).
    """
    if isinstance(images, np.ndarray):
        if images.dtype != np.uint8:
            raise TypeError(f"numpy images must be uint8, got {images.dtype}")
        arr = images[None] if images.ndim == 3 else images
        if arr.ndim != 4 or arr.shape[-1] != 3:
            raise ValueError(f"expected HxWx3 or NxHxWx3 RGB, got shape {images.shape}")
        # NHWC memory permuted to NCHW *is* channels-last, so no copy is needed for it.
        t = torch.from_numpy(np.ascontiguousarray(arr)).to(device).permute(0, 3, 1, 2)
        return t.float().div_(255.0)
    if not isinstance(images, torch.Tensor):
        raise TypeError(f"images must be a tensor or a numpy array, got {type(images)}")
    t = images[None] if images.dim() == 3 else images
    if t.dim() != 4 or t.shape[1] != 3:
        raise ValueError(f"expected [N,3,H,W] images, got {tuple(images.shape)}")
    t = t.to(device)
    if t.dtype == torch.uint8:
        return t.float().div_(255.0)
    return t.float()


def _model_device(model: nn.Module) -> torch.device:
    for p in model.parameters():
        return p.device
    return torch.device("cpu")


# --------------------------------------------------------------------------- statistics


class _Accumulator:
    """Running sums of probabilities and entropies, fp32, updated in place."""

    def __init__(self) -> None:
        self.prob_sum: torch.Tensor | None = None
        self.neg_entropy_sum: torch.Tensor | None = None
        self.count = 0

    def add(self, logits: torch.Tensor) -> None:
        logp = F.log_softmax(logits.float(), dim=1)
        p = logp.exp()
        neg_entropy = (p * logp).sum(dim=1)
        if self.prob_sum is None or self.neg_entropy_sum is None:
            self.prob_sum = p.contiguous()
            self.neg_entropy_sum = neg_entropy
        else:
            self.prob_sum.add_(p)
            self.neg_entropy_sum.add_(neg_entropy)
        self.count += 1

    def result(self) -> MCResult:
        """Final statistics as ordinary (not inference-mode) tensors.

        Inference tensors reject in-place updates and autograd outside inference mode;
        callers (map fusion, tests) should not have to know, and one clone of
        ``[N,K,H,W]`` is negligible next to the network.
        """
        if self.prob_sum is None or self.neg_entropy_sum is None:
            raise RuntimeError("no samples accumulated")
        with torch.inference_mode():
            probs = self.prob_sum.div_(self.count)
            if self.count == 1:
                # MI of one sample is exactly 0; skip the cancellation noise of H - H.
                uncertainty = torch.zeros_like(probs[:, 0])
            else:
                expected_entropy = self.neg_entropy_sum.div_(-self.count)
                uncertainty = mutual_information(probs, expected_entropy)
        return MCResult(probs.clone(), uncertainty.clone())


def mutual_information(mean_probs: torch.Tensor, expected_entropy: torch.Tensor) -> torch.Tensor:
    """``H[mean_probs] - expected_entropy`` over dim 1, clamped to ``[0, log K]``.

    The clamp only removes float round-off: MI is non-negative by Jensen's inequality
    and bounded by the entropy of the mean, itself at most ``log K``.
    """
    k = mean_probs.shape[1]
    p = mean_probs.float()
    entropy_of_mean: torch.Tensor = -torch.special.xlogy(p, p).sum(dim=1)
    return (entropy_of_mean - expected_entropy.float()).clamp_(0.0, math.log(k))


# --------------------------------------------------------------------------- plain path


@contextlib.contextmanager
def _dropout_only_train_mode(model: nn.Module) -> Iterator[None]:
    """Eval mode for everything (BN uses running stats) except dropout layers."""
    modes = [(m, m.training) for m in model.modules()]
    try:
        model.eval()
        for m in model.modules():
            if isinstance(m, nn.modules.dropout._DropoutNd):
                m.train()
        yield
    finally:
        for m, mode in modes:
            m.training = mode


def _has_active_dropout(model: nn.Module) -> bool:
    return any(isinstance(m, nn.modules.dropout._DropoutNd) and m.p > 0 for m in model.modules())


def _plain_predict(
    model: nn.Module,
    x: torch.Tensor,
    samples: int,
    bf16: bool,
    seed: int | None,
) -> MCResult:
    device = x.device
    acc = _Accumulator()
    stochastic = samples > 1 and _has_active_dropout(model)
    autocast = (
        torch.autocast(device.type, dtype=torch.bfloat16) if bf16 else contextlib.nullcontext()
    )
    fork_devices = [device] if device.type == "cuda" else []
    with (
        torch.random.fork_rng(devices=fork_devices, enabled=seed is not None),
        torch.inference_mode(),
        autocast,
    ):
        if seed is not None:
            torch.manual_seed(seed)
        if stochastic:
            with _dropout_only_train_mode(model):
                for _ in range(samples):
                    acc.add(model(x))
        else:
            modes = [(m, m.training) for m in model.modules()]
            try:
                model.eval()
                acc.add(model(x))
            finally:
                for m, mode in modes:
                    m.training = mode
    return acc.result()


# --------------------------------------------------------------------------- fast path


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


def _merge(branch: torch.Tensor, x: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    # Out of place: the first block's branch is cached and reused across samples.
    if mask is None:
        return torch.add(branch, x).relu_()
    return torch.addcmul(x, branch, mask).relu_()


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
    key = (_state_key(model), _model_device(model))
    with _plan_lock:
        cached = _plan_cache.get(model, {}).get(dtype)
        if cached is not None and cached[0] == key:
            return cached[1]
    with torch.no_grad():
        plan = _compile_plan(model, dtype)
    with _plan_lock:
        _plan_cache.setdefault(model, {})[dtype] = (key, plan)
    return plan


def _dropout_mask(
    n: int, channels: int, p: float, device: torch.device, generator: torch.Generator | None
) -> torch.Tensor:
    # Same shape, dtype and RNG calls as ATen's feature dropout (empty -> bernoulli_ ->
    # div_), so that seeded runs reproduce nn.Dropout2d's masks exactly.
    mask = torch.empty((n, channels, 1, 1), dtype=torch.float32, device=device)
    return mask.bernoulli_(1.0 - p, generator=generator).div_(1.0 - p)


def _fast_predict(
    model: ERFNet,
    x: torch.Tensor,
    samples: int,
    bf16: bool,
    generator: torch.Generator | None,
) -> MCResult:
    dtype = torch.bfloat16 if bf16 else torch.float32
    plan = _get_plan(model, dtype)
    out_hw = (int(x.shape[-2]), int(x.shape[-1]))
    n = int(x.shape[0])
    acc = _Accumulator()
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
        skip = h
        cached_branch = split.branch(skip)
        for _ in range(samples):
            mask = _dropout_mask(n, split.channels, split.p, x.device, generator).to(dtype)
            h = _merge(cached_branch, skip, mask)
            for step in plan.steps[first + 1 :]:
                h = _run_step(step, h, generator, stochastic=True)
            acc.add(plan.head(h)[..., : out_hw[0], : out_hw[1]])
    return acc.result()


def _run_step(
    step: _Step, h: torch.Tensor, generator: torch.Generator | None, stochastic: bool
) -> torch.Tensor:
    if isinstance(step, _NonBottleneck):
        branch = step.branch(h)
        if step.p == 0 or not stochastic:
            return branch.add_(h).relu_()
        mask = _dropout_mask(h.shape[0], step.channels, step.p, h.device, generator)
        # The branch is a fresh tensor here, so it can be overwritten in place.
        return branch.mul_(mask.to(branch.dtype)).add_(h).relu_()
    return step(h)


# --------------------------------------------------------------------------- public API


def mc_predict(
    model: nn.Module,
    images: ImageInput,
    samples: int,
    *,
    fast: bool = True,
    bf16: bool | None = None,
    generator: torch.Generator | None = None,
    seed: int | None = None,
) -> MCResult:
    """MC-dropout prediction of ``samples`` stochastic forward passes.

    Args:
        model: an :class:`ERFNet` (fast path) or any module mapping ``[N,3,H,W]`` to
            logits ``[N,K,H,W]`` (plain path). Its train/eval flags are respected only
            for dropout: batch norm always uses running statistics.
        images: float ``[N,3,H,W]`` / ``[3,H,W]`` in ``[0,1]``, a uint8 tensor of that
            shape, or uint8 numpy ``HxWx3`` / ``NxHxWx3`` RGB.
        samples: number of MC samples ``T >= 1``. ``T = 1`` runs the deterministic
            network (dropout off) and returns zero uncertainty.
        fast: use the fast inference plan (ERFNet only; other models fall back).
        bf16: bfloat16 compute; ``None`` enables it where the hardware runs bf16
            natively (see :func:`bf16_supported`), ``False`` is the fp32 reference.
        generator: RNG for the dropout masks (fast path); makes results repeatable.
        seed: seeds a fresh generator (fast path) or, for the plain path, the global
            RNG inside a forked RNG state; equal seeds give both paths equal masks.

    Returns:
        :class:`MCResult` with float32 ``probs [N,K,H,W]`` and ``uncertainty [N,H,W]``.
    """
    if samples < 1:
        raise ValueError(f"samples must be >= 1, got {samples}")
    if generator is not None and seed is not None:
        raise ValueError("pass either generator or seed, not both")
    device = _model_device(model)
    x = images_to_tensor(images, device)
    use_bf16 = bf16_supported(device) if bf16 is None else bf16
    if fast and isinstance(model, ERFNet):
        if seed is not None:
            generator = torch.Generator(device=device).manual_seed(seed)
        return _fast_predict(model, x, samples, use_bf16, generator)
    if generator is not None:
        # nn.Dropout cannot take a generator: derive a seed from it for the global RNG.
        seed = int(torch.randint(0, 2**62, (1,), generator=generator).item())
    return _plain_predict(model, x, samples, use_bf16, seed)


def predict_image(
    model: nn.Module,
    rgb: npt.NDArray[np.uint8],
    samples: int,
    *,
    fast: bool = True,
    bf16: bool | None = None,
    generator: torch.Generator | None = None,
    seed: int | None = None,
) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]:
    """Single uint8 ``HxWx3`` RGB image -> (probs ``[K,H,W]``, uncertainty ``[H,W]``)."""
    if rgb.ndim != 3:
        raise ValueError(f"expected one HxWx3 image, got shape {rgb.shape}")
    result = mc_predict(model, rgb, samples, fast=fast, bf16=bf16, generator=generator, seed=seed)
    probs: npt.NDArray[np.float32] = result.probs[0].cpu().numpy()
    uncertainty: npt.NDArray[np.float32] = result.uncertainty[0].cpu().numpy()
    return probs, uncertainty
