"""A pretraining dataset with a taxonomy of its own (classes.yaml beside the images), as the
paper pretrains on Cityscapes for Potsdam: the table's checks, which area class takes which
dataset class, the head transfer (every other weight kept), and a pretraining run on such a
dataset giving the area's model with a re-initialised head and saying so."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from service.core.images import encode_png
from service.core.models import Environment
from service.core.schemas import POTSDAM_CLASSES
from service.core.settings import Settings
from service.jobs.pretraining import pretrained_checkpoint
from service.learning.datasets import DatasetError, read_class_table
from service.learning.transfer import HEAD, map_classes, transfer_head
from service.perception.registry import initial_model, load_checkpoint
from service.profiles import load_profile

STREET = """\
void: 255
classes:
  - {id: 0, name: road, area: impervious surfaces}
  - {id: 1, name: Building}
  - {id: 2, name: vegetation, area: tree}
  - {id: 3, name: sky}
  - {id: 4, name: car, area: null}
"""


def table_at(folder: Path, text: str, name: str = "classes.yaml") -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / name).write_text(text)
    return folder


def test_a_table_maps_by_its_area_names_then_by_name(tmp_path: Path) -> None:
    table = read_class_table(table_at(tmp_path, STREET))
    assert table is not None
    assert table.label_ids == {0, 1, 2, 3, 4, 255} and table.num_classes == 256
    assert table.void_id == 255
    transfer = map_classes(table, POTSDAM_CLASSES, void_id=0)
    # Explicit names first; "Building" by its own name (case aside); "sky" matches nothing;
    # "car" is explicitly no area class, so the area's car gets a fresh row.
    assert transfer.rows == {1: 0, 2: 1, 4: 2}
    assert transfer.mapped == {"impervious surfaces": "road", "building": "Building",
                               "tree": "vegetation"}
    assert transfer.reinitialised == ["low vegetation", "car", "clutter"]
    assert transfer.unused == ["sky", "car"]


def test_json_tables_and_a_table_without_void(tmp_path: Path) -> None:
    text = json.dumps({"classes": [{"id": 3, "name": "a"}, {"id": 5, "name": "b"}]})
    table = read_class_table(table_at(tmp_path, text, "classes.json"))
    assert table is not None and table.void is None
    assert table.num_classes == 6 and table.void_id == 0  # an id no label holds
    assert read_class_table(tmp_path / "none") is None


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("classes: []", "`classes` is empty"),
        ("- a\n- b", "a mapping with a `classes` list"),
        ("classes: [{id: 1, name: a}]\nextra: 1", "unknown key(s) ['extra']"),
        ("classes: [{id: 256, name: a}]", "classes[0].id: 256 is not a label id"),
        ("classes: [{id: true, name: a}]", "classes[0].id: True is not a label id"),
        ("classes: [{id: 1, name: ''}]", "name '' is not a non-empty string"),
        ("classes: [{id: 1, name: a}, {id: 1, name: b}]", "class id 1 appears twice"),
        ("classes: [{id: 1, name: a}, {id: 2, name: A}]", "class name 'a' appears twice"),
        ("void: 1\nclasses: [{id: 1, name: a}]", "void 1 is also a class id"),
        ("classes: [{id: 1, name: a, area: 3}]", "area 3 is not a class name or null"),
        ("classes: [{id: 1, name: a, colour: red}]", "give {id, name} and optionally area"),
        ("classes: [{id: 1, name: a}", "is not YAML or JSON"),
    ],
)
def test_bad_tables_name_the_file_and_the_entry(tmp_path: Path, text: str, needle: str) -> None:
    table_at(tmp_path, text)
    with pytest.raises(DatasetError) as refused:
        read_class_table(tmp_path)
    assert needle in str(refused.value) and "classes.yaml" in str(refused.value)


def test_a_mapping_the_area_cannot_take_is_refused(tmp_path: Path) -> None:
    unknown = read_class_table(table_at(tmp_path / "a", "classes: [{id: 1, name: x, area: lake}]"))
    assert unknown is not None
    with pytest.raises(DatasetError, match="names area class 'lake', which the area"):
        map_classes(unknown, POTSDAM_CLASSES, void_id=0)
    both = read_class_table(table_at(
        tmp_path / "b", "classes: [{id: 1, name: roof, area: building}, {id: 2, name: building}]"
    ))
    assert both is not None
    with pytest.raises(DatasetError, match="'roof' and 'building' both map to area class"):
        map_classes(both, POTSDAM_CLASSES, void_id=0)
    two = table_at(tmp_path / "c", "classes: [{id: 1, name: x}]")
    (two / "classes.json").write_text('{"classes": [{"id": 1, "name": "x"}]}')
    with pytest.raises(DatasetError, match="give one class table"):
        read_class_table(two)


def test_the_head_transfer_keeps_every_other_weight_and_the_mapped_rows() -> None:
    source = initial_model("tiny", num_classes=5, dropout_p=0.1, seed=1)
    target = initial_model("tiny", num_classes=7, dropout_p=0.1, seed=2)
    fresh = {k: v.clone() for k, v in target.state_dict().items()}
    transfer_head(source, target, {2: 4, 5: 0})
    after, before = target.state_dict(), source.state_dict()
    for name, tensor in after.items():
        if not name.startswith(HEAD):
            assert torch.equal(tensor, before[name]), name
    weight = after[HEAD + "weight"]
    assert torch.equal(weight[:, 2], before[HEAD + "weight"][:, 4])
    assert torch.equal(weight[:, 5], before[HEAD + "weight"][:, 0])
    for row in (0, 1, 3, 4, 6):  # not mapped: as initialised
        assert torch.equal(weight[:, row], fresh[HEAD + "weight"][:, row])
        assert after[HEAD + "bias"][row] == fresh[HEAD + "bias"][row]
    # So a mapped class scores every pixel exactly as its dataset class did.
    x = torch.rand(2, 3, 32, 32)
    with torch.no_grad():
        ours, theirs = target.eval()(x), source.eval()(x)
    assert torch.allclose(ours[:, 2], theirs[:, 4]) and torch.allclose(ours[:, 5], theirs[:, 0])
    with pytest.raises(ValueError, match="widths differ"):
        transfer_head(initial_model("lite", 5), target, {})


def _street_dataset(root: Path) -> None:
    rng = np.random.default_rng(0)
    table_at(root, STREET)
    for split, n in (("train", 3), ("val", 1)):
        (root / split / "images").mkdir(parents=True)
        (root / split / "labels").mkdir(parents=True)
        for i in range(n):
            rgb = rng.integers(0, 256, (16, 16, 3), dtype=np.uint8)
            labels = rng.choice(np.array([0, 1, 2, 3, 4, 255], np.uint8), (16, 16))
            (root / split / "images" / f"{i}.png").write_bytes(encode_png(rgb))
            (root / split / "labels" / f"{i}.png").write_bytes(encode_png(labels, rgb=False))


def test_pretraining_on_another_taxonomy_gives_the_area_a_new_head(tmp_path: Path) -> None:
    settings = Settings(data_dir=tmp_path / "data", cache_dir=tmp_path / "cache", profile="tiny")
    profile = load_profile("tiny", overrides={"pretrain_steps": 1, "batch_size": 2})
    env = Environment(name="x", width_m=1, height_m=1, resolution_m=1, void_id=0,
                      classes=POTSDAM_CLASSES)
    _street_dataset(tmp_path / "street")
    progress: Callable[[dict[str, Any]], None] = lambda _: None  # noqa: E731
    checkpoint, transfer = pretrained_checkpoint(
        settings, profile, env, "dataset", tmp_path / "street", progress
    )
    assert transfer is not None and transfer.reinitialised == ["low vegetation", "car", "clutter"]
    model = load_checkpoint(checkpoint)
    assert model.num_classes == 7  # the area's head
    (fit,) = [p for p in (tmp_path / "cache").glob("*.ckpt") if "-area-" not in p.name]
    pretrained = load_checkpoint(fit)
    assert pretrained.num_classes == 256  # the dataset's ids, void 255 included
    head = model.state_dict()[HEAD + "weight"]
    assert torch.equal(head[:, 2], pretrained.state_dict()[HEAD + "weight"][:, 1])  # building
    # Cached: the same dataset and area give the same file, untouched.
    stamp = checkpoint.stat().st_mtime_ns
    again, _ = pretrained_checkpoint(settings, profile, env, "dataset", tmp_path / "street",
                                     progress)
    assert again == checkpoint and again.stat().st_mtime_ns == stamp
    # Another mapping of the same classes: the same fit, another head.
    table_at(tmp_path / "street", STREET.replace("area: tree", "area: low vegetation"))
    remapped, moved = pretrained_checkpoint(
        settings, profile, env, "dataset", tmp_path / "street", progress
    )
    assert moved is not None and moved.rows[3] == 2 and 4 not in moved.rows
    assert remapped != checkpoint
    head = load_checkpoint(remapped).state_dict()[HEAD + "weight"]
    assert torch.equal(head[:, 3], pretrained.state_dict()[HEAD + "weight"][:, 2])
    assert len([p for p in (tmp_path / "cache").glob("*.ckpt") if "-area-" not in p.name]) == 1


def test_labels_outside_the_table_are_named(tmp_path: Path) -> None:
    settings = Settings(data_dir=tmp_path / "data", cache_dir=tmp_path / "cache", profile="tiny")
    profile = load_profile("tiny", overrides={"pretrain_steps": 1, "batch_size": 2})
    env = Environment(name="x", width_m=1, height_m=1, resolution_m=1, void_id=0,
                      classes=POTSDAM_CLASSES)
    _street_dataset(tmp_path / "street")
    bad = np.full((16, 16), 9, np.uint8)
    (tmp_path / "street" / "val" / "labels" / "0.png").write_bytes(encode_png(bad, rgb=False))
    from service.core.errors import Unprocessable

    with pytest.raises(Unprocessable, match=r"class ids \[9\] not among \[0, 1, 2, 3, 4, 255\]"):
        pretrained_checkpoint(settings, profile, env, "dataset", tmp_path / "street",
                              lambda _: None)


def test_ipp_pretrain_says_which_head_rows_came_from_the_dataset(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from sqlalchemy.orm import Session
    from typer.testing import CliRunner

    from service.cli import app as ipp_app
    from service.core.db import make_engine

    for name, value in (("DATA_DIR", tmp_path / "data"), ("CACHE_DIR", tmp_path / "cache"),
                        ("PROFILE", "tiny")):
        monkeypatch.setenv(f"IPP_{name}", str(value))
    runner = CliRunner()
    assert runner.invoke(ipp_app, ["db", "upgrade"]).exit_code == 0
    engine = make_engine(Settings().effective_database_url)
    with Session(engine) as session:
        env = Environment(name="field", width_m=10, height_m=10, resolution_m=1, void_id=0,
                          classes=POTSDAM_CLASSES)
        session.add(env)
        session.commit()
        env_id = env.id
    engine.dispose()
    _street_dataset(tmp_path / "street")
    _street_dataset(tmp_path / "bad")
    table_at(tmp_path / "bad", STREET.replace("area: tree", "area: lake"))

    done = runner.invoke(ipp_app, ["pretrain", "--env", str(env_id), "--dataset",
                                   str(tmp_path / "street")])
    said = " ".join(done.output.split())
    assert done.exit_code == 0, done.output
    assert "succeeded" in said
    assert "from the dataset impervious surfaces <- road, building <- Building, tree <- " \
        "vegetation; re-initialised low vegetation, car, clutter" in said
    assert "dataset classes unused: sky, car" in said
    refused = runner.invoke(ipp_app, ["pretrain", "--env", str(env_id), "--dataset",
                                      str(tmp_path / "bad")])
    said = " ".join(refused.output.split())
    # failed, not queued again: a wrong class table fails every attempt the same way
    assert "failed" in said and "names area class 'lake', which the area does not have" in said
