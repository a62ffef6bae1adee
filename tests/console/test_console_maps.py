"""The console's maps say what they show (issue 24 item 7), in a real headless Chromium
against a real uvicorn server: each map has a caption, a scale bar in metres, and its key
(the class key of the semantic map in the chosen palette, a colour bar with the fixed scale
of the uncertainty and coverage maps, 0 to ln K nats and 1 to 32 views); the flown paths
have a key per mission and a selector of whose paths to draw (all missions by default;
before, only the newest mission's path, in an unlabelled colour)."""

from __future__ import annotations

import math
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from tests.support.api import TINY_ENV, TINY_MISSION, meta, png
from tests.support.browser import chromium_page, needs_chromium
from tests.support.palettes import DISPLAY, POTSDAM
from tests.support.servers import LiveServer, live_server

pytestmark = [pytest.mark.browser]

# The semantic map's colours as drawn in the page (the <img> into a canvas).
IMAGE_COLOURS = """(img) => {
  const c = document.createElement("canvas");
  [c.width, c.height] = [img.naturalWidth, img.naturalHeight];
  const ctx = c.getContext("2d");
  ctx.drawImage(img, 0, 0);
  const d = ctx.getImageData(0, 0, c.width, c.height).data;
  const seen = new Set();
  for (let i = 0; i < d.length; i += 4) seen.add(`${d[i]},${d[i + 1]},${d[i + 2]}`);
  return [...seen];
}"""


@pytest.fixture
def server(tmp_path: Path) -> Iterator[LiveServer]:
    with live_server(tmp_path / "data") as live:
        yield live


def _two_missions(server: LiveServer, operator: str) -> tuple[int, int]:
    """An area with an aborted mission of two frames and a flying one of one frame."""
    op = {"Authorization": f"Bearer {operator}"}
    ids = []
    with httpx.Client(base_url=server.base_url, headers=op, timeout=60) as http:
        env = http.post("/environments", json=TINY_ENV).json()
        for n, poses in enumerate(([(14.4, 14.4), (40.0, 14.4)], [(70.0, 80.0)])):
            made = http.post(f"/environments/{env['id']}/missions", json=TINY_MISSION).json()
            for seq, (x, y) in enumerate(poses):
                stored = http.post(f"/missions/{made['id']}/frames",
                                   files={"image": ("f.png", png(seed=seq), "image/png")},
                                   data={"meta": meta(seq, x=x, y=y)})
                assert stored.status_code == 201, stored.text
            if n == 0:
                assert http.post(f"/missions/{made['id']}/abort").status_code == 200
            ids.append(int(made["id"]))
    return ids[0], ids[1]


def _swatches(page: Any) -> dict[str, tuple[int, ...]]:
    items = page.locator('figure[data-layer="semantics"] .class-key li')
    return {
        items.nth(i).inner_text().strip(): tuple(
            int(v) for v in (items.nth(i).get_attribute("data-rgb") or "").split(","))
        for i in range(items.count())
    }


@needs_chromium
def test_every_map_has_its_key_caption_colour_bar_and_scale_bar(
    server: LiveServer, tmp_path: Path
) -> None:
    from playwright.sync_api import expect

    operator = server.token("operator", name="console-operator")
    first, second = _two_missions(server, operator)
    errors: list[str] = []
    with chromium_page(errors, width=1280) as page:
        page.goto(f"{server.base_url}/console/")
        page.fill("#token", operator)
        page.click("#signin")
        semantics = page.locator('figure[data-layer="semantics"]')
        expect(semantics).to_have_attribute("data-frames", "3")  # both missions' frames

        for layer, words in (("semantics", "most likely class"),
                             ("uncertainty", "mutual information of the MC-dropout samples, "
                                             "in nats"),
                             ("coverage", "how many frames saw each cell")):
            figure = page.locator(f'figure[data-layer="{layer}"]')
            expect(figure.locator("figcaption")).to_contain_text(f"{layer}: ")
            expect(figure.locator("figcaption")).to_contain_text(words)
            # A scale bar of 20 m (about a quarter of 115.2 m), as wide as 20 m of the map.
            bar = figure.locator(".scale-bar")
            expect(bar).to_have_attribute("data-metres", "20")
            expect(bar.locator(".label")).to_have_text("20 m")
            widths = page.evaluate(
                "(f) => [f.querySelector('.scale-bar .bar').getBoundingClientRect().width,"
                " f.querySelector('.stacked').getBoundingClientRect().width]",
                figure.element_handle())
            assert widths[0] / widths[1] == pytest.approx(20 / TINY_ENV["width_m"], rel=0.03)
            # Its key (class key or colour bar) spans the map's width, under it.
            spans = page.evaluate(
                "(f) => [f.querySelector('.map-key').getBoundingClientRect(),"
                " f.querySelector('.stacked').getBoundingClientRect()]"
                ".map((r) => [r.width, r.top, r.bottom])", figure.element_handle())
            assert spans[0][0] >= 0.9 * spans[1][0] and spans[0][1] >= spans[1][2], spans
            if layer != "semantics":
                ramp = figure.locator(".colour-bar .ramp").bounding_box()
                assert ramp is not None and ramp["width"] >= 0.9 * spans[1][0]
                assert ramp["height"] >= 8

        # The class key: every class but void, in the display palette by default...
        assert _swatches(page) == {n: DISPLAY[n] for n in DISPLAY if n != "void"}
        img = semantics.locator("img").element_handle()
        page.wait_for_function("img => img.complete && img.naturalWidth > 0", arg=img)
        shown = {tuple(int(v) for v in c.split(",")) for c in page.evaluate(IMAGE_COLOURS, img)}
        assert shown and shown <= set(DISPLAY.values()), shown
        # ...and in the area's own (Potsdam) colours when chosen, the map with it.
        page.select_option("#palette", "potsdam")
        expect(semantics).to_have_attribute("data-palette", "potsdam")
        assert _swatches(page) == {n: POTSDAM[n] for n in POTSDAM if n != "void"}
        page.wait_for_function(
            "img => img.complete && img.naturalWidth > 0", arg=semantics.locator("img")
            .element_handle())
        shown = {tuple(int(v) for v in c.split(",")) for c in page.evaluate(
            IMAGE_COLOURS, semantics.locator("img").element_handle())}
        assert shown and shown <= set(POTSDAM.values()), shown

        # The colour bars' fixed scales: 0 to ln 7 nats (square root: ln 7 / 4 in the
        # middle), 1 to 32 views.
        uncertainty = page.locator('figure[data-layer="uncertainty"] .colour-bar')
        expect(uncertainty).to_have_attribute("data-max", f"{math.log(7):.4f}")
        expect(uncertainty.locator(".ticks span")).to_have_text(
            ["0", f"{math.log(7) / 4:.2f}", f"{math.log(7):.2f} nats (ln 7)"])
        coverage = page.locator('figure[data-layer="coverage"] .colour-bar')
        expect(coverage).to_have_attribute("data-max", "32")
        expect(coverage.locator(".ticks span")).to_have_text(["1 view", "5.7", "≥ 32 views"])

        # Flown paths: all missions, each with its colour in the key; then one chosen.
        canvas = page.locator('figure[data-layer="semantics"] canvas')
        expect(canvas).to_have_attribute("data-paths", f"{first},{second}")
        key = page.locator("#path-key li[data-mission-id]")
        expect(key).to_have_count(2)
        expect(key.nth(0)).to_contain_text(f"mission 1 (#{first}): 2 frames, aborted")
        expect(key.nth(1)).to_contain_text(f"mission 2 (#{second}): 1 frame, flying")
        colours = {key.nth(i).get_attribute("data-colour") for i in range(2)}
        assert len(colours) == 2
        page.screenshot(path=str(tmp_path / "console-maps.png"), full_page=True)
        page.select_option("#path-mission", str(first))
        expect(canvas).to_have_attribute("data-paths", str(first))
        expect(key).to_have_count(1)
        expect(page.locator('figure[data-layer="uncertainty"] canvas')).to_have_attribute(
            "data-paths", str(first))
        page.select_option("#path-mission", "none")
        expect(canvas).to_have_attribute("data-paths", "")
        expect(uncertainty).to_have_attribute("data-max", f"{math.log(7):.4f}")  # unchanged
    assert errors == []
