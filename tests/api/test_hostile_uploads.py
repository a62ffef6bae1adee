"""Hostile uploads against a real `ipp serve` child process on loopback (issue 11, item 1):
zero bytes, truncated, random bytes, decompression bombs plain and interlaced, 16-bit, grey,
RGBA, JPEG and an over-size body, to every endpoint that takes an image (frames, evaluation
images and their labels, dense masks). Every one is a 4xx in the documented shape, nothing is
stored, and the service's peak RSS (VmHWM, reset after a warm-up) stays within 100 MiB of
its baseline."""

from __future__ import annotations

import os
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import httpx
import pytest
from sqlalchemy.orm import Session

from mission_sim.station import free_port
from service.core.auth import Role, create_token
from service.core.db import make_engine
from service.core.migrate import upgrade
from service.core.processes import stop_process
from service.core.settings import Settings
from tests.support.api import TINY_ENV, TINY_MISSION, db_state, meta, png
from tests.support.pngs import bomb, header_only_bomb, jpeg, lying_png, random_png
from tests.support.seed import seed_labelling_mission
from tests.support.servers import start_serve

pytestmark = pytest.mark.slow

RSS_SLACK_KIB = 100 * 1024


def hostile(size: int, upload_limit: int) -> dict[str, bytes]:
    good = png(size)
    return {
        "zero bytes": b"",
        "truncated": good[: len(good) // 2],
        "random bytes": os.urandom(4096),
        "bomb 20000² zero IDAT": header_only_bomb(20_000, 20_000),
        "bomb 20000²": bomb(20_000, 20_000),
        "bomb 50000²": header_only_bomb(50_000, 50_000),
        "bomb 12000² interlaced": bomb(12_000, 12_000, interlaced=True),
        "bomb 4097x4096 grey": bomb(4097, 4096, channels=1),
        "header says 1x1, 1 GiB of data": lying_png(1 << 30),
        "16-bit": random_png(size, size, depth=16),
        "grey": random_png(size, size, channels=1),
        "RGBA": random_png(size, size, channels=4),
        "JPEG": jpeg(size, size),
        "over-size body": b"\x89PNG\r\n\x1a\n" + bytes(upload_limit + 1),
    }


def status_kib(pid: int, field: str) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    raise AssertionError(f"no {field} for {pid}")


@dataclass
class Service:
    url: str
    pid: int
    engine_url: str
    tokens: dict[str, dict[str, str]]


@pytest.fixture(scope="module")
def service(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Service]:
    data = tmp_path_factory.mktemp("hostile")
    url = f"sqlite:///{data / 'ipp.sqlite3'}"
    upgrade(url)
    engine = make_engine(url)
    tokens = {}
    with Session(engine) as session:
        for role in ("operator", "vehicle", "annotator"):
            _p, token = create_token(session=session, role=Role(role), name=role)
            tokens[role] = {"Authorization": f"Bearer {token}"}
        session.commit()
    engine.dispose()
    port = free_port()
    settings = Settings(data_dir=data, profile="tiny", embedded_worker=False)
    child = start_serve(settings, port, data / "serve.log")
    try:
        yield Service(f"http://127.0.0.1:{port}", child.pid, url, tokens)
    finally:
        stop_process(child, timeout_s=30)


def test_hostile_uploads_are_4xx_store_nothing_and_cost_no_memory(service: Service) -> None:
    op, vehicle, annotator = (service.tokens[r] for r in ("operator", "vehicle", "annotator"))
    size = TINY_MISSION["camera_px"]
    with httpx.Client(base_url=service.url, timeout=120) as http:
        env = http.post("/environments", json=TINY_ENV, headers=op).json()
        mission = http.post(f"/environments/{env['id']}/missions", json=TINY_MISSION,
                            headers=vehicle).json()
        # Warm up every path once with good data (model loaded, map made, a frame fused).
        ok = http.post(f"/missions/{mission['id']}/frames", headers=vehicle,
                       files={"image": ("f.png", png(size), "image/png")},
                       data={"meta": meta(0)})
        assert ok.status_code == 201, ok.text
        # The pipeline fuses it in the background and records `frame.fused`: wait for that
        # event, so no write of the good frame lands between the two database snapshots.
        deadline = time.monotonic() + 120
        while not any(
            e["kind"] == "frame.fused"
            for e in http.get("/events", params={"format": "json"}, headers=op).json()["events"]
        ):
            assert time.monotonic() < deadline, "the warm-up frame was not fused in 120 s"
            time.sleep(0.2)
        engine = make_engine(service.engine_url)
        with Session(engine) as session:
            seed_labelling_mission(session, tasks=1, size=size, kind="dense")
            session.commit()
        task = http.post("/labeling/tasks/lease", headers=annotator).json()
        assert task["kind"] == "dense"
        payloads = hostile(size, Settings().max_upload_bytes)
        labels = random_png(size, size, channels=1, depth=8)
        targets = {
            "frame": lambda data: http.post(
                f"/missions/{mission['id']}/frames", headers=vehicle,
                files={"image": ("f.png", data, "image/png")}, data={"meta": meta(1)}),
            "evaluation image": lambda data: http.post(
                f"/environments/{env['id']}/evaluation-images", headers=op,
                files={"image": ("i.png", data, "image/png"),
                       "labels": ("l.png", labels, "image/png")}, data={"split": "test"}),
            "evaluation labels": lambda data: http.post(
                f"/environments/{env['id']}/evaluation-images", headers=op,
                files={"image": ("i.png", png(size), "image/png"),
                       "labels": ("l.png", data, "image/png")}, data={"split": "val"}),
            "pretraining image": lambda data: http.post(
                f"/environments/{env['id']}/pretraining-images", headers=op,
                files={"image": ("i.png", data, "image/png"),
                       "labels": ("l.png", labels, "image/png")}, data={"split": "train"}),
            "pretraining labels": lambda data: http.post(
                f"/environments/{env['id']}/pretraining-images", headers=op,
                files={"image": ("i.png", png(size), "image/png"),
                       "labels": ("l.png", data, "image/png")}, data={"split": "val"}),
            "dense mask": lambda data: http.put(
                f"/labeling/tasks/{task['id']}/mask", content=data,
                headers={**annotator, "Content-Type": "image/png"}),
        }
        with Session(engine) as session:
            before = db_state(session)
        baseline = status_kib(service.pid, "VmRSS")
        Path(f"/proc/{service.pid}/clear_refs").write_text("5")  # reset the peak (VmHWM)
        failures = []
        for target, send in targets.items():
            for name, data in payloads.items():
                r = send(data)
                body = r.json()
                if not (400 <= r.status_code < 500 and set(body) == {"error", "detail"}):
                    failures.append((target, name, r.status_code, body))
        peak = status_kib(service.pid, "VmHWM")
        # No pretraining file was kept either: the area still has no dataset to pretrain on.
        queued = http.post(f"/environments/{env['id']}/pretraining-runs", headers=op,
                           json={"init": "dataset"})
        assert queued.status_code == 422, queued.text
        with Session(engine) as session:
            after = db_state(session)
        engine.dispose()
    print(f"hostile uploads: {sum(map(len, [payloads] * len(targets)))} requests, peak RSS "
          f"{peak - baseline:+d} KiB over the baseline {baseline} KiB")
    assert failures == []
    # The lease renewal of each refused mask rolled back with it: nothing changed at all.
    assert after == before
    assert peak - baseline <= RSS_SLACK_KIB, f"peak {peak} KiB vs baseline {baseline} KiB"
