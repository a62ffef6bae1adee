"""The annotator page in a real headless Chromium against a real uvicorn server: sign in
with a token, answer by clicking and by keys, undo once, and find the answers stored."""

from __future__ import annotations

import shutil
from collections.abc import Iterator
from pathlib import Path

import pytest
from sqlalchemy import func, select

from service.core.models import Job, LabelTask, Mission, PixelAnswer, PixelQuery
from tests.live_server import LiveServer, live_server
from tests.seed import seed_labelling_mission

pytestmark = pytest.mark.browser

CHROMIUM = shutil.which("chromium")


@pytest.fixture
def server(tmp_path: Path) -> Iterator[LiveServer]:
    with live_server(tmp_path / "data") as live:
        yield live


@pytest.mark.skipif(CHROMIUM is None, reason="no `chromium` on PATH (apt-get install chromium)")
def test_an_annotator_labels_a_task_in_the_browser(server: LiveServer) -> None:
    from playwright.sync_api import expect, sync_playwright

    with server.session() as session:
        seeded = seed_labelling_mission(session, tasks=1, queries_per_task=5, size=64)
        session.commit()
        task_id = seeded.task_ids[0]
        queries = list(
            session.scalars(
                select(PixelQuery.id).where(PixelQuery.task_id == task_id).order_by(PixelQuery.id)
            )
        )
    token = server.token("annotator", name="browser-annotator")

    errors: list[str] = []
    with sync_playwright() as p:
        browser = p.chromium.launch(
            executable_path=CHROMIUM,
            args=["--no-sandbox", "--disable-gpu", "--disable-background-networking"],
        )
        try:
            page = browser.new_page(viewport={"width": 1280, "height": 900})
            page.on("pageerror", lambda exc: errors.append(str(exc)))
            page.goto(f"{server.base_url}/labeling/")

            expect(page.locator("#login")).to_be_visible()
            page.fill("#token", token)
            page.click("#start")

            where = page.locator("#where")
            expect(where).to_contain_text("query 1 of 5")
            expect(page.locator("#classes button")).to_have_count(6)  # void is no answer
            assert page.evaluate("document.getElementById('view').width") >= 64

            page.click('#classes button[data-class-id="2"]')  # query 1: building, by click
            expect(where).to_contain_text("query 2 of 5")
            page.keyboard.press("3")  # query 2: low vegetation...
            expect(where).to_contain_text("query 3 of 5")
            page.keyboard.press("z")  # ...undone,
            expect(where).to_contain_text("query 2 of 5")
            page.keyboard.press("4")  # ...and answered tree instead
            expect(where).to_contain_text("query 3 of 5")
            page.keyboard.press("0")  # query 3: unsure
            expect(where).to_contain_text("query 4 of 5")
            page.click("#unsure")  # query 4: unsure, by click
            expect(where).to_contain_text("query 5 of 5")
            page.keyboard.press("6")  # query 5: clutter; the end of the task sends the batch

            expect(page.locator("#idle")).to_be_visible(timeout=15_000)
            expect(page.locator("#idle-title")).to_have_text("No open tasks")

            # The token is kept: a reload goes straight back to work, not to the sign-in form.
            page.reload()
            expect(page.locator("#idle")).to_be_visible()
            expect(page.locator("#login")).to_be_hidden()
        finally:
            browser.close()
    assert errors == []

    with server.session() as session:
        answers = dict(
            session.execute(
                select(PixelQuery.id, PixelQuery.class_id).where(PixelQuery.task_id == task_id)
            ).all()
        )
        assert answers == {
            queries[0]: 2,
            queries[1]: 4,
            queries[2]: None,
            queries[3]: None,
            queries[4]: 6,
        }
        # The undone answer never left the browser: one history row per query.
        assert session.scalar(select(func.count(PixelAnswer.id))) == 5
        task = session.get(LabelTask, task_id)
        assert task is not None and task.status == "done"
        mission = session.get(Mission, seeded.mission_id)
        assert mission is not None and mission.status == "training"
        assert session.scalar(select(func.count(Job.id)).where(Job.kind == "train")) == 1
