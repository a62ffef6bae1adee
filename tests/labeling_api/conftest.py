"""Fixtures of the labelling API's tests."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import pytest
from sqlalchemy.orm import Session, sessionmaker

from tests.support.seed import SeededMission, seed_labelling_mission


@pytest.fixture
def seed(db_sessions: sessionmaker[Session]) -> Callable[..., SeededMission]:
    """Seeds a mission waiting for labels (:func:`seed_labelling_mission`'s keywords), committed
    to the test's database."""

    def make(**kwargs: Any) -> SeededMission:
        with db_sessions() as session:
            seeded = seed_labelling_mission(session, **kwargs)
            session.commit()
        return seeded

    return make
