"""The pages' palettes as the pages have them: the display palette of /static/ipp.js, the
shared stylesheet's colours, and the class table's Potsdam colours (exported labels)."""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

from service.core.schemas import POTSDAM_CLASSES

ROOT = Path(__file__).resolve().parents[2]
SHARED = ROOT / "service/static/shared"


def display_palette() -> dict[str, dict[str, Any]]:
    """The display palette as the pages have it (the JSON block of /static/ipp.js)."""
    text = (SHARED / "ipp.js").read_text()
    block = re.search(r"/\* palettes: JSON \*/(.*?)/\* end palettes \*/", text, re.S)
    assert block is not None, "ipp.js has no palettes block"
    palette: dict[str, dict[str, Any]] = json.loads(block.group(1))["display"]
    return palette


def css_colours() -> dict[str, str]:
    """The custom properties of the shared base stylesheet, by name (without ``--``)."""
    text = (SHARED / "base.css").read_text()
    return dict(re.findall(r"--([a-z-]+):\s*(#[0-9a-fA-F]{3,6})\s*;", text))


POTSDAM = {c["name"]: tuple(c["color"]) for c in POTSDAM_CLASSES}
DISPLAY = {name: tuple(entry["color"]) for name, entry in display_palette().items()}
