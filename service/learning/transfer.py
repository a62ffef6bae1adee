"""An area's model from a network pretrained on another taxonomy, as the paper starts from
Cityscapes for Potsdam: every weight but the classifier head (ERFNet's ``output_conv``) is
kept; the head's row of an area class is copied from the dataset class that maps to it
(``classes.yaml``, service.learning.datasets) and freshly initialised where none does."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import torch

from service.learning.datasets import ClassTable, DatasetError
from service.perception.erfnet import ERFNet

__all__ = ["HEAD", "HeadTransfer", "map_classes", "transfer_head"]

HEAD = "output_conv."


@dataclass(frozen=True)
class HeadTransfer:
    """What the area's head took from the dataset's, by class name."""

    rows: dict[int, int]  # area class id -> dataset class id
    mapped: dict[str, str]  # area class -> dataset class
    reinitialised: list[str]  # area classes with a fresh head row (void aside)
    unused: list[str]  # dataset classes no area class takes

    def as_json(self) -> dict[str, Any]:
        return {"mapped": self.mapped, "reinitialised": self.reinitialised, "unused": self.unused}


def map_classes(
    table: ClassTable, area_classes: Sequence[dict[str, Any]], void_id: int
) -> HeadTransfer:
    """Which dataset class each area class's head row comes from: the one whose ``area``
    names it (case aside), else none. DatasetError for a name the area lacks (given in the
    table) or two dataset classes naming one area class."""
    by_name = {str(c["name"]).lower(): c for c in area_classes if int(c["id"]) != void_id}
    rows: dict[int, int] = {}
    mapped: dict[str, str] = {}
    for dataset_class in table.classes:
        if dataset_class.area is None:
            continue
        area = by_name.get(dataset_class.area.lower())
        if area is None:
            if dataset_class.explicit:
                raise DatasetError(
                    f"{table.source}: class {dataset_class.name!r} names area class "
                    f"{dataset_class.area!r}, which the area does not have (its classes: "
                    f"{sorted(str(c['name']) for c in by_name.values())})"
                )
            continue  # matched by name only where the area has that name
        area_id = int(area["id"])
        if area_id in rows:
            first = next(c.name for c in table.classes if c.id == rows[area_id])
            raise DatasetError(
                f"{table.source}: classes {first!r} and {dataset_class.name!r} both map to "
                f"area class {area['name']!r}; one head row takes one class"
            )
        rows[area_id] = dataset_class.id
        mapped[str(area["name"])] = dataset_class.name
    taken = set(rows.values())
    return HeadTransfer(
        rows=rows,
        mapped=mapped,
        reinitialised=[str(c["name"]) for c in by_name.values() if int(c["id"]) not in rows],
        unused=[c.name for c in table.classes if c.id not in taken],
    )


@torch.no_grad()
def transfer_head(source: ERFNet, target: ERFNet, rows: dict[int, int]) -> None:
    """Load ``source``'s weights into ``target`` (same width, any class counts) but for the
    head, whose rows ``rows`` (target class -> source class) are copied; ``target``'s other
    head rows keep their initialisation."""
    if source.width != target.width:
        raise ValueError(f"widths differ: {source.width!r} vs {target.width!r}")
    state = target.state_dict()
    for name, tensor in source.state_dict().items():
        if not name.startswith(HEAD):
            state[name] = tensor.detach().clone()
    weight, bias = state[HEAD + "weight"], state[HEAD + "bias"]  # [in, classes, k, k], [classes]
    source_weight, source_bias = source.output_conv.weight, source.output_conv.bias
    assert source_bias is not None
    for to, frm in rows.items():
        weight[:, to] = source_weight[:, frm]
        bias[to] = source_bias[frm]
    target.load_state_dict(state)
