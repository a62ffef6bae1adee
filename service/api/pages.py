"""Pages of a list: ``limit`` (at most :data:`MAX_PAGE`) and ``offset`` on every list
endpoint; a ``Link: <...>; rel="next"`` header names the next page while there is one."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Annotated, Any, TypeVar

from fastapi import Depends, Query, Request, Response
from sqlalchemy import Select
from sqlalchemy.orm import Session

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


@dataclass(frozen=True)
class Paging:
    """One list request's page: ``limit`` items from ``offset``, and where to set the link."""

    request: Request
    response: Response
    limit: int
    offset: int

    def of(self, items: Sequence[T]) -> list[T]:
        """The first ``limit`` of ``items`` (fetched with ``limit + 1`` to know whether more
        follow), with the next page's link set on the response if they do."""
        if len(items) > self.limit:
            next_page = {"limit": self.limit, "offset": self.offset + self.limit}
            query = self.request.url.include_query_params(**next_page).query
            self.response.headers["Link"] = f'<{self.request.url.path}?{query}>; rel="next"'
        return list(items[: self.limit])

    def of_list(self, items: Sequence[T]) -> list[T]:
        """This page of all of ``items``."""
        return self.of(items[self.offset : self.offset + self.limit + 1])

    def of_query(self, session: Session, query: Select[T]) -> list[T]:
        """This page of the rows of ``query`` (which must be ordered)."""
        return self.of(session.scalars(query.offset(self.offset).limit(self.limit + 1)).all())


def _paging(
    request: Request, response: Response, limit: Limit = DEFAULT_PAGE, offset: Offset = 0
) -> Paging:
    return Paging(request, response, limit, offset)


PageDep = Annotated[Paging, Depends(_paging)]
