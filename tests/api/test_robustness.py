"""Issue 11: the 500s found by fuzzing (ids out of range, degenerate areas and footprints),
bounds on one request's work (map bytes, α, the live-map cache), and PNG bombs refused from
their header before anything is inflated."""

from __future__ import annotations

import re
import struct
import time
import tracemalloc
from collections.abc import Callable
from typing import Any

import pytest
from fastapi.testclient import TestClient
from hypothesis import given, settings
from hypothesis import strategies as st
from sqlalchemy.orm import Session

from service.api.deps import MAX_ID
from service.core.errors import Unprocessable
from service.core.images import decode_label_png, decode_rgb_png, inspect_png, png_header
from service.maps.cache import LruBytes, map_bytes
from tests.support.api import TINY_ENV, TINY_MISSION, assert_error, db_state, meta, png
from tests.support.pngs import bomb, header_only_bomb, random_png

Headers = dict[str, str]


# --- ids out of the database's range: 404/422, never 500 -----------------------------------


def _id_routes(client: TestClient) -> list[tuple[str, str]]:
    schema = client.get("/openapi.json").json()
    return [
        (method.upper(), path)
        for path, item in schema["paths"].items()
        for method in item
        if re.search(r"\{\w+_id\}", path)
    ]


def test_every_route_with_an_id_says_it_in_its_schema(client: TestClient) -> None:
    """One constrained type at the edge: every id parameter has the same documented range."""
    schema = client.get("/openapi.json").json()
    seen = 0
    for item in schema["paths"].values():
        for op in item.values():
            for param in op.get("parameters", []):
                if param["name"].endswith("_id"):
                    seen += 1
                    body = param["schema"]
                    body = next((s for s in body.get("anyOf", [body]) if "maximum" in s), body)
                    assert body.get("maximum") == MAX_ID, (op["operationId"], param)
    assert seen >= 20


@pytest.mark.parametrize("big", [2**63, 2**64 + 1, MAX_ID + 1, 0, -1])
def test_ids_out_of_range_are_422_on_every_route(
    client: TestClient, operator: Headers, annotator: Headers, big: int
) -> None:
    routes = _id_routes(client)
    assert len(routes) >= 20
    for method, path in routes:
        url = re.sub(r"\{\w+_id\}", str(big), path).replace("{layer}", "semantics")
        for headers in (operator, annotator):
            r = client.request(method, url, headers=headers)
            assert r.status_code in (403, 404, 422), (method, url, r.status_code, r.text)
            assert set(r.json()) == {"error", "detail"}


@pytest.mark.parametrize(
    "url",
    [
        "/environments/{env}/maps/semantics.png?mission_id=9223372036854775808",
        "/labeling/progress?mission_id=9223372036854775808",
        "/missions/1/labels?format=png&frame_id=9223372036854775808",
    ],
)
def test_ids_out_of_range_in_a_query_are_422(
    client: TestClient, operator: Headers, env_id: int, url: str
) -> None:
    assert_error(client.get(url.format(env=env_id), headers=operator), 422, "9223372036854775808")


def test_an_answer_naming_a_huge_query_id_is_422(client: TestClient, annotator: Headers) -> None:
    r = client.post(
        "/labeling/tasks/1/answers", json=[{"query_id": 2**63, "class_id": 1}], headers=annotator
    )
    assert_error(r, 422, "query_id")


def test_a_frame_seq_beyond_the_column_is_422(
    client: TestClient, operator: Headers, env_id: int
) -> None:
    mission = client.post(f"/environments/{env_id}/missions", json=TINY_MISSION, headers=operator)
    r = client.post(
        f"/missions/{mission.json()['id']}/frames",
        headers=operator,
        files={"image": ("f.png", png(), "image/png")},
        data={"meta": meta(2**63)},
    )
    assert_error(r, 422, "seq")


# --- degenerate areas and footprints ---------------------------------------------------------


@pytest.mark.parametrize(
    ("spec", "needle"),
    [
        ({"width_m": 1e-310, "height_m": 1e-310, "resolution_m": 1e-310}, "resolution_m"),
        ({"width_m": 0.1, "height_m": 50.0, "resolution_m": 1.0}, "1 cell per side"),
        ({"width_m": 50.0, "height_m": 0.4, "resolution_m": 1.0}, "0x50"),
    ],
)
def test_degenerate_areas_are_refused(
    client: TestClient, operator: Headers, db_session: Session, spec: dict[str, float], needle: str
) -> None:
    before = db_state(db_session)
    assert_error(client.post("/environments", json={"name": "a", **spec}, headers=operator), 422,
                 needle)
    assert db_state(db_session) == before


def test_a_footprint_under_one_cell_is_refused(
    client: TestClient, operator: Headers, env_id: int, db_session: Session
) -> None:
    before = db_state(db_session)
    spec = {**TINY_MISSION, "altitude_m": 0.001}
    r = client.post(f"/environments/{env_id}/missions", json=spec, headers=operator)
    assert_error(r, 422, "altitude_m=0.001")
    assert db_state(db_session) == before


# --- bounded work ----------------------------------------------------------------------------


def test_map_bytes_count_the_classes_and_cannot_be_bypassed(
    client: TestClient, operator: Headers, settings: Any
) -> None:
    # 199 990 000 cells of 2 classes: under the old 1e8-cells cap per class count... refused.
    two = [{"id": 0, "name": "void", "color": [0, 0, 0]}, {"id": 1, "name": "x", "color": [1, 1, 1]}]
    spec = {"name": "huge", "width_m": 19_999.0, "height_m": 100.0, "resolution_m": 0.1,
            "classes": two}
    size = map_bytes(1000, 199_990, 2)
    assert size > settings.max_map_bytes
    assert_error(client.post("/environments", json=spec, headers=operator), 422, str(size),
                 "IPP_MAX_MAP_BYTES")
    # The same cells with 64 classes is refused by bytes where the cell count alone passes.
    many = [{"id": i, "name": f"c{i}", "color": [i, i, i]} for i in range(64)]
    rows = cols = int((settings.max_map_bytes / (4 * 64 + 8)) ** 0.5) + 2
    spec = {"name": "many", "width_m": cols * 1.0, "height_m": rows * 1.0, "resolution_m": 1.0,
            "classes": many}
    assert_error(client.post("/environments", json=spec, headers=operator), 422, "bytes")
    spec["classes"] = two
    assert client.post("/environments", json=spec, headers=operator).status_code == 201


@pytest.mark.parametrize("name", ["human_alpha", "pseudo_alpha"])
def test_alpha_is_bounded_by_the_image(
    client: TestClient, operator: Headers, env_id: int, name: str
) -> None:
    pixels = TINY_MISSION["camera_px"] ** 2
    spec = {**TINY_MISSION, name: pixels + 1}
    r = client.post(f"/environments/{env_id}/missions", json=spec, headers=operator)
    assert_error(r, 422, name, str(pixels))
    spec[name] = pixels
    assert client.post(f"/environments/{env_id}/missions", json=spec,
                       headers=operator).status_code == 201


def test_the_lru_cache_drops_the_least_recently_used_by_bytes() -> None:
    cache: LruBytes[str, int] = LruBytes(100, size=lambda v: v)
    cache["a"], cache["b"] = 40, 40
    assert cache.get("a") == 40  # a is now the most recently used
    cache["c"] = 40  # 120 > 100: b goes
    assert cache.keys() == ["a", "c"] and cache.bytes == 80
    cache["d"] = 500  # alone over the budget: kept (in use), everything else dropped
    assert cache.keys() == ["d"] and cache.bytes == 500
    assert cache.pop("d") == 500 and cache.bytes == 0 and len(cache) == 0


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.sampled_from("abcdef"), st.integers(1, 60),
                          st.booleans()), max_size=40))
def test_the_lru_cache_never_holds_more_than_its_budget(
    ops: list[tuple[str, int, bool]],
) -> None:
    cache: LruBytes[str, int] = LruBytes(100, size=lambda v: v)
    order: list[str] = []  # a model of the recency order
    for key, value, read in ops:
        if read:
            if cache.get(key) is not None:
                order.remove(key)
                order.append(key)
            continue
        cache[key] = value
        if key in order:
            order.remove(key)
        order.append(key)
        order = [k for k in order if k in cache]
        assert cache.bytes == sum(cache[k] for k in list(cache.keys()))
        assert cache.bytes <= 100 or len(cache) == 1
        assert cache.keys() == order


def test_the_runtime_caches_live_maps_by_bytes(settings: Any) -> None:
    from service.runtime import Runtime

    runtime = Runtime(settings=settings.model_copy(update={"map_cache_bytes": 1234}),
                      profile=None, sessions=None)  # type: ignore[arg-type]
    assert isinstance(runtime.areas, LruBytes) and runtime.areas.budget == 1234


# --- PNG bombs and broken PNGs ---------------------------------------------------------------


def _peak_bytes(fn: Callable[[], object]) -> tuple[int, float, BaseException | None]:
    tracemalloc.start()
    start = time.perf_counter()
    error: BaseException | None = None
    try:
        fn()
    except Unprocessable as exc:
        error = exc
    finally:
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
    return peak, time.perf_counter() - start, error


@pytest.mark.parametrize(
    "data",
    [header_only_bomb(20_000, 20_000), bomb(20_000, 20_000), bomb(12_000, 12_000, interlaced=True),
     bomb(4097, 4096)],
    ids=["zero-idat-20000", "bomb-20000", "interlaced-12000", "just-over"],
)
@pytest.mark.parametrize("check", ["inspect", "rgb", "label"])
def test_bombs_are_refused_from_the_header(data: bytes, check: str) -> None:
    fn = {
        "inspect": lambda: inspect_png(data, max_pixels=4096 * 4096),
        "rgb": lambda: decode_rgb_png(data, max_pixels=4096 * 4096),
        "label": lambda: decode_label_png(data, max_pixels=4096 * 4096),
    }[check]
    peak, _seconds, error = _peak_bytes(fn)
    assert error is not None and ("px" in str(error) or "bomb" in str(error)), error
    assert peak < 4 << 20, peak  # a few MiB: the file itself, never its pixels


def test_a_bomb_within_the_pixel_bound_is_inflated_in_bounded_pieces() -> None:
    data = bomb(4096, 4096)  # 50 MB of pixel data in a 50 kB file: allowed, streamed
    peak, _seconds, error = _peak_bytes(lambda: inspect_png(data, max_pixels=4096 * 4096))
    assert error is None
    assert peak < 8 << 20, peak


def test_inspect_reads_the_header_and_depth() -> None:
    assert png_header(random_png(40, 30), max_pixels=1200).width == 40
    info = inspect_png(random_png(33, 20, depth=16), max_pixels=10_000)
    assert (info.width, info.height, info.channels, info.bit_depth) == (33, 20, 3, 16)
    info = inspect_png(random_png(33, 21, channels=4), max_pixels=10_000)
    assert info.channels == 4
    info = inspect_png(bomb(29, 31, interlaced=True), max_pixels=10_000)
    assert info.interlaced and (info.width, info.height) == (29, 31)
    with pytest.raises(Unprocessable, match="1200"):
        png_header(random_png(40, 31), max_pixels=1200)


def test_inspect_refuses_pixel_data_of_the_wrong_size_or_filter() -> None:
    import struct
    import zlib

    from tests.support.pngs import chunk

    ihdr = chunk(b"IHDR", struct.pack(">IIBBBBB", 4, 4, 8, 2, 0, 0, 0))
    end = chunk(b"IEND", b"")
    sig = b"\x89PNG\r\n\x1a\n"
    short = sig + ihdr + chunk(b"IDAT", zlib.compress(bytes(13 * 3))) + end
    long = sig + ihdr + chunk(b"IDAT", zlib.compress(bytes(13 * 5))) + end
    bad_filter = sig + ihdr + chunk(b"IDAT", zlib.compress(b"\x07" + bytes(51))) + end
    cut = sig + ihdr + chunk(b"IDAT", zlib.compress(bytes(52))[:-6]) + end
    for data, needle in [(short, "needs 52"), (long, "more than the 52"),
                         (bad_filter, "row filter"), (cut, "52")]:
        with pytest.raises(Unprocessable, match=needle):
            inspect_png(data, max_pixels=100)


def _idat_stream(data: bytes) -> tuple[int, bytes]:
    """(offset of the one IDAT chunk's body, the body) of a PNG written by ``cv2``."""
    at = data.index(b"IDAT")
    (length,) = struct.unpack(">I", data[at - 4 : at])
    return at + 4, data[at + 4 : at + 4 + length]


@settings(max_examples=150, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 10**6), st.integers(1, 255)), min_size=0, max_size=4),
       st.integers(0, 10**6))
def test_inspect_agrees_with_zlib_on_damaged_pixel_data(
    flips: list[tuple[int, int]], cut: int
) -> None:
    """The frame store inflates with ISA-L; whatever a damaged DEFLATE stream does, it is
    refused with a 422 (never another exception) exactly when zlib cannot inflate it to the
    size the header promises."""
    import zlib

    from tests.support.pngs import chunk

    good = random_png(24, 17, seed=3)
    start, body = _idat_stream(good)
    damaged = bytearray(body)
    for where, xor in flips:
        damaged[where % len(damaged)] ^= xor
    stream = bytes(damaged[: len(damaged) - cut % 3])  # sometimes cut short as well
    ihdr_end = good.index(b"IDAT") - 4
    data = good[:ihdr_end] + chunk(b"IDAT", stream) + chunk(b"IEND", b"")
    expected = 17 * (1 + 24 * 3)
    try:
        inflater = zlib.decompressobj()
        raw = inflater.decompress(stream, expected + 1)
        zlib_ok = inflater.eof and len(raw) == expected and max(raw[:: 1 + 24 * 3]) <= 4
    except zlib.error:
        zlib_ok = False
    try:
        inspect_png(data, max_pixels=10_000)
        accepted = True
    except Unprocessable:
        accepted = False
    assert accepted == zlib_ok


def _accepts(data: bytes) -> bool:
    try:
        inspect_png(data, max_pixels=10_000)
    except Unprocessable:
        return False
    return True


@settings(max_examples=100, deadline=None)
@given(st.lists(st.integers(0, 10**6), max_size=12),
       st.lists(st.tuples(st.integers(0, 10**6), st.integers(1, 255)), max_size=2))
def test_inspect_judges_a_stream_the_same_however_it_is_cut_into_chunks(
    cuts: list[int], flips: list[tuple[int, int]]
) -> None:
    """Encoders split the one DEFLATE stream over many IDAT chunks (8 KiB each for libpng,
    some empty); the check inflates them joined, and its verdict on a stream, good or
    damaged, must not depend on where the chunks end."""
    import itertools

    from tests.support.pngs import chunk

    good = random_png(24, 17, seed=5)
    _start, body = _idat_stream(good)
    damaged = bytearray(body)
    for where, xor in flips:
        damaged[where % len(damaged)] ^= xor
    stream = bytes(damaged)
    head = good[: good.index(b"IDAT") - 4]
    bounds = sorted({0, len(stream), *(c % (len(stream) + 1) for c in cuts)})
    pieces = [stream[a:b] for a, b in itertools.pairwise(bounds)]
    if cuts:
        pieces.insert(cuts[0] % (len(pieces) + 1), b"")  # an empty IDAT is legal
    split = head + b"".join(chunk(b"IDAT", p) for p in pieces) + chunk(b"IEND", b"")
    whole = head + chunk(b"IDAT", stream) + chunk(b"IEND", b"")
    assert _accepts(split) == _accepts(whole)
    if not flips:
        assert _accepts(split)


# --- roles: evaluation images are the operator's; a mission is its vehicle's -----------------


def _post_frame(client: TestClient, headers: Headers, mission_id: int, seq: int) -> Any:
    return client.post(f"/missions/{mission_id}/frames", headers=headers,
                       files={"image": ("f.png", png(seed=seq), "image/png")},
                       data={"meta": meta(seq)})


def test_evaluation_images_are_operator_only(
    client: TestClient, operator: Headers, vehicle: Headers, env_id: int, db_session: Session
) -> None:
    files = {"image": ("i.png", png(), "image/png"),
             "labels": ("l.png", _labels(), "image/png")}
    before = db_state(db_session)
    r = client.post(f"/environments/{env_id}/evaluation-images", files=files,
                    data={"split": "val"}, headers=vehicle)
    assert_error(r, 403, "vehicle")
    assert db_state(db_session) == before
    r = client.post(f"/environments/{env_id}/evaluation-images", files=files,
                    data={"split": "val"}, headers=operator)
    assert r.status_code == 201, r.text


def _labels() -> bytes:
    import numpy as np

    from service.core.images import encode_png

    return encode_png(np.ones((48, 48), np.uint8), rgb=False)


def test_evaluation_labels_of_another_size_are_refused_from_the_header(
    client: TestClient, operator: Headers, env_id: int
) -> None:
    files = {"image": ("i.png", png(), "image/png"),
             "labels": ("l.png", bomb(20_000, 20_000, channels=1), "image/png")}
    r = client.post(f"/environments/{env_id}/evaluation-images", files=files,
                    data={"split": "test"}, headers=operator)
    assert_error(r, 422, "labels", "20000x20000")


def test_a_mission_is_flown_by_the_vehicle_that_created_it(
    client: TestClient, make_token: Callable[[str], str], operator: Headers, env_id: int,
    complete: Callable[..., Any],
) -> None:
    mine = {"Authorization": f"Bearer {make_token('vehicle')}"}
    other = {"Authorization": f"Bearer {make_token('vehicle')}"}
    mission = client.post(f"/environments/{env_id}/missions", json=TINY_MISSION, headers=mine)
    assert mission.status_code == 201, mission.text
    mid = mission.json()["id"]
    assert mission.json()["vehicle_id"] is not None
    assert_error(_post_frame(client, other, mid, 0), 403, f"Mission {mid}")
    assert_error(client.get(f"/missions/{mid}/next-waypoint", headers=other), 403)
    assert_error(client.post(f"/missions/{mid}/complete", headers=other), 403)
    assert client.get(f"/missions/{mid}", headers=mine).json()["status"] == "flying"
    assert _post_frame(client, mine, mid, 0).status_code == 201
    assert client.get(f"/missions/{mid}/next-waypoint", headers=mine).status_code == 200
    assert complete(mid, operator)["status"] in ("labelling", "training")  # the operator may


def test_an_operators_mission_is_bound_to_the_first_vehicle_that_flies_it(
    client: TestClient, make_token: Callable[[str], str], operator: Headers, env_id: int
) -> None:
    first = {"Authorization": f"Bearer {make_token('vehicle')}"}
    second = {"Authorization": f"Bearer {make_token('vehicle')}"}
    mission = client.post(f"/environments/{env_id}/missions", json=TINY_MISSION, headers=operator)
    mid = mission.json()["id"]
    assert mission.json()["vehicle_id"] is None
    assert _post_frame(client, first, mid, 0).status_code == 201
    bound = client.get(f"/missions/{mid}", headers=operator).json()["vehicle_id"]
    assert bound is not None
    assert_error(_post_frame(client, second, mid, 1), 403, str(bound))
    assert_error(client.post(f"/missions/{mid}/complete", headers=second), 403)
    assert _post_frame(client, operator, mid, 1).status_code == 201  # the operator may
    assert client.post(f"/missions/{mid}/complete", headers=first).status_code == 202


# --- pages ------------------------------------------------------------------------------


def _all_pages(client: TestClient, url: str, headers: Headers) -> tuple[list[Any], int]:
    items: list[Any] = []
    pages = 0
    next_url: str | None = url
    while next_url is not None:
        r = client.get(next_url, headers=headers)
        assert r.status_code == 200, r.text
        items.extend(r.json())
        pages += 1
        link = r.links.get("next")
        next_url = link["url"] if link else None
    return items, pages


def test_lists_come_in_pages_with_a_link_to_the_next(
    client: TestClient, operator: Headers
) -> None:
    ids = []
    for k in range(5):
        r = client.post("/environments", json={**TINY_ENV, "name": f"page-{k}"}, headers=operator)
        ids.append(r.json()["id"])
    first = client.get("/environments?limit=2", headers=operator)
    assert len(first.json()) == 2 and "rel=\"next\"" in first.headers["link"]
    items, pages = _all_pages(client, "/environments?limit=2", operator)
    assert [e["id"] for e in items if e["id"] in ids] == ids and pages == 3
    last = client.get("/environments?limit=2&offset=4", headers=operator)
    assert "link" not in last.headers
    for _run in range(3):
        r = client.post(f"/environments/{ids[0]}/training-runs", headers=operator)
        if r.status_code == 201:
            client.post(f"/training-runs/{r.json()['id']}/cancel", headers=operator)
    runs, _ = _all_pages(client, f"/environments/{ids[0]}/training-runs?limit=1", operator)
    everything = client.get(f"/environments/{ids[0]}/training-runs", headers=operator).json()
    assert runs == everything and len(runs) == 3
    assert client.get(f"/environments/{ids[0]}/history?limit=1", headers=operator).json() == []


@pytest.mark.parametrize(
    "url",
    ["/environments?limit=0", "/environments?limit=1001", "/environments?offset=-1",
     "/environments?limit=x", "/environments/1/training-runs?limit=100000",
     "/environments/1/history?offset=99999999999", "/labeling/tasks/lease?queries_limit=0"],
)
def test_page_parameters_out_of_range_are_422(
    client: TestClient, operator: Headers, annotator: Headers, url: str
) -> None:
    method = "POST" if "lease" in url else "GET"
    headers = annotator if "lease" in url else operator
    r = client.request(method, url, headers=headers)
    assert_error(r, 422, "limit" if "limit" in url else "offset")


def test_the_lease_pages_its_queries(
    client: TestClient, annotator: Headers, db_sessions: Any
) -> None:
    from tests.support.seed import seed_labelling_mission

    with db_sessions() as session:
        seed_labelling_mission(session, tasks=1, queries_per_task=25, size=16)
        session.commit()
    seen: list[int] = []
    for _ in range(3):
        task = client.post("/labeling/tasks/lease?queries_limit=10", headers=annotator).json()
        assert task["total"] == 25 and task["answered"] == len(seen)
        page_ids = [q["id"] for q in task["queries"]]
        assert len(page_ids) == min(10, 25 - len(seen)) and not set(page_ids) & set(seen)
        seen += page_ids
        r = client.post(f"/labeling/tasks/{task['id']}/answers", headers=annotator,
                        json=[{"query_id": q, "class_id": 1} for q in page_ids])
        assert r.status_code == 200, r.text
    assert len(seen) == 25 and r.json()["done"]
