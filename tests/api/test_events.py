"""GET /events: a tiny flight's real events as one JSON page (both backends), the refusals,
and the stream itself on a real uvicorn server: delivered as they happen, resumed with
Last-Event-ID without a loss or a repeat, and no obstacle to a SIGTERM'd `ipp serve`."""

from __future__ import annotations

import json
import os
import signal
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from fastapi.testclient import TestClient
from sqlalchemy.orm import Session, sessionmaker

from mission_sim.station import free_port, wait_for_health
from service.core.auth import Role, create_token
from service.core.db import make_engine, unit_of_work
from service.core.events import record_event
from service.core.models import Environment
from service.core.settings import Settings
from tests.support.api import TINY_ENV, TINY_MISSION, meta, png
from tests.support.servers import LiveServer, live_server, spawn_serve

Headers = dict[str, str]


def page(client: TestClient, headers: Headers, **params: Any) -> dict[str, Any]:
    response = client.get("/events", params={"format": "json", **params}, headers=headers)
    assert response.status_code == 200, response.text
    body: dict[str, Any] = response.json()
    return body


def post_frame(client: TestClient, headers: Headers, mission_id: int, seq: int,
               pose: dict[str, float], kind: str = "waypoint") -> dict[str, Any]:
    r = client.post(f"/missions/{mission_id}/frames", headers=headers,
                    files={"image": ("f.png", png(seed=seq), "image/png")},
                    data={"meta": meta(seq, pose["x"], pose["y"], pose["z"], kind)})
    assert r.status_code == 201, r.text
    body: dict[str, Any] = r.json()
    return body


def test_a_tiny_flight_and_its_labelling_are_told_in_order(
    client: TestClient, operator: Headers, vehicle: Headers, annotator: Headers,
    complete: Callable[..., Any],
) -> None:
    env_id = client.post("/environments", json=TINY_ENV, headers=operator).json()["id"]
    other = client.post("/environments", json={**TINY_ENV, "name": "other"},
                        headers=operator).json()["id"]
    spec = {**TINY_MISSION, "human_strategy": "random", "human_alpha": 5,
            "pseudo_strategy": "none"}
    mission = client.post(f"/environments/{env_id}/missions", json=spec, headers=vehicle).json()
    client.post(f"/environments/{other}/missions", json=spec, headers=vehicle)
    first = post_frame(client, vehicle, mission["id"], 0, mission["start_pose"])
    step = client.get(f"/missions/{mission['id']}/next-waypoint", headers=vehicle).json()
    again = client.get(f"/missions/{mission['id']}/next-waypoint", headers=vehicle).json()
    assert again == step  # asked twice, granted (and told) once
    second = post_frame(client, vehicle, mission["id"], 1, step["pose"])
    complete(mission["id"], vehicle)
    task = client.post("/labeling/tasks/lease", headers=annotator).json()
    queries = [q["id"] for q in task["queries"]]
    half = len(queries) // 2
    for chunk in (queries[:half], queries[half:]):
        body = [{"query_id": q, "class_id": 1} for q in chunk]
        r = client.post(f"/labeling/tasks/{task['id']}/answers", json=body, headers=annotator)
        assert r.status_code == 200, r.text

    got = page(client, operator, environment_id=env_id, limit=1000)
    events = got["events"]
    assert {e["environment_id"] for e in events} == {env_id}
    assert got["last_id"] >= events[-1]["id"]
    ids = [e["id"] for e in events]
    assert ids == sorted(ids) and len(set(ids)) == len(ids)
    kinds = [e["kind"] for e in events]
    m = mission["id"]

    def data(kind: str) -> list[dict[str, Any]]:
        return [e["data"] for e in events if e["kind"] == kind]

    assert [d["status"] for d in data("mission.status")] == [
        "flying", "completing", "labelling"]
    assert data("frame.stored") == [
        {"mission_id": m, "frame_id": first["id"], "seq": 0, "frame_kind": "waypoint"},
        {"mission_id": m, "frame_id": second["id"], "seq": 1, "frame_kind": "waypoint"},
    ]
    fused = [f for d in data("frame.fused") for f in d["frame_ids"]]
    assert fused == [first["id"], second["id"]]  # inline perception: each told once
    assert all(d["mission_id"] == m and d["map_version"] is None for d in data("frame.fused"))
    planned = data("waypoint.planned")
    assert planned[0]["pose"] == step["pose"] and planned[0]["eta_s"] == step["eta_s"]
    assert planned[0]["budget_left_s"] == step["budget_left_s"]
    assert len(planned) == 1
    (created,) = data("tasks.created")
    assert created == {"mission_id": m, "tasks": 2, "queries": 10}
    progress = data("labeling.progress")
    assert [(p["answered"], p["total"]) for p in progress] == [(half, 10), (len(queries), 10)]
    assert progress[-1]["tasks_done"] == 1 and progress[-1]["tasks"] == 2
    # The order of what happened.
    order = [kinds.index(k) for k in ("frame.stored", "frame.fused", "waypoint.planned",
                                      "tasks.created", "labeling.progress")]
    assert order == sorted(order)
    # Resuming after any id gives exactly the rest.
    cut = ids[len(ids) // 2]
    rest = page(client, operator, environment_id=env_id, after=cut, limit=1000)["events"]
    assert [e["id"] for e in rest] == [i for i in ids if i > cut]
    # Pages: the limit, and last_id to go on from.
    first_page = page(client, operator, environment_id=env_id, limit=3)
    assert [e["id"] for e in first_page["events"]] == ids[:3]
    assert first_page["last_id"] == ids[2]
    # Accept: application/json is the JSON page too.
    r = client.get("/events", params={"environment_id": env_id, "limit": 2},
                   headers={**annotator, "Accept": "application/json"})
    assert [e["id"] for e in r.json()["events"]] == ids[:2]


def test_a_finished_flight_tells_its_end_once(
    client: TestClient, operator: Headers, vehicle: Headers
) -> None:
    env_id = client.post("/environments", json=TINY_ENV, headers=operator).json()["id"]
    # A budget too small for any waypoint: the first ask is the end.
    mission = client.post(f"/environments/{env_id}/missions",
                          json={**TINY_MISSION, "budget_s": 0.5}, headers=vehicle).json()
    post_frame(client, vehicle, mission["id"], 0, mission["start_pose"])
    for _ in range(2):
        body = client.get(f"/missions/{mission['id']}/next-waypoint", headers=vehicle).json()
        assert body["done"] is True
    planned = [e for e in page(client, operator, environment_id=env_id)["events"]
               if e["kind"] == "waypoint.planned"]
    assert [e["data"] for e in planned] == [
        {"mission_id": mission["id"], "done": True, "budget_left_s": 0.5}]


def test_refusals_name_the_bad_value(client: TestClient, operator: Headers) -> None:
    def refused(status: int, needle: str, headers: Headers | None = None,
                **params: Any) -> None:
        r = client.get("/events", params={"format": "json", **params},
                       headers={**operator, **(headers or {})})
        assert r.status_code == status, r.text
        body = r.json()
        assert set(body) == {"error", "detail"} and needle in body["detail"], body

    refused(422, "-1", after=-1)
    refused(422, "0", limit=0)
    refused(422, "5000", limit=5000)
    refused(422, "abc", after="abc")
    refused(404, "Environment 999", environment_id=999)
    refused(422, "'x1'", headers={"Last-Event-ID": "x1"})
    refused(422, "'-3'", headers={"Last-Event-ID": "-3"})
    # Past Python's int-conversion limit, and a digit that is not ASCII: 422, not 500.
    refused(422, "Last-Event-ID '1111", headers={"Last-Event-ID": "1" * 4301})
    # '²' (latin-1 on the wire, as HTTP/1.1 header bytes are read): str.isdigit says yes.
    refused(422, "Last-Event-ID", headers={"Last-Event-ID": "²".encode("latin-1")})  # type: ignore[dict-item]
    refused(422, "xml", format="xml")
    assert client.get("/events").status_code == 401
    assert client.get("/events", headers={"Authorization": "Bearer nope"}).status_code == 401


# ---- the stream, on a real server ----------------------------------------------------------


def read_events(lines: Iterator[str], count: int, timeout_s: float = 20.0
                ) -> list[dict[str, Any]]:
    """Parse ``count`` events from an open stream (comments and retry lines skipped)."""
    events: list[dict[str, Any]] = []
    fields: dict[str, str] = {}
    deadline = time.monotonic() + timeout_s
    for line in lines:
        assert time.monotonic() < deadline, f"only {len(events)} of {count} events came"
        if line == "":
            if "data" in fields:
                event = json.loads(fields["data"])
                assert fields["id"] == str(event["id"]) and fields["event"] == event["kind"]
                events.append(event)
                if len(events) == count:
                    return events
            fields = {}
        elif not line.startswith(":"):
            name, _, value = line.partition(": ")
            fields[name] = value
    raise AssertionError(f"the stream ended after {len(events)} of {count} events")


@pytest.fixture
def server(tmp_path: Path) -> Iterator[LiveServer]:
    with live_server(tmp_path / "data") as live:
        yield live


def add_environment(live: LiveServer, name: str) -> int:
    with unit_of_work(sessionmaker(bind=live.engine)) as session:
        env = Environment(name=name, width_m=10.0, height_m=10.0, resolution_m=1.0,
                          classes=[{"id": 0, "name": "void", "color": [0, 0, 0]}])
        session.add(env)
        session.flush()
        return env.id


def record(live: LiveServer, env_id: int | None, n: int, start: int = 0) -> None:
    """``n`` events, each in a transaction of its own (as the service writes them)."""
    for i in range(start, start + n):
        with Session(live.engine) as session:
            record_event(session, kind="job.epoch", environment_id=env_id, job_id=1,
                         epoch=i, epochs=99, val_miou=None)
            session.commit()


def test_the_stream_resumes_from_last_event_id_losing_and_repeating_nothing(
    server: LiveServer,
) -> None:
    env_id = add_environment(server, "a")
    other = add_environment(server, "b")
    headers = {"Authorization": f"Bearer {server.token('annotator')}"}
    url = f"{server.base_url}/events"
    record(server, env_id, 3)
    with httpx.Client(timeout=30) as http:
        with http.stream("GET", url, params={"environment_id": env_id}, headers=headers) as r:
            assert r.status_code == 200
            assert r.headers["content-type"].startswith("text/event-stream")
            lines = r.iter_lines()
            seen = read_events(lines, 3)
            # Recorded while the stream is open: delivered as they commit.
            record(server, other, 2)
            record(server, env_id, 2, start=3)
            seen += read_events(lines, 2, timeout_s=5)
            # Disconnect mid-stream: these are recorded while no one listens.
        record(server, env_id, 4, start=5)
        record(server, other, 1)
        resume = {**headers, "Last-Event-ID": str(seen[-1]["id"])}
        with http.stream("GET", url, params={"environment_id": env_id, "limit": 4},
                         headers=resume) as r:
            lines = r.iter_lines()
            seen += read_events(lines, 4)
            assert list(lines) == []  # the limit ends the stream: nothing repeated after it
    assert [e["data"]["epoch"] for e in seen] == list(range(9))
    assert all(e["environment_id"] == env_id for e in seen)
    ids = [e["id"] for e in seen]
    assert ids == sorted(set(ids))
    assert {"id", "kind", "environment_id", "created_at", "data"} == set(seen[0])


def _read_until_end(lines: Iterator[str], timeout_s: float) -> tuple[list[str], float]:
    """Every line until the server ends the stream, and how long that took."""
    started, seen = time.monotonic(), []
    for line in lines:
        seen.append(line)
        assert time.monotonic() - started < timeout_s, f"still open after {timeout_s} s"
    return seen, time.monotonic() - started


@pytest.mark.parametrize("how", ["revoked", "expired"])
def test_an_open_stream_ends_within_seconds_of_its_token_ending(
    server: LiveServer, how: str
) -> None:
    env_id = add_environment(server, "a")
    name = f"annotator-{how}"
    expires = None
    if how == "expired":
        import datetime as dt

        expires = dt.datetime.now(dt.UTC) + dt.timedelta(seconds=3)
    with Session(server.engine) as session:
        _principal, token = create_token(session=session, role=Role.annotator, name=name,
                                         expires_at=expires)
        session.commit()
    headers = {"Authorization": f"Bearer {token}"}
    with httpx.Client(timeout=20) as http, http.stream(
        "GET", f"{server.base_url}/events", params={"environment_id": env_id}, headers=headers
    ) as r:
        assert r.status_code == 200
        lines = r.iter_lines()
        record(server, env_id, 1)
        assert len(read_events(lines, 1, timeout_s=5)) == 1
        if how == "revoked":
            from service.core.auth import revoke_token

            with Session(server.engine) as session:
                revoke_token(session=session, who=name)
                session.commit()
        rest, took = _read_until_end(lines, timeout_s=10)
    assert took < 5 + (3 if how == "expired" else 0), f"the stream went on for {took:.1f} s"
    # It says why, as the last event, and delivers nothing after the token ended.
    assert "event: token.ended" in rest
    data = json.loads(next(l for l in reversed(rest) if l.startswith("data: "))[6:])
    assert data["reason"] == how and name in data["detail"]
    again = httpx.get(f"{server.base_url}/events", params={"format": "json"}, headers=headers)
    assert again.status_code == 401


def _open(http: httpx.Client, live: LiveServer, token: str) -> httpx.Response:
    request = http.build_request("GET", f"{live.base_url}/events",
                                 headers={"Authorization": f"Bearer {token}"})
    return http.send(request, stream=True)


def test_streams_are_capped_per_token_and_in_all_with_retry_after(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("IPP_EVENT_STREAMS_PER_TOKEN", "2")
    monkeypatch.setenv("IPP_EVENT_STREAMS_MAX", "3")
    with live_server(tmp_path / "data") as live, httpx.Client(timeout=10) as http:
        one, two = live.token("annotator"), live.token("operator")
        first, second = _open(http, live, one), _open(http, live, one)
        assert first.status_code == second.status_code == 200
        refused = http.get(f"{live.base_url}/events", headers={"Authorization": f"Bearer {one}"})
        assert refused.status_code == 429 and refused.headers["Retry-After"].isdigit()
        assert refused.json()["error"] == "TooManyRequests"
        assert "IPP_EVENT_STREAMS_PER_TOKEN=2" in refused.json()["detail"]
        third = _open(http, live, two)
        assert third.status_code == 200
        refused = http.get(f"{live.base_url}/events", headers={"Authorization": f"Bearer {two}"})
        assert refused.status_code == 429 and "IPP_EVENT_STREAMS_MAX=3" in refused.json()["detail"]
        # A JSON page is no stream: never refused for them.
        page = http.get(f"{live.base_url}/events", params={"format": "json"},
                        headers={"Authorization": f"Bearer {two}"})
        assert page.status_code == 200
        # A closed stream frees its place.
        first.close()
        deadline = time.monotonic() + 10
        while True:
            again = _open(http, live, one)
            if again.status_code == 200 or time.monotonic() > deadline:
                break
            again.close()
            time.sleep(0.2)
        assert again.status_code == 200
        for response in (second, third, again):
            response.close()


def test_idle_streams_share_one_reader_of_the_event_table(
    server: LiveServer, monkeypatch: pytest.MonkeyPatch
) -> None:
    from service.api import event_hub

    reads: list[float] = []
    real = event_hub.read_page

    def counted(*args: Any, **kwargs: Any) -> Any:
        reads.append(time.monotonic())
        return real(*args, **kwargs)

    monkeypatch.setattr(event_hub, "read_page", counted)
    monkeypatch.setattr("service.api.events.read_page", counted)
    tokens = [server.token("annotator") for _ in range(5)]

    def reads_per_second(streams: int) -> float:
        opened = [_open(http, server, tokens[i % 5]) for i in range(streams)]
        assert all(r.status_code == 200 for r in opened)
        time.sleep(1.0)  # the backlogs are read (empty)
        start = len(reads)
        time.sleep(2.0)
        rate = (len(reads) - start) / 2.0
        for r in opened:
            r.close()
        return rate

    with httpx.Client(timeout=10) as http:
        one = reads_per_second(1)
        many = reads_per_second(20)
    assert 1 <= one <= 6, one  # the poller's 4 reads a second
    assert many <= one + 2, (one, many)  # not 20 times as many


def test_an_unfiltered_stream_sends_every_area_and_ends_when_the_server_stops(
    tmp_path: Path,
) -> None:
    server = live_server(tmp_path / "data")
    live = server.__enter__()
    try:
        a, b = add_environment(live, "a"), add_environment(live, "b")
        headers = {"Authorization": f"Bearer {live.token('operator')}"}
        # Reads time out after 10 s (keepalives come every 15): a stream left open fails.
        with httpx.Client(timeout=10) as http, http.stream(
            "GET", f"{live.base_url}/events", headers=headers
        ) as r:
            lines = r.iter_lines()
            record(live, a, 1)
            record(live, b, 1, start=1)
            got = read_events(lines, 2, timeout_s=5)
            assert [e["environment_id"] for e in got] == [a, b]
            stopping = time.monotonic()
            server.__exit__(None, None, None)  # stop the server, this stream still open
            took = time.monotonic() - stopping
            assert [line for line in lines if line and not line.startswith(":")] == []
    except BaseException:
        server.__exit__(None, None, None)
        raise
    assert took < 5, f"the server took {took:.1f} s to stop with a stream open"


@pytest.mark.parametrize("how", [signal.SIGTERM, signal.SIGINT])
def test_ipp_serve_with_an_open_stream_exits_promptly(tmp_path: Path, how: int) -> None:
    port = free_port()
    settings = Settings(data_dir=tmp_path / "data", profile="tiny", embedded_worker=False)
    log = tmp_path / "serve.log"
    process = spawn_serve(settings, port, log=log, worker=True, new_session=True)
    try:
        url = f"http://127.0.0.1:{port}"
        wait_for_health(url, process, log, timeout_s=90)
        engine = make_engine(settings.effective_database_url)
        with Session(engine) as session:
            _principal, token = create_token(session=session, role=Role.operator, name="watch")
            session.commit()
        engine.dispose()
        # A stream the shutdown left open would go on with a keepalive every 15 s: give up
        # on it after 60 s (it fails the test instead of hanging it). The bound is generous
        # because a loaded 2-core machine takes seconds to deliver SIGTERM's effects; what
        # is tested is that the stream ends by itself, which it never did before.
        with httpx.Client(timeout=30) as http, http.stream(
            "GET", f"{url}/events", headers={"Authorization": f"Bearer {token}"}
        ) as stream:
            lines = stream.iter_lines()
            assert next(lines).startswith("retry:")
            sent = time.monotonic()
            process.send_signal(how)
            rest = []
            for line in lines:  # the server ends the stream as its shutdown begins
                rest.append(line)
                assert time.monotonic() - sent < 60, "the stream outlived the shutdown"
            ended = time.monotonic() - sent
        code = process.wait(timeout=60)
        assert code == 0, log.read_text()
        assert ended < 60, f"the stream ended {ended:.1f} s after the signal"
        assert all(line.startswith(":") or line == "" for line in rest)
    finally:
        if process.poll() is None:
            os.killpg(process.pid, signal.SIGKILL)
            process.wait()
    with pytest.raises(ProcessLookupError):
        os.killpg(process.pid, 0)  # nothing of its process group is left
