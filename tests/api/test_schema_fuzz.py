"""Schemathesis against the service's own OpenAPI schema, over real HTTP to a uvicorn server
on loopback, with each role's token and with none: no response is a 5xx, and every response
(status code, body, content type, headers) matches the schema. Two phases: every operation
alone, and stateful sequences that feed one response's ids to the next request (the links
between operations that schemathesis infers from the schema: the area a POST made, its
missions, their frames, runs and tasks).

In the suite each operation gets ``IPP_FUZZ_EXAMPLES`` examples per role (default 2, about a
thousand requests in all) and each role ``IPP_FUZZ_SCENARIOS`` sequences (default 8) of up to
``IPP_FUZZ_STEPS`` calls (default 6); ``scripts/fuzz_api`` runs both with more before a
release and checks that at least 2000 requests were sent, some of them in sequences."""

from __future__ import annotations

import contextlib
import json
import os
from collections import Counter
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import schemathesis
from hypothesis import HealthCheck, Phase, settings
from hypothesis.errors import FlakyStrategyDefinition
from schemathesis.checks import (
    content_type_conformance,
    not_a_server_error,
    response_headers_conformance,
    response_schema_conformance,
    status_code_conformance,
)

from service.app import create_app
from service.core.settings import Settings
from tests.support.api import TINY_ENV, TINY_MISSION, meta, png
from tests.support.servers import LiveServer, live_server

pytestmark = pytest.mark.fuzz

EXAMPLES = int(os.environ.get("IPP_FUZZ_EXAMPLES", "2"))
SCENARIOS = int(os.environ.get("IPP_FUZZ_SCENARIOS", "8"))
STEPS = int(os.environ.get("IPP_FUZZ_STEPS", "6"))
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
    _as_sent(case)
    response = case.call(base_url=server.base_url, headers=tokens[role], timeout=120)
    _count(response)
    case.validate_response(response, checks=CHECKS)


@pytest.mark.parametrize("role", ROLES, ids=[r or "no-token" for r in ROLES])
def test_sequences_of_linked_calls_get_no_5xx(
    role: str | None, server: LiveServer, tokens: dict[str | None, dict[str, str]]
) -> None:
    headers = tokens[role]
    failures: list[str] = []

    class Sequences(schema.as_state_machine()):  # type: ignore[misc]
        def before_call(self, case: Any) -> None:
            _as_sent(case)

        def get_call_kwargs(self, case: Any) -> dict[str, Any]:
            return {"base_url": server.base_url, "headers": headers, "timeout": 120}

        def after_call(self, response: Any, case: Any) -> None:
            _count(response, stateful=True)

        def validate_response(self, response: Any, case: Any, **_kwargs: Any) -> None:
            # Each response is checked as it comes and its failure kept: replaying a
            # sequence against a server whose state has moved on is not a finding.
            try:
                case.validate_response(response, checks=CHECKS)
            except Exception as exc:  # collected, asserted below
                text = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
                failures.append(f"{case.method} {case.path} -> {response.status_code}: {text}")

    before = SENT["stateful"]
    # Hypothesis stops with FlakyStrategyDefinition where the live server's state differs
    # from the first run of a prefix it replays (an id made then is refused now); every
    # response up to there was checked.
    with contextlib.suppress(FlakyStrategyDefinition):
        Sequences.run(
            settings=settings(
                max_examples=SCENARIOS,
                stateful_step_count=STEPS,
                deadline=None,
                derandomize=True,
                database=None,
                phases=[Phase.generate],
                suppress_health_check=list(HealthCheck),
            )
        )
    assert SENT["stateful"] > before  # the sequences ran
    assert failures == []


def _as_sent(case: Any) -> None:
    """The role's token replaces any generated Authorization header; the event stream never
    ends by itself, so its JSON page (the same reads) is fuzzed instead."""
    case.headers = {k: v for k, v in (case.headers or {}).items() if k.lower() != "authorization"}
    if case.path == "/events":
        case.query = {**(case.query or {}), "format": "json"}


def _count(response: Any, *, stateful: bool = False) -> None:
    SENT["requests"] += 1
    SENT["stateful"] += stateful
    SENT[str(response.status_code)] += 1
