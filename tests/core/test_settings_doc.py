"""Every setting is a field of `Settings`: the README's table is rendered from its fields, and no
module of the service, the labelling API or the simulator reads an ``IPP_`` variable of its own
from the environment."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

from service.core.settings import Settings
from service.core.settings_doc import (
    END,
    START,
    block,
    env_name,
    render_default,
    replace_block,
    settings_table,
)

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ("service", "labeling_api", "mission_sim")
REGENERATE = ".venv/bin/python -m service.core.settings_doc --write README.md"

# IPP_ variables that are not settings of the service, each with why.
NOT_SETTINGS = {
    # A handshake between a parent and the child it starts (`ipp serve` -> worker -> job, the
    # simulator's station -> `ipp serve`): the parent's pid, set per child, never configured.
    "IPP_PARENT_PID": "read",
    # The client commands' bearer token (`ipp watch --token`, read by typer): a credential of
    # whoever calls the service, not a setting of it; it must not travel in `as_env()`.
    "IPP_TOKEN": "named",
}
ENV_READS_ALLOWED = {name for name, how in NOT_SETTINGS.items() if how == "read"}
SETTING_NAMES = {env_name(field) for field in Settings.model_fields}


def test_the_readme_table_is_the_settings() -> None:
    readme = (ROOT / "README.md").read_text()
    assert block(readme) == settings_table(), (
        "README.md's settings table differs from Settings.model_fields; regenerate it with "
        f"`{REGENERATE}`"
    )


def test_every_setting_is_described() -> None:
    bare = [name for name, info in Settings.model_fields.items() if not info.description]
    assert bare == []


def test_the_table_check_can_fail() -> None:
    readme = f"before\n{START}\n| stale |\n{END}\nafter\n"
    assert block(readme) != settings_table()
    fixed = replace_block(readme, settings_table())
    assert block(fixed) == settings_table()
    assert fixed.startswith("before\n") and fixed.endswith(f"{END}\nafter\n")
    with pytest.raises(ValueError, match="markers"):
        block("no markers here")


def test_the_table_names_every_variable_once() -> None:
    table = settings_table()
    names = re.findall(r"^\| `(IPP_[A-Z0-9_]+)` \|", table, flags=re.MULTILINE)
    assert names == [env_name(f) for f in Settings.model_fields]
    assert len(table.splitlines()) == 2 + len(Settings.model_fields)


def test_defaults_read_as_they_are_written() -> None:
    fields = Settings.model_fields
    assert render_default("database_url", fields["database_url"]) == "unset"
    assert render_default("embedded_worker", fields["embedded_worker"]) == "`true`"
    assert render_default("data_dir", fields["data_dir"]) == "`./data`"
    assert render_default("cache_dir", fields["cache_dir"]) == "`~/.cache/ipp-ground-station`"
    assert render_default("max_upload_bytes", fields["max_upload_bytes"]) == "`20971520` (20 MiB)"
    assert render_default("max_map_bytes", fields["max_map_bytes"]) == "`1342177280` (1.25 GiB)"
    assert render_default("max_image_pixels", fields["max_image_pixels"]) == "`16777216` (4096²)"
    assert render_default("lease_ttl_s", fields["lease_ttl_s"]) == "`600`"
    assert render_default("train_precision", fields["train_precision"]) == "`32-true`"


# --- IPP_ variables in the code ----------------------------------------------------------


def _is_environ(node: ast.AST) -> bool:
    """``os.environ`` or a bare ``environ``."""
    if isinstance(node, ast.Attribute):
        return node.attr == "environ" and isinstance(node.value, ast.Name)
    return isinstance(node, ast.Name) and node.id == "environ"


def _string_constants(tree: ast.Module) -> dict[str, str]:
    """Module-level ``NAME = "..."`` (annotated or not)."""
    found = {}
    for node in tree.body:
        targets: list[ast.expr] = []
        if isinstance(node, ast.Assign):
            targets, value = node.targets, node.value
        elif isinstance(node, ast.AnnAssign) and node.value is not None:
            targets, value = [node.target], node.value
        if targets and isinstance(value, ast.Constant) and isinstance(value.value, str):
            found.update({t.id: value.value for t in targets if isinstance(t, ast.Name)})
    return found


def environ_names(tree: ast.Module, known: dict[str, str]) -> list[tuple[int, str]]:
    """(line, variable) of every key the module reads from or writes to the environment
    (``os.environ[...]``, ``.get/.pop/.setdefault``, ``in os.environ``, ``os.getenv``,
    ``os.environ.update({...})``), names resolved through string constants."""
    constants = {**known, **_string_constants(tree)}

    def resolve(node: ast.expr) -> str | None:
        if isinstance(node, ast.Constant) and isinstance(node.value, str):
            return node.value
        if isinstance(node, ast.Name):
            return constants.get(node.id)
        if isinstance(node, ast.Attribute):
            return constants.get(node.attr)
        return None

    keys: list[tuple[int, ast.expr]] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Subscript) and _is_environ(node.value):
            keys.append((node.lineno, node.slice))
        elif isinstance(node, ast.Compare) and any(_is_environ(c) for c in node.comparators):
            keys.append((node.lineno, node.left))
        elif isinstance(node, ast.Call) and node.args:
            func = node.func
            attr = func.attr if isinstance(func, ast.Attribute) else None
            called = attr or (func.id if isinstance(func, ast.Name) else None)
            on_environ = isinstance(func, ast.Attribute) and _is_environ(func.value)
            if (on_environ and attr in {"get", "pop", "setdefault"}) or called in {
                "getenv",
                "putenv",
            }:
                keys.append((node.lineno, node.args[0]))
            elif on_environ and attr == "update" and isinstance(node.args[0], ast.Dict):
                keys.extend((node.lineno, k) for k in node.args[0].keys if k is not None)
    names = [(line, resolve(key)) for line, key in keys]
    return sorted((line, name) for line, name in names if name is not None)


def _sources() -> dict[str, ast.Module]:
    return {
        str(path.relative_to(ROOT)): ast.parse(path.read_text(), filename=str(path))
        for package in PACKAGES
        for path in sorted((ROOT / package).rglob("*.py"))
    }


def test_no_module_reads_an_ipp_variable_but_through_settings() -> None:
    trees = _sources()
    known: dict[str, str] = {}
    for tree in trees.values():
        known.update(_string_constants(tree))
    direct = {
        f"{file}:{line}": name
        for file, tree in trees.items()
        for line, name in environ_names(tree, known)
        if name.startswith("IPP_") and name not in ENV_READS_ALLOWED
    }
    assert direct == {}, (
        "IPP_ variables are settings: make each a field of service.core.settings.Settings "
        "(with a description), read it from there and pass it to children with as_env()"
    )


def test_the_environ_check_can_fail() -> None:
    tree = ast.parse(
        "import os\nNAME = 'IPP_B'\n"
        "os.environ.get('IPP_A')\nos.environ[NAME] = '1'\nos.getenv('IPP_C')\n"
        "'IPP_D' in os.environ\nos.environ.update({'IPP_E': '1'})\nos.environ.get(OTHER)\n"
    )
    assert environ_names(tree, {"OTHER": "IPP_F"}) == [
        (3, "IPP_A"),
        (4, "IPP_B"),
        (5, "IPP_C"),
        (6, "IPP_D"),
        (7, "IPP_E"),
        (8, "IPP_F"),
    ]


def test_every_ipp_name_in_the_code_is_a_setting() -> None:
    """A variable the code names (a child's environment, a message, a docstring) exists."""
    unknown = {}
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            names = set(re.findall(r"\bIPP_[A-Z][A-Z0-9_]*", path.read_text()))
            extra = names - SETTING_NAMES - set(NOT_SETTINGS)
            if extra:
                unknown[str(path.relative_to(ROOT))] = sorted(extra)
    assert unknown == {}
