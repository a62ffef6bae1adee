"""The access matrix (issue 11): every route of the app x no token, malformed headers, a
revoked token (where revocation exists) and each role. Who may call what is written out
below, once; a route the table does not name fails the test, so a new route has to say."""

from __future__ import annotations

import re
from collections.abc import Callable
from typing import Any

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

import service.core.auth as auth
from service.core.models import Principal
from tests.support.api import TINY_ENV, TINY_MISSION, meta, png
from tests.support.seed import seed_labelling_mission

Headers = dict[str, str]
ANY = frozenset({"operator", "vehicle", "annotator"})
OP, OP_VEHICLE, ANNOTATOR = frozenset({"operator"}), frozenset({"operator", "vehicle"}), frozenset({"annotator"})
PUBLIC = None  # no token needed

ACCESS: dict[tuple[str, str], frozenset[str] | None] = {
    ("GET", "/health"): PUBLIC,
    ("GET", "/me"): ANY,
    ("GET", "/labeling"): PUBLIC,
    ("GET", "/labeling/"): PUBLIC,
    ("GET", "/labeling/static/{name}"): PUBLIC,
    ("POST", "/environments"): OP,
    ("GET", "/environments"): ANY,
    ("GET", "/environments/{env_id}"): ANY,
    ("POST", "/environments/{env_id}/evaluation-images"): OP,
    ("POST", "/environments/{env_id}/pretraining-images"): OP,
    ("POST", "/environments/{env_id}/pretraining-runs"): OP,
    ("PUT", "/environments/{env_id}/pretraining-classes"): OP,
    ("GET", "/environments/{env_id}/pretraining-classes"): ANY,
    ("GET", "/pretraining-runs/{run_id}"): ANY,
    ("GET", "/environments/{env_id}/maps/{layer}.png"): ANY,
    ("GET", "/environments/{env_id}/history"): ANY,
    ("POST", "/environments/{env_id}/missions"): OP_VEHICLE,
    ("GET", "/missions/{mission_id}"): ANY,
    ("POST", "/missions/{mission_id}/frames"): OP_VEHICLE,
    ("GET", "/missions/{mission_id}/next-waypoint"): OP_VEHICLE,
    ("POST", "/missions/{mission_id}/complete"): OP_VEHICLE,
    ("POST", "/missions/{mission_id}/abort"): OP_VEHICLE,
    ("GET", "/frames/{frame_id}"): ANY,
    ("GET", "/frames/{frame_id}/image"): ANY,
    ("POST", "/environments/{env_id}/training-runs"): OP,
    ("GET", "/environments/{env_id}/training-runs"): ANY,
    ("GET", "/environments/{env_id}/jobs"): ANY,
    ("GET", "/training-runs/{run_id}"): ANY,
    ("GET", "/training-runs/{run_id}/epochs"): ANY,
    ("POST", "/training-runs/{run_id}/cancel"): OP,
    ("POST", "/pretraining-runs/{run_id}/cancel"): OP,
    ("POST", "/labeling/tasks/lease"): ANNOTATOR,
    ("POST", "/labeling/tasks/{task_id}/answers"): ANNOTATOR,
    ("PUT", "/labeling/tasks/{task_id}/mask"): ANNOTATOR,
    ("POST", "/labeling/tasks/{task_id}/release"): ANNOTATOR,
    ("GET", "/labeling/tasks/{task_id}/image"): frozenset({"annotator", "operator"}),
    ("GET", "/labeling/progress"): frozenset({"annotator", "operator"}),
    ("GET", "/labeling/annotators"): OP,
    ("GET", "/missions/{mission_id}/labels"): OP,
    ("GET", "/environments/{env_id}/missions"): ANY,
    ("GET", "/missions/{mission_id}/frames"): ANY,
    ("GET", "/environments/{env_id}/model-versions"): ANY,
    ("POST", "/environments/{env_id}/model-versions/{model_version_id}/activate"): OP,
    ("GET", "/environments/{env_id}/model-activations"): ANY,
    ("GET", "/console"): PUBLIC,
    ("GET", "/console/"): PUBLIC,
    ("GET", "/console/static/{name}"): PUBLIC,
    ("GET", "/static/{name}"): PUBLIC,
    ("GET", "/events"): ANY,
}
# Query parameters a route is called with here (the event stream: its JSON page, which ends).
QUERY: dict[str, dict[str, str]] = {"/events": {"format": "json"}}

# Columns without a role: (name, make the Authorization header from a valid token).
BAD_HEADERS: dict[str, Callable[[str], Headers]] = {
    "no token": lambda _t: {},
    "empty bearer": lambda _t: {"Authorization": "Bearer "},
    "bare token": lambda t: {"Authorization": t},
    "other scheme": lambda t: {"Authorization": f"Basic {t}"},
    "unknown token": lambda _t: {"Authorization": "Bearer not-a-token-anyone-holds"},
}


# Routes left out of the OpenAPI schema (the annotator page and its files).
HIDDEN = [("GET", "/labeling"), ("GET", "/labeling/"), ("GET", "/labeling/static/{name}"),
          ("GET", "/console"), ("GET", "/console/"), ("GET", "/console/static/{name}"),
          ("GET", "/static/{name}")]


def routes(client: TestClient) -> list[tuple[str, str]]:
    """Every route: those of the app's OpenAPI schema, and the hidden ones."""
    paths = client.get("/openapi.json").json()["paths"]
    return [(m.upper(), p) for p, item in paths.items() for m in item] + HIDDEN


def test_the_table_names_every_route(client: TestClient) -> None:
    missing = sorted(set(routes(client)) - set(ACCESS))
    assert missing == [], f"say who may call these routes in ACCESS: {missing}"
    assert sorted(set(ACCESS) - set(routes(client))) == []


@pytest.fixture
def ids(client: TestClient, operator: Headers, db_sessions: sessionmaker[Session]) -> dict[str, Any]:
    env = client.post("/environments", json=TINY_ENV, headers=operator).json()
    mission = client.post(f"/environments/{env['id']}/missions", json=TINY_MISSION,
                          headers=operator).json()
    frame = client.post(f"/missions/{mission['id']}/frames", headers=operator,
                        files={"image": ("f.png", png(), "image/png")},
                        data={"meta": meta(0)}).json()
    run = client.post(f"/environments/{env['id']}/training-runs", headers=operator).json()
    with db_sessions() as session:
        seeded = seed_labelling_mission(session, tasks=1, queries_per_task=3)
        session.commit()
    return {"env_id": env["id"], "mission_id": mission["id"], "frame_id": frame["id"],
            "run_id": run["id"], "task_id": seeded.task_ids[0], "layer": "semantics",
            "name": "app.js", "model_version_id": 1}


def call(client: TestClient, method: str, path: str, ids: dict[str, Any], headers: Headers) -> Any:
    url = re.sub(r"\{(\w+)\}", lambda m: str(ids[m.group(1)]), path)
    return client.request(method, url, headers=headers, params=QUERY.get(path))


def revoked_token(make_token: Callable[[str], str], db_sessions: sessionmaker[Session],
                  role: str) -> str:
    token = make_token(role)
    with db_sessions() as session:
        principal = session.scalars(
            select(Principal).where(Principal.token_hash == auth.hash_token(token))
        ).one()
        auth.revoke_token(session=session, who=str(principal.id))  # type: ignore[attr-defined]
        session.commit()
    return token


COLUMNS = [*BAD_HEADERS, "revoked", "operator", "vehicle", "annotator"]


@pytest.mark.parametrize("column", COLUMNS)
def test_access_matrix(
    client: TestClient, make_token: Callable[[str], str], db_sessions: sessionmaker[Session],
    ids: dict[str, Any], column: str,
) -> None:
    if column == "revoked" and not hasattr(auth, "revoke_token"):
        pytest.skip("no token revocation in this build (ipp token revoke)")
    if column == "bare token" and not hasattr(auth, "revoke_token"):
        pytest.xfail("the 401 echoes a bare token until item 7 (h11b: tokens) is merged")
    token = make_token("operator")
    if column in BAD_HEADERS:
        headers = BAD_HEADERS[column](token)
    elif column == "revoked":
        token = revoked_token(make_token, db_sessions, "operator")
        headers = {"Authorization": f"Bearer {token}"}
    else:
        token = make_token(column)
        headers = {"Authorization": f"Bearer {token}"}
    wrong = []
    for method, path in routes(client):
        allowed = ACCESS[(method, path)]
        r = call(client, method, path, ids, headers)
        assert r.status_code < 500, (method, path, column, r.status_code, r.text)
        if r.headers.get("content-type", "").startswith("application/json") and r.status_code >= 400:
            body = r.json()
            assert set(body) == {"error", "detail"}, (method, path, body)
            assert token not in body["detail"], (method, path, "echoes the token")
        if allowed is PUBLIC:
            ok = r.status_code not in (401, 403)
        elif column in ("operator", "vehicle", "annotator"):
            ok = (r.status_code not in (401, 403)) if column in allowed else r.status_code == 403
        else:
            ok = r.status_code == 401
        if not ok:
            wrong.append((method, path, r.status_code))
    assert wrong == [], f"{column}: {wrong}"
