"""Schemathesis against the service's own OpenAPI schema, over real HTTP to a uvicorn server
on loopback, with each role's token and with none: no response is a 5xx, and every response
(status code, body, content type, headers) matches the schema.

In the suite each operation gets ``IPP_FUZZ_EXAMPLES`` examples per role (default 2, about a
thousand requests in all); ``scripts/fuzz_api`` runs it with more before a release and
checks that at least 2000 requests were sent."""

from __future__ import annotations

import json
import os
from collections import Counter
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import schemathesis
from hypothesis import HealthCheck, settings
from schemathesis.checks import (
    content_type_conformance,
    not_a_server_error,
    response_headers_conformance,
    response_schema_conformance,
    status_code_conformance,
)

from service.app import create_app
from service.core.settings import Settings
from tests.helpers import TINY_ENV, TINY_MISSION, meta, png
from tests.live_server import LiveServer, live_server

pytestmark = pytest.mark.fuzz

EXAMPLES = int(os.environ.get("IPP_FUZZ_EXAMPLES", "2"))
ROLES = ["operator", "vehicle", "annotator", None]
CHECKS = [
    not_a_server_error,
    status_code_conformance,
    content_type_conformance,
    response_headers_conformance,
    response_schema_conformance,
]
# The schema is the app's own, exactly as it serves it at /openapi.json.
schema = schemathesis.openapi.from_dict(
    create_app(Settings(profile="tiny", embedded_worker=False)).openapi()
)
SENT: Counter[str] = Counter()


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    import httpx

    with live_server(tmp_path_factory.mktemp("fuzz")) as live:
        # Something for the ids to find: an area, a mission with a frame, a label task.
        op = {"Authorization": f"Bearer {live.token('operator')}"}
        with httpx.Client(base_url=live.base_url, headers=op, timeout=60) as http:
            env = http.post("/environments", json=TINY_ENV).json()
            mission = http.post(f"/environments/{env['id']}/missions", json=TINY_MISSION).json()
            http.post(f"/missions/{mission['id']}/frames",
                      files={"image": ("f.png", png(), "image/png")}, data={"meta": meta(0)})
        yield live
    summary = os.environ.get("IPP_FUZZ_SUMMARY")
    if summary:
        Path(summary).write_text(json.dumps(dict(SENT)))


@pytest.fixture(scope="module")
def tokens(server: LiveServer) -> dict[str | None, dict[str, str]]:
    out: dict[str | None, dict[str, str]] = {None: {}}
    for role in ROLES:
        if role is not None:
            out[role] = {"Authorization": f"Bearer {server.token(role)}"}
    return out


@pytest.mark.parametrize("role", ROLES, ids=[r or "no-token" for r in ROLES])
@schema.parametrize()
@settings(max_examples=EXAMPLES, deadline=None, derandomize=True,
          suppress_health_check=list(HealthCheck))
def test_no_5xx_and_every_response_matches_the_schema(
    case: Any, role: str | None, server: LiveServer, tokens: dict[str | None, dict[str, str]]
) -> None:
    headers = dict(case.headers or {})
    headers.pop("Authorization", None)
    headers.update(tokens[role])
    if case.path == "/events":
        # The stream never ends by itself; its JSON page (the same reads) is fuzzed instead.
        case.query["format"] = "json"
    response = case.call(base_url=server.base_url, headers=headers, timeout=120)
    SENT["requests"] += 1
    SENT[str(response.status_code)] += 1
    case.validate_response(response, checks=CHECKS)
