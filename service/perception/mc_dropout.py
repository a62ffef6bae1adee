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
from collections.abc import Iterator

import numpy as np
import numpy.typing as npt
import torch
from torch import nn

from service.perception.erfnet import ERFNet
from service.perception.hardware import bf16_supported, model_device
from service.perception.mc_fast import fast_predict
from service.perception.mc_stats import Accumulator, MCResult, mutual_information

__all__ = [
    "MCResult",
    "bf16_supported",
    "images_to_tensor",
    "mc_predict",
    "mutual_information",
    "predict_image",
    "predict_images",
]

ImageInput = torch.Tensor | npt.NDArray[np.uint8]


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
    acc = Accumulator()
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
    device = model_device(model)
    x = images_to_tensor(images, device)
    use_bf16 = bf16_supported(device) if bf16 is None else bf16
    if fast and isinstance(model, ERFNet):
        if seed is not None:
            generator = torch.Generator(device=device).manual_seed(seed)
        return fast_predict(model, x, samples, use_bf16, generator)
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


def predict_images(
    model: nn.Module,
    rgbs: list[npt.NDArray[np.uint8]],
    samples: int,
    seeds: list[int],
    *,
    bf16: bool | None = None,
) -> list[tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]]:
    """Several same-sized uint8 RGB images in one batched MC-dropout call, image i seeded by
    ``seeds[i]``: each image gets the dropout masks :func:`predict_image` with that seed
    draws (the fast path's per-image generators), so batching does not change what is drawn."""
    if len(rgbs) != len(seeds):
        raise ValueError(f"{len(rgbs)} images but {len(seeds)} seeds")
    if not rgbs:
        return []
    if not isinstance(model, ERFNet) or len({im.shape for im in rgbs}) > 1:
        pairs = zip(rgbs, seeds, strict=True)
        return [predict_image(model, im, samples, bf16=bf16, seed=s) for im, s in pairs]
    device = model_device(model)
    x = images_to_tensor(np.stack(rgbs), device)
    use_bf16 = bf16_supported(device) if bf16 is None else bf16
    generators = [torch.Generator(device=device).manual_seed(s) for s in seeds]
    result = fast_predict(model, x, samples, use_bf16, generators)
    probs = result.probs.cpu().numpy()
    uncertainty = result.uncertainty.cpu().numpy()
    return [(probs[i], uncertainty[i]) for i in range(len(rgbs))]
