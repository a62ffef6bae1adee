"""The arrows between packages run one way (docs/design.md §3): the service imports neither the
simulator nor the labelling API (they plug in through entry points), the simulator never
imports the service (it talks REST and runs `ipp` commands), and the plugins compose into
the application and the CLI; a plugin that is installed but broken fails loudly. Beside them,
tests take shared code from ``tests/support`` only (no test module imports another, a
``conftest`` or ``benchmarks``), and benchmarks take nothing of ``tests`` but that package."""

from __future__ import annotations

import ast
import os
import re
import subprocess
import sys
from collections.abc import Callable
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


# -- the rooms inside the service: the README's map of rooms is the one list --------------------

ROOM_LINE = re.compile(r"^  (?P<name>[a-z_]+)(?P<kind>/|\.py)\s.*; imports (?P<allowed>[^;]+)$")


def map_of_rooms() -> dict[str, set[str]]:
    """The README's map of rooms: each room of ``service/`` (a sub-package or a top-level
    module) and the rooms it may import."""
    block = README.split("```text", 1)[1].split("```", 1)[0].splitlines()
    start = next(i for i, line in enumerate(block) if line.startswith("service/"))
    lines = []
    for line in block[start + 1 :]:
        if not line.startswith("  "):
            break
        lines.append(line)
    rooms: dict[str, str] = {}
    for line in lines:
        match = ROOM_LINE.match(line)
        assert match, f"README map of rooms: no '; imports ...' in {line!r}"
        rooms[match["name"]] = match["allowed"].strip()
    subpackages = {n for n in rooms if (ROOT / "service" / n).is_dir()}
    out: dict[str, set[str]] = {}
    for name, text in rooms.items():
        allowed: set[str] = set()
        for word in (w.strip() for w in text.split(",")):
            if word == "no room":
                continue
            if word.startswith("every room"):
                but = word.removeprefix("every room").removeprefix(" but ").strip()
                allowed |= subpackages - {but} - {name}
            else:
                allowed.add(word)
        out[name] = allowed
    return out


README = (ROOT / "README.md").read_text()


def _type_checking_nodes(tree: ast.Module) -> set[int]:
    nodes: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and getattr(node.test, "id", None) == "TYPE_CHECKING":
            nodes.update(id(n) for child in node.body for n in ast.walk(child))
    return nodes


def module_imports(source: str, module: str) -> set[str]:
    """Every module that ``source`` (the module named ``module``, e.g. ``service.maps.view``)
    imports, in any form: ``import a.x``, ``from a.x import y``, ``from a import x``
    (both ``a`` and ``a.x``: a submodule or not), relative imports, ``importlib.import_module``
    with a constant name, and imports under ``if TYPE_CHECKING:`` (types are a dependency
    too)."""
    package = module.split(".")[:-1]
    names: set[str] = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parent = package[: len(package) - node.level + 1]
                base = ".".join([*parent, *([node.module] if node.module else [])])
            names.add(base)
            names.update(f"{base}.{alias.name}" for alias in node.names)  # a submodule or not
        elif (
            isinstance(node, ast.Call)
            and getattr(node.func, "attr", getattr(node.func, "id", "")) in ("import_module",
                                                                                "__import__")
            and node.args
            and isinstance(node.args[0], ast.Constant)
            and isinstance(node.args[0].value, str)
        ):
            names.add(node.args[0].value)
    return names


def service_imports(source: str, module: str) -> set[str]:
    """Every ``service.*`` module that ``source`` imports (:func:`module_imports`)."""
    names = module_imports(source, module)
    return {n for n in names if n == "service" or n.startswith("service.")}


def rooms_imported(source: str, module: str) -> set[str]:
    """The rooms of ``service/`` that the module's imports reach (a sub-package or a
    top-level module; names that are neither, like a function imported from a room, count
    for the room they come from)."""
    rooms = set()
    for name in service_imports(source, module):
        parts = name.split(".")
        if len(parts) < 2:
            continue
        first = parts[1]
        if (ROOT / "service" / first).is_dir() or (ROOT / "service" / f"{first}.py").exists():
            rooms.add(first)
    return rooms


def _service_files() -> list[tuple[Path, str, str]]:
    """(path, dotted module name, room) of every file under service/."""
    out = []
    for path in sorted((ROOT / "service").rglob("*.py")):
        rel = path.relative_to(ROOT).with_suffix("")
        parts = list(rel.parts)
        module = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        if parts[-1] == "__init__" and len(parts) == 2:
            continue  # service/__init__.py
        room = parts[1] if len(parts) > 2 else parts[1]
        out.append((path, module, room))
    return out


def test_every_room_of_the_service_is_on_the_map() -> None:
    rooms = map_of_rooms()
    found = {room for _path, _module, room in _service_files()}
    assert found == set(rooms), (sorted(found - set(rooms)), sorted(set(rooms) - found))
    for name, allowed in rooms.items():
        assert allowed <= set(rooms) - {name}, (name, sorted(allowed - set(rooms)))


@pytest.mark.parametrize("room", sorted(map_of_rooms()))
def test_each_room_imports_only_the_rooms_the_map_allows(room: str) -> None:
    allowed = map_of_rooms()[room]
    bad = {}
    for path, module, own in _service_files():
        if own != room:
            continue
        extra = rooms_imported(path.read_text(), module) - allowed - {room}
        if extra:
            bad[str(path.relative_to(ROOT))] = sorted(extra)
    assert bad == {}, f"service/{room} may import only {sorted(allowed)} (README's map of rooms)"


@pytest.mark.parametrize(
    "source",
    [
        "from service import jobs\n",
        "from .. import jobs\n",
        "from ..jobs import run\n",
        "from ..jobs.run import main\n",
        "import service.jobs.run\n",
        "from service.jobs.run import main\n",
        "import importlib\nimportlib.import_module('service.jobs.run')\n",
        "from importlib import import_module\nimport_module('service.jobs')\n",
        "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from service.jobs import run\n",
    ],
)
def test_the_room_check_sees_every_form_of_import(source: str) -> None:
    # As if written in service/maps/view.py, which may not import jobs.
    assert "jobs" in rooms_imported(source, "service.maps.view")
    assert "jobs" not in map_of_rooms()["maps"]


def test_the_labelling_api_imports_only_what_the_map_allows() -> None:
    line = next(l for l in README.splitlines() if l.startswith("labeling_api/"))
    allowed = tuple(w.strip() for w in line.split("; imports ", 1)[1].split(","))
    bad = {}
    for path in sorted((ROOT / "labeling_api").rglob("*.py")):
        rel = path.relative_to(ROOT).with_suffix("")
        names = service_imports(path.read_text(), ".".join(rel.parts))
        extra = sorted(
            n for n in names if not any(n == a or n.startswith(f"{a}.") for a in allowed)
            and n != "service"
        )
        if extra:
            bad[str(path.relative_to(ROOT))] = extra
    assert bad == {}, f"labeling_api may import only {allowed} (README's map of rooms)"


# -- tests and benchmarks: helpers come from tests/support, never from a test module ---------


def _dotted(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _is_test_module(name: str) -> bool:
    parts = name.split(".")
    return parts[0] == "tests" and any(p.startswith("test_") or p == "conftest" for p in parts)


def offences_in_tests(source: str, module: str) -> list[str]:
    """What a file of ``tests/`` may not import: a test module (``tests.**.test_*``) or a
    ``conftest`` (fixtures reach a test through pytest; shared code is in ``tests.support``),
    or anything of ``benchmarks``."""
    return sorted(
        n for n in module_imports(source, module)
        if _is_test_module(n) or n.split(".")[0] == "benchmarks"
    )


def offences_in_benchmarks(source: str, module: str) -> list[str]:
    """What a benchmark may not import: anything of ``tests`` but ``tests.support`` (the
    seeders and the two fits it shares with the tests)."""
    return sorted(
        n for n in module_imports(source, module)
        if n.split(".")[0] == "tests" and n.split(".")[:2] != ["tests", "support"]
        and n != "tests"
    )


def _offences(folder: str, check: Callable[[str, str], list[str]]) -> dict[str, list[str]]:
    bad = {}
    for path in sorted((ROOT / folder).rglob("*.py")):
        found = check(path.read_text(), _dotted(path))
        if found:
            bad[str(path.relative_to(ROOT))] = found
    return bad


def test_no_test_module_imports_another_or_a_benchmark() -> None:
    assert _offences("tests", offences_in_tests) == {}


def test_benchmarks_import_only_the_tests_support_package() -> None:
    assert _offences("benchmarks", offences_in_benchmarks) == {}


@pytest.mark.parametrize(
    "source",
    [
        "from tests.learning.test_learning import grid_image\n",
        "import tests.learning.test_learning\n",
        "from tests.learning import test_learning\n",
        "from . import test_learning\n",
        "from .test_learning import grid_image\n",
        "from tests.conftest import BACKENDS\n",
        "from benchmarks.lightning_overhead import plain_fit\n",
        "import benchmarks.machine\n",
        "from benchmarks import live\n",
        "import importlib\nimportlib.import_module('tests.learning.test_learning')\n",
        "import typing\nif typing.TYPE_CHECKING:\n    from benchmarks.live import Server\n",
    ],
)
def test_the_test_check_sees_every_form_of_import(source: str) -> None:
    # As if written in tests/learning/test_evaluation_ci.py.
    assert offences_in_tests(source, "tests.learning.test_evaluation_ci")


@pytest.mark.parametrize(
    "source",
    ["from tests.support.images import grid_image\n", "from tests.support import seed\n",
     "from . import conftest_helpers\n", "from mission_sim.station import free_port\n"],
)
def test_the_test_check_lets_tests_support_through(source: str) -> None:
    assert offences_in_tests(source, "tests.learning.test_evaluation_ci") == []


@pytest.mark.parametrize(
    ("source", "bad"),
    [
        ("from tests.support.images import grid_image\n", False),
        ("from tests.support import seed\n", False),
        ("from service.learning.train import fit\n", False),
        ("from tests.api.test_events import read_events\n", True),
        ("from tests.conftest import BACKENDS\n", True),
        ("import tests.seed\n", True),
    ],
)
def test_the_benchmark_check_lets_only_tests_support_through(source: str, bad: bool) -> None:
    assert bool(offences_in_benchmarks(source, "benchmarks.labeling")) is bad
