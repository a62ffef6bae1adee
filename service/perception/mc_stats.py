"""MC-dropout statistics: the running mean of softmax and entropy, and mutual information."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F

__all__ = ["Accumulator", "MCResult", "mutual_information"]


@dataclass(frozen=True)
class MCResult:
    """MC-dropout prediction.

    probs: ``[N, K, H, W]`` float32, mean softmax over the samples.
    uncertainty: ``[N, H, W]`` float32, mutual information in nats.
    """

    probs: torch.Tensor
    uncertainty: torch.Tensor


class Accumulator:
    """Running sums of probabilities and entropies, fp32, updated in place."""

    def __init__(self) -> None:
        self.prob_sum: torch.Tensor | None = None
        self.neg_entropy_sum: torch.Tensor | None = None
        self.count = 0

    def add(self, logits: torch.Tensor) -> None:
        # NCHW first: log_softmax over dim 1 of channels-last logits (the fast path's head) is
        # ~1.6x slower than the copy plus the NCHW kernel; logp is then reused in place.
        logp = F.log_softmax(logits.float().contiguous(), dim=1)
        p = logp.exp()
        neg_entropy = logp.mul_(p).sum(dim=1)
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
