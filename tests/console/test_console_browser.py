"""The operator's console in a real headless Chromium against a real uvicorn server and a
real worker: sign in, create an area in the form, watch a tiny two-mission campaign (flown
by the simulator over REST in a thread) update the map and the history chart, roll back to
the first model with the button and see the current version change and its map rebuild
run, queue and cancel a training, start a mission from the form; no page errors.

Screenshots go to the test's tmp dir, and to ``IPP_SCREENSHOT_DIR`` when it is set (the
README's docs/img/console.png is made this way)."""

from __future__ import annotations

import io
import math
import os
import re
import shutil
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from rich.console import Console
from sqlalchemy import select

from mission_sim.camera import Camera
from mission_sim.campaign import CampaignRow, run_campaign
from mission_sim.client import GroundStation
from mission_sim.evalset import upload_evaluation_set
from mission_sim.vehicle import MissionSpec
from mission_sim.world import generate_world
from service.core.models import Environment, Job, Mission, ModelActivation, ModelVersion
from service.jobs.worker import Worker
from tests.support.api import TINY_ENV, TINY_MISSION, meta, png
from tests.support.browser import chromium_page, needs_chromium
from tests.support.servers import LiveServer, live_server

pytestmark = [pytest.mark.browser, pytest.mark.slow]

RES, CAMERA_PX = 0.6, 48
ALTITUDE = CAMERA_PX * RES / (2 * math.tan(math.radians(45)))  # one image px = one cell
SPEC = MissionSpec(budget_s=60.0, altitude_m=ALTITUDE, camera_px=CAMERA_PX,
                   capture_spacing_m=10.0, step_px=24, human_alpha=40, seed=5)


@pytest.fixture
def server(tmp_path: Path) -> Iterator[LiveServer]:
    with live_server(tmp_path / "data") as live:
        yield live


class Background(threading.Thread):
    """Runs ``target`` and keeps its result or exception for the test to check."""

    def __init__(self, name: str, target: Any) -> None:
        super().__init__(name=name, daemon=True)
        self._target_fn = target
        self.result: Any = None
        self.error: BaseException | None = None

    def run(self) -> None:
        try:
            self.result = self._target_fn()
        except BaseException as exc:  # reported by the test
            self.error = exc


def _shoot(page: Any, tmp_path: Path, name: str) -> None:
    page.screenshot(path=str(tmp_path / name), full_page=True)
    target = os.environ.get("IPP_SCREENSHOT_DIR")
    if target:
        Path(target).mkdir(parents=True, exist_ok=True)
        shutil.copyfile(tmp_path / name, Path(target) / name)


@needs_chromium
def test_an_operator_watches_a_campaign_and_rolls_back(
    server: LiveServer, tmp_path: Path
) -> None:
    from playwright.sync_api import expect

    world = generate_world(size=192, seed=3, resolution_m=RES)
    operator = server.token("operator", name="console-operator")
    vehicle, annotator = server.token("vehicle"), server.token("annotator")
    worker = Worker(server.settings)
    worker_thread = Background("worker", worker.run)
    worker_thread.start()

    errors: list[str] = []
    campaign: Background | None = None
    try:
        with chromium_page(errors) as page:
            page.on("dialog", lambda dialog: dialog.accept())  # Roll back and Cancel ask
            page.goto(f"{server.base_url}/console/")

            # 1. sign in (a wrong token is refused and named), then create the area
            expect(page.locator("#login")).to_be_visible()
            page.fill("#token", "not-a-token")
            page.click("#signin")
            expect(page.locator("#login-error")).not_to_be_empty()
            page.fill("#token", operator)
            page.click("#signin")
            expect(page.locator("#app")).to_be_visible()
            page.fill("#area-name", "console-field")
            page.fill("#area-width", str(world.width_m))
            page.fill("#area-height", str(world.height_m))
            page.fill("#area-res", str(world.resolution_m))
            page.click("#area-create")
            expect(page.locator("#area-title")).to_contain_text("console-field")
            expect(page.locator("#history-chart")).to_have_attribute("data-rows", "0")
            with server.session() as session:
                env = session.scalar(
                    select(Environment).where(Environment.name == "console-field")
                )
                assert env is not None and (env.width_m, env.resolution_m) == (
                    world.width_m, world.resolution_m,
                )
                env_id = env.id
            semantics_img = page.locator('figure[data-layer="semantics"] img')
            expect(semantics_img).to_have_attribute("src", re.compile(r"^blob:"))
            blank = semantics_img.get_attribute("src")

            # 2. a tiny campaign of two missions, flown over REST beside the page
            with GroundStation(server.base_url, operator) as client:
                upload_evaluation_set(client, env_id, world,
                                      Camera(CAMERA_PX, 45.0), ALTITUDE, 2, 1, 0)

            def fly() -> list[CampaignRow]:
                return run_campaign(
                    base_url=server.base_url, operator_token=operator,
                    vehicle_token=vehicle, annotator_tokens=annotator, world=world,
                    mission_spec=SPEC, missions=2, env_id=env_id, poll_s=0.5,
                    label_timeout_s=240, training_timeout_s=400,
                    console=Console(file=io.StringIO()),
                )

            campaign = Background("campaign", fly)
            campaign.start()

            # the map fills in while the first mission flies (frames, path drawn)
            semantics = page.locator('figure[data-layer="semantics"]')
            expect(semantics).not_to_have_attribute("data-frames", "0", timeout=60_000)
            expect(page.locator("#missions tbody tr")).to_have_count(1)
            # the history chart gets a point per mission, the epoch chart a line
            expect(page.locator("#history-chart circle.miou")).to_have_count(
                1, timeout=240_000)
            expect(page.locator("#epoch-chart circle.epoch").first).to_be_visible()
            _shoot(page, tmp_path, "console-after-mission-1.png")
            expect(page.locator("#history-chart circle.miou")).to_have_count(
                2, timeout=240_000)
            # A mission's point says how long its model took after its last answer.
            expect(page.locator("#history-chart circle.miou title").last).to_contain_text(
                "s from its last answer to this model")
            campaign.join(timeout=240)
            assert not campaign.is_alive() and campaign.error is None, campaign.error
            assert [r.status for r in campaign.result] == ["done", "done"]
            assert semantics_img.get_attribute("src") != blank
            expect(page.locator('#missions tbody tr[data-status="done"]')).to_have_count(2)

            # 3. roll back to the first trained model with its button
            with server.session() as session:
                versions = session.scalars(
                    select(ModelVersion).where(ModelVersion.environment_id == env_id)
                    .order_by(ModelVersion.version)
                ).all()
                first, newest = versions[0], versions[-1]
            assert len(versions) == 2
            expect(page.locator("#versions tbody tr")).to_have_count(2)
            row = page.locator(f'#versions tr[data-version="{first.version}"]')
            expect(row.locator("button.activate")).to_have_text("Roll back")
            row.locator("button.activate").click()
            expect(row).to_have_attribute("data-current", "true")
            expect(page.locator("#area-info")).to_have_attribute(
                "data-model-version", str(first.version))
            expect(page.locator('#activations li[data-reason="rollback"]')).to_contain_text(
                f"v{first.version} rollback (was v{newest.version}) by console-operator")
            with server.session() as session:
                activation = session.scalars(
                    select(ModelActivation).where(ModelActivation.reason == "rollback")
                ).one()
                assert activation.model_version_id == first.id
                assert activation.previous_model_version_id == newest.id
                rebuild_id = activation.job_id
                assert rebuild_id is not None
            deadline_ms = 120_000
            page.wait_for_function(
                "async ([id, token]) => { const r = await fetch('/training-runs/' + id, "
                "{headers: {Authorization: 'Bearer ' + token}}); return r.status === 404; }",
                arg=[rebuild_id, operator], timeout=5_000,
            )  # a rebuild is no training run: the page's list never shows it
            _wait_job(server, rebuild_id, deadline_ms)
            page.reload()  # the token is kept for the tab: straight back to the area
            expect(page.locator("#app")).to_be_visible()
            expect(page.locator(f'#versions tr[data-version="{first.version}"]')
                   ).to_have_attribute("data-current", "true")
            for layer in ("semantics", "uncertainty", "coverage"):
                img = page.locator(f'figure[data-layer="{layer}"] img')
                expect(img).to_have_attribute("src", re.compile(r"^blob:"))
                page.wait_for_function("img => img.complete && img.naturalWidth > 0",
                                       arg=img.element_handle())
            # With the event stream, a fresh page replays it: the epoch line comes back
            # (without one, the page polls, and epochs are known only while a run runs).
            expect(page.locator("#live")).to_have_text(re.compile("^(live|polling)$"))
            if page.locator("#live").inner_text() == "live":
                expect(page.locator("#epoch-chart")).to_have_attribute(
                    "data-run-id", str(newest_run_id(server, env_id)))
                expect(page.locator("#epoch-chart circle.epoch")).not_to_have_count(0)
            _shoot(page, tmp_path, "console.png")

            # 4. queue a training and cancel it (the worker is stopped: it stays queued)
            worker.stop()
            worker_thread.join(timeout=60)
            page.click("#train-queue")
            queued = page.locator('#runs tbody tr[data-status="queued"]')
            expect(queued).to_have_count(1)
            queued.locator("button.cancel").click()
            expect(page.locator("#runs tbody tr").first).to_have_attribute(
                "data-status", "cancelled")

            # 5. start a mission from the form
            page.click("#mission-details summary")
            page.fill("#m-budget", "90")
            page.select_option("#m-planner", "coverage")
            page.select_option("#m-human", "random")
            page.fill("#m-alpha", "30")
            page.fill("#m-beta", "0.1")
            page.click("#mission-start")
            expect(page.locator('#missions tbody tr[data-status="flying"]')).to_have_count(1)
            expect(page.locator("#mission-error")).to_be_empty()
    finally:
        worker.stop()
        worker_thread.join(timeout=60)
        if campaign is not None:
            campaign.join(timeout=60)
    assert errors == []

    with server.session() as session:
        rebuild = session.get(Job, rebuild_id)
        assert rebuild is not None and rebuild.status == "succeeded", rebuild.error
        env = session.get(Environment, env_id)
        assert env is not None and env.current_model_id == first.id
        cancelled = session.scalars(select(Job).where(Job.status == "cancelled")).one()
        assert cancelled.kind == "train"
        flying = session.execute(
            select(Job.id).where(Job.status.in_(("queued", "running")))
        ).all()
        assert flying == []
    from service.core.models import Mission

    with server.session() as session:
        made = session.scalars(
            select(Mission).where(Mission.status == "flying")
        ).one()
        assert (made.budget_s, made.planner, made.human_strategy) == (90.0, "coverage", "random")
        assert (made.human_alpha, made.human_beta, made.pseudo_beta) == (30, 0.1, 0.1)


def newest_run_id(server: LiveServer, env_id: int) -> int:
    """The newest training run of the area."""
    with server.session() as session:
        run_id = session.scalar(
            select(Job.id).where(Job.environment_id == env_id, Job.kind == "train")
            .order_by(Job.id.desc())
        )
    assert run_id is not None
    return run_id


def _wait_job(server: LiveServer, job_id: int, timeout_ms: int) -> None:
    import time

    deadline = time.monotonic() + timeout_ms / 1000
    while time.monotonic() < deadline:
        with server.session() as session:
            job = session.get(Job, job_id)
            assert job is not None
            if job.status in ("succeeded", "failed", "cancelled"):
                assert job.status == "succeeded", job.error
                return
        time.sleep(0.3)
    raise AssertionError(f"job {job_id} did not finish in {timeout_ms} ms")


@needs_chromium
def test_signed_out_nothing_of_an_area_stays_and_other_roles_are_refused(
    server: LiveServer, tmp_path: Path
) -> None:
    """Before sign-in the app (areas list, create form) showed: `#app{display:flex}` beat
    `hidden`. After a sign-out the area's maps and missions stayed in the page. An annotator
    token signed in to an empty list."""
    from playwright.sync_api import expect

    operator = server.token("operator", name="console-operator")
    annotator = server.token("annotator", name="ann-1")
    errors: list[str] = []
    with chromium_page(errors) as page:
        page.goto(f"{server.base_url}/console/")
        expect(page.locator("#login")).to_be_visible()
        expect(page.locator("#app")).to_be_hidden()
        expect(page.locator("#area-form")).to_be_hidden()

        page.fill("#token", annotator)
        page.click("#signin")
        expect(page.locator("#login-error")).to_contain_text("needs an operator token")
        expect(page.locator("#login-error")).to_contain_text("annotator ann-1")
        expect(page.locator("#app")).to_be_hidden()

        page.fill("#token", operator)
        page.click("#signin")
        expect(page.locator("#app")).to_be_visible()
        page.fill("#area-name", "secret-field")
        page.fill("#area-width", "115.2")
        page.fill("#area-height", "115.2")
        page.fill("#area-res", "0.6")
        page.click("#area-create")
        expect(page.locator("#area-title")).to_contain_text("secret-field")
        _shoot(page, tmp_path, "console-signed-in.png")

        page.click("#signout")
        expect(page.locator("#login")).to_be_visible()
        expect(page.locator("#app")).to_be_hidden()
        assert "secret-field" not in page.content()
        _shoot(page, tmp_path, "console-signed-out.png")
    assert errors == []


@needs_chromium
def test_an_operator_completes_and_aborts_flying_missions_and_sees_why_they_ended(
    server: LiveServer, tmp_path: Path
) -> None:
    """A mission started in the console could be neither completed nor aborted there, so
    the area stayed blocked; and no mission said why it ended."""
    from playwright.sync_api import expect

    operator = server.token("operator", name="console-operator")
    op = {"Authorization": f"Bearer {operator}"}
    with httpx.Client(base_url=server.base_url, headers=op, timeout=60) as http:
        env = http.post("/environments", json=TINY_ENV).json()

    def flying_mission() -> int:
        with httpx.Client(base_url=server.base_url, headers=op, timeout=60) as http:
            made = http.post(f"/environments/{env['id']}/missions", json=TINY_MISSION).json()
            stored = http.post(f"/missions/{made['id']}/frames",
                               files={"image": ("f.png", png(), "image/png")},
                               data={"meta": meta(0)})
            assert stored.status_code == 201, stored.text
        return int(made["id"])

    first = flying_mission()
    errors: list[str] = []
    dialogs: list[str] = []
    answer = {"accept": False}

    def on_dialog(dialog: Any) -> None:
        dialogs.append(dialog.message)
        if answer["accept"]:
            dialog.accept()
        else:
            dialog.dismiss()

    with chromium_page(errors) as page:
        page.on("dialog", on_dialog)
        page.goto(f"{server.base_url}/console/")
        page.fill("#token", operator)
        page.click("#signin")
        row = page.locator(f'#missions tr[data-mission-id="{first}"]')
        expect(row).to_have_attribute("data-status", "flying")

        # Abort asks first: dismissed, nothing happens; accepted, the mission ends.
        row.locator("button.abort").click()
        assert "Abort mission 1" in dialogs[-1] and "without labelling" in dialogs[-1]
        expect(row).to_have_attribute("data-status", "flying")
        answer["accept"] = True
        row.locator("button.abort").click()
        expect(row).to_have_attribute("data-status", "aborted")
        expect(row.locator("td.ended")).to_have_text("aborted by operator 'console-operator'")
        expect(row.locator("button")).to_have_count(0)

        # The area is free: the next one flies, and Complete turns it into labelling.
        second = flying_mission()
        page.reload()
        row = page.locator(f'#missions tr[data-mission-id="{second}"]')
        expect(row).to_have_attribute("data-status", "flying")
        row.locator("button.complete").click()
        assert "Complete mission 2" in dialogs[-1]
        expect(row).not_to_have_attribute("data-status", "flying", timeout=30_000)
        expect(row.locator("td.ended")).to_have_text(
            "completed on request before the planner was done"
        )
        expect(page.locator("#status")).to_contain_text(f"(#{second}) is")
        _shoot(page, tmp_path, "console-missions-ended.png")
    assert errors == []
    with server.session() as session:
        statuses = dict(session.execute(select(Mission.id, Mission.status)).all())
    assert statuses[first] == "aborted" and statuses[second] in ("labelling", "training")


@needs_chromium
def test_stale_messages_go_when_what_they_said_is_over(server: LiveServer, tmp_path: Path) -> None:
    """"Mission 1 … is still flying" stayed red after the mission ended; the raw "Failed to
    fetch" stayed after the server was back; the sign-in card named a command that fails."""
    from playwright.sync_api import expect

    operator = server.token("operator", name="console-operator")
    op = {"Authorization": f"Bearer {operator}"}
    with httpx.Client(base_url=server.base_url, headers=op, timeout=60) as http:
        env = http.post("/environments", json=TINY_ENV).json()
        flying = http.post(f"/environments/{env['id']}/missions", json=TINY_MISSION).json()
    errors: list[str] = []
    with chromium_page(errors) as page:
        page.goto(f"{server.base_url}/console/")
        expect(page.locator("#login")).to_contain_text(
            "ipp token create --role operator --name NAME"
        )
        page.fill("#token", operator)
        page.click("#signin")
        expect(page.locator("#missions tbody tr")).to_have_count(1)

        # Starting a second mission while the first flies: refused, and said so...
        page.click("#mission-details summary")
        page.click("#mission-form button[type=submit]")
        expect(page.locator("#mission-error")).to_contain_text("still flying")
        # ...until the first one ends (here over REST, as a vehicle or script would).
        with httpx.Client(base_url=server.base_url, headers=op, timeout=60) as http:
            assert http.post(f"/missions/{flying['id']}/abort").status_code == 200
        expect(page.locator("#mission-error")).to_have_text("", timeout=15_000)

        # The server unreachable: a banner in words, not "Failed to fetch"; both go when
        # it answers again.
        page.route("**/training-runs", lambda route: route.abort("connectionrefused"))
        page.click("#train-queue")
        expect(page.locator("#unreachable")).to_be_visible()
        expect(page.locator("#train-error")).to_contain_text("server is unreachable")
        assert "Failed to fetch" not in page.locator("body").inner_text()
        _shoot(page, tmp_path, "console-unreachable.png")
        page.unroute("**/training-runs")
        page.click("#train-queue")
        expect(page.locator("#unreachable")).to_be_hidden()
        expect(page.locator("#status")).to_contain_text("queued")
    assert errors == []


@needs_chromium
def test_every_job_shows_with_its_progress_time_left_and_number(
    server: LiveServer, tmp_path: Path
) -> None:
    """While `ipp pretrain` ran, the Training card was empty; runs were numbered by job id,
    so they jumped 2 -> 4 -> 7 between the rebuilds."""
    from playwright.sync_api import expect

    from service.core import queue

    operator = server.token("operator", name="console-operator")
    with httpx.Client(base_url=server.base_url, timeout=60,
                      headers={"Authorization": f"Bearer {operator}"}) as http:
        env = http.post("/environments", json=TINY_ENV).json()
    with server.session() as session:
        rebuild = queue.enqueue(session, kind="rebuild_maps", environment_id=env["id"])
        rebuild.status = "succeeded"
        pretrain = queue.enqueue(session, kind="pretrain", environment_id=env["id"])
        pretrain.status = "running"
        pretrain.progress = {"stage": "pretraining", "step": 100, "max_steps": 450,
                             "elapsed_s": 50.0, "val_miou": 0.25}
        session.commit()
        rebuild_id, pretrain_id = rebuild.id, pretrain.id
    errors: list[str] = []
    with chromium_page(errors) as page:
        page.goto(f"{server.base_url}/console/")
        page.fill("#token", operator)
        page.click("#signin")
        row = page.locator(f'#runs tr[data-job-id="{pretrain_id}"]')
        expect(row).to_contain_text("pretraining 1")
        expect(row.locator("td.progress")).to_have_text("step 100 / 450")
        expect(row.locator("td.left")).to_have_text("3 min")  # 0.5 s a step, 350 to go: 175 s
        expect(row).to_contain_text("25.0 %")
        expect(row.locator("button.cancel")).to_have_count(1)
        expect(page.locator(f'#runs tr[data-job-id="{rebuild_id}"]')).to_contain_text(
            "map rebuild 1")
        page.click("#train-queue")  # job 3 of the area, its first training
        expect(page.locator("#status")).to_contain_text("Training 1 queued")
        expect(page.locator('#runs tr[data-kind="train"]')).to_contain_text("training 1")
        _shoot(page, tmp_path, "console-jobs.png")
        page.once("dialog", lambda dialog: dialog.accept())  # Cancel asks first
        row.locator("button.cancel").click()
        expect(page.locator("#status")).to_contain_text("pretraining 1: cancel requested")
    assert errors == []


def _stored_versions(server: LiveServer, env_id: int, mission_id: int | None) -> list[int]:
    """v0 pretrained (random init), v1 trained after the mission (val 50 %), v2 trained by
    hand with a lower val mIoU (30 %), current: the rows a pretraining and two trainings
    leave, with real checkpoints (the server loads the current one)."""
    from service.perception.registry import initial_model, save_checkpoint

    ids: list[int] = []
    with server.session() as session:
        for version, kind, mission, val in ((0, "pretrain", None, None),
                                             (1, "train", mission_id, 0.5),
                                             (2, "train", None, 0.3)):
            job = Job(kind=kind, environment_id=env_id, status="succeeded", mission_id=mission,
                      payload={"init": "random"} if kind == "pretrain" else {},
                      progress={}, result={})
            session.add(job)
            session.flush()
            path = server.settings.checkpoints_dir / f"env{env_id}-v{version}.ckpt"
            save_checkpoint(initial_model("tiny", 7, seed=version), path)
            row = ModelVersion(environment_id=env_id, version=version, job_id=job.id,
                               parent_id=ids[-1] if ids else None, checkpoint_path=str(path),
                               width="tiny", val_miou=val)
            session.add(row)
            session.flush()
            ids.append(row.id)
        env = session.get(Environment, env_id)
        assert env is not None
        env.current_model_id, env.pretrained_model_id = ids[-1], ids[0]
        session.commit()
    return ids


@needs_chromium
def test_versions_name_their_parent_and_rule_and_a_rollback_asks_first(
    server: LiveServer, tmp_path: Path
) -> None:
    """The parent column showed an id; Roll back and Cancel acted on one click; nothing said
    why v2 was promoted with a lower val mIoU than v1, nor that the next training replaces
    a rolled-back version."""
    from playwright.sync_api import expect

    from service.core import queue

    operator = server.token("operator", name="console-operator")
    op = {"Authorization": f"Bearer {operator}"}
    with httpx.Client(base_url=server.base_url, headers=op, timeout=60) as http:
        env = http.post("/environments", json=TINY_ENV).json()
        mission = http.post(f"/environments/{env['id']}/missions", json=TINY_MISSION).json()
        assert http.post(f"/missions/{mission['id']}/abort").status_code == 200
    ids = _stored_versions(server, env["id"], mission["id"])
    with server.session() as session:
        queued = queue.enqueue(session, kind="train", environment_id=env["id"])
        session.commit()
        queued_id = queued.id
    errors: list[str] = []
    dialogs: list[str] = []
    answer = {"accept": False}

    def on_dialog(dialog: Any) -> None:
        dialogs.append(dialog.message)
        dialog.accept() if answer["accept"] else dialog.dismiss()

    with chromium_page(errors) as page:
        page.on("dialog", on_dialog)
        page.goto(f"{server.base_url}/console/")
        page.fill("#token", operator)
        page.click("#signin")
        rows = page.locator("#versions tbody tr")
        expect(rows).to_have_count(3)
        expect(page.locator("#versions tbody td.parent")).to_have_text(["v1", "v0", "–"])
        v2, v1 = (page.locator(f'#versions tr[data-version="{n}"]') for n in (2, 1))
        expect(v2.locator("td.why")).to_contain_text("trained by hand on every label so far")
        expect(v2.locator("td.why")).to_contain_text("whatever its val mIoU")
        expect(v1.locator("td.why")).to_contain_text(
            f"trained after mission {mission['index']}")
        expect(page.locator('#versions tr[data-version="0"] td.why')).to_have_text(
            "random init: the area's starting model")
        expect(page.locator("#versions-note")).to_be_hidden()

        # Roll back asks first: dismissed, v2 stays; accepted, v1 is current and the page
        # says that the next training replaces it.
        v1.locator("button.activate").click()
        assert "Roll back to v1 (current: v2)?" in dialogs[-1]
        assert "the next training replaces it" in dialogs[-1]
        expect(v2).to_have_attribute("data-current", "true")
        answer["accept"] = True
        v1.locator("button.activate").click()
        expect(v1).to_have_attribute("data-current", "true")
        expect(page.locator("#versions-note")).to_have_text(
            "v1 is current, not the newest (v2): the next training (after the next mission, "
            "or Queue training) replaces it with v3, since every training's model is promoted.")
        _shoot(page, tmp_path, "console-versions-rolled-back.png")

        # Cancel asks first too.
        answer["accept"] = False
        queued_row = page.locator(f'#runs tr[data-job-id="{queued_id}"]')
        queued_row.locator("button.cancel").click()
        assert dialogs[-1] == f"Cancel training 3 (job {queued_id})? It never runs."
        expect(queued_row).to_have_attribute("data-status", "queued")
        answer["accept"] = True
        queued_row.locator("button.cancel").click()
        expect(queued_row).to_have_attribute("data-status", "cancelled")
    assert errors == []
    with server.session() as session:
        env_row = session.get(Environment, env["id"])
        assert env_row is not None and env_row.current_model_id == ids[1]


@needs_chromium
def test_empty_states_say_what_to_do_next(server: LiveServer, tmp_path: Path) -> None:
    """A new area showed blank tables and three black maps: each now says what to do next
    (no model: pretrain or upload one; no missions: start one), until there is something."""
    from playwright.sync_api import expect

    operator = server.token("operator", name="console-operator")
    op = {"Authorization": f"Bearer {operator}"}
    errors: list[str] = []
    with chromium_page(errors) as page:
        page.goto(f"{server.base_url}/console/")
        page.fill("#token", operator)
        page.click("#signin")
        expect(page.locator('#areas li[data-empty="no-areas"]')).to_contain_text(
            "No areas yet: create one below")
        page.fill("#area-name", "empty-field")
        page.click("#area-create")
        expect(page.locator("#area-title")).to_contain_text("empty-field")
        expect(page.locator('#areas li[data-empty]')).to_have_count(0)
        env_id = int(page.locator("#areas button.area").get_attribute("data-env-id") or 0)

        maps_empty = page.locator("#maps-empty")
        expect(maps_empty).to_have_attribute("data-empty", "no-model")
        expect(maps_empty).to_contain_text("No model yet: Pretrain or upload a model")
        expect(maps_empty).to_contain_text("No frames yet: Start a mission")
        expect(page.locator(".maps")).to_be_hidden()  # no black squares
        expect(page.locator("#area-info")).to_contain_text("Pretrain or upload a model")
        expect(page.locator('#versions tr[data-empty="no-model"]')).to_contain_text(
            f"No model yet: Pretrain or upload a model: `ipp pretrain --env {env_id}`")
        expect(page.locator('#runs tr[data-empty="no-jobs"]')).to_contain_text(
            "No jobs yet: Pretrain or upload a model first")
        missions_empty = page.locator('#missions tr[data-empty="no-missions"]')
        expect(missions_empty).to_contain_text("No missions yet: Start a mission")
        _shoot(page, tmp_path, "console-empty-area.png")

        # With a model, the maps' note is only about frames; its button opens the form.
        _stored_versions(server, env_id, mission_id=None)
        page.reload()
        expect(maps_empty).to_have_attribute("data-empty", "no-frames")
        expect(maps_empty).not_to_contain_text("No model yet")
        expect(page.locator('#versions tr[data-empty]')).to_have_count(0)
        expect(page.locator('#runs tr[data-empty]')).to_have_count(0)
        expect(page.locator("#mission-details")).not_to_have_attribute("open", "")
        missions_empty.locator("button.start-first").click()
        expect(page.locator("#mission-details")).to_have_attribute("open", "")
        expect(page.locator("#m-budget")).to_be_focused()
        page.click("#mission-start")
        expect(page.locator('#missions tbody tr[data-status="flying"]')).to_have_count(1)
        expect(page.locator("#missions tr[data-empty]")).to_have_count(0)
        expect(maps_empty).to_be_visible()  # a mission, but still no frame

        # The first frame: the maps show, the note goes.
        mission_id = page.locator("#missions tbody tr").get_attribute("data-mission-id")
        with httpx.Client(base_url=server.base_url, headers=op, timeout=60) as http:
            stored = http.post(f"/missions/{mission_id}/frames",
                               files={"image": ("f.png", png(), "image/png")},
                               data={"meta": meta(0)})
            assert stored.status_code == 201, stored.text
        expect(page.locator(".maps")).to_be_visible(timeout=15_000)
        expect(maps_empty).to_be_hidden()
    assert errors == []


@needs_chromium
def test_charts_say_their_units_epochs_from_1_the_baseline_interval_and_each_class(
    server: LiveServer, tmp_path: Path
) -> None:
    """The epoch chart had no y unit, counted epochs from 0 and drew only the epochs the page
    happened to see; the history had no baseline, no interval and no per-class IoU, and did
    not say its pixel counts are cumulative."""
    from playwright.sync_api import expect

    from service.core.events import record_job
    from service.core.models import Evaluation
    from tests.support.seed import new_mission

    operator = server.token("operator", name="console-operator")
    with httpx.Client(base_url=server.base_url, timeout=60,
                      headers={"Authorization": f"Bearer {operator}"}) as http:
        env = http.post("/environments", json=TINY_ENV).json()
    with server.session() as session:
        mission = new_mission(session, env["id"], index=1, status="done")
        mission_id = mission.id
        session.commit()
    ids = _stored_versions(server, env["id"], mission_id)
    with server.session() as session:
        pre, trained = (session.get(ModelVersion, i) for i in ids[:2])
        assert pre is not None and trained is not None
        for version, mission_of, miou, ci, human, per_class in (
            (pre, None, 0.324, (0.312, 0.336), 0, {"1": 0.5, "2": 0.25, "6": 0.0}),
            (trained, mission_id, 0.468, (0.456, 0.48), 4960, {"1": 0.7, "2": 0.4, "6": 0.05}),
        ):
            session.add(Evaluation(environment_id=env["id"], mission_id=mission_of,
                                   model_version_id=version.id, job_id=version.job_id,
                                   miou=miou, miou_ci_low=ci[0], miou_ci_high=ci[1],
                                   accuracy=0.6, per_class_iou=per_class, human_pixels=human,
                                   pseudo_pixels=2 * human, test_images=40))
        # The newest run (training 2, v2's) ran 3 epochs, all before the page was opened.
        newest = session.get(ModelVersion, ids[2])
        assert newest is not None
        run = session.get(Job, newest.job_id)
        assert run is not None
        run.result = {"epochs": 3, "best_val_miou": 0.5}
        for epoch, val in ((0, 0.2), (1, 0.45), (2, 0.5)):
            record_job(session, "job.epoch", run, epoch=epoch, epochs=9, val_miou=val)
        session.commit()
        run_id, run_number = run.id, 2
    errors: list[str] = []
    with chromium_page(errors) as page:
        page.goto(f"{server.base_url}/console/")
        page.fill("#token", operator)
        page.click("#signin")
        chart = page.locator("#epoch-chart")
        expect(chart).to_have_attribute("data-run-id", str(run_id))
        expect(chart.locator("circle.epoch")).to_have_count(3)  # the row's "3 epochs"
        expect(page.locator(f'#runs tr[data-job-id="{run_id}"] td.progress')).to_have_text(
            "3 epochs")
        expect(chart.locator("text.xtick")).to_have_text(["1", "3"])
        expect(chart).to_contain_text("val mIoU (%)")
        expect(chart).to_contain_text("50 %")
        expect(chart.locator("circle.epoch title").first).to_have_text(
            "epoch 1: val mIoU 20.0 %")
        expect(page.locator("#epoch-caption")).to_have_text(
            f"training {run_number} (succeeded): 3 of 3 epoch(s), best val mIoU 50.0 %")

        history = page.locator("#history-chart")
        expect(history).to_have_attribute("data-rows", "2")
        expect(history.locator("line.baseline")).to_have_count(1)
        expect(history.locator("text.baseline-label")).to_have_text("pretrained 32.4 %")
        expect(history.locator("path.ci")).to_have_count(2)
        expect(history.locator("circle.miou title").last).to_contain_text(
            "mIoU 46.8 % (95 % interval 45.6 % – 48.0 %), 4960 human px")
        expect(history).to_contain_text("46.8 %")
        expect(page.locator("figure.chart figcaption").last).to_contain_text(
            "pixel counts are cumulative")
        per_class = page.locator("#per-class")
        expect(per_class.locator("th")).to_have_text(
            ["mission", "model", "impervious surfaces", "building", "clutter", "mIoU"])
        expect(per_class.locator("tbody tr").nth(0).locator("td")).to_have_text(
            ["pretrained", "v0", "50.0 %", "25.0 %", "0.0 %", "32.4 %"])
        expect(per_class.locator("tbody tr").nth(1).locator("td")).to_have_text(
            ["1", "v1", "70.0 %", "40.0 %", "5.0 %", "46.8 %"])
        _shoot(page, tmp_path, "console-charts.png")
    assert errors == []
