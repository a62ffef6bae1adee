"""The event hub on its own: however many streams subscribe at once, one poller reads the
table, and closing it ends every stream."""

from __future__ import annotations

import asyncio
from pathlib import Path
from typing import Any

import pytest

from service.api import event_hub
from service.api.event_hub import EventStreams, StreamEnd
from service.core.db import make_engine, make_sessionmaker
from service.core.migrate import upgrade


def test_concurrent_first_subscriptions_start_one_poller(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    url = f"sqlite:///{tmp_path / 'ipp.sqlite3'}"
    upgrade(url)
    engine = make_engine(url)
    sessions = make_sessionmaker(engine)
    reads: list[int] = []
    real = event_hub.read_page

    def counted(*args: Any, **kwargs: Any) -> Any:
        reads.append(1)
        return real(*args, **kwargs)

    monkeypatch.setattr(event_hub, "read_page", counted)

    async def run() -> tuple[int, list[object]]:
        hub = EventStreams(per_token=10, total=10)
        subs = await asyncio.gather(*(hub.subscribe(sessions, i, None) for i in range(6)))
        await asyncio.sleep(1.0)
        n = len(reads)
        hub.close()
        await asyncio.sleep(0.1)
        return n, [await asyncio.wait_for(s.queue.get(), 2) for s, _ in subs]

    try:
        n, last = asyncio.run(run())
    finally:
        engine.dispose()
    assert 2 <= n <= 6, n  # one poller: four reads a second, not six times as many
    assert all(isinstance(item, StreamEnd) and item.reason == "shutdown" for item in last)
