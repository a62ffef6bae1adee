"""The console and the annotator page share one script (/static/ipp.js: the API call, the
token, the status line, signing out) and one base stylesheet (/static/base.css), in a real
headless Chromium against a real uvicorn server. They had drifted apart: the annotator page
kept its token in localStorage (on disk, for every tab) and signed out on a 403, the
console kept it in sessionStorage and did not.

The rule both follow now: the token lives in sessionStorage (this tab only); a 401 (the
token is unknown, revoked or expired) signs out and says why; a 403 (a valid token whose
role may not do this) is said where it happened, and the page stays signed in."""

from __future__ import annotations

import contextlib
import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from sqlalchemy import select, update

from service.core.auth import revoke_token
from service.core.models import Principal
from tests.support.api import TINY_ENV
from tests.support.browser import chromium_page, needs_chromium
from tests.support.seed import seed_labelling_mission
from tests.support.servers import LiveServer, live_server

ROOT = Path(__file__).resolve().parents[2]
PAGE_SCRIPTS = {
    "console": ROOT / "service/static/console/console.js",
    "labeling": ROOT / "labeling_api/static/app.js",
}
TOKEN_KEYS = {"console": "ipp.console.token", "labeling": "ipp.labeling.token"}
SIGN_IN = {"console": "#signin", "labeling": "#start"}


@pytest.fixture
def server(tmp_path: Path) -> Iterator[LiveServer]:
    with live_server(tmp_path / "data") as live:
        yield live


def test_neither_page_carries_its_own_api_call_token_store_or_status_line() -> None:
    shared = (ROOT / "service/static/shared/ipp.js").read_text()
    for needle in (
        "class ApiError",
        "async function api(",
        "function setStatus(",
        "function signOut(",
    ):
        assert needle in shared
    for page, path in PAGE_SCRIPTS.items():
        text = path.read_text()
        for needle in (
            "class ApiError",
            "function api(",
            "function setStatus(",
            "function signOut(",
            "Authorization",
            "localStorage.setItem(TOKEN",
            "localStorage.getItem(TOKEN",
            "sessionStorage.setItem(TOKEN",
        ):
            assert needle not in text, f"{page}: {needle!r} is the shared script's"


def test_the_shared_files_are_served_by_name_only(server: LiveServer) -> None:
    with httpx.Client(base_url=server.base_url, timeout=30) as http:
        script = http.get("/static/ipp.js")
        assert script.status_code == 200
        assert script.headers["content-type"].startswith("text/javascript")
        assert "sessionStorage" in script.text
        style = http.get("/static/base.css")
        assert style.status_code == 200 and style.headers["content-type"].startswith("text/css")
        for name in ("../app.py", "..%2Fapp.py", "console.js", "nope.js"):
            assert http.get(f"/static/{name}").status_code == 404
        for page in ("/console/", "/labeling/"):
            html = http.get(page).text
            # the shared files first: the page's own script and style build on them
            own_css, own_js = re.findall(rf'"({page}static/[a-z]+\.(?:css|js))"', html)
            assert html.index('"/static/base.css"') < html.index(own_css)
            assert html.index('"/static/ipp.js"') < html.index(own_js)


def _loaded(page: Any) -> list[str]:
    return page.evaluate(
        "performance.getEntriesByType('resource').map((e) => new URL(e.name).pathname)"
    )


def _storage(page: Any, kind: str) -> dict[str, str]:
    return page.evaluate(f"Object.fromEntries(Object.entries({kind}))")


@needs_chromium
@pytest.mark.browser
def test_both_pages_load_the_shared_script_and_keep_the_token_for_the_tab_only(
    server: LiveServer,
) -> None:
    from playwright.sync_api import expect

    with server.session() as session:
        seed_labelling_mission(session, tasks=1, queries_per_task=3, size=32)
        session.commit()
    tokens = {"console": server.token("operator"), "labeling": server.token("annotator")}
    errors: list[str] = []
    with chromium_page(errors) as page:
        for name, token in tokens.items():
            page.goto(f"{server.base_url}/{name}/")
            expect(page.locator("#login")).to_be_visible()
            loaded = _loaded(page)
            assert "/static/ipp.js" in loaded and "/static/base.css" in loaded, loaded
            assert page.evaluate("typeof IPP.api") == "function"
            # no page-level copy of the shared code is defined next to it
            assert page.evaluate("typeof ApiError") == "undefined"
            # the shared stylesheet's base is in force (its focus ring colour)
            assert (
                page.evaluate(
                    "getComputedStyle(document.documentElement).getPropertyValue('--focus')"
                ).strip()
                == "#1d4ed8"
            )

            page.fill("#token", token)
            page.click(SIGN_IN[name])
            expect(page.locator("#signout")).to_be_visible()
            assert _storage(page, "sessionStorage").get(TOKEN_KEYS[name]) == token
            assert token not in _storage(page, "localStorage").values()
            page.reload()  # the tab keeps it: straight back in
            expect(page.locator("#signout")).to_be_visible()
            expect(page.locator("#login")).to_be_hidden()

            page.click("#signout")
            expect(page.locator("#login")).to_be_visible()
            assert TOKEN_KEYS[name] not in _storage(page, "sessionStorage")

        # A token an older annotator page left in localStorage: moved to the tab, off disk.
        page.evaluate(f"localStorage.setItem('ipp.labeling.token', '{tokens['labeling']}')")
        page.reload()
        expect(page.locator("#signout")).to_be_visible()
        assert "ipp.labeling.token" not in _storage(page, "localStorage")
        assert _storage(page, "sessionStorage")["ipp.labeling.token"] == tokens["labeling"]
    assert errors == []


def _set_role(server: LiveServer, name: str, role: str) -> None:
    with server.session() as session:
        session.execute(update(Principal).where(Principal.name == name).values(role=role))
        session.commit()


def _revoke(server: LiveServer, name: str) -> None:
    with server.session() as session:
        revoke_token(session=session, who=name)
        session.commit()


@needs_chromium
@pytest.mark.browser
def test_the_console_says_a_403_and_signs_out_on_a_401(server: LiveServer) -> None:
    from playwright.sync_api import TimeoutError as PlaywrightTimeout
    from playwright.sync_api import expect

    operator = server.token("operator", name="op-403")
    with httpx.Client(
        base_url=server.base_url, timeout=30, headers={"Authorization": f"Bearer {operator}"}
    ) as http:
        assert http.post("/environments", json=TINY_ENV).status_code == 201
    errors: list[str] = []
    with chromium_page(errors) as page:
        page.goto(f"{server.base_url}/console/")
        page.fill("#token", operator)
        page.click("#signin")
        expect(page.locator("#area-title")).to_contain_text(TINY_ENV["name"])

        # 403: the token is valid, its role (now vehicle) may not queue a training.
        _set_role(server, "op-403", "vehicle")
        page.click("#train-queue")
        expect(page.locator("#train-error")).to_contain_text("Role 'vehicle' may not do this")
        expect(page.locator("#app")).to_be_visible()
        expect(page.locator("#login")).to_be_hidden()
        assert _storage(page, "sessionStorage")[TOKEN_KEYS["console"]] == operator

        # 401: the token is revoked: signed out, saying why, the token gone from the tab.
        _set_role(server, "op-403", "operator")
        _revoke(server, "op-403")
        # The click meets the 401, unless the page met it first: its event stream ends with
        # the token and the page re-reads the area (CI saw that under load). Either way it
        # must end signed out, saying why.
        with contextlib.suppress(PlaywrightTimeout):
            page.locator("#train-queue").click(timeout=3000)
        expect(page.locator("#login")).to_be_visible()
        expect(page.locator("#app")).to_be_hidden()
        expect(page.locator("#login-error")).to_contain_text("was revoked")
        assert TOKEN_KEYS["console"] not in _storage(page, "sessionStorage")
    assert errors == []


@needs_chromium
@pytest.mark.browser
def test_the_annotator_page_says_a_403_keeps_the_answers_and_signs_out_on_a_401(
    server: LiveServer,
) -> None:
    from playwright.sync_api import expect

    with server.session() as session:
        seeded = seed_labelling_mission(session, tasks=1, queries_per_task=2, size=32)
        session.commit()
    annotator = server.token("annotator", name="ann-403")
    errors: list[str] = []
    with chromium_page(errors) as page:
        page.goto(f"{server.base_url}/labeling/")
        page.fill("#token", annotator)
        page.click("#start")
        expect(page.locator("#where")).to_contain_text("query 1 of 2")

        # 403 on sending the answers (the role is now vehicle): said, the page stays
        # signed in, the answers stay in the outbox.
        _set_role(server, "ann-403", "vehicle")
        page.keyboard.press("2")
        page.keyboard.press("3")
        expect(page.locator("#status")).to_contain_text("Role 'vehicle' may not do this")
        expect(page.locator("#status")).to_contain_text("kept in this browser")
        expect(page.locator("#login")).to_be_hidden()
        assert _storage(page, "sessionStorage")[TOKEN_KEYS["labeling"]] == annotator
        outbox = [k for k in _storage(page, "localStorage") if "outbox" in k]
        assert len(outbox) == 1

        # 401 (revoked): signed out, saying why and that the answers are kept.
        _set_role(server, "ann-403", "annotator")
        _revoke(server, "ann-403")
        page.reload()
        expect(page.locator("#login")).to_be_visible()
        expect(page.locator("#login-error")).to_contain_text("was revoked")
        assert TOKEN_KEYS["labeling"] not in _storage(page, "sessionStorage")
        with server.session() as session:
            answered = session.scalars(
                select(Principal.id).where(Principal.name == "ann-403")
            ).all()
        assert answered  # the principal row stays (answers keep their author)
    assert errors == []
    assert seeded.task_ids
