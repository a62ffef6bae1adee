"""Training data: labelled images, dihedral augmentation and the human/pseudo batch mix.

An image's ``mask`` holds class ids with void (0) wherever it is unlabelled: a sparse human
label has α labelled pixels, a pseudo label α map-rendered ones, a dense label all of them.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Literal

import cv2
import lightning as L
import numpy as np
import numpy.typing as npt
import torch
from torch.utils.data import DataLoader, Dataset, Sampler

from service.learning.module import HUMAN, PSEUDO

__all__ = [
    "LabelledImage",
    "MixedBatchSampler",
    "SegmentationDataModule",
    "SegmentationDataset",
    "check_same_size",
    "dihedral",
    "pseudo_share",
    "resize_labelled",
]

Source = Literal["human", "pseudo"]
EpochMode = Literal["human", "longer"]
Sample = dict[str, torch.Tensor]


@dataclass(frozen=True, eq=False)
class LabelledImage:
    """One training/evaluation image: ``rgb`` uint8 HxWx3, ``mask`` uint8 HxW (void = 0)."""

    rgb: npt.NDArray[np.uint8]
    mask: npt.NDArray[np.uint8]
    source: Source = "human"

    def __post_init__(self) -> None:
        if self.rgb.ndim != 3 or self.rgb.shape[2] != 3 or self.rgb.dtype != np.uint8:
            raise ValueError(
                f"rgb has shape {self.rgb.shape} and dtype {self.rgb.dtype}; expected HxWx3 uint8"
            )
        if self.mask.shape != self.rgb.shape[:2] or self.mask.dtype != np.uint8:
            raise ValueError(
                f"mask has shape {self.mask.shape} and dtype {self.mask.dtype}; "
                f"expected {self.rgb.shape[:2]} uint8"
            )
        if self.source not in ("human", "pseudo"):
            raise ValueError(f"source has value {self.source!r}; expected 'human' or 'pseudo'")

    @property
    def size(self) -> tuple[int, int]:
        return int(self.mask.shape[0]), int(self.mask.shape[1])


def resize_labelled(image: LabelledImage, width_px: int) -> LabelledImage:
    """``image`` scaled to ``width_px`` wide (aspect kept): RGB by area averaging when shrinking
    (bilinear when enlarging), labels by nearest neighbour, as the reference resizes its inputs
    (344 px wide). A sparse label keeps the labelled pixels nearest sampling picks."""
    h, w = image.size
    if width_px < 1:
        raise ValueError(f"width_px has value {width_px}; must be >= 1")
    if w == width_px:
        return image
    height = max(1, round(h * width_px / w))
    interp = cv2.INTER_AREA if width_px < w else cv2.INTER_LINEAR
    rgb = np.asarray(cv2.resize(image.rgb, (width_px, height), interpolation=interp), np.uint8)
    mask = cv2.resize(image.mask, (width_px, height), interpolation=cv2.INTER_NEAREST)
    return LabelledImage(rgb=rgb, mask=np.asarray(mask, np.uint8), source=image.source)


def dihedral(array: npt.NDArray[np.uint8], rotations: int, flip: bool) -> npt.NDArray[np.uint8]:
    """One of the 8 symmetries of the square on the first two axes (nadir images have no up)."""
    out = np.rot90(array, rotations, axes=(0, 1))
    if flip:
        out = out[:, ::-1]
    return np.ascontiguousarray(out)


def check_same_size(images: Sequence[LabelledImage], split: str) -> None:
    """Batches are stacked, so every image of a split must have the same size."""
    sizes = sorted({image.size for image in images})
    if len(sizes) > 1:
        raise ValueError(
            f"{split} images have different sizes {sizes}; images of one split are batched "
            "together and must share one size (evaluate differently sized images separately)"
        )


class SegmentationDataset(Dataset[Sample]):
    """Images as tensors; with ``augment`` a random flip/90° rotation per draw (torch RNG)."""

    def __init__(self, images: Sequence[LabelledImage], *, augment: bool = False) -> None:
        self.images = list(images)
        self.augment = augment

    def __len__(self) -> int:
        return len(self.images)

    def __getitem__(self, index: int) -> Sample:
        image = self.images[index]
        rgb, mask = image.rgb, image.mask
        if self.augment:
            # torch's RNG, so Lightning's seed_everything(workers=True) seeds it in workers too.
            rotations, flip = divmod(int(torch.randint(8, ()).item()), 2)
            rgb, mask = dihedral(rgb, rotations, bool(flip)), dihedral(mask, rotations, bool(flip))
        return {
            "image": torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1).float() / 255.0,
            "mask": torch.from_numpy(np.ascontiguousarray(mask)).long(),
            "source": torch.tensor(HUMAN if image.source == "human" else PSEUDO),
        }


def pseudo_share(batch_size: int) -> int:
    """Pseudo images per mixed batch: 2 of 8 (the paper), scaled; at least one of each source."""
    if batch_size < 2:
        raise ValueError(f"a mixed batch needs batch_size >= 2, got {batch_size}")
    return min(batch_size - 1, max(1, round(batch_size / 4)))


class MixedBatchSampler(Sampler[list[int]]):
    """Batches of ``batch_size - n_pseudo`` human and ``n_pseudo`` pseudo indices.

    One epoch shows every human image once (reshuffled each epoch); pseudo images are drawn
    without replacement from a running permutation that is reshuffled when exhausted, so over
    epochs all of them are seen evenly. The last batch may hold fewer human images. With
    ``epoch="longer"`` (the authors' reference) an epoch runs over the longer of the two
    sources instead, both drawn from running permutations, every batch full. With only
    one source present it is plain shuffled batching. Under data parallelism each rank takes
    every ``num_replicas``-th batch of the same (seeded) sequence, truncated to equal length.
    """

    def __init__(
        self,
        sources: Sequence[int],
        batch_size: int,
        *,
        n_pseudo: int | None = None,
        seed: int = 0,
        num_replicas: int = 1,
        rank: int = 0,
        epoch: EpochMode = "human",
    ) -> None:
        if epoch not in ("human", "longer"):
            raise ValueError(f"epoch has value {epoch!r}; expected 'human' or 'longer'")
        if batch_size < 1:
            raise ValueError(f"batch_size has value {batch_size}; must be >= 1")
        if not 0 <= rank < num_replicas:
            raise ValueError(f"rank {rank} is outside [0, {num_replicas})")
        flags = np.asarray(sources)
        self.human = np.flatnonzero(flags == HUMAN)
        self.pseudo = np.flatnonzero(flags == PSEUDO)
        if self.human.size + self.pseudo.size != flags.size:
            raise ValueError("sources must be HUMAN (0) or PSEUDO (1)")
        self.batch_size = batch_size
        self.mixed = self.human.size > 0 and self.pseudo.size > 0 and batch_size >= 2
        self.n_pseudo = 0
        if self.mixed:
            self.n_pseudo = n_pseudo if n_pseudo is not None else pseudo_share(batch_size)
        if self.mixed and not 0 < self.n_pseudo < batch_size:
            raise ValueError(f"n_pseudo has value {n_pseudo}; must lie in [1, {batch_size})")
        self.n_human = batch_size - self.n_pseudo
        self.num_replicas, self.rank = num_replicas, rank
        self.epoch = epoch
        self.generator = torch.Generator().manual_seed(seed)
        self._pseudo_queue: list[int] = []
        self._human_queue: list[int] = []

    def _total_batches(self) -> int:
        if self.mixed and self.epoch == "longer":
            return max(
                math.ceil(self.human.size / self.n_human),
                math.ceil(self.pseudo.size / self.n_pseudo),
            )
        n = self.human.size if self.mixed else self.human.size + self.pseudo.size
        return math.ceil(n / (self.n_human if self.mixed else self.batch_size))

    def __len__(self) -> int:
        return max(1, self._total_batches() // self.num_replicas) if self._total_batches() else 0

    def _permutation(self, indices: npt.NDArray[np.intp]) -> list[int]:
        order = torch.randperm(indices.size, generator=self.generator).numpy()
        return [int(i) for i in indices[order]]

    def _next_from(self, queue: list[int], indices: npt.NDArray[np.intp], count: int) -> list[int]:
        out: list[int] = []
        while len(out) < count:
            if not queue:
                queue.extend(self._permutation(indices))
            take = min(count - len(out), len(queue))
            out += queue[:take]
            del queue[:take]
        return out

    def _next_pseudo(self, count: int) -> list[int]:
        return self._next_from(self._pseudo_queue, self.pseudo, count)

    def __iter__(self) -> Iterator[list[int]]:
        if self.mixed and self.epoch == "longer":
            batches = [
                self._next_from(self._human_queue, self.human, self.n_human)
                + self._next_pseudo(self.n_pseudo)
                for _ in range(self._total_batches())
            ]
        elif self.mixed:
            human = self._permutation(self.human)
            batches = [
                human[i : i + self.n_human] + self._next_pseudo(self.n_pseudo)
                for i in range(0, len(human), self.n_human)
            ]
        else:
            everything = self._permutation(np.concatenate((self.human, self.pseudo)))
            batches = [
                everything[i : i + self.batch_size]
                for i in range(0, len(everything), self.batch_size)
            ]
        if self.num_replicas > 1 and batches:
            per_rank = len(self)
            padded = batches * math.ceil(per_rank * self.num_replicas / len(batches))
            batches = padded[self.rank :: self.num_replicas][:per_rank]
        yield from batches


class SegmentationDataModule(L.LightningDataModule):
    """Train/val/test lists of :class:`LabelledImage`; mixed human/pseudo training batches."""

    def __init__(
        self,
        train: Sequence[LabelledImage],
        val: Sequence[LabelledImage] = (),
        test: Sequence[LabelledImage] = (),
        *,
        batch_size: int = 8,
        num_workers: int = 0,
        n_pseudo: int | None = None,
        seed: int = 0,
        epoch: EpochMode = "human",
    ) -> None:
        super().__init__()
        for split, images in (("train", train), ("val", val), ("test", test)):
            check_same_size(images, split)
        if not train:
            raise ValueError("no training images")
        self.train_images, self.val_images, self.test_images = list(train), list(val), list(test)
        self.batch_size = batch_size
        self.num_workers = num_workers
        self.n_pseudo = n_pseudo
        self.seed = seed
        self.epoch: EpochMode = epoch

    def train_dataloader(self) -> DataLoader[Sample]:
        trainer = self.trainer
        sampler = MixedBatchSampler(
            [HUMAN if image.source == "human" else PSEUDO for image in self.train_images],
            self.batch_size,
            n_pseudo=self.n_pseudo,
            seed=self.seed,
            num_replicas=trainer.world_size if trainer is not None else 1,
            rank=trainer.global_rank if trainer is not None else 0,
            epoch=self.epoch,
        )
        return DataLoader(
            SegmentationDataset(self.train_images, augment=True),
            batch_sampler=sampler,
            num_workers=self.num_workers,
            persistent_workers=self.num_workers > 0,
        )

    def _eval_loader(self, images: list[LabelledImage]) -> DataLoader[Sample]:
        return DataLoader(
            SegmentationDataset(images),
            batch_size=self.batch_size,
            shuffle=False,
            num_workers=self.num_workers,
            persistent_workers=self.num_workers > 0,
        )

    def val_dataloader(self) -> DataLoader[Sample]:
        return self._eval_loader(self.val_images)

    def test_dataloader(self) -> DataLoader[Sample]:
        return self._eval_loader(self.test_images)
