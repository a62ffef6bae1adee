"""The annotator page in a real headless Chromium against a real uvicorn server: sign in
with a token, answer by clicking and by keys, undo once, and find the answers stored; and
answers given while the server is unreachable kept through Pause, a reload and an expired
lease until the server has them."""

from __future__ import annotations

import datetime as dt
import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from sqlalchemy import func, select, update

from service.core.models import Job, LabelTask, Mission, PixelAnswer, PixelQuery, utcnow
from tests.support.browser import chromium_page, needs_chromium
from tests.support.seed import seed_labelling_mission
from tests.support.servers import LiveServer, live_server

pytestmark = pytest.mark.browser



@pytest.fixture
def server(tmp_path: Path) -> Iterator[LiveServer]:
    with live_server(tmp_path / "data") as live:
        yield live


@needs_chromium
def test_an_annotator_labels_a_task_in_the_browser(server: LiveServer) -> None:
    from playwright.sync_api import expect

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
    with chromium_page(errors) as page:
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


def _stored_answers(server: LiveServer, task_id: int) -> dict[int, int | None]:
    with server.session() as session:
        rows = session.execute(
            select(PixelQuery.id, PixelQuery.class_id).where(
                PixelQuery.task_id == task_id, PixelQuery.answered.is_(True)
            )
        ).all()
    return {q: c for q, c in rows}


def _lease_holder(server: LiveServer, task_id: int) -> int | None:
    with server.session() as session:
        task = session.get(LabelTask, task_id)
        assert task is not None
        return task.lease_holder_id


@needs_chromium
def test_answers_given_while_the_server_is_unreachable_survive_pause_and_reload(
    server: LiveServer,
) -> None:
    from playwright.sync_api import expect

    with server.session() as session:
        seeded = seed_labelling_mission(session, tasks=1, queries_per_task=14, size=64)
        session.commit()
        task_id = seeded.task_ids[0]
        queries = list(
            session.scalars(
                select(PixelQuery.id).where(PixelQuery.task_id == task_id).order_by(PixelQuery.id)
            )
        )
    token = server.token("annotator", name="offline-annotator")
    answers_path = "**/labeling/tasks/*/answers"

    def drop(route: Any) -> None:
        route.abort("connectionrefused")

    errors: list[str] = []
    with chromium_page(errors) as page:
        page.goto(f"{server.base_url}/labeling/")
        page.fill("#token", token)
        page.click("#start")
        where = page.locator("#where")
        idle_text = page.locator("#idle-text")
        expect(where).to_contain_text("query 1 of 14")

        # Two answers, then the server becomes unreachable, four more, and Pause.
        page.keyboard.press("2")
        page.keyboard.press("3")
        page.route(answers_path, drop)
        for key in "4561":
            page.keyboard.press(key)
        expect(where).to_contain_text("query 7 of 14")
        page.click("#pause")
        expect(page.locator("#idle-title")).to_have_text("Paused")
        expect(idle_text).to_contain_text("6 answers not saved yet")
        expect(idle_text).not_to_contain_text("are saved")
        assert _stored_answers(server, task_id) == {}

        # The server is back: the kept answers arrive, and only then is the task handed
        # back with the words that say so.
        page.unroute(answers_path)
        expect(idle_text).to_have_text(
            "Your answers are saved and the task is back in the queue.", timeout=40_000
        )
        first = dict(zip(queries[:6], [2, 3, 4, 5, 6, 1], strict=True))
        assert _stored_answers(server, task_id) == first
        assert _lease_holder(server, task_id) is None

        # Resume: the same task, eight open. Three answers, unreachable again, a reload.
        page.click("#resume")
        expect(where).to_contain_text("query 1 of 8")
        page.route(answers_path, drop)
        for key in "222":
            page.keyboard.press(key)
        expect(where).to_contain_text("query 4 of 8")
        page.reload()
        expect(page.locator("#idle-title")).to_have_text("Waiting for the server")
        # (The unloading page's keepalive send may have reached the server; unacknowledged,
        # the answers stay in the outbox all the same, and sending them again is harmless.)
        expect(idle_text).to_contain_text("3 answers not saved yet")

        page.unroute(answers_path)
        expect(where).to_contain_text("query 1 of 5", timeout=40_000)
        assert _stored_answers(server, task_id) == first | dict.fromkeys(queries[6:9], 2)
        with server.session() as session:  # one history row per answer: no doubles
            assert session.scalar(select(func.count(PixelAnswer.id))) == 9
        # Nothing is left in the page's outbox once the server has it all.
        outboxes = "Object.keys(localStorage).filter((k) => k.includes('outbox'))"
        assert page.evaluate(outboxes) == []
    assert errors == []


@needs_chromium
def test_answers_kept_past_their_lease_are_sent_when_nobody_took_the_task(
    server: LiveServer,
) -> None:
    from playwright.sync_api import expect

    with server.session() as session:
        seeded = seed_labelling_mission(session, tasks=2, queries_per_task=4, size=64)
        session.commit()
        task_id = seeded.task_ids[0]
    annotator = server.token("annotator", name="slow-annotator")
    operator = server.token("operator", name="console-operator")

    errors: list[str] = []
    with chromium_page(errors) as page:
        page.goto(f"{server.base_url}/labeling/")
        # Only annotators label: another role's token is refused at sign-in, by name.
        page.fill("#token", operator)
        page.click("#start")
        expect(page.locator("#login-error")).to_contain_text(
            "needs an annotator token; that token is an operator's"
        )
        page.fill("#token", annotator)
        page.click("#start")
        expect(page.locator("#where")).to_contain_text("query 1 of 4")
        page.keyboard.press("2")
        page.keyboard.press("5")
        with server.session() as session:  # the lease runs out before they are sent
            session.execute(
                update(LabelTask)
                .where(LabelTask.id == task_id)
                .values(lease_expires_at=utcnow() - dt.timedelta(seconds=1))
            )
            session.commit()
        page.click("#pause")
        expect(page.locator("#idle-text")).to_have_text(
            "Your answers are saved and the task is back in the queue."
        )
    assert errors == []
    assert sorted(_stored_answers(server, task_id).values()) == [2, 5]
    assert _lease_holder(server, task_id) is None
    with server.session() as session:  # the other task was not left leased
        other = session.get(LabelTask, seeded.task_ids[1])
        assert other is not None and other.lease_holder_id is None


@needs_chromium
def test_the_page_explains_itself_and_undo_goes_back_into_the_finished_task(
    server: LiveServer, tmp_path: Path
) -> None:
    """No instructions and no word on what each class covers (what counts as clutter?); Undo
    stopped at the task boundary, and an undone query did not say what its answer had been."""
    from playwright.sync_api import expect

    with server.session() as session:
        seeded = seed_labelling_mission(session, tasks=2, queries_per_task=2, size=64)
        session.commit()
        queries = {
            task_id: list(session.scalars(select(PixelQuery.id).where(
                PixelQuery.task_id == task_id).order_by(PixelQuery.id)))
            for task_id in seeded.task_ids
        }
    token = server.token("annotator", name="browser-annotator")
    errors: list[str] = []
    with chromium_page(errors) as page:
        page.goto(f"{server.base_url}/labeling/")
        page.fill("#token", token)
        page.click("#start")
        where, who = page.locator("#where"), page.locator("#who")
        expect(where).to_contain_text("query 1 of 2")
        expect(page.locator("#instructions")).to_have_text(
            "Which class is the pixel in the crosshair? Press its number (or click it), "
            "0 if you can't tell, Z to go back one.")  # one line of instructions
        glossary = page.locator("#glossary")
        expect(glossary.locator("dt")).to_have_text(
            ["impervious surfaces", "building", "low vegetation", "tree", "car", "clutter"])
        expect(glossary.locator("dd").last).to_contain_text("water, bare soil, containers")
        expect(page.locator('#classes button[data-class-id="6"]')).to_have_attribute(
            "title", re.compile("^Anything that is none of the above"))
        expect(page.locator("#undo")).to_be_disabled()

        first, second = seeded.task_ids
        expect(who).to_contain_text(f"task {first}")
        page.keyboard.press("2")  # building
        page.keyboard.press("5")  # car: the task is done, the next one comes
        expect(who).to_contain_text(f"task {second}", timeout=15_000)
        expect(where).to_contain_text("query 1 of 2")
        expect(page.locator("#undo")).to_be_enabled()

        # Undo at the first query of the next task: back to the last one of the first,
        # its answer said and marked.
        page.keyboard.press("z")
        expect(who).to_contain_text(f"task {first}")
        expect(where).to_contain_text("query 2 of 2")
        expect(page.locator("#status")).to_contain_text("(it was car) — answer it again")
        expect(page.locator("#had")).to_have_text("your answer was: car")
        expect(page.locator("#classes button.was")).to_have_attribute("data-class-id", "5")
        _shoot(page, tmp_path, "labeling-undo-across-tasks.png")
        page.keyboard.press("4")  # tree, instead: the first task changes, then back
        expect(who).to_contain_text(f"task {second}", timeout=15_000)
        expect(where).to_contain_text("query 1 of 2")
        expect(page.locator("#had")).to_have_text("")
        page.keyboard.press("1")
        page.keyboard.press("1")
        expect(page.locator("#idle-title")).to_have_text("No open tasks", timeout=15_000)
    assert errors == []
    with server.session() as session:
        answers = dict(session.execute(select(PixelQuery.id, PixelQuery.class_id).where(
            PixelQuery.task_id.in_(seeded.task_ids))).all())
        history = session.scalars(select(PixelAnswer.class_id).where(
            PixelAnswer.query_id == queries[first][1]).order_by(PixelAnswer.id)).all()
        mission = session.get(Mission, seeded.mission_id)
    assert answers == {queries[first][0]: 2, queries[first][1]: 4,
                       queries[second][0]: 1, queries[second][1]: 1}
    assert list(history) == [5, 4]
    assert mission is not None and mission.status != "labelling"  # both tasks done


def _shoot(page: Any, tmp_path: Path, name: str) -> None:
    page.screenshot(path=str(tmp_path / name), full_page=True)
