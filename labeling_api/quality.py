"""How good each annotator is: volume, pace, unsure share, and agreement with the majority
on repeated queries (``GET /labeling/annotators``).

Every figure is a grouped SELECT: pace from the answer history grouped by (annotator, batch
time), since a batch shares one timestamp; agreement from ``query_vote`` joined to each
decided query's majority (an answer with two of at most three votes). Rows grow with the
annotators' batches, never with a Python loop over queries.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from sqlalchemy import case, func, select
from sqlalchemy.orm import Session

from labeling_api.schemas import AnnotatorQuality
from service.core.models import PixelAnswer, PixelQuery, Principal, QueryVote

# A pause between two answer batches longer than this is not counted as working time.
IDLE_GAP_S = 300.0


def _pace(session: Session, ids: Sequence[int]) -> dict[int, tuple[int, int, float, int]]:
    """Per annotator: answers, unsure, active seconds, answers given in active time."""
    a = PixelAnswer
    rows = session.execute(
        select(
            a.principal_id,
            a.answered_at,
            func.count(),
            func.coalesce(func.sum(case((a.class_id.is_(None), 1), else_=0)), 0),
        )
        .where(a.principal_id.in_(ids))
        .group_by(a.principal_id, a.answered_at)
        .order_by(a.principal_id, a.answered_at)
    ).all()
    if not rows:
        return {}
    who = np.array([r[0] for r in rows], dtype=np.int64)
    at = np.array([r[1].timestamp() for r in rows], dtype=np.float64)
    count = np.array([r[2] for r in rows], dtype=np.int64)
    unsure = np.array([r[3] for r in rows], dtype=np.int64)
    gap = np.diff(at, prepend=at[0])
    same = np.concatenate([[False], who[1:] == who[:-1]])
    counted = same & (gap <= IDLE_GAP_S)  # a batch after a short pause: its time is work
    pids, index = np.unique(who, return_inverse=True)
    sums = [
        np.bincount(index, weights=w, minlength=len(pids))
        for w in (count, unsure, np.where(counted, gap, 0.0), np.where(counted, count, 0))
    ]
    return {
        int(pid): (int(sums[0][i]), int(sums[1][i]), float(sums[2][i]), int(sums[3][i]))
        for i, pid in enumerate(pids.tolist())
    }


def _agreement(session: Session, ids: Sequence[int]) -> dict[int, tuple[int, int, int]]:
    """Per annotator: decided repeated queries with a majority, agreed with it, ties."""
    v = QueryVote
    majority = (
        select(v.query_id, v.class_id)
        .group_by(v.query_id, v.class_id)
        .having(func.count() >= 2)
        .subquery()
    )
    has_majority = majority.c.query_id.is_not(None)
    agreed = has_majority & v.class_id.is_not_distinct_from(majority.c.class_id)
    rows = session.execute(
        select(
            v.principal_id,
            func.coalesce(func.sum(case((has_majority, 1), else_=0)), 0),
            func.coalesce(func.sum(case((agreed, 1), else_=0)), 0),
            func.coalesce(func.sum(case((has_majority, 0), else_=1)), 0),
        )
        .join(PixelQuery, PixelQuery.id == v.query_id)
        .outerjoin(majority, majority.c.query_id == v.query_id)
        .where(PixelQuery.answered, v.principal_id.in_(ids))
        .group_by(v.principal_id)
    ).all()
    return {int(r[0]): (int(r[1]), int(r[2]), int(r[3])) for r in rows}


def annotator_quality(session: Session, principals: Sequence[Principal]) -> list[AnnotatorQuality]:
    """The figures of ``principals`` (one page of them), in their order."""
    ids = [p.id for p in principals]
    pace = _pace(session, ids)
    agreement = _agreement(session, ids)
    out = []
    for p in principals:
        answers, unsure, active_s, in_active = pace.get(p.id, (0, 0, 0.0, 0))
        repeated, agreed, ties = agreement.get(p.id, (0, 0, 0))
        out.append(
            AnnotatorQuality(
                principal_id=p.id,
                name=p.name,
                answers=answers,
                unsure=unsure,
                unsure_share=unsure / answers if answers else 0.0,
                active_s=active_s,
                answers_per_minute=in_active / (active_s / 60.0) if active_s > 0 else None,
                repeated_queries=repeated,
                agreed=agreed,
                agreement=agreed / repeated if repeated else None,
                ties=ties,
            )
        )
    return out
