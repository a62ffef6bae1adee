"""No Docker engine runs here, so the compose file and the Dockerfile are checked against the
code they start: every variable is a setting, the database URL reaches the database the
compose file creates, the commands parse with the real CLI, and the image pins the torch the
bootstrap script installs."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import pytest
import yaml
from typer.testing import CliRunner

from service.cli import app
from service.core.settings import Settings

ROOT = Path(__file__).resolve().parents[1]
COMPOSE = yaml.safe_load((ROOT / "docker" / "compose.yaml").read_text())
IPP = ("service", "worker")


def _env(name: str) -> dict[str, Any]:
    return dict(COMPOSE["services"][name]["environment"])


@pytest.mark.parametrize("name", IPP)
def test_every_variable_is_a_setting_and_parses(
    name: str, monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    env = _env(name)
    unknown = [k for k in env if k.removeprefix("IPP_").lower() not in Settings.model_fields]
    assert not unknown, f"{name} sets variables Settings ignores: {unknown}"
    for key, value in env.items():
        monkeypatch.setenv(key, str(value))
    settings = Settings()
    assert settings.effective_database_url == env["IPP_DATABASE_URL"]


@pytest.mark.parametrize("name", IPP)
def test_the_database_url_reaches_the_composed_postgres(name: str) -> None:
    url = urlsplit(_env(name)["IPP_DATABASE_URL"])
    pg = _env("postgres")
    assert url.scheme == "postgresql+psycopg"  # the driver the postgres extra installs
    assert url.hostname in COMPOSE["services"] and "postgres" in (
        COMPOSE["services"][url.hostname]["image"]
    )
    assert (url.port or 5432) == 5432
    assert (url.username, url.password, url.path.lstrip("/")) == (
        pg["POSTGRES_USER"],
        pg["POSTGRES_PASSWORD"],
        pg["POSTGRES_DB"],
    )
    assert name == "service" or "service" in COMPOSE["services"][name]["depends_on"]


@pytest.mark.parametrize("name", IPP)
def test_the_commands_parse_with_the_real_cli(name: str) -> None:
    command = COMPOSE["services"][name]["command"]
    assert command[0] == "ipp"
    result = CliRunner().invoke(app, [*command[1:], "--help"])
    assert result.exit_code == 0, result.output


def test_service_and_workers_share_the_data_dir_and_only_the_service_serves() -> None:
    for name in IPP:
        data_dir = _env(name)["IPP_DATA_DIR"]
        mounts = {v.split(":")[1] for v in COMPOSE["services"][name]["volumes"]}
        assert data_dir in mounts, f"{name}: checkpoints under {data_dir} would not be shared"
    assert {v.split(":")[0] for n in IPP for v in COMPOSE["services"][n]["volumes"]} <= set(
        COMPOSE["volumes"]
    )
    # ipp serve would start its own embedded worker beside the worker service otherwise.
    assert "--no-worker" in COMPOSE["services"]["service"]["command"]


def test_the_image_pins_the_torch_the_bootstrap_installs() -> None:
    docker = (ROOT / "docker" / "Dockerfile").read_text()
    bootstrap = (ROOT / "scripts" / "bootstrap").read_text()
    pinned = set(re.findall(r'"torch==([\d.]+)"', bootstrap))
    image = re.search(r"ARG TORCH_VERSION=([\d.]+)", docker)
    assert image is not None and pinned == {image.group(1)}
    # torch first (from its own index), then the project, so pip never pulls another build.
    assert docker.index('"torch==${TORCH_VERSION}"') < docker.index('pip install ".[postgres]"')
