"""What every response says about itself: security headers on pages and API alike, a 405
that names every allowed method, and 413 for a body over the limit however it is sent."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from sqlalchemy.orm import Session, sessionmaker

from service.app import create_app
from service.core.settings import Settings
from tests.support.api import TINY_ENV

Headers = dict[str, str]


@pytest.mark.parametrize("path", ["/console", "/labeling", "/health", "/environments/999"])
def test_every_response_carries_the_security_headers(client: TestClient, path: str) -> None:
    response = client.get(path, follow_redirects=True)
    policy = response.headers["content-security-policy"]
    assert "frame-ancestors 'none'" in policy and "script-src 'self'" in policy
    assert "'unsafe-inline'" not in policy
    assert response.headers["x-frame-options"] == "DENY"
    assert response.headers["x-content-type-options"] == "nosniff"


def test_a_405_names_every_method_of_the_path(client: TestClient, operator: Headers) -> None:
    response = client.request("OPTIONS", "/environments", headers=operator)
    assert response.status_code == 405
    assert response.headers["allow"] == "GET, POST"
    assert response.json()["error"] == "MethodNotAllowed"
    env = client.post("/environments", json=TINY_ENV, headers=operator).json()
    gone = client.delete(f"/environments/{env['id']}/training-runs", headers=operator)
    assert gone.status_code == 405 and gone.headers["allow"] == "GET, POST"


@pytest.fixture
def small_client(
    tmp_path: Path, db_sessions: sessionmaker[Session]
) -> Iterator[TestClient]:
    settings = Settings(data_dir=tmp_path / "data", profile="tiny", embedded_worker=False,
                        perception="inline", max_upload_bytes=64 * 1024)
    with TestClient(create_app(settings, sessions=db_sessions),
                    raise_server_exceptions=False) as test_client:
        yield test_client


def test_a_chunked_body_over_the_limit_is_413_not_400(
    small_client: TestClient, operator: Headers
) -> None:
    """No Content-Length: the limit is found while the body streams in, inside the multipart
    parser, which answered 400 for it."""
    env = small_client.post("/environments", json=TINY_ENV, headers=operator).json()
    boundary = "b0undary"

    def body() -> Iterator[bytes]:
        yield (f"--{boundary}\r\nContent-Disposition: form-data; name=\"image\"; "
               f"filename=\"a.png\"\r\nContent-Type: image/png\r\n\r\n").encode()
        for _ in range(32):
            yield b"\x00" * 4096
        yield f"\r\n--{boundary}--\r\n".encode()

    response = small_client.post(
        f"/environments/{env['id']}/pretraining-images",
        content=body(),
        headers={**operator, "Content-Type": f"multipart/form-data; boundary={boundary}"},
    )
    assert "content-length" not in {k.lower() for k in response.request.headers}
    assert response.status_code == 413, response.text
    assert response.json()["error"] == "PayloadTooLarge"
    assert response.headers["x-frame-options"] == "DENY"


def test_next_waypoint_refuses_a_mission_done_flying_without_touching_the_map(
    client: TestClient, operator: Headers, db_sessions: sessionmaker[Session],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Under fuzz load the 409 took 10-14 s: it came after waiting for the area's fusion."""
    from service.runtime import Runtime
    from tests.support.seed import seed_labelling_mission

    with db_sessions() as session:
        seeded = seed_labelling_mission(session)
        session.commit()

    def no_map(*_args: object, **_kwargs: object) -> None:
        raise AssertionError("the map was fused for a refusal")

    monkeypatch.setattr(Runtime, "refresh_area", no_map)
    response = client.get(f"/missions/{seeded.mission_id}/next-waypoint", headers=operator)
    assert response.status_code == 409, response.text
    assert "'labelling'" in response.json()["detail"]
