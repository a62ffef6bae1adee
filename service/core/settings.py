"""One settings object for the service, the worker and the `ipp` CLI (prefix ``IPP_``)."""

from __future__ import annotations

from enum import StrEnum
from pathlib import Path
from typing import Literal

from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

ProfileName = Literal["tiny", "quick", "bench", "paper"]


class TrainingBudget(StrEnum):
    """A profile's two training budgets (service.profiles.with_budget)."""

    fast = "fast"
    full = "full"


class Settings(BaseSettings):
    """Read from the environment (``IPP_DATA_DIR``, ``IPP_DATABASE_URL``, ...)."""

    model_config = SettingsConfigDict(env_prefix="IPP_", extra="ignore")

    data_dir: Path = Field(
        default=Path("data"),
        description="Where the SQLite file, checkpoints and training logs live (a relative "
        "path: from the working directory).",
    )
    database_url: str | None = Field(
        default=None,
        description="SQLAlchemy URL, e.g. `postgresql+psycopg://user:pw@host/db`; unset: the "
        "SQLite file `ipp.sqlite3` in the data dir.",
    )
    host: str = Field(
        default="127.0.0.1",
        description="The address `ipp serve` binds (`--host` overrides it); the CLI's "
        "client commands call `http://host:port` unless given `--url`.",
    )
    port: int = Field(
        default=8000, ge=0, le=65535, description="The port `ipp serve` listens on (`--port`)."
    )
    profile: ProfileName = Field(
        default="quick",
        description="The run configuration's preset (`service/profiles.py`); "
        "`ipp profile show` prints its fields.",
    )
    profile_file: Path | None = Field(
        default=None, description="YAML/TOML/JSON of profile fields overriding the preset."
    )
    training_budget: TrainingBudget = Field(
        default=TrainingBudget.fast,
        description="`fast` or `full`: the profile's training budgets (pretraining steps, "
        "re-training epochs and patience) in full, or its `fast_share` of them (quick: 3/8, "
        "which keeps the demo within 10 minutes on a slow 2-core machine; tiny, bench and "
        "paper have one budget). A name, never measured: the same command trains the same budgets "
        "on any machine.",
    )

    max_upload_bytes: int = Field(
        default=20 * 1024 * 1024,
        gt=0,
        description="The largest request body; a larger one is refused with 413 (by its "
        "Content-Length, else while it streams in).",
    )
    max_image_pixels: int = Field(
        default=4096 * 4096,
        gt=0,
        description="The most pixels of an uploaded evaluation image, refused from its PNG "
        "header before decoding; frames are held to their mission's camera, masks to their "
        "frame.",
    )
    max_map_bytes: int = Field(
        default=5 << 28,
        gt=0,
        description="The most bytes one area's maps may take (cells x (4 x classes + 8)); "
        "the paper's 6000² cells of 7 classes take 1.3 GB (1.21 GiB) of the default 1.25 GiB.",
    )
    map_cache_bytes: int = Field(
        default=2 << 30,
        gt=0,
        description="The live maps kept in memory, least recently used dropped first "
        "(a dropped area is rebuilt from its snapshot and frames when asked for).",
    )
    lease_ttl_s: float = Field(
        default=600.0,
        gt=0,
        description="How long an annotator holds a leased labelling task; every answer "
        "renews the lease, an expired one lets the task go to someone else.",
    )
    sqlite_busy_timeout_ms: int = Field(
        default=30_000,
        ge=0,
        description="SQLite: how long a connection waits for another's write lock before "
        "failing with 'database is locked'.",
    )
    sqlite_checkpoint_interval_s: float = Field(
        default=1.0,
        ge=0,
        description="SQLite: how often a background thread of the service copies the WAL back "
        "into the database file (a passive checkpoint), so that no request's commit does it; "
        "0 leaves it to the commits (every 10000 pages, about 40 MB).",
    )

    perception: Literal["pipeline", "inline", "off"] = Field(
        default="pipeline",
        description="How stored frames reach the maps. 'pipeline': an upload answers once the "
        "frame is committed and a thread per area fuses frames behind it (MC dropout, in frame "
        "order, in batches); 'inline': the upload fuses before answering (one request at a time "
        "per connection, e.g. tests on one shared connection); 'off': frames are fused only "
        "when the maps are needed (next-waypoint, completion, pictures).",
    )
    perception_batch: int = Field(
        default=4, ge=1, description="Frames per MC-dropout call in the perception pipeline."
    )
    perception_nice: int = Field(
        default=10,
        ge=0,
        le=19,
        description="Nice increment of the perception threads, so uploads and other requests "
        "preempt MC dropout on a busy machine (Linux).",
    )
    waypoint_wait_s: float = Field(
        default=20.0,
        ge=0,
        description="How long next-waypoint waits for the mission's frames to be fused "
        "before answering 202 with retry_after_s.",
    )
    embedded_worker: bool = Field(
        default=True, description="`ipp serve` starts one job worker process beside the server."
    )
    completion_worker: bool = Field(
        default=True,
        description="With the embedded worker, `ipp serve` starts a second one that runs only "
        "mission completions, so that annotators get a mission's tasks while a training runs.",
    )
    job_heartbeat_s: float = Field(
        default=5.0,
        gt=0,
        description="How often a worker heartbeats its running job and looks for a cancel "
        "request (at least every 0.5 s).",
    )
    job_stale_after_s: float = Field(
        default=60.0,
        gt=0,
        description="A running job without a heartbeat for this long (its worker died) goes "
        "back to the queue, or fails after its last attempt.",
    )
    event_streams_per_token: int = Field(
        default=8,
        ge=1,
        description="The most `GET /events` streams one token may hold open at once; past it "
        "the next gets 429 with Retry-After.",
    )
    event_streams_max: int = Field(
        default=1000,
        ge=1,
        description="The most `GET /events` streams the server holds open at once, all tokens "
        "together; past it the next gets 429 with Retry-After. An idle stream costs a queue, "
        "not a poll: one reader per process feeds them all.",
    )
    queued_jobs_per_area: int = Field(
        default=8,
        ge=1,
        description="The most jobs one area may have queued (not yet running) that a request "
        "asked for (training and pretraining runs, model activations); past it such a "
        "request gets 429 with Retry-After. The service's own follow-up jobs are not refused.",
    )
    job_max_attempts: int = Field(
        default=3, ge=1, description="How often a job is tried before it fails for good."
    )
    job_poll_s: float = Field(
        default=1.0,
        gt=0,
        description="How often an idle worker looks for a queued job (the first backoff "
        "when the database is busy); a job queued in between wakes it at once.",
    )
    job_spare_process: bool = Field(
        default=True,
        description="Each worker keeps one job process started ahead, its imports made "
        "(Python, torch, Lightning: seconds, and about 300 MiB of memory), so that the next "
        "job starts without them; the next one starts as a job starts or the worker idles.",
    )

    repeat_share: float = Field(
        default=0.0,
        ge=0,
        le=1,
        description="The share of pixel queries asked of two annotators (a third when they "
        "disagree) for a mission that names no repeat_share; 0: one answer per query.",
    )

    train_accelerator: str = Field(
        default="auto",
        description="Lightning's `Trainer(accelerator=)` for training and pretraining jobs "
        "(`cpu`, `gpu`, ...).",
    )
    train_devices: str = Field(
        default="auto",
        description="Lightning's `Trainer(devices=)` for training jobs: a count (`4`), device "
        "ids (`0,1`) or `auto`.",
    )
    train_strategy: str = Field(
        default="auto",
        description="Lightning's `Trainer(strategy=)` for training jobs (`ddp` over several "
        "devices).",
    )
    train_precision: str = Field(
        default="32-true",
        description="Lightning's `Trainer(precision=)` for training and pretraining jobs "
        "(`bf16-mixed`, ...).",
    )
    retrain_from: Literal["pretrained", "current"] = Field(
        default="pretrained",
        description="Each re-training starts from the pretrained "
        "checkpoint (the paper's choice) or fine-tunes the current version.",
    )

    cache_dir: Path = Field(
        default=Path("~/.cache/ipp-ground-station"),
        description="Pretrained checkpoints, keyed by their configuration, shared by runs.",
    )

    @field_validator("data_dir", "cache_dir")
    @classmethod
    def _absolute(cls, value: Path) -> Path:
        return value.expanduser().resolve()

    def as_env(self) -> dict[str, str]:
        """These settings as IPP_* variables, for a child process (worker, job, server)."""
        values = self.model_dump(mode="json")
        return {f"IPP_{k.upper()}": str(v) for k, v in values.items() if v is not None}

    @property
    def effective_database_url(self) -> str:
        if self.database_url:
            return self.database_url
        return f"sqlite:///{self.data_dir / 'ipp.sqlite3'}"

    @property
    def checkpoints_dir(self) -> Path:
        return self.data_dir / "checkpoints"

    @property
    def runs_dir(self) -> Path:
        return self.data_dir / "runs"
