"""Request and response bodies of the annotator API."""

from __future__ import annotations

import datetime as dt

from pydantic import BaseModel, ConfigDict, Field, StrictInt

# One request may carry a whole task's answers; the cap keeps the IN (...) list of the
# lookup under SQLite's parameter limit and a single request's work bounded.
MAX_ANSWERS_PER_REQUEST = 5000
INT32_MAX = 2**31 - 1  # the id columns' range (32-bit on PostgreSQL)


class ClassOut(BaseModel):
    id: int
    name: str
    color: list[int] = Field(description="RGB, 0..255 each")


class QueryOut(BaseModel):
    id: int
    row: int
    col: int


class LeasedTask(BaseModel):
    """A task leased to the caller: what to label and until when the lease holds."""

    id: int
    mission_id: int
    frame_id: int
    kind: str = Field(description="sparse: answer the queries; dense: PUT a mask")
    total: int = Field(description="pixel queries of the task")
    answered: int = Field(description="queries with an answer (unsure included)")
    queries: list[QueryOut] = Field(
        description="the oldest open (unanswered) queries, at most `queries_limit`"
    )
    image_url: str
    width_px: int
    height_px: int
    classes: list[ClassOut] = Field(description="the environment's classes, void included")
    void_id: int = Field(description="the void class: never an answer")
    lease_expires_at: dt.datetime


class AnswerIn(BaseModel):
    model_config = ConfigDict(extra="forbid")

    query_id: StrictInt = Field(ge=1, le=INT32_MAX)
    class_id: StrictInt | None = Field(description="a class id, or null for unsure")


class AnswerResult(BaseModel):
    task_id: int
    total: int
    answered: int
    open: int
    recorded: int = Field(description="answers that were new or changed (history rows written)")
    done: bool
    lease_expires_at: dt.datetime | None = Field(
        description="null once the task is done; null with done false: you have answered "
        "everything of it open to you, its repeated queries wait for other annotators and "
        "your lease ended (lease the next task); null too when a re-sent batch the server "
        "had already is acknowledged without a lease"
    )


class MaskResult(BaseModel):
    task_id: int
    done: bool
    width_px: int
    height_px: int


class ReleaseResult(BaseModel):
    task_id: int
    released: bool = Field(description="false when the caller held no lease (nothing to do)")


class MissionProgress(BaseModel):
    mission_id: int
    status: str
    tasks: int
    tasks_done: int
    tasks_leased: int = Field(description="open tasks under an unexpired lease")
    queries: int
    answered: int
    unsure: int


class AnnotatorProgress(BaseModel):
    principal_id: int
    name: str
    tasks: int = Field(description="tasks holding a current answer or mask of theirs")
    tasks_done: int
    answers_given: int = Field(description="every answer submitted, changes included")
    answered: int = Field(description="queries whose current answer is theirs")
    unsure: int = Field(description="of those, answered unsure")
    masks: int = Field(description="dense masks of theirs")


class Progress(BaseModel):
    missions: list[MissionProgress]
    annotators: list[AnnotatorProgress]


class AnnotatorQuality(BaseModel):
    principal_id: int
    name: str
    answers: int = Field(description="every pixel answer given, changes included")
    unsure: int = Field(description="of those, unsure")
    unsure_share: float
    active_s: float = Field(
        description="seconds between consecutive answer batches of theirs, gaps over "
        "`idle_gap_s` left out"
    )
    answers_per_minute: float | None = Field(
        description="answers given in active time per active minute (null: no active time yet)"
    )
    repeated_queries: int = Field(
        description="decided repeated queries they answered that have a majority answer"
    )
    agreed: int = Field(description="of those, where their answer is the majority's")
    agreement: float | None = Field(description="agreed / repeated_queries (null when 0)")
    ties: int = Field(description="decided repeated queries of theirs without a majority")
