"""The operator's console: one static page (plain HTML, JS and CSS, no build step) that
signs in with a bearer token and drives the REST API and the live events from the browser;
and the files every page shares (``/static/ipp.js``, ``/static/base.css``: the API call,
the token rule, the status line, the palettes and the base stylesheet), which the annotator
page loads too."""

from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter
from fastapi.responses import FileResponse, RedirectResponse

from service.core.errors import NotFound

router = APIRouter(include_in_schema=False)

STATIC_DIR = Path(__file__).resolve().parents[1] / "static" / "console"
STATIC_TYPES = {"console.js": "text/javascript", "console.css": "text/css"}
SHARED_DIR = Path(__file__).resolve().parents[1] / "static" / "shared"
SHARED_TYPES = {"ipp.js": "text/javascript", "base.css": "text/css"}


@router.get("/console")
def console_redirect() -> RedirectResponse:
    return RedirectResponse("/console/")


@router.get("/console/")
def console_page() -> FileResponse:
    """The page; it asks for an operator token and talks to the API."""
    return FileResponse(STATIC_DIR / "index.html", media_type="text/html")


def _named_file(directory: Path, types: dict[str, str], name: str, what: str) -> FileResponse:
    # Only the listed files, by name: no path from the URL ever reaches the filesystem.
    media_type = types.get(name)
    if media_type is None:
        raise NotFound(f"No {what} file {name!r}; there are {sorted(types)}.")
    return FileResponse(directory / name, media_type=media_type)


@router.get("/console/static/{name}")
def console_static(name: str) -> FileResponse:
    return _named_file(STATIC_DIR, STATIC_TYPES, name, "console")


@router.get("/static/{name}")
def shared_static(name: str) -> FileResponse:
    """A file both pages load; by name only, like the pages' own."""
    return _named_file(SHARED_DIR, SHARED_TYPES, name, "shared")
