"""The arrows between packages run one way (docs/design.md §3): the service imports neither the
simulator nor the labelling API (they plug in through entry points), the simulator never
imports the service (it talks REST and runs `ipp` commands), and the plugins compose into
the application and the CLI; a plugin that is installed but broken fails loudly."""

from __future__ import annotations

import ast
import os
import subprocess
import sys
from importlib import invalidate_caches
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from service.app import create_app, plugin_routers
from service.core.settings import Settings

ROOT = Path(__file__).resolve().parents[1]


def imported_modules(package: str) -> dict[str, set[str]]:
    """Every module each file of the package imports (absolute names, relative resolved)."""
    found: dict[str, set[str]] = {}
    for path in sorted((ROOT / package).rglob("*.py")):
        tree = ast.parse(path.read_text(), filename=str(path))
        names: set[str] = set()
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                names.update(alias.name for alias in node.names)
            elif isinstance(node, ast.ImportFrom):
                if node.level:  # relative: inside the package itself
                    names.add(package)
                elif node.module:
                    names.add(node.module)
            elif (
                isinstance(node, ast.Call)
                and isinstance(node.func, ast.Attribute | ast.Name)
                and getattr(node.func, "attr", getattr(node.func, "id", "")) == "import_module"
                and node.args
                and isinstance(node.args[0], ast.Constant)
            ):
                names.add(str(node.args[0].value))
        found[str(path.relative_to(ROOT))] = names
    return found


def offenders(package: str, forbidden: tuple[str, ...]) -> dict[str, list[str]]:
    bad = {
        file: sorted(n for n in names if n.split(".")[0] in forbidden)
        for file, names in imported_modules(package).items()
    }
    return {file: names for file, names in bad.items() if names}


def test_the_finder_sees_imports() -> None:
    # the check itself can fail: labeling_api does import the service
    assert offenders("labeling_api", ("service",))


@pytest.mark.parametrize(
    ("package", "forbidden"),
    [
        ("service", ("mission_sim", "labeling_api")),
        ("mission_sim", ("service", "labeling_api")),
        ("labeling_api", ("mission_sim",)),
    ],
)
def test_no_arrow_runs_backwards(package: str, forbidden: tuple[str, ...]) -> None:
    assert offenders(package, forbidden) == {}


def test_service_source_never_names_the_packages_above_it() -> None:
    for path in (ROOT / "service").rglob("*.py"):
        text = path.read_text()
        assert "mission_sim" not in text and "labeling_api" not in text, path


def test_labeling_routes_are_composed_through_the_plugin(tmp_path: Path) -> None:
    app = create_app(Settings(data_dir=tmp_path, profile="tiny", embedded_worker=False))
    paths = set(app.openapi()["paths"])
    assert "/labeling/tasks/lease" in paths and "/environments" in paths
    with TestClient(app) as client:
        assert client.post("/labeling/tasks/lease").status_code == 401


def test_a_broken_plugin_fails_loudly(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    dist = tmp_path / "broken_plugin-1.0.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: broken-plugin\nVersion: 1.0\n")
    (dist / "entry_points.txt").write_text("[ipp.routers]\nbroken = no_such_module_h13:router\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    invalidate_caches()
    with pytest.raises(ModuleNotFoundError, match="no_such_module_h13"):
        plugin_routers()
    (dist / "entry_points.txt").write_text("[ipp.routers]\nnot_a_router = os:sep\n")
    invalidate_caches()
    with pytest.raises(TypeError, match="not_a_router.*not a fastapi.APIRouter"):
        plugin_routers()


def test_ipp_demo_is_the_simulators_plugin() -> None:
    ipp = Path(sys.executable).parent / "ipp"
    done = subprocess.run(
        [str(ipp), "demo", "--help"],
        capture_output=True,
        text=True,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
        timeout=120,
        check=False,
    )
    assert done.returncode == 0, done.stderr
    for option in ("--profile", "--missions", "--out", "--config"):
        assert option in done.stdout


# The rooms inside the service and the rooms each may import (the README's map of rooms).
# Imports under ``if TYPE_CHECKING:`` name types only and are left out.
ROOMS: dict[str, set[str]] = {
    "core": set(),
    "perception": set(),
    "maps": {"core", "perception"},
    "missions": {"core", "maps"},
    "labels": {"core", "maps", "perception"},
    "learning": {"core", "perception"},
    "jobs": {"core", "perception", "maps", "missions", "labels", "learning", "profiles"},
    "api": {"core", "perception", "maps", "missions", "labels", "learning", "jobs", "runtime",
            "profiles"},
}


def _runtime_imports(tree: ast.Module) -> set[str]:
    """Absolute ``service.*`` imports outside ``if TYPE_CHECKING:`` blocks."""
    skipped: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and getattr(node.test, "id", None) == "TYPE_CHECKING":
            skipped.update(id(n) for child in node.body for n in ast.walk(child))
    names = set()
    for node in ast.walk(tree):
        if id(node) in skipped:
            continue
        if isinstance(node, ast.ImportFrom) and node.module and not node.level:
            names.add(node.module)
        elif isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
    return {n for n in names if n.startswith("service.")}


@pytest.mark.parametrize("room", sorted(ROOMS))
def test_each_room_imports_only_the_rooms_below_it(room: str) -> None:
    bad = {}
    for path in sorted((ROOT / "service" / room).rglob("*.py")):
        rooms = {n.split(".")[1] for n in _runtime_imports(ast.parse(path.read_text()))}
        extra = rooms - ROOMS[room] - {room}
        if extra:
            bad[str(path.relative_to(ROOT))] = sorted(extra)
    assert bad == {}, f"service/{room} may import only {sorted(ROOMS[room])}"


def test_the_room_check_can_fail() -> None:
    tree = ast.parse("from service.api.deps import SessionDep\nimport service.maps.area\n")
    assert _runtime_imports(tree) == {"service.api.deps", "service.maps.area"}
