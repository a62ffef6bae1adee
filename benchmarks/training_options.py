"""Candidates for a faster training step that ``benchmarks/training_floor.py`` does not time
inside the step (issue 25): the optimizer's kernels, ``torch.compile`` and the loss computed on
the labelled pixels only. Each beside the service's current choice, in the same process.

    PYTHONPATH=. .venv/bin/python -m benchmarks.training_options [--no-compile]

* AdamW alone, one step over every parameter of the lite and the full ERFNet (random
  gradients): the per-tensor loop, ``foreach`` and ``fused`` (the service's), median of 40.
* Eq. 3 forward + backward on 8 x 7 x 160² logits with 1 % and 50 % of the pixels labelled:
  as the service computes it (cross entropy over every pixel, masked) against gathering the
  labelled pixels first; median of 30, and the largest difference of loss and gradient (the
  service's loss computes in float32).
* ``torch.compile`` of the lite net, fwd + loss + bwd + fused AdamW at 8 x 160²: the first
  step (the compile: about a minute with a cold inductor cache, seconds with a warm one) and
  the median of 25 after it, against eager.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import torch
import torch.nn.functional as F

from benchmarks.machine import print_machine
from service.learning.module import semi_supervised_loss
from service.perception.erfnet import build_model


def median_ms(fn: Callable[[], object], repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return 1e3 * statistics.median(times)


def optimizers() -> None:
    print("AdamW, one step over every parameter (median of 40):")
    for width in ("lite", "full"):
        row = []
        for name, kwargs in (
            ("per-tensor", {"foreach": False}),
            ("foreach", {"foreach": True}),
            ("fused", {"fused": True}),
        ):
            net = build_model(width)
            for p in net.parameters():
                p.grad = torch.randn_like(p)
            opt = torch.optim.AdamW(net.parameters(), lr=1e-3, weight_decay=1e-4, **kwargs)
            row.append(f"{name} {median_ms(opt.step, 40):.2f} ms")
        print(f"  {width:5s}: " + ", ".join(row))


def gathered_loss(logits: torch.Tensor, target: torch.Tensor, source: torch.Tensor) -> torch.Tensor:
    """Eq. 3 on the labelled pixels only (void 0), each source over its own pixels."""
    labelled = target != 0
    ce = F.cross_entropy(logits.movedim(1, -1)[labelled], target[labelled], reduction="none")
    src = source.view(-1, 1, 1).expand_as(target)[labelled]
    total = logits.new_zeros(())
    for flag in (0, 1):
        chosen = src == flag
        total = total + ce[chosen].sum() / chosen.sum().clamp(min=1)
    return total


def losses() -> None:
    print("Eq. 3 forward + backward, 8 x 7 x 160² logits (median of 30):")
    torch.manual_seed(0)
    source = torch.tensor([0] * 6 + [1] * 2)
    for share in (0.01, 0.5):
        target = torch.randint(1, 7, (8, 160, 160))
        target[torch.rand(8, 160, 160) > share] = 0

        def full(target: torch.Tensor = target) -> None:
            x = torch.randn(8, 7, 160, 160, requires_grad=True)
            semi_supervised_loss(x, target, source)[0].backward()  # type: ignore[no-untyped-call]

        def gathered(target: torch.Tensor = target) -> None:
            x = torch.randn(8, 7, 160, 160, requires_grad=True)
            gathered_loss(x, target, source).backward()  # type: ignore[no-untyped-call]

        x = torch.randn(8, 7, 160, 160, dtype=torch.float64, requires_grad=True)
        a = semi_supervised_loss(x, target, source)[0]
        (ga,) = torch.autograd.grad(a, x)
        b = gathered_loss(x, target, source)
        (gb,) = torch.autograd.grad(b, x)
        print(
            f"  {share:4.0%} labelled: every pixel {median_ms(full, 30):.2f} ms, gathered "
            f"{median_ms(gathered, 30):.2f} ms; |loss diff| {abs(float((a - b).detach())):.1e}, "
            f"|grad diff| {float((ga - gb).abs().max()):.1e}"
        )


def compiled() -> None:
    print("torch.compile of the lite net, 8 x 160², fwd + loss + bwd + fused AdamW:")
    torch.manual_seed(0)
    x = torch.rand(8, 3, 160, 160)
    target = torch.randint(0, 7, (8, 160, 160))
    target[torch.rand(8, 160, 160) > 0.01] = 0
    source = torch.tensor([0] * 6 + [1] * 2)
    for mode in ("eager", "compiled"):
        net = build_model("lite").train()
        model = net if mode == "eager" else torch.compile(net)
        opt = torch.optim.AdamW(net.parameters(), fused=True)

        def step(model: Callable[..., torch.Tensor] = model, opt: torch.optim.AdamW = opt) -> None:
            opt.zero_grad(set_to_none=True)
            semi_supervised_loss(model(x), target, source)[0].backward()  # type: ignore[no-untyped-call]
            opt.step()

        first = median_ms(step, 1)
        print(f"  {mode:8s}: first step {first / 1e3:.1f} s, then {median_ms(step, 25):.1f} ms")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--no-compile", action="store_true", help="skip torch.compile (~1 min)")
    args = parser.parse_args()
    print_machine()
    optimizers()
    losses()
    if not args.no_compile:
        compiled()


if __name__ == "__main__":
    main()
