"""The demo report's maps say what they show (issue 24 item 7), drawn from the pictures a
real uvicorn server serves: the world's ground truth beside the semantic map, a class key
(name and colour) under both, colour bars with the service's fixed scales on the
uncertainty (0 to ln K nats) and coverage (1 to 32 views) maps, a scale bar in metres on
each, and a caption line per map. Checked in the figure object and in the saved PNG."""

from __future__ import annotations

import math
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest
from matplotlib.text import Text

from mission_sim import report
from mission_sim.client import GroundStation, Pose
from mission_sim.world import generate_world
from service.maps import render
from tests.support.api import png
from tests.support.servers import LiveServer, live_server

RES = 0.6


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    with live_server(tmp_path_factory.mktemp("report")) as live:
        yield live


def test_the_report_states_the_services_fixed_scales() -> None:
    assert report.COVERAGE_MAX_HITS == render.COVERAGE_MAX_HITS
    assert report.UNCERTAINTY_GAMMA == render.UNCERTAINTY_GAMMA
    assert "mutual information of the MC-dropout samples, in nats" in report.CAPTIONS[
        "uncertainty"]
    assert report.scale_bar_metres(115.2) == 20 and report.scale_bar_metres(1000) == 200


def test_the_maps_figure_has_its_keys_colour_bars_and_scale_bars(
    server: LiveServer, tmp_path: Path
) -> None:
    world = generate_world(size=96, seed=3, resolution_m=RES)
    operator = server.token("operator")
    with GroundStation(server.base_url, operator) as client:
        env = client.create_environment(
            name="report-field", width_m=world.width_m, height_m=world.height_m,
            resolution_m=RES)
        mission = client.create_mission(env["id"], {
            "budget_s": 150.0, "altitude_m": 14.4, "camera_px": 48,
            "capture_spacing_m": 12.0, "step_px": 24})
        for seq, x in enumerate((14.4, 40.0)):
            client.upload_frame(mission["id"], image_png=png(seed=seq), seq=seq,
                                kind="waypoint", pose=Pose(x=x, y=14.4, z=14.4))
        pictures = report.map_pictures(client, env["id"], None)
    assert all(isinstance(p, np.ndarray) for p in pictures.values()), pictures

    fig = report.maps_figure(pictures, env, world, title="live")
    titles = [ax.get_title() for ax in fig.axes if ax.get_title()]
    assert titles == ["ground truth", "semantics", "uncertainty", "coverage"]

    # The class key: every class but void, by name, in its colour.
    classes = [c for c in env["classes"] if c["id"] != env["void_id"]]
    (legend,) = fig.legends
    assert [t.get_text() for t in legend.get_texts()] == [c["name"] for c in classes]
    faces = [tuple(round(255 * v) for v in h.get_facecolor()[:3])
             for h in legend.legend_handles]
    assert faces == [tuple(c["color"]) for c in classes]

    # The colour bars, with the fixed scales: 0..ln 7 nats (square root), 1..32 views (log).
    bars = {ax.get_xlabel(): ax for ax in fig.axes if ax.get_label() == "<colorbar>"}
    assert len(bars) == 2, list(bars)
    nats = next(ax for label, ax in bars.items() if "nats" in label)
    views = next(ax for label, ax in bars.items() if "frames" in label)
    assert nats.get_xlim() == pytest.approx((0.0, math.log(7)))
    assert [t.get_text() for t in nats.get_xticklabels()] == [
        "0", f"{math.log(7) / 4:.2f}", f"{math.log(7):.2f}"]
    assert views.get_xlim() == pytest.approx((1.0, 32.0)) and views.get_xscale() == "log"

    # A 10 m scale bar (about a quarter of 57.6 m) on each of the four maps.
    texts = [t.get_text() for t in fig.findobj(Text)]
    assert texts.count("10 m") == 4

    # The saved picture (as the report writes it) shows the key's colours and the bars'.
    path = tmp_path / "maps.png"
    fig.savefig(path, dpi=110)
    image = cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB).reshape(-1, 3)
    seen = {tuple(int(v) for v in rgb) for rgb in np.unique(image, axis=0)}
    for c in classes:
        assert tuple(c["color"]) in seen, c["name"]

    def near(rgb: tuple[int, int, int]) -> bool:
        return bool((np.abs(image.astype(int) - rgb).max(axis=1) <= 3).any())

    for top in ((252, 255, 164), (253, 231, 37)):  # inferno's and viridis's top colours
        assert near(top), top


def test_the_maps_without_a_world_or_a_picture_still_say_so(server: LiveServer) -> None:
    env = {"id": 1, "width_m": 57.6, "height_m": 57.6, "void_id": 0,
           "classes": [{"id": 0, "name": "void", "color": [0, 0, 0]},
                       {"id": 1, "name": "road", "color": [200, 200, 200]}]}
    grey = np.full((96, 96, 3), 128, np.uint8)
    fig = report.maps_figure({"semantics": grey, "uncertainty": "no snapshot yet",
                              "coverage": grey}, env)
    titles = [ax.get_title() for ax in fig.axes if ax.get_title()]
    assert titles == ["semantics", "uncertainty", "coverage"]
    assert "no snapshot yet" in [t.get_text() for t in fig.findobj(Text)]
    assert [t.get_text() for t in fig.legends[0].get_texts()] == ["road"]
