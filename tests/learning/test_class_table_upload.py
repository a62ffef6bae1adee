"""A pretraining dataset's own taxonomy over REST (PUT/GET /environments/{id}/pretraining-
classes), as the simulator uploads its oblique street-taxonomy set: the table is validated
against the area at once, later images are checked against its ids, and it cannot change
under stored images."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from fastapi.testclient import TestClient

from mission_sim.dataset import oblique_crops, write_dataset
from mission_sim.world.oblique import street_class_table
from service.core.images import encode_png
from service.core.settings import Settings
from service.jobs.pretraining import uploaded_dataset_dir
from service.learning.datasets import read_class_table, read_dataset

Headers = dict[str, str]
STREET = {
    "void": 255,
    "classes": [
        {"id": 0, "name": "road", "area": "impervious surfaces"},
        {"id": 1, "name": "building"},
        {"id": 9, "name": "sky", "area": None},
    ],
}


def _image(client: TestClient, headers: Headers, env_id: int, name: str, top: int) -> Any:
    rng = np.random.default_rng(top)
    labels = np.full((16, 16), top, np.uint8)
    files = {
        "image": ("i.png", encode_png(rng.integers(0, 256, (16, 16, 3), dtype=np.uint8))),
        "labels": ("l.png", encode_png(labels, rgb=False)),
    }
    return client.post(
        f"/environments/{env_id}/pretraining-images",
        headers=headers,
        files=files,
        data={"split": "train", "name": name},
    )


def test_the_table_is_stored_mapped_and_checks_later_images(
    client: TestClient, operator: Headers, vehicle: Headers, env_id: int, settings: Settings
) -> None:
    path = f"/environments/{env_id}/pretraining-classes"
    assert client.get(path, headers=operator).status_code == 404
    put = client.put(path, json=STREET, headers=operator)
    assert put.status_code == 200, put.text
    body = put.json()
    assert body["mapped"] == {"impervious surfaces": "road", "building": "building"}
    assert "tree" in body["reinitialised"] and body["unused"] == ["sky"]
    assert client.get(path, headers=vehicle).json() == body
    # What the pretraining job reads is the same table.
    stored = read_class_table(uploaded_dataset_dir(settings, env_id))
    assert stored is not None and stored.label_ids == {0, 1, 9, 255}
    # Images are checked against the table's ids now, not the area's (6 is not in it).
    assert _image(client, operator, env_id, "sky", top=9).status_code == 201
    refused = _image(client, operator, env_id, "six", top=6)
    assert refused.status_code == 422 and "[6]" in refused.json()["detail"]
    # The same table again is harmless; another one under stored images is refused.
    assert client.put(path, json=STREET, headers=operator).status_code == 200
    other = {"classes": [{"id": 1, "name": "road"}]}
    moved = client.put(path, json=other, headers=operator)
    assert moved.status_code == 409 and "1 pretraining image labelled" in moved.json()["detail"]
    assert read_class_table(uploaded_dataset_dir(settings, env_id)) == stored


@pytest.mark.parametrize(
    ("table", "needle"),
    [
        ({"classes": [{"id": 0, "name": "road", "area": "lake"}]}, "'lake'"),
        ({"classes": [{"id": 0, "name": "a"}, {"id": 0, "name": "b"}]}, "class id 0"),
        ({"void": 3, "classes": [{"id": 3, "name": "a"}]}, "void 3"),
        ({"classes": [{"id": 300, "name": "a"}]}, "300"),
        ({"classes": []}, "classes"),
    ],
)
def test_bad_tables_are_refused_naming_the_entry(
    client: TestClient, operator: Headers, env_id: int, table: dict[str, Any], needle: str
) -> None:
    response = client.put(f"/environments/{env_id}/pretraining-classes", json=table,
                          headers=operator)  # fmt: skip
    assert response.status_code == 422
    assert set(response.json()) == {"error", "detail"} and needle in response.json()["detail"]


def test_a_table_after_images_in_the_area_ids_is_refused(
    client: TestClient, operator: Headers, vehicle: Headers, env_id: int
) -> None:
    assert _image(client, operator, env_id, "plain", top=3).status_code == 201
    path = f"/environments/{env_id}/pretraining-classes"
    response = client.put(path, json=STREET, headers=operator)
    assert response.status_code == 409 and "the area's class ids" in response.json()["detail"]
    assert client.put(path, json=STREET, headers=vehicle).status_code == 403


def test_oblique_views_are_written_with_a_table_the_service_reads(tmp_path: Path) -> None:
    crops = oblique_crops(style="source", size=160, seed=3, resolution_m=0.6, crop_px=32,
                          train=4, val=2)  # fmt: skip
    assert write_dataset(crops, tmp_path, street_class_table()) == 6
    table = read_class_table(tmp_path)
    assert table is not None and yaml.safe_load((tmp_path / "classes.yaml").read_text())
    assert [c.area for c in table.classes] == [None] * 6  # every head row fresh
    data = read_dataset(tmp_path, table.label_ids)
    assert (len(data.train), len(data.val)) == (4, 2)
