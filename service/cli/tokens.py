"""``ipp token create | list | revoke``: bearer tokens, straight on the database."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from typing import Annotated

import typer
from rich.table import Table
from sqlalchemy.orm import Session

from service.cli.base import _settings, console
from service.core.errors import AppError

token_app = typer.Typer(help="Bearer tokens.", no_args_is_help=True)


@token_app.command("create")
def token_create(
    role: Annotated[str, typer.Option(help="operator | vehicle | annotator")],
    name: Annotated[str, typer.Option(help="Who holds it")],
    expires_in: Annotated[
        str | None,
        typer.Option(help="Expiry: a duration (7d, 12h, 30m, 2w) or an ISO date/datetime"),
    ] = None,
) -> None:
    """Create a bearer token and print it once (only its hash is stored)."""
    from service.core.auth import Role, create_token, parse_expiry

    try:
        parsed = Role(role)
    except ValueError:
        console.print(f"[red]role {role!r} is not one of {[r.value for r in Role]}[/red]")
        raise typer.Exit(2) from None
    try:
        expires_at = parse_expiry(expires_in) if expires_in is not None else None
    except ValueError as exc:
        console.print(f"[red]--expires-in: {exc}[/red]")
        raise typer.Exit(2) from None
    with _token_session() as session:
        _principal, token = create_token(
            session=session, role=parsed, name=name, expires_at=expires_at
        )
    print(token)


@token_app.command("list")
def token_list(
    all_: Annotated[bool, typer.Option("--all", help="Also revoked and expired tokens")] = False,
) -> None:
    """The tokens (never the secrets): id, name, role, created, expiry, state."""
    from service.core.auth import list_tokens, token_state

    table = Table(title="Tokens")
    for column in ("id", "name", "role", "created", "expires", "state"):
        table.add_column(column)
    with _token_session() as session:
        for p in list_tokens(session=session, include_inactive=all_):
            table.add_row(
                str(p.id),
                p.name,
                p.role,
                p.created_at.strftime("%Y-%m-%d %H:%M"),
                p.expires_at.strftime("%Y-%m-%d %H:%M") if p.expires_at else "-",
                token_state(p),
            )
    console.print(table)


@token_app.command("revoke")
def token_revoke(
    who: Annotated[str, typer.Argument(help="Token id, or a name (all its tokens)")],
) -> None:
    """Revoke tokens at once; their principals stay, so their answers keep their author."""
    from service.core.auth import revoke_token

    try:
        with _token_session() as session:
            revoked = revoke_token(session=session, who=who)
            described = [f"{p.id} ({p.name}, {p.role})" for p in revoked]
    except AppError as exc:
        console.print(f"[red]{exc.detail}[/red]")
        raise typer.Exit(2) from None
    console.print(f"revoked {len(described)} token(s): {', '.join(described)}")


@contextmanager
def _token_session() -> Iterator[Session]:
    from service.core.db import engine_from_settings, make_sessionmaker, unit_of_work
    from service.core.migrate import upgrade

    settings = _settings()
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    upgrade(settings.effective_database_url)
    engine = engine_from_settings(settings)
    try:
        with unit_of_work(make_sessionmaker(engine)) as session:
            yield session
    finally:
        engine.dispose()
