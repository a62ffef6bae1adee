"""Token lifecycle: list, revoke (refused at once), expiry, authorship kept after revocation,
and no credential ever echoed in an error — through the API and the `ipp token` CLI."""

from __future__ import annotations

import datetime as dt
import re
from collections.abc import Callable
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import select, update
from sqlalchemy.orm import Session, sessionmaker
from typer.testing import CliRunner

from service.cli import app as cli_app
from service.core.auth import Role, create_token, parse_expiry, revoke_token
from service.core.db import make_engine, make_sessionmaker
from service.core.models import PixelAnswer, Principal, utcnow
from tests.support.seed import seed_labelling_mission

Sessions = sessionmaker[Session]


def bearer(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


def new_token(db_sessions: Sessions, role: str, name: str, **kwargs: object) -> str:
    with db_sessions() as session:
        _p, token = create_token(session=session, role=Role(role), name=name, **kwargs)  # type: ignore[arg-type]
        session.commit()
    return token


@pytest.mark.parametrize(
    "header",
    [
        "{token}",  # a bare token, no scheme
        "Token {token}",
        "Basic {token}",
        "bearer",
        "{token} {token}",
    ],
)
def test_a_malformed_header_is_401_and_never_echoes_the_token(
    client: TestClient, db_sessions: Sessions, header: str
) -> None:
    token = new_token(db_sessions, "operator", "alice")
    response = client.get("/environments", headers={"Authorization": header.format(token=token)})
    assert response.status_code == 401
    assert response.json()["error"] == "Unauthorized"
    secret = token.removeprefix("ipp_")
    assert secret not in response.text and secret[:12] not in response.text


def test_an_unknown_token_is_401_without_echo(client: TestClient) -> None:
    response = client.get("/environments", headers=bearer("ipp_not-a-real-token-123456"))
    assert response.status_code == 401
    assert "not-a-real-token" not in response.text


def test_revoked_token_is_refused_at_once(client: TestClient, db_sessions: Sessions) -> None:
    token = new_token(db_sessions, "operator", "carol")
    assert client.get("/environments", headers=bearer(token)).status_code == 200
    with db_sessions() as session:
        (revoked,) = revoke_token(session=session, who="carol")
        session.commit()
    response = client.get("/environments", headers=bearer(token))
    assert response.status_code == 401
    assert "revoked" in response.json()["detail"]
    with db_sessions() as session:  # revoked, not deleted
        row = session.get(Principal, revoked.id)
        assert row is not None and row.revoked_at is not None


def test_revoke_by_id_leaves_other_tokens_of_the_name(
    client: TestClient, db_sessions: Sessions
) -> None:
    first = new_token(db_sessions, "vehicle", "uav")
    second = new_token(db_sessions, "vehicle", "uav")
    with db_sessions() as session:
        first_id = session.scalar(select(Principal.id).order_by(Principal.id.desc()).offset(1))
        revoke_token(session=session, who=str(first_id))
        session.commit()
    assert client.get("/environments", headers=bearer(first)).status_code == 401
    assert client.get("/environments", headers=bearer(second)).status_code == 200
    with db_sessions() as session, pytest.raises(Exception, match="No unrevoked token"):
        revoke_token(session=session, who=str(first_id))


def test_expired_token_is_401(client: TestClient, db_sessions: Sessions) -> None:
    token = new_token(
        db_sessions, "operator", "dave", expires_at=utcnow() + dt.timedelta(hours=1)
    )
    assert client.get("/environments", headers=bearer(token)).status_code == 200
    with db_sessions() as session:
        session.execute(
            update(Principal)
            .where(Principal.name == "dave")
            .values(expires_at=utcnow() - dt.timedelta(seconds=1))
        )
        session.commit()
    response = client.get("/environments", headers=bearer(token))
    assert response.status_code == 401 and "expired" in response.json()["detail"]


def test_revoking_an_annotator_keeps_the_authorship_of_the_answers(
    client: TestClient, db_sessions: Sessions, operator: dict[str, str]
) -> None:
    with db_sessions() as session:
        seeded = seed_labelling_mission(session, tasks=1, queries_per_task=3)
        session.commit()
    token = new_token(db_sessions, "annotator", "erin")
    task = client.post("/labeling/tasks/lease", headers=bearer(token)).json()
    body = [{"query_id": q["id"], "class_id": 1} for q in task["queries"]]
    answered = client.post(f"/labeling/tasks/{task['id']}/answers", json=body, headers=bearer(token))
    assert answered.status_code == 200, answered.text
    with db_sessions() as session:
        revoke_token(session=session, who="erin")
        session.commit()
    assert client.post("/labeling/tasks/lease", headers=bearer(token)).status_code == 401
    progress = client.get(
        "/labeling/progress", params={"mission_id": seeded.mission_id}, headers=operator
    )
    assert progress.status_code == 200, progress.text
    (erin,) = [a for a in progress.json()["annotators"] if a["name"] == "erin"]
    assert erin["answered"] == 3
    with db_sessions() as session:
        authors = session.scalars(
            select(Principal.name).join(PixelAnswer, PixelAnswer.principal_id == Principal.id)
        ).all()
    assert authors == ["erin"] * 3


@pytest.mark.parametrize(
    ("value", "seconds"),
    [("7d", 7 * 86_400), ("12h", 43_200), ("30m", 1_800), ("90s", 90), ("2w", 1_209_600)],
)
def test_parse_expiry_durations(value: str, seconds: int) -> None:
    now = dt.datetime(2027, 1, 1, tzinfo=dt.UTC)
    assert parse_expiry(value, now=now) == now + dt.timedelta(seconds=seconds)


def test_parse_expiry_iso_and_refusals() -> None:
    now = dt.datetime(2027, 1, 1, tzinfo=dt.UTC)
    assert parse_expiry("2027-02-01", now=now) == dt.datetime(2027, 2, 1, tzinfo=dt.UTC)
    assert parse_expiry("2027-01-02T03:00:00+01:00", now=now) == dt.datetime(
        2027, 1, 2, 2, tzinfo=dt.UTC
    )
    with pytest.raises(ValueError, match="not in the future"):
        parse_expiry("2026-12-31", now=now)
    with pytest.raises(ValueError, match="neither a duration"):
        parse_expiry("soon", now=now)


# --- the CLI on a real SQLite file ------------------------------------------------------------


@pytest.fixture
def cli(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Callable[..., str]:
    monkeypatch.setenv("IPP_DATA_DIR", str(tmp_path / "data"))
    runner = CliRunner()

    def run(*args: str, code: int = 0) -> str:
        result = runner.invoke(cli_app, list(args))
        assert result.exit_code == code, result.output
        return result.output

    return run


def test_cli_create_list_revoke(cli: Callable[..., str], tmp_path: Path) -> None:
    token = cli("token", "create", "--role", "annotator", "--name", "frank").strip()
    cli("token", "create", "--role", "vehicle", "--name", "uav-9", "--expires-in", "7d")
    listed = cli("token", "list")
    assert "frank" in listed and "uav-9" in listed and token not in listed
    assert re.search(r"uav-9.*vehicle.*active", listed)
    out = cli("token", "revoke", "frank")
    assert "revoked 1 token" in out and "frank" in out
    assert "frank" not in cli("token", "list")
    assert re.search(r"frank.*revoked", cli("token", "list", "--all"))
    cli("token", "revoke", "frank", code=2)
    cli("token", "create", "--role", "operator", "--name", "x", "--expires-in", "soon", code=2)
    engine = make_engine(f"sqlite:///{tmp_path / 'data' / 'ipp.sqlite3'}")
    with make_sessionmaker(engine)() as session:
        uav = session.scalar(select(Principal).where(Principal.name == "uav-9"))
        assert uav is not None and uav.expires_at is not None
        left = uav.expires_at - utcnow()
        assert dt.timedelta(days=6, hours=23) < left <= dt.timedelta(days=7)
    engine.dispose()
