"""Bayesian ERFNet, MC-dropout inference and the model registry."""

from __future__ import annotations

import math
import threading
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch import nn

from service.perception.erfnet import WIDTHS, ERFNet, build_model
from service.perception.mc_dropout import bf16_supported, mc_predict, predict_image
from service.perception.registry import (
    CheckpointError,
    LoadedModel,
    ModelRegistry,
    initial_model,
    load_checkpoint,
    save_checkpoint,
)

K = 7


def _randomise_bn(model: nn.Module, seed: int = 0) -> nn.Module:
    """Non-trivial BN statistics, so that BN folding in the fast path is exercised."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, nn.BatchNorm2d):
                assert m.running_mean is not None and m.running_var is not None
                m.running_mean.copy_(torch.rand(m.num_features, generator=g) * 0.4 - 0.2)
                m.running_var.copy_(torch.rand(m.num_features, generator=g) * 1.5 + 0.5)
                m.weight.copy_(torch.rand(m.num_features, generator=g) + 0.5)
                m.bias.copy_(torch.rand(m.num_features, generator=g) * 0.2 - 0.1)
    return model


@pytest.fixture
def tiny() -> ERFNet:
    model = initial_model("tiny", K, 0.5, seed=1)
    _randomise_bn(model)
    return model


def _images(n: int = 2, h: int = 24, w: int = 32, seed: int = 0) -> torch.Tensor:
    return torch.rand(n, 3, h, w, generator=torch.Generator().manual_seed(seed))


def _blob_batch(n: int, size: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Images of axis-aligned colour blocks; the label is the block's colour index."""
    rng = np.random.default_rng(seed)
    palette = np.array(
        [[1, 1, 1], [0, 0, 1], [0, 1, 1], [0, 1, 0], [1, 1, 0], [1, 0, 0]], np.float32
    )
    cells = 4
    ids = rng.integers(0, len(palette), size=(n, cells, cells))
    labels = np.kron(ids, np.ones((size // cells, size // cells), np.int64)) + 1
    images = palette[labels - 1].transpose(0, 3, 1, 2)
    images = np.clip(images + rng.normal(0, 0.05, images.shape), 0, 1).astype(np.float32)
    return torch.from_numpy(images), torch.from_numpy(labels)


def _fit(model: ERFNet, steps: int, size: int = 32) -> ERFNet:
    torch.manual_seed(0)
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    model.train()
    for step in range(steps):
        x, y = _blob_batch(4, size, seed=step)
        loss = F.cross_entropy(model(x), y)
        opt.zero_grad()
        loss.backward()
        opt.step()
    return model.eval()


# ----------------------------------------------------------------------------- network


def test_full_parameter_count_matches_paper() -> None:
    n = sum(p.numel() for p in build_model("full").parameters())
    assert abs(n - 2.06e6) / 2.06e6 < 0.02, n


def test_widths_are_ordered_by_size() -> None:
    sizes = {w: sum(p.numel() for p in build_model(w).parameters()) for w in WIDTHS}
    assert sizes["tiny"] < sizes["lite"] < sizes["full"]
    assert all(spec.description for spec in WIDTHS.values())


@pytest.mark.parametrize("width", ["full", "lite", "tiny"])
@pytest.mark.parametrize("hw", [(32, 48), (27, 35)])
def test_output_shape(width: str, hw: tuple[int, int]) -> None:
    model = build_model(width, num_classes=5, dropout_p=0.3).eval()  # type: ignore[arg-type]
    with torch.no_grad():
        out = model(torch.rand(2, 3, *hw))
    assert out.shape == (2, 5, *hw)
    assert torch.isfinite(out).all()


def test_channels_last_inside_computes_what_nchw_computes() -> None:
    """The network runs channels-last (weights and activations) for speed; its logits and
    every gradient equal those of the same network run in NCHW throughout, and the logits
    leave it contiguous NCHW whatever layout the input came in."""
    torch.manual_seed(0)
    net = build_model("tiny", 5, 0.0).train()
    assert all(p.is_contiguous(memory_format=torch.channels_last) for p in net.parameters()
               if p.dim() == 4)
    nchw = build_model("tiny", 5, 0.0).train()
    nchw.load_state_dict(net.state_dict())
    for p in nchw.parameters():
        p.data = p.data.contiguous()
    x = torch.rand(2, 3, 37, 45)

    logits = net(x.contiguous(memory_format=torch.channels_last))
    assert logits.shape == (2, 5, 37, 45) and logits.is_contiguous()
    # The same blocks on NCHW tensors (forward converts to channels-last; bypass it).
    reference = nchw.head(nchw.decoder(nchw.encoder(ERFNet.pad_input(x))), (37, 45))
    assert not reference.is_contiguous(memory_format=torch.channels_last)
    torch.testing.assert_close(logits, reference, rtol=1e-4, atol=1e-4)  # summation order
    logits.square().mean().backward()
    reference.square().mean().backward()
    for (name, a), b in zip(net.named_parameters(), nchw.parameters(), strict=True):
        assert a.grad is not None and b.grad is not None
        torch.testing.assert_close(a.grad, b.grad, rtol=1e-3, atol=1e-5, msg=name)


def test_every_non_bottleneck_block_ends_in_dropout() -> None:
    model = build_model("full", dropout_p=0.5)
    dropouts = [m for m in model.modules() if isinstance(m, nn.Dropout2d)]
    assert len(dropouts) == 5 + 8 + 2 + 2
    assert all(d.p == 0.5 for d in dropouts)


def test_invalid_arguments() -> None:
    with pytest.raises(ValueError):
        build_model("huge")  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        build_model("tiny", dropout_p=1.0)


# ----------------------------------------------------------------------------- MC dropout


@pytest.mark.parametrize("fast", [True, False])
def test_mc_outputs_are_distributions(tiny: ERFNet, fast: bool) -> None:
    res = mc_predict(tiny, _images(), 6, fast=fast, bf16=False, seed=0)
    assert res.probs.shape == (2, K, 24, 32) and res.probs.dtype == torch.float32
    assert res.uncertainty.shape == (2, 24, 32) and res.uncertainty.dtype == torch.float32
    assert (res.probs >= 0).all()
    torch.testing.assert_close(res.probs.sum(1), torch.ones(2, 24, 32))
    assert (res.uncertainty >= 0).all() and (res.uncertainty <= math.log(K) + 1e-6).all()
    assert res.uncertainty.max() > 0  # p = 0.5 dropout does disagree somewhere


def test_uncertainty_is_zero_without_dropout_or_with_one_sample() -> None:
    no_dropout = initial_model("tiny", K, 0.0, seed=2)
    for fast in (True, False):
        assert mc_predict(no_dropout, _images(), 5, fast=fast, bf16=False).uncertainty.eq(0).all()
    model = initial_model("tiny", K, 0.5, seed=2)
    one = mc_predict(model, _images(), 1, bf16=False)
    assert one.uncertainty.eq(0).all()
    # A single sample is the deterministic network: dropout off, so equal to eval().
    with torch.no_grad():
        expected = torch.softmax(model.eval()(_images()), 1)
    torch.testing.assert_close(one.probs, expected, atol=1e-5, rtol=1e-4)


def test_fast_path_equals_plain_path_with_same_masks(tiny: ERFNet) -> None:
    x = _images(2, 27, 35)  # odd size: exercises padding and cropping as well
    plain = mc_predict(tiny, x, 5, fast=False, bf16=False, seed=123)
    fast = mc_predict(tiny, x, 5, fast=True, bf16=False, seed=123)
    torch.testing.assert_close(fast.probs, plain.probs, atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(fast.uncertainty, plain.uncertainty, atol=1e-5, rtol=1e-4)


def test_fast_path_in_sample_chunks_equals_plain_path(
    tiny: ERFNet, monkeypatch: pytest.MonkeyPatch
) -> None:
    # Samples run batched, in chunks when a batch would be large: 1, 2 or 3 samples per call
    # (3 of 7: a short last chunk) all draw the plain path's masks.
    import service.perception.mc_fast as mc_fast

    x = _images(2, 27, 35)
    plain = mc_predict(tiny, x, 7, fast=False, bf16=False, seed=5)
    for per_call in (1, 2, 3):
        cells = 2 * 4 * 5  # images x cells at the first dropout (1/8 of 27 x 35, padded)
        monkeypatch.setattr(mc_fast, "_SAMPLE_PIXELS", per_call * cells)
        fast = mc_predict(tiny, x, 7, fast=True, bf16=False, seed=5)
        torch.testing.assert_close(fast.probs, plain.probs, atol=1e-5, rtol=1e-4)
        torch.testing.assert_close(fast.uncertainty, plain.uncertainty, atol=1e-5, rtol=1e-4)


def test_small_frames_batch_all_samples_and_400_squared_two_a_call() -> None:
    # One thread once looped sample by sample whatever the frame: 2.3x the batched floor for a
    # 64² frame, 1.4x at 200². Small frames now run all samples in one call, a 400² frame
    # (100² cells at the first dropout) two at a time (the quiet sweep's best on 1 and 2
    # threads: 0.78-0.80x the batch-8 floor).
    from service.perception.mc_fast import samples_per_call

    assert samples_per_call(8, 16 * 16) == 8
    assert samples_per_call(8, 50 * 50) == 8
    assert samples_per_call(8, 100 * 100) == 2  # the best per call at 400² (1 and 2 threads)
    assert samples_per_call(8, 4 * 100 * 100) == 1  # bounded memory for 4 frames


def test_samples_merge_channels_last_without_copying_per_sample() -> None:
    # The first dropout block's output for c samples of n images, sample-major: equal to the
    # repeat-based formula, and channels-last (repeat returned NCHW, so the layers after the
    # split converted formats on every call).
    from service.perception.mc_fast import merge_samples

    gen = torch.Generator().manual_seed(0)
    n, c, channels = 2, 3, 5
    skip = torch.randn(n, channels, 6, 7, generator=gen).contiguous(
        memory_format=torch.channels_last
    )
    branch = torch.randn(n, channels, 6, 7, generator=gen).contiguous(
        memory_format=torch.channels_last
    )
    mask = (torch.rand(c * n, channels, 1, 1, generator=gen) > 0.5).float() * 2.0
    merged = merge_samples(branch, skip, mask)
    expected = torch.relu(skip.repeat(c, 1, 1, 1) + branch.repeat(c, 1, 1, 1) * mask)
    torch.testing.assert_close(merged, expected, rtol=0, atol=0)
    assert merged.is_contiguous(memory_format=torch.channels_last)


def test_seeded_runs_repeat_and_seeds_differ(tiny: ERFNet) -> None:
    x = _images()
    a = mc_predict(tiny, x, 4, bf16=False, seed=7)
    b = mc_predict(tiny, x, 4, bf16=False, generator=torch.Generator().manual_seed(7))
    c = mc_predict(tiny, x, 4, bf16=False, seed=8)
    assert torch.equal(a.probs, b.probs) and torch.equal(a.uncertainty, b.uncertainty)
    assert not torch.equal(a.uncertainty, c.uncertainty)
    with pytest.raises(ValueError):
        mc_predict(tiny, x, 4, seed=1, generator=torch.Generator())
    with pytest.raises(ValueError):
        mc_predict(tiny, x, 0)


def test_model_flags_untouched(tiny: ERFNet) -> None:
    tiny.train()
    for fast in (True, False):
        mc_predict(tiny, _images(), 3, fast=fast, bf16=False, seed=0)
        assert all(m.training for m in tiny.modules())
    tiny.eval()
    mc_predict(tiny, _images(), 3, fast=False, bf16=False, seed=0)
    assert not any(m.training for m in tiny.modules())


def test_fast_path_sees_weight_updates(tiny: ERFNet) -> None:
    x = _images()
    before = mc_predict(tiny, x, 3, bf16=False, seed=0)
    with torch.no_grad():
        tiny.output_conv.bias.add_(torch.arange(K, dtype=torch.float32))
    after = mc_predict(tiny, x, 3, bf16=False, seed=0)
    plain = mc_predict(tiny, x, 3, fast=False, bf16=False, seed=0)
    assert not torch.allclose(before.probs, after.probs)
    torch.testing.assert_close(after.probs, plain.probs, atol=1e-5, rtol=1e-4)


def test_numpy_and_uint8_inputs(tiny: ERFNet) -> None:
    rgb = np.random.default_rng(0).integers(0, 256, (20, 28, 3), dtype=np.uint8)
    probs, unc = predict_image(tiny, rgb, 4, bf16=False, seed=3)
    assert probs.shape == (K, 20, 28) and unc.shape == (20, 28)
    assert probs.dtype == np.float32 and unc.dtype == np.float32
    as_tensor = torch.from_numpy(rgb).permute(2, 0, 1).float()[None] / 255.0
    ref = mc_predict(tiny, as_tensor, 4, bf16=False, seed=3)
    np.testing.assert_allclose(probs, ref.probs[0].numpy(), atol=1e-6)
    uint8_tensor = mc_predict(tiny, torch.from_numpy(rgb).permute(2, 0, 1), 4, bf16=False, seed=3)
    torch.testing.assert_close(uint8_tensor.probs, ref.probs)
    with pytest.raises(TypeError):
        predict_image(tiny, rgb.astype(np.float32), 2)  # type: ignore[arg-type]


def test_non_erfnet_models_use_the_plain_path() -> None:
    model = nn.Sequential(nn.Conv2d(3, 8, 3, padding=1), nn.Dropout2d(0.5), nn.Conv2d(8, K, 1))
    res = mc_predict(model, _images(), 4, seed=0, bf16=False)
    torch.testing.assert_close(res.probs.sum(1), torch.ones(2, 24, 32))
    assert res.uncertainty.max() > 0


@pytest.mark.skipif(not bf16_supported("cpu"), reason="no native bf16 on this CPU")
def test_bf16_close_to_fp32_on_a_confident_model() -> None:
    model = _fit(initial_model("tiny", K, 0.2, seed=0), steps=40)
    x, _ = _blob_batch(2, 32, seed=999)
    ref = mc_predict(model, x, 4, bf16=False, seed=5)
    low = mc_predict(model, x, 4, bf16=True, seed=5)
    agreement = (ref.probs.argmax(1) == low.probs.argmax(1)).float().mean().item()
    assert agreement >= 0.97, agreement
    assert (low.probs - ref.probs).abs().mean() < 0.02
    assert (low.uncertainty - ref.uncertainty).abs().mean() < 0.02


# ----------------------------------------------------------------------------- registry


def test_initial_model_is_deterministic_and_keeps_global_rng() -> None:
    torch.manual_seed(42)
    expected_next = torch.rand(1)
    torch.manual_seed(42)
    a = initial_model("tiny", K, 0.5, seed=0)
    assert torch.equal(torch.rand(1), expected_next)
    b = initial_model("tiny", K, 0.5, seed=0)
    c = initial_model("tiny", K, 0.5, seed=1)
    sa, sb, sc = a.state_dict(), b.state_dict(), c.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert not all(torch.equal(sa[k], sc[k]) for k in sa)
    assert not a.training


def test_registry_get_set_swap() -> None:
    registry = ModelRegistry()
    with pytest.raises(KeyError):
        registry.get("area-1")
    first = initial_model("tiny", seed=0)
    registry.set("area-1", 1, first)
    held = registry.get("area-1")
    assert held == LoadedModel(1, first)
    second = initial_model("tiny", seed=1)
    registry.set("area-1", 2, second)
    assert registry.get("area-1").version == 2 and registry.get("area-1").model is second
    assert held.model is first  # an in-flight request keeps the model it fetched
    assert registry.env_ids() == ["area-1"]
    registry.remove("area-1")
    assert registry.env_ids() == []


def test_registry_default_factory_builds_once_under_concurrency() -> None:
    calls: list[str] = []

    def factory(env_id: str) -> nn.Module:
        calls.append(env_id)
        return initial_model("tiny", seed=0)

    registry = ModelRegistry(factory)
    got: list[LoadedModel] = []
    threads = [threading.Thread(target=lambda: got.append(registry.get("a"))) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert calls == ["a"]
    assert all(g is got[0] for g in got) and got[0].version is None


def test_checkpoint_round_trip(tmp_path: Path, tiny: ERFNet) -> None:
    path = tmp_path / "ckpt" / "v3.ckpt"
    save_checkpoint(tiny, path)
    loaded = load_checkpoint(path)
    assert isinstance(loaded, ERFNet) and loaded.width == "tiny" and not loaded.training
    x = _images()
    torch.testing.assert_close(
        mc_predict(loaded, x, 3, bf16=False, seed=0).probs,
        mc_predict(tiny, x, 3, bf16=False, seed=0).probs,
    )
    registry = ModelRegistry()
    entry = registry.load("area", 3, path)
    assert entry.version == 3 and registry.get("area") is entry


def test_lightning_layout_with_extra_members(tmp_path: Path) -> None:
    model = initial_model("lite", 5, 0.3, seed=4)
    state = {f"net.{k}": v for k, v in model.state_dict().items()}
    state["criterion.weight"] = torch.ones(5)  # a LightningModule member, not the net
    path = tmp_path / "lightning.ckpt"
    torch.save(
        {
            "state_dict": state,
            "hyper_parameters": {"width": "lite", "num_classes": 5, "dropout_p": 0.3, "lr": 1e-3},
            "epoch": 3,
            "pytorch-lightning_version": "2.4.0",
        },
        path,
    )
    loaded = load_checkpoint(path)
    assert (loaded.width, loaded.num_classes, loaded.dropout_p) == ("lite", 5, 0.3)
    assert all(torch.equal(loaded.state_dict()[k], v) for k, v in model.state_dict().items())


def test_plain_state_dict_infers_architecture(tmp_path: Path) -> None:
    model = initial_model("tiny", 4, 0.5, seed=0)
    path = tmp_path / "plain.pt"
    torch.save(model.state_dict(), path)
    loaded = load_checkpoint(path, dropout_p=0.25)
    assert (loaded.width, loaded.num_classes, loaded.dropout_p) == ("tiny", 4, 0.25)


def test_corrupted_checkpoints_raise_and_keep_the_previous_model(
    tmp_path: Path, tiny: ERFNet
) -> None:
    good = tmp_path / "good.ckpt"
    save_checkpoint(tiny, good)
    truncated = tmp_path / "truncated.ckpt"
    truncated.write_bytes(good.read_bytes()[:200])
    garbage = tmp_path / "garbage.ckpt"
    garbage.write_bytes(b"not a checkpoint at all")
    wrong_arch = tmp_path / "wrong.ckpt"
    torch.save(
        {"state_dict": dict(tiny.state_dict()), "hyper_parameters": {"width": "lite"}},
        wrong_arch,
    )
    nan = tmp_path / "nan.ckpt"
    broken = initial_model("tiny", seed=0)
    with torch.no_grad():
        broken.output_conv.weight.fill_(float("nan"))
    save_checkpoint(broken, nan)

    registry = ModelRegistry()
    registry.set("area", 1, tiny)
    for bad in (truncated, garbage, wrong_arch, nan, tmp_path / "missing.ckpt"):
        with pytest.raises(CheckpointError) as info:
            registry.load("area", 2, bad)
        assert str(bad) in str(info.value) and info.value.path == bad
        assert registry.get("area") == LoadedModel(1, tiny)
