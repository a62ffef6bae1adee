"""Per-area model registry and checkpoint loading.

The service process keeps one model per area (environment id). Re-training produces a
new checkpoint; once it is promoted the registry swaps the reference under a lock, so a
request that already fetched the old :class:`LoadedModel` finishes with it while new
requests see the new one. Models are never mutated after being registered (MC
inference does not toggle their train/eval flags), which is what makes sharing one
instance between request threads safe.

Checkpoints are either Lightning checkpoints (``{"state_dict": {"net.<param>": ...},
"hyper_parameters": {"width": ..., "num_classes": ..., "dropout_p": ...}}``) or plain
ERFNet state dicts. A checkpoint that cannot be read or does not fit ERFNet raises
:class:`CheckpointError`; the caller keeps serving the previous model.
"""

from __future__ import annotations

import os
import pickle
import tempfile
import threading
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, cast, get_args

import torch
from torch import nn

from service.perception.erfnet import WIDTHS, ERFNet, Width, build_model

__all__ = [
    "CheckpointError",
    "LoadedModel",
    "ModelRegistry",
    "initial_model",
    "load_checkpoint",
    "save_checkpoint",
]

# The LightningModule stores the network as ``self.net``.
_LIGHTNING_PREFIX = "net."
# torch.compile wraps modules and prefixes their parameters with this.
_COMPILED_PREFIX = "_orig_mod."
_DEFAULT_DROPOUT_P = 0.5


class CheckpointError(RuntimeError):
    """A checkpoint could not be loaded; ``path`` names the offending file."""

    def __init__(self, path: str | os.PathLike[str], reason: str) -> None:
        self.path = Path(path)
        self.reason = reason
        super().__init__(f"cannot load checkpoint {self.path}: {reason}")


@dataclass(frozen=True)
class LoadedModel:
    """A served model and the version it came from (``None``: initial, never trained)."""

    version: int | None
    model: nn.Module


class ModelRegistry:
    """One model per environment id, replaced atomically when a version is promoted."""

    def __init__(self, default_factory: Callable[[str], nn.Module] | None = None) -> None:
        """``default_factory(env_id)`` builds the version-``None`` model on first use;
        without it, :meth:`get` of an unknown area raises ``KeyError``."""
        self._lock = threading.Lock()
        self._models: dict[str, LoadedModel] = {}
        self._default_factory = default_factory

    def get(self, env_id: str) -> LoadedModel:
        with self._lock:
            loaded = self._models.get(env_id)
            if loaded is None:
                if self._default_factory is None:
                    raise KeyError(f"no model registered for area {env_id!r}")
                # Built under the lock so that concurrent first requests share one model.
                loaded = LoadedModel(None, self._default_factory(env_id).eval())
                self._models[env_id] = loaded
            return loaded

    def set(self, env_id: str, version: int | None, model: nn.Module) -> LoadedModel:
        """Serve ``model`` for ``env_id`` from now on and return the new entry.

        The model is put in eval mode: ownership passes to the registry."""
        loaded = LoadedModel(version, model.eval())
        with self._lock:
            self._models[env_id] = loaded
        return loaded

    def load(self, env_id: str, version: int | None, path: str | os.PathLike[str]) -> LoadedModel:
        """Load a checkpoint and promote it. On :class:`CheckpointError` nothing changes."""
        model = load_checkpoint(path, map_location=self._device_of(env_id))
        return self.set(env_id, version, model)

    def remove(self, env_id: str) -> None:
        with self._lock:
            self._models.pop(env_id, None)

    def env_ids(self) -> list[str]:
        with self._lock:
            return sorted(self._models)

    def _device_of(self, env_id: str) -> torch.device:
        with self._lock:
            current = self._models.get(env_id)
        if current is not None:
            for p in current.model.parameters():
                return p.device
        return torch.device("cpu")


def initial_model(
    width: Width = "full",
    num_classes: int = 7,
    dropout_p: float = _DEFAULT_DROPOUT_P,
    seed: int = 0,
) -> ERFNet:
    """A freshly initialised ERFNet, identical for equal arguments (eval mode).

    The global RNG is forked, so seeding here does not disturb the caller's stream.
    """
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = build_model(width, num_classes, dropout_p)
    return model.eval()


def save_checkpoint(model: ERFNet, path: str | os.PathLike[str]) -> None:
    """Write ``model`` in the Lightning layout :func:`load_checkpoint` reads.

    Written to a temporary file and renamed, so a crash never leaves a half-written
    checkpoint under the final name.
    """
    target = Path(path)
    payload = {
        "state_dict": {
            _LIGHTNING_PREFIX + k: v.detach().cpu() for k, v in model.state_dict().items()
        },
        "hyper_parameters": {
            "width": model.width,
            "num_classes": model.num_classes,
            "dropout_p": model.dropout_p,
        },
    }
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=target.name + ".", suffix=".tmp", dir=target.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            torch.save(payload, fh)
        os.replace(tmp, target)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def load_checkpoint(
    path: str | os.PathLike[str],
    *,
    map_location: str | torch.device = "cpu",
    width: Width | None = None,
    num_classes: int | None = None,
    dropout_p: float | None = None,
    allow_pickle: bool = True,
) -> ERFNet:
    """Build an ERFNet from a Lightning checkpoint or a plain state dict (eval mode).

    Architecture arguments override the checkpoint's ``hyper_parameters``; where
    neither gives them, width and class count are inferred from tensor shapes and
    ``dropout_p`` defaults to 0.5. Tensors are read with ``weights_only=True`` first;
    checkpoints whose hyper-parameters hold arbitrary Python objects are unpickled in
    full only if ``allow_pickle`` (they are the service's own training output).

    Raises:
        CheckpointError: unreadable file, unexpected layout, mismatching or non-finite
            weights.
    """
    try:
        raw = _read(path, map_location, allow_pickle)
        state, hparams = _split(raw)
        width_ = width or _hparam_width(hparams) or _infer_width(state)
        classes = num_classes or _hparam_int(hparams, "num_classes") or _infer_classes(state)
        p = dropout_p if dropout_p is not None else _hparam_float(hparams, "dropout_p")
        model = build_model(width_, classes, _DEFAULT_DROPOUT_P if p is None else p)
        model.load_state_dict(state, strict=True)
    except CheckpointError:
        raise
    except Exception as exc:  # any failure means "keep the previous model"
        raise CheckpointError(path, f"{type(exc).__name__}: {exc}") from exc
    for name, tensor in model.state_dict().items():
        if tensor.is_floating_point() and not bool(torch.isfinite(tensor).all()):
            raise CheckpointError(path, f"non-finite values in {name}")
    return model.to(map_location).eval()


def _read(
    path: str | os.PathLike[str], map_location: str | torch.device, allow_pickle: bool
) -> Any:
    if not Path(path).is_file():
        raise CheckpointError(path, "no such file")
    try:
        return torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError:
        if not allow_pickle:
            raise
        return torch.load(path, map_location=map_location, weights_only=False)


def _split(raw: Any) -> tuple[dict[str, torch.Tensor], Mapping[str, Any]]:
    if not isinstance(raw, Mapping):
        raise ValueError(f"expected a dict, got {type(raw).__name__}")
    hparams: Mapping[str, Any] = {}
    if "state_dict" in raw:
        state = raw["state_dict"]
        hp = raw.get("hyper_parameters", {})
        if isinstance(hp, Mapping):
            hparams = hp
    else:
        state = raw
    if not isinstance(state, Mapping) or not all(
        isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in state.items()
    ):
        raise ValueError("state dict must map parameter names to tensors")
    tensors = cast(Mapping[str, torch.Tensor], state)
    if any(k.startswith(_LIGHTNING_PREFIX) for k in tensors):
        # Other LightningModule members (metrics, loss weights) are not the network.
        tensors = {
            k[len(_LIGHTNING_PREFIX) :]: v
            for k, v in tensors.items()
            if k.startswith(_LIGHTNING_PREFIX)
        }
    return {k.removeprefix(_COMPILED_PREFIX): v for k, v in tensors.items()}, hparams


def _hparam_width(hparams: Mapping[str, Any]) -> Width | None:
    value = hparams.get("width")
    if value is None:
        return None
    if value not in get_args(Width):
        raise ValueError(f"unknown width {value!r} in hyper_parameters")
    return cast(Width, value)


def _hparam_int(hparams: Mapping[str, Any], key: str) -> int | None:
    value = hparams.get(key)
    return None if value is None else int(value)


def _hparam_float(hparams: Mapping[str, Any], key: str) -> float | None:
    value = hparams.get(key)
    return None if value is None else float(value)


def _infer_width(state: Mapping[str, torch.Tensor]) -> Width:
    # encoder.0 is the first downsampler: its conv makes channels[0] - 3 feature maps.
    weight = state.get("encoder.0.conv.weight")
    if weight is None:
        raise ValueError("not an ERFNet state dict (no encoder.0.conv.weight)")
    first = int(weight.shape[0]) + 3
    for name, spec in WIDTHS.items():
        if spec.channels[0] == first:
            return cast(Width, name)
    raise ValueError(f"no ERFNet width with {first} first-stage channels")


def _infer_classes(state: Mapping[str, torch.Tensor]) -> int:
    weight = state.get("output_conv.weight")
    if weight is None:
        raise ValueError("not an ERFNet state dict (no output_conv.weight)")
    # ConvTranspose2d weights are [in, out, kh, kw].
    return int(weight.shape[1])
