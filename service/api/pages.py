"""Pages of a list: ``limit`` (at most :data:`MAX_PAGE`) and ``offset`` on every list
endpoint; a ``Link: <...>; rel="next"`` header names the next page while there is one."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Annotated, Any, TypeVar

from fastapi import Query, Request, Response

T = TypeVar("T")

MAX_PAGE = 1000
DEFAULT_PAGE = 100
MAX_OFFSET = 2**31 - 1

Limit = Annotated[int, Query(ge=1, le=MAX_PAGE, description=f"items per page, 1..{MAX_PAGE}")]
Offset = Annotated[int, Query(ge=0, le=MAX_OFFSET, description="items to skip")]

# For the OpenAPI document of a list endpoint.
PAGE_RESPONSES: dict[int | str, dict[str, Any]] = {
    200: {
        "headers": {
            "Link": {
                "description": 'The next page, `<path?limit=..&offset=..>; rel="next"`; '
                "absent on the last page.",
                "schema": {"type": "string"},
            }
        }
    }
}


def page(
    request: Request, response: Response, items: Sequence[T], limit: int, offset: int
) -> list[T]:
    """The first ``limit`` of ``items`` (fetched with ``limit + 1`` to know whether more
    follow), with the next page's link set on ``response`` if they do."""
    if len(items) > limit:
        query = request.url.include_query_params(limit=limit, offset=offset + limit).query
        response.headers["Link"] = f'<{request.url.path}?{query}>; rel="next"'
    return list(items[:limit])
