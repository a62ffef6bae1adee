"""What every `ipp` command module shares: the application, the console, the settings, and
the database they open."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import typer
from rich.console import Console

from service.core.settings import Settings

if TYPE_CHECKING:
    from sqlalchemy import Engine

app = typer.Typer(
    help="IPP ground station: semi-supervised active learning for UAV missions.",
    no_args_is_help=True,
)
console = Console()


def _settings() -> Settings:
    return Settings()


def _no_database(where: str, why: str = "no database") -> typer.Exit:
    console.print(
        f"{why} at {where}; run `ipp db upgrade` or check IPP_DATA_DIR",
        style="red",
        markup=False,
        highlight=False,
        soft_wrap=True,
    )
    return typer.Exit(2)


def open_database(settings: Settings) -> Engine:
    """The engine of the settings' migrated database; else one line that says where it
    looked and what to do, and exit 2. A wrong IPP_DATA_DIR printed a 150-line traceback
    (and left an empty SQLite file there)."""
    from sqlalchemy import inspect
    from sqlalchemy.engine import make_url
    from sqlalchemy.exc import SQLAlchemyError

    from service.core.db import engine_from_settings, is_sqlite

    url = settings.effective_database_url
    where = make_url(url).render_as_string(hide_password=True)
    if is_sqlite(url):
        database = make_url(url).database
        if database and database != ":memory:":
            where = str(Path(database).resolve())
            if not Path(database).is_file():
                raise _no_database(where)
    engine = engine_from_settings(settings)
    try:
        with engine.connect() as connection:
            migrated = inspect(connection).has_table("alembic_version")
    except SQLAlchemyError as exc:
        first = str(getattr(exc, "orig", None) or exc).splitlines()[0]
        if "database is locked" in first:  # it is there, and busy: the callers ride that out
            return engine
        engine.dispose()
        raise _no_database(where, f"cannot open the database ({first})") from None
    if not migrated:
        engine.dispose()
        raise _no_database(where, "no migrated database")
    return engine
