"""The settings table of the README, rendered from ``Settings.model_fields``.

``python -m service.core.settings_doc`` prints it; ``... --write README.md`` puts it between the
README's markers (``tests/core/test_settings_doc.py`` fails while the two differ)."""

from __future__ import annotations

import argparse
import math
import sys
import typing
from pathlib import Path

from pydantic.fields import FieldInfo

from service.core.settings import Settings

START = "<!-- settings-table:start -->"
END = "<!-- settings-table:end -->"

_UNITS = (("GiB", 1 << 30), ("MiB", 1 << 20), ("KiB", 1 << 10))


def env_name(field: str) -> str:
    """The environment variable of a field of :class:`Settings`."""
    prefix = Settings.model_config.get("env_prefix", "")
    return f"{prefix}{field}".upper()


def _unit(name: str, value: int) -> str:
    """A byte size in its binary unit, a pixel count as a square: `` (20 MiB)``, `` (4096²)``."""
    if name.endswith("_bytes"):
        for unit, size in _UNITS:
            if value >= size and (value * 100) % size == 0:
                return f" ({value / size:g} {unit})"
    if name.endswith("_pixels") and value > 0:
        side = math.isqrt(value)
        if side * side == value:
            return f" ({side}²)"
    return ""


def render_default(name: str, info: FieldInfo) -> str:
    """The default as it is written in the environment: None as *unset*, booleans as
    ``true``/``false``, a relative path from the working directory, byte sizes and pixel
    counts with their unit."""
    value = info.get_default(call_default_factory=True)
    if value is None:
        return "unset"
    suffix = ""
    if isinstance(value, bool):
        text = "true" if value else "false"
    elif isinstance(value, int):
        text, suffix = str(value), _unit(name, value)
    elif isinstance(value, float):
        text = f"{value:g}"
    elif isinstance(value, Path) and not value.is_absolute() and not str(value).startswith("~"):
        text = f"./{value}"
    else:
        text = str(value)
    return f"`{text}`{suffix}"


def _choices(info: FieldInfo) -> list[str]:
    annotation = info.annotation
    if typing.get_origin(annotation) is typing.Literal:
        return [str(c) for c in typing.get_args(annotation)]
    return []


def _cell(text: str) -> str:
    return " ".join(text.split()).replace("|", "\\|")


def settings_table() -> str:
    """A Markdown table of every setting: its variable, its default and what it does."""
    rows = ["| Variable | Default | What it sets |", "| --- | --- | --- |"]
    for name, info in Settings.model_fields.items():
        description = info.description or ""
        choices = _choices(info)
        if choices:
            description += " One of " + ", ".join(f"`{c}`" for c in choices) + "."
        rows.append(
            f"| `{env_name(name)}` | {_cell(render_default(name, info))} | {_cell(description)} |"
        )
    return "\n".join(rows) + "\n"


def replace_block(text: str, table: str) -> str:
    """``text`` with what stands between the markers replaced by ``table``."""
    start, end = text.find(START), text.find(END)
    if start < 0 or end < start:
        raise ValueError(f"the markers {START} ... {END} are missing")
    return f"{text[: start + len(START)]}\n\n{table}\n{text[end:]}"


def block(text: str) -> str:
    """What stands between the markers of ``text`` (the table, as written)."""
    start, end = text.find(START), text.find(END)
    if start < 0 or end < start:
        raise ValueError(f"the markers {START} ... {END} are missing")
    return text[start + len(START) : end].strip("\n") + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="The README's table of the IPP_ settings.")
    parser.add_argument(
        "--write", type=Path, metavar="FILE", help="replace the table between FILE's markers"
    )
    args = parser.parse_args(argv)
    table = settings_table()
    if args.write is None:
        sys.stdout.write(table)
        return 0
    path: Path = args.write
    path.write_text(replace_block(path.read_text(), table))
    return 0


if __name__ == "__main__":
    sys.exit(main())
