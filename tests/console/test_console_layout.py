"""The console's layout from 800 px up, in a real headless Chromium against a real uvicorn
server: issue 24 item 11 ("at 800 px wide the epoch chart covers the runs table and the
missions table overflows"). At each width no two of the page's blocks overlap (the epoch
chart and the runs table above all), no table spills out of its card (a wide one scrolls
inside its own box), and the page itself never scrolls sideways."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from service.core import queue
from tests.support.browser import chromium_page, needs_chromium
from tests.support.api import TINY_ENV, TINY_MISSION, meta, png
from tests.support.servers import LiveServer, live_server

pytestmark = [pytest.mark.browser]

WIDTHS = (800, 1024, 1280)

# Every block of the page that must not overlap another one it does not contain, and each
# table's card (what it must stay inside).
LAYOUT = """() => {
  const box = (el) => { const r = el.getBoundingClientRect();
    return { left: r.left, right: r.right, top: r.top, bottom: r.bottom }; };
  const name = (el) => el.id ? `#${el.id}` : `${el.tagName.toLowerCase()}.${el.className}`;
  const blocks = [...document.querySelectorAll(
    "#side, main > h2, main > p, .card, .card > h3, .card > .split, table, figure, " +
    ".table-scroll, details, form")].filter((el) => el.offsetParent !== null);
  const overlaps = [];
  for (let i = 0; i < blocks.length; i++) {
    for (let j = i + 1; j < blocks.length; j++) {
      const [a, b] = [blocks[i], blocks[j]];
      if (a.contains(b) || b.contains(a)) continue;
      const [p, q] = [box(a), box(b)];
      const x = Math.min(p.right, q.right) - Math.max(p.left, q.left);
      const y = Math.min(p.bottom, q.bottom) - Math.max(p.top, q.top);
      if (x > 0.5 && y > 0.5) overlaps.push(`${name(a)} / ${name(b)}`);
    }
  }
  const spills = [];
  for (const table of document.querySelectorAll("main table")) {
    if (table.offsetParent === null) continue;
    const card = table.closest(".card");
    const shown = table.parentElement;  // the table itself, or the box it scrolls in
    const [c, s] = [box(card), box(shown)];
    if (s.left < c.left - 0.5 || s.right > c.right + 0.5) {
      spills.push(`#${table.id} leaves its card`);
    }
    if (card.scrollWidth > card.clientWidth + 1) spills.push(`#${table.id}'s card overflows`);
    if (shown !== table && table.scrollWidth > shown.clientWidth + 1 &&
        !["auto", "scroll"].includes(getComputedStyle(shown).overflowX)) {
      spills.push(`#${table.id} overflows its box, which does not scroll`);
    }
  }
  const chart = box(document.querySelector("#epoch-chart").closest("figure"));
  const runs = box(document.querySelector("#runs"));
  return {
    overlaps, spills,
    page: [document.documentElement.scrollWidth, document.documentElement.clientWidth],
    chartOverRuns: Math.min(chart.right, runs.right) > Math.max(chart.left, runs.left) &&
      Math.min(chart.bottom, runs.bottom) > Math.max(chart.top, runs.top),
  };
}"""


@pytest.fixture
def server(tmp_path: Path) -> Iterator[LiveServer]:
    with live_server(tmp_path / "data") as live:
        yield live


def _area_with_missions_and_jobs(server: LiveServer, operator: str) -> int:
    """An area with three ended missions (frames, long "why it ended" texts) and a
    training, a pretraining and a map rebuild in its runs table."""
    op = {"Authorization": f"Bearer {operator}"}
    with httpx.Client(base_url=server.base_url, headers=op, timeout=60) as http:
        env = http.post("/environments", json=TINY_ENV).json()
        for i in range(3):
            made = http.post(f"/environments/{env['id']}/missions", json=TINY_MISSION).json()
            stored = http.post(f"/missions/{made['id']}/frames",
                               files={"image": ("f.png", png(seed=i), "image/png")},
                               data={"meta": meta(0)})
            assert stored.status_code == 201, stored.text
            assert http.post(f"/missions/{made['id']}/abort").status_code == 200
    with server.session() as session:
        for kind, status, progress in (
            ("rebuild_maps", "succeeded", {"frames": 3}),
            ("pretrain", "running", {"stage": "pretraining", "step": 10, "max_steps": 450,
                                     "elapsed_s": 5.0, "val_miou": 0.25}),
            ("train", "queued", {}),
        ):
            job = queue.enqueue(session, kind=kind, environment_id=env["id"])
            job.status, job.progress = status, progress
        session.commit()
    return int(env["id"])


def _measure(server: LiveServer, operator: str, width: int, tmp_path: Path) -> dict[str, Any]:
    from playwright.sync_api import expect

    errors: list[str] = []
    with chromium_page(errors, width=width, height=900) as page:
        page.goto(f"{server.base_url}/console/")
        page.fill("#token", operator)
        page.click("#signin")
        expect(page.locator("#missions tbody tr[data-status='aborted']")).to_have_count(3)
        expect(page.locator("#runs tbody tr[data-job-id]")).to_have_count(3)
        page.locator("#mission-details summary").click()  # the form takes room too
        page.screenshot(path=str(tmp_path / f"console-{width}.png"), full_page=True)
        measured: dict[str, Any] = page.evaluate(LAYOUT)
    assert errors == []
    return measured


@needs_chromium
def test_nothing_overlaps_or_spills_from_800_px_up(server: LiveServer, tmp_path: Path) -> None:
    operator = server.token("operator", name="console-operator")
    _area_with_missions_and_jobs(server, operator)
    for width in WIDTHS:
        measured = _measure(server, operator, width, tmp_path)
        assert not measured["chartOverRuns"], f"{width} px: the epoch chart covers the runs"
        assert measured["overlaps"] == [], f"{width} px: {measured['overlaps']}"
        assert measured["spills"] == [], f"{width} px: {measured['spills']}"
        scroll_width, client_width = measured["page"]
        assert scroll_width <= client_width, f"{width} px: the page scrolls sideways"
