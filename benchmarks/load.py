"""Mixed load against one service: 4 vehicles uploading frames and 16 annotators answering
pixel queries at once for 60 s. Checks that no request got a 5xx and that nothing was lost
or doubled (every acknowledged frame stored once with its bytes, every acknowledged answer
recorded once), and prints p50/p99 per endpoint beside a solo baseline measured in the
same run (one vehicle and one annotator alone), as a ratio.

    .venv/bin/python -m benchmarks.load [--seconds 60] [--vehicles 4] [--annotators 16]
        [--batch 5] [--repeat-share 1]
    IPP_DATABASE_URL=postgresql+psycopg://... .venv/bin/python -m benchmarks.load

Runs ``ipp serve --no-worker`` (tiny profile, perception on ingest) on a fresh SQLite file,
or on the PostgreSQL database that IPP_DATABASE_URL names (rows are added under fresh names;
nothing is dropped). Exit status 1 when a check fails.
"""

from __future__ import annotations

import argparse
import hashlib
import os
import sys
import tempfile
import threading
import time
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import numpy as np
from sqlalchemy import Engine, func, select
from sqlalchemy.orm import Session

from benchmarks.live import live_server, tiny_env
from benchmarks.machine import describe
from service.core.auth import Role, create_token
from service.core.db import make_engine
from service.core.images import encode_png
from service.core.migrate import upgrade
from service.core.models import Frame, PixelAnswer, Principal
from tests.support.seed import seed_labelling_mission, true_answers

ENV = {"width_m": 115.2, "height_m": 115.2, "resolution_m": 0.6}
MISSION = {"budget_s": 100_000.0, "altitude_m": 14.4, "camera_px": 48, "step_px": 24}


@dataclass
class Record:
    """Latencies per endpoint, statuses, and what the service acknowledged."""

    latency: dict[str, list[float]] = field(default_factory=lambda: defaultdict(list))
    statuses: dict[str, dict[int, int]] = field(
        default_factory=lambda: defaultdict(lambda: defaultdict(int))
    )
    frames: dict[tuple[int, int], str] = field(default_factory=dict)  # (mission, seq) → sha
    answers: dict[tuple[int, str], int | None] = field(default_factory=dict)
    failures: list[str] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def timed(
        self, client: httpx.Client, endpoint: str, method: str, path: str, **kwargs: object
    ) -> httpx.Response:
        start = time.perf_counter()
        response = client.request(method, path, **kwargs)  # type: ignore[arg-type]
        seconds = time.perf_counter() - start
        with self.lock:
            self.latency[endpoint].append(seconds)
            self.statuses[endpoint][response.status_code] += 1
            if response.status_code >= 500:
                self.failures.append(f"{endpoint}: {response.status_code} {response.text[:300]}")
        return response


def fly(
    base: str,
    token: str,
    mission_id: int,
    stop: threading.Event,
    record: Record,
    limit: int | None = None,
) -> None:
    """Upload frames (new seq each) over the area until stopped; every 10th asks for the
    mission's state."""
    rng = np.random.default_rng(mission_id)
    headers = {"Authorization": f"Bearer {token}"}
    with httpx.Client(base_url=base, headers=headers, timeout=120) as client:
        seq = 0
        while not stop.is_set() and (limit is None or seq < limit):
            image = encode_png(rng.integers(0, 256, (48, 48, 3), dtype=np.uint8))
            x, y = (float(v) for v in rng.uniform(14.4, 115.2 - 14.4, 2))
            meta = (
                f'{{"seq": {seq}, "kind": "{"waypoint" if seq % 4 == 0 else "in_between"}", '
                f'"pose": {{"x": {x:.3f}, "y": {y:.3f}, "z": 14.4}}}}'
            )
            response = record.timed(
                client,
                "POST /missions/{id}/frames",
                "POST",
                f"/missions/{mission_id}/frames",
                files={"image": ("f.png", image, "image/png")},
                data={"meta": meta},
            )
            if response.status_code in (200, 201):
                with record.lock:
                    record.frames[(mission_id, seq)] = hashlib.sha256(image).hexdigest()
            seq += 1
            if seq % 10 == 0:
                record.timed(client, "GET /missions/{id}", "GET", f"/missions/{mission_id}")


def annotate(
    base: str,
    token: str,
    name: str,
    seqs: dict[int, int],
    batch: int,
    stop: threading.Event,
    record: Record,
    limit: int | None = None,
) -> None:
    headers = {"Authorization": f"Bearer {token}"}
    given = 0
    with httpx.Client(base_url=base, headers=headers, timeout=120) as client:
        while not stop.is_set() and (limit is None or given < limit):
            response = record.timed(
                client, "POST /labeling/tasks/lease", "POST", "/labeling/tasks/lease"
            )
            if response.status_code != 200:
                return  # 204: nothing left to label
            task = response.json()
            answers = true_answers(task, seqs)
            for i in range(0, len(answers), batch):
                if stop.is_set():
                    return
                chunk = answers[i : i + batch]
                response = record.timed(
                    client,
                    "POST /labeling/tasks/{id}/answers",
                    "POST",
                    f"/labeling/tasks/{task['id']}/answers",
                    json=chunk,
                )
                if response.status_code != 200:
                    break
                with record.lock:
                    for a in chunk:
                        record.answers[(a["query_id"], name)] = a["class_id"]
                given += len(chunk)


def setup(
    engine: Engine,
    base: str,
    vehicles: int,
    annotators: int,
    tasks: int,
    queries: int,
    tag: str,
    repeated: int = 0,
) -> tuple[list[tuple[str, int]], list[tuple[str, str]], dict[int, int]]:
    with Session(engine) as session:
        operator = create_token(session=session, role=Role.operator, name=f"{tag}-op")[1]
        vehicle_tokens = [
            create_token(session=session, role=Role.vehicle, name=f"{tag}-uav-{i}")[1]
            for i in range(vehicles)
        ]
        annotator_tokens = [
            (
                f"{tag}-ann-{i}",
                create_token(session=session, role=Role.annotator, name=f"{tag}-ann-{i}")[1],
            )
            for i in range(annotators)
        ]
        seeded = seed_labelling_mission(
            session, tasks=tasks, queries_per_task=queries, size=64, rng_seed=1,
            repeated=repeated,
        )
        seqs = dict(
            session.execute(
                select(Frame.id, Frame.seq).where(Frame.mission_id == seeded.mission_id)
            ).all()
        )
        session.commit()
    flights = []
    with httpx.Client(
        base_url=base, headers={"Authorization": f"Bearer {operator}"}, timeout=60
    ) as client:
        for i, token in enumerate(vehicle_tokens):
            env = client.post("/environments", json={**ENV, "name": f"{tag}-area-{i}"})
            env.raise_for_status()
            mission = client.post(f"/environments/{env.json()['id']}/missions", json=MISSION)
            mission.raise_for_status()
            flights.append((token, int(mission.json()["id"])))
    return flights, annotator_tokens, seqs


def run(
    base: str,
    flights: list[tuple[str, int]],
    annotator_tokens: list[tuple[str, str]],
    seqs: dict[int, int],
    batch: int,
    seconds: float | None,
    record: Record,
    frame_limit: int | None = None,
    answer_limit: int | None = None,
) -> float:
    stop = threading.Event()
    threads = [
        threading.Thread(target=fly, args=(base, token, mission_id, stop, record, frame_limit))
        for token, mission_id in flights
    ] + [
        threading.Thread(
            target=annotate, args=(base, token, name, seqs, batch, stop, record, answer_limit)
        )
        for name, token in annotator_tokens
    ]
    start = time.perf_counter()
    for thread in threads:
        thread.start()
    if seconds is not None:
        time.sleep(seconds)
        stop.set()
    for thread in threads:
        thread.join()
    return time.perf_counter() - start


def verify(engine: Engine, record: Record) -> list[str]:
    """Nothing lost or doubled: acknowledged frames stored once with their bytes, and
    every acknowledged answer recorded exactly once by its annotator."""
    problems = list(record.failures)
    missions = sorted({m for m, _ in record.frames})
    with Session(engine) as session:
        stored = {
            (m, s): sha
            for m, s, sha in session.execute(
                select(Frame.mission_id, Frame.seq, Frame.sha256).where(
                    Frame.mission_id.in_(missions)
                )
            )
        }
        names = sorted({n for _, n in record.answers})
        rows = session.execute(
            select(PixelAnswer.query_id, Principal.name, PixelAnswer.class_id, func.count())
            .join(Principal, Principal.id == PixelAnswer.principal_id)
            .where(Principal.name.in_(names))
            .group_by(PixelAnswer.query_id, Principal.name, PixelAnswer.class_id)
        ).all()
    lost = [k for k, sha in record.frames.items() if stored.get(k) != sha]
    if lost:
        problems.append(f"{len(lost)} acknowledged frames missing or changed, e.g. {lost[:3]}")
    extra = set(stored) - set(record.frames)
    if extra:  # an upload stored but not acknowledged: only possible for a failed request
        print(f"  note: {len(extra)} stored frames were not acknowledged (timeouts?)")
    recorded = {(q, n): (c, count) for q, n, c, count in rows}
    missing = [k for k, c in record.answers.items() if recorded.get(k, (None, 0))[0] != c]
    doubled = [k for k, (_c, count) in recorded.items() if count > 1]
    if missing:
        problems.append(f"{len(missing)} acknowledged answers missing, e.g. {missing[:3]}")
    if doubled:
        problems.append(f"{len(doubled)} answers recorded more than once, e.g. {doubled[:3]}")
    return problems


def percentiles(values: list[float]) -> tuple[float, float]:
    if not values:
        return float("nan"), float("nan")
    p50, p99 = np.percentile(np.asarray(values) * 1000, [50, 99])
    return float(p50), float(p99)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Mixed vehicle + annotator load.")
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--vehicles", type=int, default=4)
    parser.add_argument("--annotators", type=int, default=16)
    parser.add_argument("--batch", type=int, default=5, help="answers per POST")
    parser.add_argument("--tasks", type=int, default=2000, help="labelling tasks seeded")
    parser.add_argument("--queries", type=int, default=20, help="queries per task")
    parser.add_argument(
        "--repeat-share",
        type=float,
        default=0.0,
        help="share of each task's queries asked of two annotators (the mission's repeat_share)",
    )
    args = parser.parse_args(argv)
    repeated = round(args.repeat_share * args.queries)

    print(describe(), flush=True)
    with tempfile.TemporaryDirectory(prefix="ipp-load-") as tmp:
        data_dir = Path(tmp) / "data"
        data_dir.mkdir(parents=True)
        url = os.environ.get("IPP_DATABASE_URL") or f"sqlite:///{data_dir / 'load.sqlite3'}"
        upgrade(url)
        engine = make_engine(url)
        tag = f"load{int(time.time())}"
        with live_server(tiny_env(url, data_dir), stderr=None) as server:
            base = server.url
            print(
                f"service on {engine.dialect.name}; {args.vehicles} vehicles, "
                f"{args.annotators} annotators, {args.batch} answers per POST, "
                f"{repeated} of {args.queries} queries a task repeated",
                flush=True,
            )
            # Solo baseline (one vehicle, one annotator), after a warm-up round that loads
            # the model and fills the caches; each round labels its own mission fully.
            for solo in (Record(), Record()):
                flights, annotators, seqs = setup(
                    engine, base, 1, 1, 3, args.queries, f"{tag}-solo{id(solo)}"
                )
                run(base, flights, annotators, seqs, args.batch, None, solo, frame_limit=20)
            record = Record()
            flights, annotators, seqs = setup(
                engine,
                base,
                args.vehicles,
                args.annotators,
                args.tasks,
                args.queries,
                tag,
                repeated,
            )
            elapsed = run(base, flights, annotators, seqs, args.batch, args.seconds, record)
            problems = verify(engine, solo) + verify(engine, record)
        engine.dispose()

    print(
        f"\n{elapsed:.1f} s under load: {len(record.frames)} frames stored, "
        f"{len(record.answers)} answers recorded"
    )
    print(
        f"{'endpoint':<38}{'n':>7}{'p50 ms':>9}{'p99 ms':>9}{'solo p50':>10}{'ratio':>7}  statuses"
    )
    for endpoint in sorted(record.latency):
        p50, p99 = percentiles(record.latency[endpoint])
        base50, _ = percentiles(solo.latency.get(endpoint, []))
        statuses = dict(sorted(record.statuses[endpoint].items()))
        print(
            f"{endpoint:<38}{len(record.latency[endpoint]):>7}{p50:>9.1f}{p99:>9.1f}"
            f"{base50:>10.1f}{p50 / base50:>7.1f}  {statuses}"
        )
    if problems:
        print("\nFAILED:\n  " + "\n  ".join(problems))
        return 1
    print("\nno 5xx; nothing lost or doubled")
    return 0


if __name__ == "__main__":
    sys.exit(main())
