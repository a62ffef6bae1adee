"""Reads never wait for writers: every GET endpoint reads through the read-session dependency
(on SQLite a snapshot that takes neither the process's writer queue nor the write lock), and
so does the token check. Shown on a real SQLite file with its write lock held by another
connection, and by walking every route's dependencies."""

from __future__ import annotations

import sqlite3
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi import APIRouter
from fastapi.dependencies.models import Dependant
from fastapi.routing import APIRoute
from fastapi.testclient import TestClient

from service.api.deps import SessionDep, get_read_session, get_session
from service.app import create_app
from service.core.auth import Role, create_token
from service.core.settings import Settings
from tests.support.api import TINY_ENV, TINY_MISSION, meta, png


def _calls(dependant: Dependant) -> set[object]:
    found = {dependant.call}
    for sub in dependant.dependencies:
        found |= _calls(sub)
    return found


def _routes() -> list[APIRoute]:
    """Every route of the service's routers and of the plugins' (the annotator API)."""
    from service.api import console, environments, events, jobs, me, missions, models
    from service.api import pretraining
    from service.app import plugin_routers

    routers = [environments, events, missions, jobs, pretraining, models, console, me]
    every = [m.router for m in routers] + list(plugin_routers())
    return [r for router in every for r in router.routes if isinstance(r, APIRoute)]


def writing_gets(routes: list[APIRoute]) -> set[str]:
    return {r.path for r in routes if "GET" in r.methods and get_session in _calls(r.dependant)}


def test_no_get_takes_the_write_session() -> None:
    routes = _routes()
    gets = [r for r in routes if "GET" in r.methods]
    assert len(gets) > 20
    assert writing_gets(routes) == set()
    reading = {r.path for r in gets if get_read_session in _calls(r.dependant)}
    assert {"/missions/{mission_id}", "/environments/{env_id}/history"} <= reading


def test_the_walk_can_fail() -> None:
    """A GET taking the write session is caught (the walk does not pass vacuously)."""
    router = APIRouter()

    @router.get("/writes")
    def writes(session: SessionDep) -> None: ...

    assert writing_gets([r for r in router.routes if isinstance(r, APIRoute)]) == {"/writes"}


@pytest.fixture
def served(tmp_path: Path) -> Iterator[tuple[TestClient, dict[str, str], Settings]]:
    settings = Settings(data_dir=tmp_path / "data", profile="tiny", embedded_worker=False,
                        perception="inline", sqlite_busy_timeout_ms=200)
    with TestClient(create_app(settings), raise_server_exceptions=False) as client:
        runtime = client.app.state.runtime  # type: ignore[attr-defined]
        with runtime.sessions() as session:
            _p, token = create_token(session=session, role=Role.operator, name="op")
            session.commit()
        yield client, {"Authorization": f"Bearer {token}"}, settings


def test_reads_answer_while_another_writer_holds_the_lock(
    served: tuple[TestClient, dict[str, str], Settings],
) -> None:
    client, headers, settings = served
    env = client.post("/environments", json=TINY_ENV, headers=headers).json()
    mission = client.post(f"/environments/{env['id']}/missions", json=TINY_MISSION,
                          headers=headers).json()
    frame = client.post(f"/missions/{mission['id']}/frames", headers=headers,
                        files={"image": ("f.png", png(), "image/png")},
                        data={"meta": meta(0)})
    assert frame.status_code == 201, frame.text
    reads = [
        "/me",
        "/environments",
        f"/environments/{env['id']}",
        f"/environments/{env['id']}/missions",
        f"/environments/{env['id']}/history",
        f"/environments/{env['id']}/training-runs",
        f"/environments/{env['id']}/jobs",
        f"/environments/{env['id']}/model-versions",
        f"/environments/{env['id']}/model-activations",
        f"/environments/{env['id']}/maps/semantics.png",
        f"/missions/{mission['id']}",
        f"/missions/{mission['id']}/frames",
        f"/frames/{frame.json()['id']}",
        f"/frames/{frame.json()['id']}/image",
    ]
    writer = sqlite3.connect(str(settings.data_dir / "ipp.sqlite3"), isolation_level=None)
    try:
        writer.execute("BEGIN IMMEDIATE")  # another process is writing: the lock is held
        writer.execute("UPDATE principal SET name = name")
        for path in reads:
            started = time.monotonic()
            response = client.get(path, headers=headers)
            assert response.status_code == 200, (path, response.text)
            assert time.monotonic() - started < 5, path
        # A write does wait for the lock, and says so when it can't get it: the test holds it.
        refused = client.post("/environments", json={**TINY_ENV, "name": "other"},
                              headers=headers)
        assert refused.status_code == 503, refused.text  # not a 500
        assert refused.json()["error"] == "DatabaseBusy" and refused.headers["Retry-After"]
    finally:
        writer.execute("ROLLBACK")
        writer.close()
