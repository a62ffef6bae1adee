"""A small typed REST client for the ground station, the only way mission_sim talks to it.

    ServiceError          the service answered 4xx (or 5xx after the retries ran out);
                          carries the status and the service's ``{"error", "detail"}``
    TransportError        no usable answer at all after the retries (httpx's own)

Retry policy: a request that never reached the server (connection refused, connect timeout)
is retried for every call, since nothing happened on the other side. A request whose answer
was lost or was a 5xx is retried only where repeating it is harmless: GETs, PUTs, and frame
uploads (the service returns the stored frame for the same seq and bytes). Backoff is
exponential with jitter and bounded, so a vehicle rides out a restart of the service but
does not hang for ever.
"""

from __future__ import annotations

import json
import random
import time
from collections.abc import Mapping, Sequence
from types import TracebackType
from typing import Any, Literal

import httpx

from mission_sim.messages import FrameKind, JSONObject, LabelQuery, Lease, NextWaypoint, Pose

__all__ = [
    "FrameKind",
    "GroundStation",
    "JSONObject",
    "LabelQuery",
    "Lease",
    "NextWaypoint",
    "Pose",
    "ServiceError",
]

# Failures where the request provably never reached the server: safe to repeat anything.
_NOT_SENT = (httpx.ConnectError, httpx.ConnectTimeout, httpx.PoolTimeout)
# Failures where the server may have acted on the request: repeat only idempotent calls.
_MAYBE_SENT = (
    httpx.ReadError,
    httpx.WriteError,
    httpx.ReadTimeout,
    httpx.WriteTimeout,
    httpx.RemoteProtocolError,
)


class ServiceError(Exception):
    """The service refused a request; ``error`` and ``detail`` are its own words."""

    def __init__(
        self, status: int, error: str, detail: str, *, method: str = "", url: str = ""
    ) -> None:
        super().__init__(status, error, detail)
        self.status, self.error, self.detail = status, error, detail
        self.method, self.url = method, url

    def __str__(self) -> str:
        where = f" ({self.method} {self.url})" if self.method else ""
        return f"{self.status} {self.error}: {self.detail}{where}"


class GroundStation:
    """One bearer token's view of the service. Thread-safe for use by one thread at a time;
    give each annotator thread its own instance (its own token and connection pool)."""

    def __init__(
        self,
        base_url: str,
        token: str,
        timeout: float = 120.0,
        *,
        retries: int = 6,
        backoff_s: float = 0.25,
        max_backoff_s: float = 8.0,
        transport: httpx.BaseTransport | None = None,
    ) -> None:
        self.base_url = base_url.rstrip("/")
        self.retries, self.backoff_s, self.max_backoff_s = retries, backoff_s, max_backoff_s
        self.retried = 0  # how many repeats this client needed, for flight logs
        self._http = httpx.Client(
            base_url=self.base_url,
            timeout=timeout,
            transport=transport,
            headers={"Authorization": f"Bearer {token}", "Accept": "application/json"},
        )

    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> GroundStation:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    # ------------------------------------------------------------------ environments
    def create_environment(
        self, *, name: str, width_m: float, height_m: float, resolution_m: float
    ) -> JSONObject:
        body = {
            "name": name,
            "width_m": width_m,
            "height_m": height_m,
            "resolution_m": resolution_m,
        }
        return self._json("POST", "/environments", idempotent=False, json=body)

    def list_environments(self) -> list[JSONObject]:
        return self._json_list("GET", "/environments")

    def get_environment(self, env_id: int) -> JSONObject:
        return self._json("GET", f"/environments/{env_id}")

    def upload_evaluation_image(
        self, env_id: int, *, image_png: bytes, labels_png: bytes, split: Literal["test", "val"]
    ) -> JSONObject:
        return self._upload_pair(
            f"/environments/{env_id}/evaluation-images", image_png, labels_png, {"split": split}
        )

    def put_pretraining_classes(self, env_id: int, table: JSONObject) -> JSONObject:
        """The pretraining dataset's own class table (``classes.yaml``), before its images."""
        return self._json("PUT", f"/environments/{env_id}/pretraining-classes", json=table)

    def upload_pretraining_image(
        self,
        env_id: int,
        *,
        name: str,
        image_png: bytes,
        labels_png: bytes,
        split: Literal["train", "val"],
    ) -> JSONObject:
        return self._upload_pair(
            f"/environments/{env_id}/pretraining-images",
            image_png,
            labels_png,
            {"split": split, "name": name},
        )

    def _upload_pair(
        self, path: str, image_png: bytes, labels_png: bytes, form: dict[str, str]
    ) -> JSONObject:
        """An RGB PNG and its label PNG as one multipart upload (not retried: it creates)."""
        files = {
            "image": ("image.png", image_png, "image/png"),
            "labels": ("labels.png", labels_png, "image/png"),
        }
        return self._json("POST", path, idempotent=False, files=files, data=form)

    def queue_pretraining(
        self, env_id: int, init: Literal["dataset", "random"] = "dataset"
    ) -> JSONObject:
        return self._json(
            "POST",
            f"/environments/{env_id}/pretraining-runs",
            idempotent=False,
            json={"init": init},
        )

    def get_pretraining_run(self, run_id: int) -> JSONObject:
        return self._json("GET", f"/pretraining-runs/{run_id}")

    def map_png(self, env_id: int, layer: str, *, mission_id: int | None = None) -> bytes:
        """A picture of one map layer (as it stood after ``mission_id``), as PNG bytes."""
        params = {} if mission_id is None else {"mission_id": mission_id}
        return self._request(
            "GET", f"/environments/{env_id}/maps/{layer}.png", params=params
        ).content

    def history(self, env_id: int) -> list[JSONObject]:
        return self._json_list("GET", f"/environments/{env_id}/history")

    def annotators(self) -> list[JSONObject]:
        """Every annotator's quality figures (operator token): ``GET /labeling/annotators``."""
        return self._json_list("GET", "/labeling/annotators")

    def queue_training_run(self, env_id: int) -> JSONObject:
        """Re-train the area's model on every label so far (``POST .../training-runs``)."""
        return self._json("POST", f"/environments/{env_id}/training-runs", idempotent=False)

    def get_training_run(self, run_id: int) -> JSONObject:
        return self._json("GET", f"/training-runs/{run_id}")

    def list_training_runs(self, env_id: int) -> list[JSONObject]:
        return self._json_list("GET", f"/environments/{env_id}/training-runs")

    # ------------------------------------------------------------------ missions
    def create_mission(self, env_id: int, spec: Mapping[str, Any]) -> JSONObject:
        return self._json(
            "POST", f"/environments/{env_id}/missions", idempotent=False, json=dict(spec)
        )

    def get_mission(self, mission_id: int) -> JSONObject:
        return self._json("GET", f"/missions/{mission_id}")

    def upload_frame(
        self, mission_id: int, *, image_png: bytes, seq: int, kind: FrameKind, pose: Pose
    ) -> JSONObject:
        """Store one frame. Retried like an idempotent call: the service answers a repeat of
        the same seq and bytes with the stored frame (200) instead of storing it twice."""
        meta = json.dumps({"seq": seq, "kind": kind, "pose": pose.to_json()})
        return self._json(
            "POST",
            f"/missions/{mission_id}/frames",
            idempotent=True,
            files={"image": (f"{seq:06d}.png", image_png, "image/png")},
            data={"meta": meta},
        )

    def next_waypoint(self, mission_id: int, *, max_wait_s: float = 900.0) -> NextWaypoint:
        """The next waypoint. The service hands out the same waypoint until its frame arrives,
        so a repeat after a lost answer is not charged twice; while the mission's frames are
        still being fused it answers 202 with ``retry_after_s``, and this asks again then
        (for up to ``max_wait_s``)."""
        deadline = time.monotonic() + max_wait_s
        path = f"/missions/{mission_id}/next-waypoint"
        while True:
            response = self._request("GET", path)
            if response.status_code != 202:
                return NextWaypoint.from_json(_object(response))
            body = _object(response)
            retry = float(body.get("retry_after_s", 1.0))
            if time.monotonic() + retry > deadline:
                raise ServiceError(
                    202,
                    "FusionPending",
                    f"frames still not fused after {max_wait_s} s: {body.get('detail')}",
                    method="GET",
                    url=path,
                )
            time.sleep(retry)

    def complete_mission(
        self, mission_id: int, *, wait: bool = True, max_wait_s: float = 3600.0
    ) -> JSONObject:
        """End the flight. The service answers 202 at once (asking again while it completes
        answers the same job, so a retry is safe) and a job makes the labelling tasks; with
        ``wait`` this returns the mission once that job is done ('labelling', or already
        'training' where no query was asked), and raises ServiceError where it failed (the
        mission is 'flying' again, its error saying why)."""
        path = f"/missions/{mission_id}/complete"
        mission = self._json("POST", path, idempotent=True)
        deadline, pause = time.monotonic() + max_wait_s, 0.1
        while wait and mission["status"] == "completing":
            if time.monotonic() + pause > deadline:
                raise ServiceError(
                    202,
                    "CompletionPending",
                    f"mission {mission_id} still completing after {max_wait_s} s "
                    f"(job {mission.get('completion_job_id')})",
                    method="POST",
                    url=path,
                )
            time.sleep(pause)
            pause = min(2.0, pause * 1.5)
            mission = self.get_mission(mission_id)
        if wait and mission["status"] == "flying":
            raise ServiceError(
                409,
                "CompletionFailed",
                f"mission {mission_id} could not be completed: {mission.get('error')}",
                method="POST",
                url=path,
            )
        return mission

    def abort_mission(self, mission_id: int) -> JSONObject:
        """End a flying mission without labelling or training it."""
        return self._json("POST", f"/missions/{mission_id}/abort", idempotent=False)

    def get_frame(self, frame_id: int) -> JSONObject:
        return self._json("GET", f"/frames/{frame_id}")

    # ------------------------------------------------------------------ labelling
    def lease_task(self) -> Lease | None:
        """Lease the next open task (or the one this token holds, renewed); None when
        nothing is open (204)."""
        response = self._request("POST", "/labeling/tasks/lease", idempotent=False)
        if response.status_code == 204 or not response.content:
            return None
        return Lease.from_json(_object(response))

    def answer(self, task_id: int, answers: Sequence[tuple[int, int | None]]) -> JSONObject:
        """Answer queries: (query id, class id or None for unsure). Repeating an answer only
        records it again, so a lost response is retried."""
        body = [{"query_id": q, "class_id": c} for q, c in answers]
        response = self._request(
            "POST", f"/labeling/tasks/{task_id}/answers", idempotent=True, json=body
        )
        return _object(response) if response.content else {}

    def put_mask(self, task_id: int, mask_png: bytes) -> JSONObject:
        response = self._request(
            "PUT",
            f"/labeling/tasks/{task_id}/mask",
            idempotent=True,
            content=mask_png,
            headers={"Content-Type": "image/png"},
        )
        return _object(response) if response.content else {}

    def release(self, task_id: int) -> None:
        self._request("POST", f"/labeling/tasks/{task_id}/release", idempotent=True)

    # ------------------------------------------------------------------ plumbing
    def _json(
        self, method: str, path: str, *, idempotent: bool | None = None, **kwargs: Any
    ) -> JSONObject:
        return _object(self._request(method, path, idempotent=idempotent, **kwargs))

    def _json_list(self, method: str, path: str, **kwargs: Any) -> list[JSONObject]:
        """Every item of a paged list: the pages are followed by their `Link: rel="next"`."""
        items: list[JSONObject] = []
        next_path: str | None = path
        while next_path is not None:
            response = self._request(method, next_path, **kwargs)
            data = response.json()
            if not isinstance(data, list):
                raise ServiceError(
                    0,
                    "UnexpectedResponse",
                    f"expected a JSON list, got {data!r:.200}",
                    method=method,
                    url=next_path,
                )
            items.extend(data)
            following = response.links.get("next")
            next_path = following["url"] if following else None
        return items

    def _request(
        self, method: str, path: str, *, idempotent: bool | None = None, **kwargs: Any
    ) -> httpx.Response:
        if idempotent is None:
            idempotent = method in ("GET", "HEAD", "PUT", "DELETE")
        attempt = 0
        while True:
            try:
                response = self._http.request(method, path, **kwargs)
            except _NOT_SENT:
                if attempt >= self.retries:
                    raise
            except _MAYBE_SENT:
                if not idempotent or attempt >= self.retries:
                    raise
            else:
                if response.status_code < 500:
                    if response.status_code >= 400:
                        raise _service_error(response)
                    return response
                if not idempotent or attempt >= self.retries:
                    raise _service_error(response)
            attempt += 1
            self.retried += 1
            time.sleep(self._delay(attempt))

    def _delay(self, attempt: int) -> float:
        # Full jitter keeps several vehicles/annotators from retrying in lock step.
        cap = min(self.max_backoff_s, self.backoff_s * 2 ** (attempt - 1))
        return random.uniform(cap / 2, cap)


def _object(response: httpx.Response) -> JSONObject:
    data = response.json()
    if not isinstance(data, dict):
        raise ServiceError(
            response.status_code,
            "UnexpectedResponse",
            f"expected a JSON object, got {data!r:.200}",
            method=response.request.method,
            url=str(response.request.url),
        )
    return data


def _service_error(response: httpx.Response) -> ServiceError:
    error, detail = "HTTPError", response.text[:500]
    try:
        body = response.json()
    except ValueError:
        body = None
    if isinstance(body, dict):
        error = str(body.get("error", error))
        detail = str(body.get("detail", detail))
    return ServiceError(
        response.status_code,
        error,
        detail,
        method=response.request.method,
        url=str(response.request.url),
    )
