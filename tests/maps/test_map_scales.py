"""The map pictures keep fixed scales (issue 24 item 7): a cell's colour depends on its own
value only, never on the largest value of the map, so the same map looks the same after a
rollback or after a frame elsewhere. Uncertainty: 0 to ln K nats (the most mutual
information K classes can have); coverage: 1 to COVERAGE_MAX_HITS views on a log scale. The
console's colour bars are drawn from the same colours."""

from __future__ import annotations

import math
import re
from pathlib import Path

import cv2
import numpy as np
import pytest
from fastapi.testclient import TestClient
from sqlalchemy.orm import Session, sessionmaker

from service.maps import render
from service.maps.area import AreaMap
from service.maps.semantic_map import SemanticMap
from service.maps.view import render_layer
from tests.support.api import TINY_ENV

ROOT = Path(__file__).resolve().parents[2]


def test_the_uncertainty_scale_is_ln_k_nats() -> None:
    assert render.uncertainty_bound(7) == pytest.approx(math.log(7))
    assert render.uncertainty_bound(2) == pytest.approx(math.log(2))
    with pytest.raises(ValueError):
        render.uncertainty_bound(1)
    with pytest.raises(ValueError):
        render.colorize_uncertainty(np.zeros((1, 1)), np.ones((1, 1), bool), 0.0)


def test_a_cells_colour_does_not_change_when_the_maximum_does() -> None:
    seen = np.ones((1, 2), bool)
    bound = render.uncertainty_bound(7)
    low = render.colorize_uncertainty(np.array([[0.1, 0.2]], np.float32), seen, bound)
    high = render.colorize_uncertainty(np.array([[0.1, 1.9]], np.float32), seen, bound)
    assert np.array_equal(low[0, 0], high[0, 0])
    assert not np.array_equal(high[0, 0], high[0, 1])
    top = render.colorize_uncertainty(np.array([[bound, 5.0]], np.float32), seen, bound)
    assert np.array_equal(top[0, 0], top[0, 1])  # above the bound saturates
    few = render.colorize_coverage(np.array([[3, 4]], np.uint16))
    many = render.colorize_coverage(np.array([[3, 400]], np.uint16))
    assert np.array_equal(few[0, 0], many[0, 0])
    assert np.array_equal(many[0, 1], render.colorize_coverage(np.array([[32]], np.uint16))[0, 0])


def test_the_uncertainty_scale_is_a_square_root() -> None:
    """A trained model's cells lie far below ln K: on the square-root scale a quarter of ln K
    is the colour map's middle and a hundredth a tenth of the way up, where a linear scale
    left them nearly black."""
    seen = np.ones((1, 4), bool)
    bound = render.uncertainty_bound(7)
    values = np.array([[0.0, bound / 100, bound / 4, bound]], np.float32)
    got = render.colorize_uncertainty(values, seen, bound)
    inferno = cv2.cvtColor(
        cv2.applyColorMap(np.arange(256, dtype=np.uint8)[None], cv2.COLORMAP_INFERNO),
        cv2.COLOR_BGR2RGB,
    )[0]
    positions = [int(np.argmin(np.abs(inferno.astype(int) - px).sum(1))) for px in got[0]]
    assert positions[0] == 0 and positions[3] == 255
    assert abs(positions[1] - 25.5) <= 1 and abs(positions[2] - 127.5) <= 1


def _decode(png: bytes) -> np.ndarray:
    image = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    return np.asarray(cv2.cvtColor(image, cv2.COLOR_BGR2RGB))


def test_the_served_picture_of_the_same_cells_is_the_same_after_the_maximum_moves(
    client: TestClient, operator: dict[str, str], db_sessions: sessionmaker[Session]
) -> None:
    env = client.post("/environments", json=TINY_ENV, headers=operator).json()
    rows, cols = env["rows"], env["cols"]
    semantic_map = SemanticMap(rows, cols, len(env["classes"]), preallocate=False)
    semantic_map.hits[:4, :4] = 1
    semantic_map.uncertainty[:4, :4] = 0.2
    area = AreaMap(env_id=env["id"], model_id=None, map=semantic_map)

    def picture(layer: str) -> np.ndarray:
        png = render_layer(sessions=db_sessions, live_area=lambda _env: area, env_id=env["id"],
                           layer=layer, mission_id=None, paths=False)
        return _decode(png)

    before = {layer: picture(layer) for layer in ("uncertainty", "coverage")}
    # A frame elsewhere: far more uncertain, seen far more often.
    semantic_map.hits[10:12, 10:12] = 30
    semantic_map.uncertainty[10:12, 10:12] = 1.5
    after = {layer: picture(layer) for layer in ("uncertainty", "coverage")}
    for layer in before:
        assert np.array_equal(before[layer][:4, :4], after[layer][:4, :4]), layer
        assert not np.array_equal(before[layer][10:12, 10:12], after[layer][10:12, 10:12])


def test_the_consoles_colour_bars_are_the_servers_colour_maps() -> None:
    css = (ROOT / "service/static/console/console.css").read_text()
    values = np.array([[0, 32, 64, 96, 128, 160, 192, 224, 255]], np.uint8)
    for name, colormap in (("inferno", cv2.COLORMAP_INFERNO), ("viridis", cv2.COLORMAP_VIRIDIS)):
        rule = re.search(rf"\.ramp\.{name}\s*\{{[^}}]*linear-gradient\(to right,([^)]*)\)", css)
        assert rule is not None, f"no {name} ramp in console.css"
        stops = [s.strip() for s in rule.group(1).split(",")]
        rgb = cv2.cvtColor(cv2.applyColorMap(values, colormap), cv2.COLOR_BGR2RGB)[0]
        assert stops == ["#" + "".join(f"{int(v):02x}" for v in c) for c in rgb]


def test_the_console_has_the_servers_coverage_bound() -> None:
    script = (ROOT / "service/static/console/console.js").read_text()
    found = re.search(r"const COVERAGE_MAX_HITS = (\d+);", script)
    assert found is not None and int(found.group(1)) == render.COVERAGE_MAX_HITS
