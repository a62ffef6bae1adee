"""Every move a mission's status can make, allowed and forbidden, through the one function
that makes them: an allowed move sets the status and records its event, a forbidden one
raises and changes nothing."""

from __future__ import annotations

import itertools

import pytest
from sqlalchemy import select
from sqlalchemy.orm import Session

from service.core.lifecycle import (
    MISSION_MOVES,
    IllegalTransition,
    MissionStatus,
    move_mission,
)
from service.core.models import Event, Mission
from tests.seed import new_mission, seed_labelled_area

ALLOWED = {
    ("flying", "completing"),
    ("flying", "aborted"),
    ("completing", "labelling"),
    ("completing", "flying"),
    ("completing", "completing"),
    ("labelling", "training"),
    ("training", "done"),
    ("training", "failed"),
}
PAIRS = list(itertools.product(MissionStatus, MissionStatus))


def test_the_table_is_the_lifecycle_written_down() -> None:
    table = {(str(a), str(b)) for a, tos in MISSION_MOVES.items() for b in tos}
    assert table == ALLOWED
    assert set(MISSION_MOVES) == set(MissionStatus)  # every status has its row
    finals = {s for s, tos in MISSION_MOVES.items() if not tos}
    assert finals == {MissionStatus.DONE, MissionStatus.FAILED, MissionStatus.ABORTED}


@pytest.mark.parametrize(("frm", "to"), PAIRS, ids=[f"{a}->{b}" for a, b in PAIRS])
def test_each_move_is_made_or_refused(db_session: Session, frm: MissionStatus,
                                      to: MissionStatus) -> None:
    seeded = seed_labelled_area(db_session, frames=1, queries=5)
    mission = new_mission(db_session, seeded.env_id, index=2, status=frm.value)
    events_before = db_session.scalar(select(Event.id).order_by(Event.id.desc()).limit(1)) or 0

    def new_events() -> list[dict[str, object]]:
        rows = db_session.scalars(select(Event).where(Event.id > events_before)).all()
        return [{"kind": e.kind, **e.data} for e in rows]

    if (frm.value, to.value) in ALLOWED:
        move_mission(db_session, mission, to, error="why" if to is MissionStatus.FAILED else None)
        db_session.flush()
        assert db_session.get(Mission, mission.id).status == to.value  # type: ignore[union-attr]
        assert new_events() == [
            {"kind": "mission.status", "mission_id": mission.id, "status": to.value}
        ]
    else:
        with pytest.raises(IllegalTransition, match=f"from '{frm}' to '{to}'"):
            move_mission(db_session, mission, to)
        assert mission.status == frm.value
        assert new_events() == []
