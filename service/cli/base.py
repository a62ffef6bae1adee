"""What every `ipp` command module shares: the application, the console, the settings."""

from __future__ import annotations

import typer
from rich.console import Console

from service.core.settings import Settings

app = typer.Typer(
    help="IPP ground station: semi-supervised active learning for UAV missions.",
    no_args_is_help=True,
)
console = Console()


def _settings() -> Settings:
    return Settings()
