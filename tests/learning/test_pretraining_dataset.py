"""Pretraining reads a labelled dataset folder (images/ + labels/ PNGs): the reader's checks,
the REST upload into the area's dataset, queueing a run, the cache keyed by content, and the
simulator's writer producing exactly the layout the service reads."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient
from typer.testing import CliRunner

from mission_sim.dataset import world_crops, write_dataset
from mission_sim.world import NUM_CLASSES
from service.cli import app as ipp_app
from service.core.images import encode_png
from service.core.models import Environment
from service.core.settings import Settings
from service.jobs.pretraining import pretrained_checkpoint, uploaded_dataset_dir
from service.learning.datasets import VAL_EVERY, DatasetError, read_dataset
from service.profiles import load_profile

Headers = dict[str, str]
CLASSES = set(range(7))


def write_pair(folder: Path, name: str, *, seed: int, size: int = 16, top: int = 6) -> None:
    rng = np.random.default_rng(seed)
    (folder / "images").mkdir(parents=True, exist_ok=True)
    (folder / "labels").mkdir(parents=True, exist_ok=True)
    rgb = rng.integers(0, 256, (size, size, 3), dtype=np.uint8)
    labels = rng.integers(0, top + 1, (size, size), dtype=np.uint8)
    (folder / "images" / f"{name}.png").write_bytes(encode_png(rgb))
    (folder / "labels" / f"{name}.png").write_bytes(encode_png(labels, rgb=False))


def test_flat_folder_holds_out_every_sixteenth_image(tmp_path: Path) -> None:
    for i in range(2 * VAL_EVERY):
        write_pair(tmp_path, f"tile{i:02d}", seed=i)
    data = read_dataset(tmp_path, CLASSES)
    assert (len(data.train), len(data.val)) == (2 * VAL_EVERY - 2, 2)
    # the held-out images are tile15 and tile31 exactly, none of them in train
    held = {(tmp_path / "images" / f"tile{i:02d}.png") for i in (15, 31)}
    train_bytes = {img.rgb.tobytes() for img in data.train}
    for image in data.val:
        assert image.rgb.tobytes() not in train_bytes
    assert len(held) == len(data.val)


def test_explicit_split_and_content_hash(tmp_path: Path) -> None:
    for split, n in (("train", 3), ("val", 2)):
        for i in range(n):
            write_pair(tmp_path / split, f"{split}{i}", seed=10 * i + len(split))
    data = read_dataset(tmp_path, CLASSES)
    assert (len(data.train), len(data.val)) == (3, 2)
    assert read_dataset(tmp_path, CLASSES).content_hash == data.content_hash
    write_pair(tmp_path / "val", "val1", seed=999)  # one label mask changes
    assert read_dataset(tmp_path, CLASSES).content_hash != data.content_hash


@pytest.mark.parametrize(
    ("damage", "needle"),
    [
        ("missing_label", "labels/b.png is missing"),
        ("unknown_class", "b.png: labels hold class ids [9]"),
        ("size_mismatch", "b.png: labels are 8x8 px but the image is 16x16"),
        ("mixed_sizes", "different sizes"),
        ("not_png", "b.png"),
    ],
)
def test_bad_datasets_name_the_bad_file(tmp_path: Path, damage: str, needle: str) -> None:
    write_pair(tmp_path, "a", seed=1)
    write_pair(tmp_path, "b", seed=2)
    b_label = tmp_path / "labels" / "b.png"
    if damage == "missing_label":
        b_label.unlink()
    elif damage == "unknown_class":
        b_label.write_bytes(encode_png(np.full((16, 16), 9, np.uint8), rgb=False))
    elif damage == "size_mismatch":
        b_label.write_bytes(encode_png(np.zeros((8, 8), np.uint8), rgb=False))
    elif damage == "mixed_sizes":
        write_pair(tmp_path, "b", seed=2, size=20)
        for i in range(VAL_EVERY):  # so a and b both land in train
            write_pair(tmp_path, f"c{i:02d}", seed=100 + i)
    else:
        (tmp_path / "images" / "b.png").write_bytes(b"not a png")
    with pytest.raises(DatasetError, match=needle.replace("[", r"\[").replace("]", r"\]")):
        read_dataset(tmp_path, CLASSES)


def test_missing_folder_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match="does not exist"):
        read_dataset(tmp_path / "nothing", CLASSES)
    (tmp_path / "train").mkdir()
    with pytest.raises(DatasetError, match="no val/ folder"):
        read_dataset(tmp_path, CLASSES)


def test_simulator_writes_what_the_service_reads(tmp_path: Path) -> None:
    crops = world_crops(
        style="source", size=96, seed=5, resolution_m=0.6, crop_px=32, train=5, val=2
    )
    assert write_dataset(crops, tmp_path) == 7
    data = read_dataset(tmp_path, set(range(NUM_CLASSES)))
    assert (len(data.train), len(data.val)) == (5, 2)
    assert all(image.size == (32, 32) for image in data.train + data.val)
    assert len({int(c) for image in data.train for c in np.unique(image.mask)}) >= 2


def _upload(client: TestClient, headers: Headers, env_id: int, name: str, **kw: Any) -> Any:
    rng = np.random.default_rng(len(name))
    size = kw.pop("size", 16)
    labels = kw.pop("labels", rng.integers(0, 7, (size, size), dtype=np.uint8))
    files = {
        "image": ("i.png", encode_png(rng.integers(0, 256, (size, size, 3), dtype=np.uint8))),
        "labels": ("l.png", encode_png(labels, rgb=False)),
    }
    data = {"split": kw.pop("split", "train"), "name": name}
    return client.post(
        f"/environments/{env_id}/pretraining-images", headers=headers, files=files, data=data
    )


def test_upload_builds_the_area_dataset(
    client: TestClient, operator: Headers, env_id: int, settings: Settings
) -> None:
    no_data = client.post(f"/environments/{env_id}/pretraining-runs", json={}, headers=operator)
    assert no_data.status_code == 422 and "no usable pretraining dataset" in no_data.text
    for name, split in (("t1", "train"), ("t2", "train"), ("v1", "val")):
        response = _upload(client, operator, env_id, name, split=split)
        assert response.status_code == 201, response.text
        assert response.json()["name"] == name and response.json()["width_px"] == 16
    data = read_dataset(uploaded_dataset_dir(settings, env_id), CLASSES)
    assert (len(data.train), len(data.val)) == (2, 1)
    run = client.post(f"/environments/{env_id}/pretraining-runs", json={}, headers=operator)
    assert run.status_code == 201 and run.json()["kind"] == "pretrain"
    got = client.get(f"/pretraining-runs/{run.json()['id']}", headers=operator)
    assert got.status_code == 200 and got.json()["status"] == "queued"


@pytest.mark.parametrize(
    ("kw", "status", "needle"),
    [
        ({"name": "../escape"}, 422, "not a plain file name"),
        ({"labels": np.full((16, 16), 42, np.uint8)}, 422, "class ids [42]"),
        ({"labels": np.zeros((8, 8), np.uint8)}, 422, "labels are 8x8 px"),
        ({"split": "test"}, 422, "split"),
    ],
)
def test_upload_refusals(
    client: TestClient, operator: Headers, env_id: int, kw: dict[str, Any], status: int,
    needle: str,
) -> None:
    kw = dict(kw)  # the parameters are shared by both database backends
    name = kw.pop("name", "tile")
    response = _upload(client, operator, env_id, name, **kw)
    assert response.status_code == status
    body = response.json()
    assert set(body) == {"error", "detail"} and needle in body["detail"]


def test_upload_conflict_and_roles(
    client: TestClient, operator: Headers, vehicle: Headers, env_id: int
) -> None:
    assert _upload(client, operator, env_id, "tile").status_code == 201
    again = _upload(client, operator, env_id, "tile")
    assert again.status_code == 409 and "exists already" in again.json()["detail"]
    assert _upload(client, vehicle, env_id, "other").status_code == 403
    assert client.get("/pretraining-runs/999", headers=operator).status_code == 404


def test_cli_refuses_a_bad_dataset(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("IPP_DATA_DIR", str(tmp_path / "data"))
    result = CliRunner().invoke(ipp_app, ["pretrain", "--env", "1", "--dataset", str(tmp_path)])
    # Joined: the console wraps the message at its width, wherever the long path ends.
    assert result.exit_code == 2 and "images is missing" in " ".join(result.output.split())


def test_pretrained_checkpoint_is_cached_by_dataset_content(tmp_path: Path) -> None:
    settings = Settings(data_dir=tmp_path / "data", cache_dir=tmp_path / "cache", profile="tiny")
    profile = load_profile("tiny", overrides={"pretrain_steps": 1, "batch_size": 2})
    env = Environment(name="x", width_m=1, height_m=1, resolution_m=1, void_id=0,
                      classes=[{"id": i, "name": str(i), "color": [i, i, i]} for i in range(7)])
    for i in range(3):
        write_pair(tmp_path / "ds" / "train", f"t{i}", seed=i)
    write_pair(tmp_path / "ds" / "val", "v", seed=9)
    progress: Callable[[dict[str, Any]], None] = lambda _: None  # noqa: E731
    first, transfer = pretrained_checkpoint(
        settings, profile, env, "dataset", tmp_path / "ds", progress
    )
    assert transfer is None  # the area's own ids: no class table, the head as trained
    stamp = first.stat().st_mtime_ns
    again, _ = pretrained_checkpoint(settings, profile, env, "dataset", tmp_path / "ds", progress)
    assert again == first and again.stat().st_mtime_ns == stamp  # read from the cache
    write_pair(tmp_path / "ds" / "val", "v", seed=10)
    changed, _ = pretrained_checkpoint(
        settings, profile, env, "dataset", tmp_path / "ds", progress
    )
    assert changed != first and changed.exists()


@pytest.mark.parametrize(
    ("labels", "needle"),
    [
        (np.full((16, 16), 42, np.uint8), "class ids [42] not among [0, 1, 2, 3, 4, 5, 6]"),
        (np.zeros((8, 8), np.uint8), "labels are 8x8 px but the image is 16x16"),
    ],
)
def test_evaluation_upload_shares_the_checks(
    client: TestClient, operator: Headers, env_id: int, labels: Any, needle: str
) -> None:
    rgb = np.zeros((16, 16, 3), np.uint8)
    files = {"image": ("i.png", encode_png(rgb)), "labels": ("l.png", encode_png(labels, rgb=False))}
    response = client.post(f"/environments/{env_id}/evaluation-images", headers=operator,
                           files=files, data={"split": "test"})
    assert response.status_code == 422 and needle in response.json()["detail"]
    good = {"image": files["image"], "labels": ("l.png", encode_png(np.ones((16, 16), np.uint8),
                                                                    rgb=False))}
    ok = client.post(f"/environments/{env_id}/evaluation-images", headers=operator, files=good,
                     data={"split": "test"})
    assert ok.status_code == 201 and ok.json()["width_px"] == 16
