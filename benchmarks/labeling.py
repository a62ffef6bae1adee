"""Answered queries per second and latency per request of the labelling API, with 1, 4
and 16 concurrent oracle annotators against a real uvicorn server (its own process, so the
clients do not share its interpreter lock). Reports requests/s beside answers/s (one POST
carries ``--batch`` answers); any answer other than 2xx fails the run.

Each level labels a fresh mission completely: 2 tasks per annotator (at least 4), each of
``--queries`` pixel queries, answered in POSTs of ``--batch`` answers. Target at 16
annotators: >= 2000 answered queries/s with p99 <= 200 ms per answers POST.

    .venv/bin/python -m benchmarks.labeling [--levels 1 4 16] [--queries 500] [--batch 25]
        [--database-url postgresql+psycopg://...]   (default: a fresh SQLite file)
"""

from __future__ import annotations

import argparse
import os
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import numpy as np
from sqlalchemy import Engine, select
from sqlalchemy.orm import Session

from benchmarks.live import UVICORN_FACTORY, Server, live_server, tiny_env
from benchmarks.machine import print_machine
from service.core.auth import Role, create_token
from service.core.db import make_engine
from service.core.migrate import upgrade
from service.core.models import Frame
from tests.support.seed import seed_labelling_mission, true_answers

TARGET_ANSWERS_PER_S = 2000.0
TARGET_P99_S = 0.200


@dataclass
class Samples:
    answer_s: list[float] = field(default_factory=list)
    lease_s: list[float] = field(default_factory=list)
    recorded: int = 0
    requests: int = 0
    failures: int = 0  # any answer other than 2xx
    statuses: dict[int, int] = field(default_factory=dict)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def add(self, kind: str, seconds: float, status: int, recorded: int = 0) -> None:
        with self.lock:
            (self.answer_s if kind == "answers" else self.lease_s).append(seconds)
            self.statuses[status] = self.statuses.get(status, 0) + 1
            self.recorded += recorded
            self.requests += 1
            self.failures += not 200 <= status < 300


def annotate(base_url: str, token: str, seqs: dict[int, int], batch: int, samples: Samples) -> None:
    with httpx.Client(
        base_url=base_url, headers={"Authorization": f"Bearer {token}"}, timeout=60
    ) as client:
        while True:
            start = time.perf_counter()
            response = client.post("/labeling/tasks/lease")
            samples.add("lease", time.perf_counter() - start, response.status_code)
            if response.status_code != 200:
                return  # 204: the mission is labelled (anything else counts as a failure)
            task = response.json()
            answers = true_answers(task, seqs)
            for i in range(0, len(answers), batch):
                start = time.perf_counter()
                response = client.post(
                    f"/labeling/tasks/{task['id']}/answers", json=answers[i : i + batch]
                )
                seconds = time.perf_counter() - start
                recorded = response.json()["recorded"] if response.status_code == 200 else 0
                samples.add("answers", seconds, response.status_code, recorded)
                if response.status_code != 200:
                    break


def seed_level(engine: Engine, tasks: int, queries: int, seed: int) -> dict[int, int]:
    with Session(engine) as session:
        seeded = seed_labelling_mission(
            session, tasks=tasks, queries_per_task=queries, size=96, rng_seed=seed
        )
        seqs = dict(
            session.execute(
                select(Frame.id, Frame.seq).where(Frame.mission_id == seeded.mission_id)
            ).all()
        )
        session.commit()
    return seqs


def percentile_ms(values: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(values), q) * 1000) if values else float("nan")


def run_level(
    live: Server, engine: Engine, tokens: list[str], level: int, queries: int, batch: int
) -> tuple[float, float, int]:
    seqs = seed_level(engine, tasks=max(4, 2 * level), queries=queries, seed=level)
    samples = Samples()
    threads = [
        threading.Thread(target=annotate, args=(live.url, token, seqs, batch, samples))
        for token in tokens[:level]
    ]
    cpu_start = live.cpu_s()
    start = time.perf_counter()
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    elapsed = time.perf_counter() - start
    # The server's CPU per request (all its threads): what a request costs it, whatever the load.
    cpu_ms = (live.cpu_s() - cpu_start) * 1000 / max(samples.requests, 1)
    rate = samples.recorded / elapsed
    p99 = percentile_ms(samples.answer_s, 99)
    print(
        f"{level:>3} annotators  {samples.recorded:>6} answers in {elapsed:6.2f} s  "
        f"{rate:7.0f} answers/s  {samples.requests / elapsed:6.0f} requests/s  "
        f"server CPU {cpu_ms:5.2f} ms/request  "
        f"{samples.failures} non-2xx  "
        f"answers POST p50 {percentile_ms(samples.answer_s, 50):6.1f} ms "
        f"p99 {p99:6.1f} ms  lease p50 {percentile_ms(samples.lease_s, 50):6.1f} ms "
        f"p99 {percentile_ms(samples.lease_s, 99):6.1f} ms  "
        f"statuses {dict(sorted(samples.statuses.items()))}",
        flush=True,
    )
    return rate, p99, samples.failures


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description="Benchmark the labelling API.")
    parser.add_argument("--levels", type=int, nargs="+", default=[1, 4, 16])
    parser.add_argument("--queries", type=int, default=500, help="pixel queries per task")
    parser.add_argument("--batch", type=int, default=25, help="answers per POST")
    parser.add_argument("--database-url", default=None, help="default: a fresh SQLite file")
    args = parser.parse_args(argv)

    with tempfile.TemporaryDirectory(prefix="ipp-labeling-bench-") as tmp:
        data_dir = Path(tmp) / "data"
        url = args.database_url or f"sqlite:///{data_dir / 'bench.sqlite3'}"
        data_dir.mkdir(parents=True)
        upgrade(url)
        engine = make_engine(url)
        with Session(engine) as session:
            tokens = [
                create_token(session=session, role=Role.annotator, name=f"bench-{i}")[1]
                for i in range(max(args.levels))
            ]
            session.commit()
        backend = engine.dialect.name
        print_machine()
        print(
            f"labelling benchmark: {backend}, {args.queries} queries per task, "
            f"{args.batch} answers per POST, {os.cpu_count()} CPUs",
            flush=True,
        )
        results = {}
        try:
            with live_server(
                tiny_env(url, data_dir), command=UVICORN_FACTORY, stdout=None, stderr=None
            ) as live:
                for level in args.levels:
                    results[level] = run_level(
                        live, engine, tokens, level, args.queries, args.batch
                    )
        finally:
            engine.dispose()
    top = max(results)
    rate, p99, _failures = results[top]
    failures = sum(f for _r, _p, f in results.values())
    verdict = rate >= TARGET_ANSWERS_PER_S and p99 <= TARGET_P99_S * 1000 and failures == 0
    print(
        f"target at {top} annotators (>= {TARGET_ANSWERS_PER_S:.0f} answers/s, p99 <= "
        f"{TARGET_P99_S * 1000:.0f} ms, no non-2xx answer): {'met' if verdict else 'NOT met'} "
        f"({rate:.0f} answers/s, p99 {p99:.1f} ms, {failures} non-2xx)"
    )
    if failures:
        raise SystemExit(f"{failures} request(s) answered other than 2xx: the run failed")


if __name__ == "__main__":
    main()
