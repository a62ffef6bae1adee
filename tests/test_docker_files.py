"""No Docker engine runs here, so the compose file is checked by reading it."""

from __future__ import annotations

from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]


def test_compose_runs_service_workers_and_postgres_on_one_database() -> None:
    compose = yaml.safe_load((ROOT / "docker" / "compose.yaml").read_text())
    services = compose["services"]
    assert set(services) == {"postgres", "service", "worker"}
    assert services["service"]["command"] == ["ipp", "serve", "--no-worker"]
    assert services["worker"]["command"] == ["ipp", "worker"]
    for name in ("service", "worker"):
        env = services[name]["environment"]
        assert env["IPP_DATABASE_URL"].startswith("postgresql+psycopg://")
        assert "@postgres:5432/" in env["IPP_DATABASE_URL"]
        assert "ipp-data:/data" in services[name]["volumes"]  # checkpoints are shared files
    assert "pgdata:/var/lib/postgresql/data" in services["postgres"]["volumes"]
    assert set(compose["volumes"]) == {"pgdata", "ipp-data"}


def test_dockerfile_installs_the_cpu_torch_before_the_project() -> None:
    text = (ROOT / "docker" / "Dockerfile").read_text()
    assert text.index('"torch==${TORCH_VERSION}"') < text.index('pip install ".[postgres]"')
    assert "ARG BASE=" in text and "FROM ${BASE}" in text
