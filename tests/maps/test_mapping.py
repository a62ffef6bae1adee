"""Tests for service.maps.semantic_map (semantic map) and service.maps.render (colour helpers)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from service.maps.cache import map_bytes
from service.maps.render import (
    colorize_coverage,
    colorize_semantics,
    colorize_uncertainty,
    draw_paths,
)
from service.maps.semantic_map import (
    EVIDENCE_SCALE,
    SemanticMap,
    Window,
    centred_window,
    footprint_center_xy,
    footprint_window,
    pose_cell,
)

K = 3
# One fixed-point unit (rounding) per fusion, plus float32 slack.
TOL = 1.0 / EVIDENCE_SCALE
FLOOR = (-(2**31) + 2**21) / EVIDENCE_SCALE  # int32 evidence: the floor, 32 736 nat behind


def logit(p: np.ndarray) -> np.ndarray:
    return np.log(p / (1 - p))


def uniform_probs(k: int, h: int, w: int, values: list[float]) -> np.ndarray:
    return np.broadcast_to(np.asarray(values, np.float32)[:, None, None], (k, h, w)).copy()


def test_footprint_window_matches_conventions() -> None:
    # 30 m altitude, 45 deg half FoV, 0.15 m cells: a 60 m = 400-cell square.
    w = footprint_window(x=30.0, y=45.0, z=30.0, half_fov_deg=45.0, resolution_m=0.15)
    assert w == Window(row0=100, col0=0, rows=400, cols=400)
    assert w.inside((6000, 6000))
    assert not Window(-1, 0, 10, 10).inside((100, 100))
    assert not Window(95, 0, 10, 10).inside((100, 100))
    assert Window(90, 90, 10, 10).inside((100, 100))


@given(
    row=st.integers(-50, 500),
    col=st.integers(-50, 500),
    side=st.integers(1, 401),
    res=st.sampled_from([0.05, 0.15, 0.2, 1.0]),
)
def test_footprint_center_xy_round_trips(row: int, col: int, side: int, res: float) -> None:
    x, y = footprint_center_xy(row, col, side, res)
    # Pick the altitude whose footprint is exactly `side` cells at 45 deg half FoV.
    z = side * res / 2.0
    assert footprint_window(x, y, z, 45.0, res) == centred_window(row, col, side)


def test_log_odds_two_fusions_by_hand() -> None:
    m = SemanticMap(4, 5, K)
    l0 = math.log(1 / (K - 1))
    assert m.prior_log_odds == l0
    # Log-odds are kept relative to the cell's leader: all classes tie (0) at the prior.
    assert np.all(m.log_odds(Window(0, 0, 4, 5)) == 0)
    win = Window(1, 1, 2, 3)
    # First measurement: no clipping needed.
    p1 = [0.6, 0.3, 0.1]
    m.fuse(win, uniform_probs(K, 2, 3, p1), np.full((2, 3), 0.5, np.float32), training=False)
    # Second: 0.995 and 0.0 get clipped to 0.99 / 0.01 and then renormalised.
    p2 = [0.995, 0.0, 0.005]
    m.fuse(win, uniform_probs(K, 2, 3, p2), np.full((2, 3), 0.1, np.float32), training=True)
    c2 = np.array([0.99, 0.01, 0.01])
    c2 /= c2.sum()
    absolute = l0 + (logit(np.array(p1)) - l0) + (logit(c2) - l0)
    expected = absolute - absolute.max()
    got = m.log_odds(win)
    for k in range(K):
        np.testing.assert_allclose(got[k], expected[k], atol=2 * TOL)
    # Cells outside the window keep the prior exactly.
    full = m.log_odds(Window(0, 0, 4, 5))
    outside = np.ones((4, 5), bool)
    outside[1:3, 1:4] = False
    assert np.all(full[:, outside] == 0)
    # Running mean of the uncertainty, hit and training counts.
    np.testing.assert_allclose(m.uncertainty[1:3, 1:4], 0.3, rtol=1e-6)
    assert np.all(m.hits[1:3, 1:4] == 2) and m.hits.sum() == 12
    assert np.all(m.train_hits[1:3, 1:4] == 1) and m.train_hits.sum() == 6
    assert np.array_equal(m.observed, m.hits > 0)
    # probabilities: normalised exp of the log-odds (odds ratios between classes kept).
    p = m.probabilities(win)
    odds = np.exp(absolute)
    np.testing.assert_allclose(p[:, 0, 0], odds / odds.sum(), rtol=1e-3)
    np.testing.assert_allclose(m.probabilities(Window(0, 0, 1, 1))[:, 0, 0], 1 / K, rtol=1e-6)


@settings(max_examples=30, deadline=None)
@given(
    values=st.lists(st.floats(0.0, 1.0, width=32), min_size=1, max_size=8),
    train=st.lists(st.booleans(), min_size=8, max_size=8),
)
def test_running_mean_and_training_counts(values: list[float], train: list[bool]) -> None:
    m = SemanticMap(3, 3, K)
    probs = uniform_probs(K, 3, 3, [0.2, 0.5, 0.3])
    for v, t in zip(values, train, strict=False):
        m.fuse(Window(0, 0, 3, 3), probs, np.full((3, 3), v, np.float32), training=t)
    np.testing.assert_allclose(m.uncertainty, np.mean(values), rtol=1e-5, atol=1e-6)
    assert np.all(m.hits == len(values))
    assert np.all(m.train_hits == sum(train[: len(values)]))


def test_a_confident_cell_changes_its_mind_only_when_the_evidence_says_so() -> None:
    # 20 views of class 0 at the clip limit, then views of class 1 at the clip limit: the
    # exact log-odds give class 0 until the contrary views outnumber the first ones.
    m = SemanticMap(2, 2, K)
    probs = uniform_probs(K, 2, 2, [1.0, 0.0, 0.0])
    for _ in range(20):
        m.fuse(Window(0, 0, 2, 2), probs, np.zeros((2, 2), np.float32), training=False)
    c = np.array([0.99, 0.01, 0.01]) / 1.01
    per_view = logit(c[:1]) - logit(c[1:2])
    lo = m.log_odds(Window(0, 0, 2, 2))
    assert np.all(lo[0] == 0)
    np.testing.assert_allclose(lo[1:], -20 * per_view[0], atol=20 * TOL)
    flip = uniform_probs(K, 2, 2, [0.0, 1.0, 0.0])
    for _ in range(19):
        m.fuse(Window(0, 0, 2, 2), flip, np.zeros((2, 2), np.float32), training=False)
    assert np.all(m.argmax() == 0)
    for _ in range(2):
        m.fuse(Window(0, 0, 2, 2), flip, np.zeros((2, 2), np.float32), training=False)
    assert np.all(m.argmax() == 1)


def test_evidence_is_held_at_the_floor_far_below_the_leader() -> None:
    # Only a class 32 736 nat behind stops falling (thousands of maximally confident views).
    m = SemanticMap(1, 1, 2, preallocate=False)
    m.evidence[1, 0, 0] = int(FLOOR * EVIDENCE_SCALE) + 5
    m.hits[0, 0] = 1
    m.fuse(Window(0, 0, 1, 1), uniform_probs(2, 1, 1, [1.0, 0.0]), np.zeros((1, 1), np.float32),
           training=False)
    assert m.evidence[0, 0, 0] == 0
    assert m.log_odds(Window(0, 0, 1, 1))[1, 0, 0] == np.float32(FLOOR)


def test_fuse_touches_only_its_window_and_clips_at_the_border() -> None:
    rng = np.random.default_rng(0)
    m = SemanticMap(20, 30, K)
    m.fuse(
        Window(5, 5, 5, 5),
        rng.dirichlet(np.ones(K), (5, 5)).transpose(2, 0, 1).astype(np.float32),
        np.ones((5, 5), np.float32),
        training=True,
    )
    before = m.copy()
    # A window hanging over the bottom-right corner: only the in-map part changes.
    win = Window(15, 25, 10, 10)
    probs = rng.dirichlet(np.ones(K), (10, 10)).transpose(2, 0, 1).astype(np.float32)
    m.fuse(win, probs, np.ones((10, 10), np.float32), training=False)
    changed = np.any(m.evidence != before.evidence, axis=0) | (m.hits != before.hits)
    assert changed[15:, 25:].all()
    changed[15:, 25:] = False
    assert not changed.any()
    assert np.array_equal(m.evidence[:, 5:10, 5:10], before.evidence[:, 5:10, 5:10])
    # Entirely outside: a no-op.
    m.fuse(Window(40, 40, 5, 5), probs[:, :5, :5], np.ones((5, 5), np.float32), training=True)
    assert m.train_hits.sum() == 25


@pytest.mark.parametrize("image_px", [4, 40])
def test_fuse_resizes_to_the_window(image_px: int) -> None:
    # A 20-cell window fused from a smaller (enlarged) or larger (area-averaged) image.
    m = SemanticMap(30, 30, K)
    probs = np.zeros((K, image_px, image_px), np.float32)
    probs[2] = 1.0
    probs[2, :, : image_px // 2] = 0.0
    probs[1, :, : image_px // 2] = 1.0
    unc = np.full((image_px, image_px), 0.25, np.float32)
    m.fuse(Window(5, 5, 20, 20), probs, unc, training=False)
    labels = m.argmax()
    assert np.all(labels[5:25, 5:12] == 1) and np.all(labels[5:25, 18:25] == 2)
    np.testing.assert_allclose(m.uncertainty[5:25, 5:25], 0.25, rtol=1e-6)
    assert m.hits.sum() == 400


def test_render_argmax_in_window_and_void_where_unobserved() -> None:
    m = SemanticMap(10, 10, K)
    probs = uniform_probs(K, 4, 4, [0.1, 0.2, 0.7])
    m.fuse(Window(0, 0, 4, 4), probs, np.full((4, 4), 0.3, np.float32), training=False)
    labels, unc, seen = m.render(Window(2, 2, 4, 4), out_px=8)
    assert labels.shape == unc.shape == seen.shape == (8, 8)
    assert labels.dtype == np.uint8 and unc.dtype == np.float32 and seen.dtype == np.bool_
    # Window cells (2..3) x (2..3) are observed -> the top-left 4x4 image pixels.
    assert np.all(labels[:4, :4] == 2) and np.all(seen[:4, :4])
    np.testing.assert_allclose(unc[:4, :4], 0.3, rtol=1e-6)
    rest = np.ones((8, 8), bool)
    rest[:4, :4] = False
    assert np.all(labels[rest] == 0) and not seen[rest].any() and np.all(unc[rest] == 0)
    # A window partly outside the map renders void there.
    labels, _, seen = m.render(Window(-2, -2, 4, 4), out_px=4)
    assert np.all(labels[2:, 2:] == 2) and labels[:2].sum() == 0 and not seen[:2].any()


def test_real_classes_only_never_picks_void() -> None:
    m = SemanticMap(2, 2, K)
    m.fuse(
        Window(0, 0, 2, 2),
        uniform_probs(K, 2, 2, [0.8, 0.05, 0.15]),
        np.zeros((2, 2), np.float32),
        training=False,
    )
    assert np.all(m.argmax() == 0)
    assert np.all(m.argmax(real_classes_only=True) == 2)
    assert np.all(m.render(Window(0, 0, 2, 2), 2, real_classes_only=True)[0] == 2)


def test_snapshot_round_trip_and_copy() -> None:
    rng = np.random.default_rng(1)
    m = SemanticMap(12, 9, K)
    for i in range(4):
        probs = rng.dirichlet(np.ones(K), (6, 6)).transpose(2, 0, 1).astype(np.float32)
        m.fuse(Window(i, i, 6, 6), probs, rng.random((6, 6), np.float32), training=i % 2 == 0)
    back = SemanticMap.from_npz_bytes(m.to_npz_bytes())
    assert (back.height, back.width, back.num_classes) == (12, 9, K)
    for name in ("evidence", "uncertainty", "hits", "train_hits"):
        assert np.array_equal(getattr(back, name), getattr(m, name)), name
        assert getattr(back, name).dtype == getattr(m, name).dtype
    assert back.prior_log_odds == m.prior_log_odds
    c = m.copy()
    c.fuse(
        Window(0, 0, 2, 2),
        np.full((K, 2, 2), 1 / K, np.float32),
        np.ones((2, 2), np.float32),
        training=False,
    )
    assert c.hits.sum() == m.hits.sum() + 4  # the copy is independent
    with pytest.raises(ValueError):
        SemanticMap.from_npz_bytes(b"not a snapshot")


def test_memory_of_a_potsdam_map_is_within_one_and_a_quarter_gib() -> None:
    # Without preallocation the pages stay lazily zeroed: quick, and (almost) no memory touched.
    m = SemanticMap(6000, 6000, 7, preallocate=False)
    assert m.nbytes <= 1.25 * 1024**3
    assert m.nbytes == 6000 * 6000 * (7 * 4 + 4 + 2 + 2) == map_bytes(6000, 6000, 7)


def test_fuse_rejects_mismatched_shapes() -> None:
    m = SemanticMap(5, 5, K)
    with pytest.raises(ValueError):
        m.fuse(
            Window(0, 0, 2, 2),
            np.ones((K + 1, 2, 2), np.float32),
            np.ones((2, 2), np.float32),
            training=False,
        )
    with pytest.raises(ValueError):
        m.fuse(
            Window(0, 0, 2, 2),
            np.ones((K, 2, 2), np.float32),
            np.ones((3, 2), np.float32),
            training=False,
        )


def test_colour_helpers() -> None:
    labels = np.array([[0, 1], [2, 9]], np.uint8)
    rgb = colorize_semantics(labels, {0: (0, 0, 0), 1: (255, 255, 255), 2: (0, 0, 255)})
    assert rgb.shape == (2, 2, 3) and rgb.dtype == np.uint8
    assert tuple(rgb[0, 1]) == (255, 255, 255) and tuple(rgb[1, 0]) == (0, 0, 255)
    assert tuple(rgb[1, 1]) == (0, 0, 0)
    unc = np.array([[0.0, 0.5], [1.0, 3.0]], np.float32)
    seen = np.array([[True, True], [True, False]])
    u = colorize_uncertainty(unc, seen, vmax=math.log(7))
    assert u.shape == (2, 2, 3) and tuple(u[1, 1]) == (128, 128, 128)
    assert not np.array_equal(u[0, 0], u[1, 0])  # low vs high uncertainty differ
    cov = colorize_coverage(np.array([[0, 1], [5, 50]], np.uint16))
    assert tuple(cov[0, 0]) == (128, 128, 128) and cov.dtype == np.uint8
    canvas = np.zeros((50, 50, 3), np.uint8)
    drawn = draw_paths(canvas, [[(5, 5), (5, 40), (40, 40)]], [(255, 0, 0)])
    assert canvas.sum() == 0  # input untouched
    assert tuple(drawn[5, 20]) == (255, 0, 0) and tuple(drawn[20, 40]) == (255, 0, 0)
    assert drawn[30, 10].sum() == 0


# -- regression: two confident classes never tie, and one-cell windows ----------------------
# (exact fusion against a float64 reference: tests/maps/test_exact_fusion.py)


@pytest.mark.parametrize("views", [20, 10_000])
def test_two_confident_classes_never_tie_at_a_cap(views: int) -> None:
    # The reproduction: class 3 at 0.6 and class 2 at 0.35 both gain evidence on every
    # view; class 3 gains more and must stay the argmax however often the cell is seen.
    m = SemanticMap(2, 2, 7, preallocate=False)
    p = np.full((7, 2, 2), 0.01, np.float32)
    p[3], p[2] = 0.6, 0.35
    for _ in range(views):
        m.fuse(Window(0, 0, 2, 2), p, np.zeros((2, 2), np.float32), training=False)
    assert np.all(m.argmax(real_classes_only=True) == 3)
    assert np.all(m.argmax() == 3)
    probs = m.probabilities(Window(0, 0, 2, 2))
    assert np.all(probs[3] > probs[2]) and np.all(probs[2] >= probs[1])


@settings(max_examples=80, deadline=None)
@given(
    rows=st.integers(1, 12),
    cols=st.integers(1, 12),
    image=st.tuples(st.integers(1, 16), st.integers(1, 16)),
    row0=st.integers(-3, 8),
    col0=st.integers(-3, 8),
    u=st.floats(0.0, 2.0, width=32),
    label=st.integers(1, K - 1),
    training=st.booleans(),
)
def test_every_window_size_fuses(
    rows: int,
    cols: int,
    image: tuple[int, int],
    row0: int,
    col0: int,
    u: float,
    label: int,
    training: bool,
) -> None:
    # Windows from 1 x 1 cell up, fused from images of any size, partly outside the map or not.
    m = SemanticMap(8, 8, K, preallocate=False)
    h, w = image
    probs = np.full((K, h, w), 0.1, np.float32)
    probs[label] = 0.8
    for _ in range(2):
        m.fuse(
            Window(row0, col0, rows, cols), probs, np.full((h, w), u, np.float32), training=training
        )
    inside = np.zeros((8, 8), bool)
    inside[max(row0, 0) : max(row0 + rows, 0), max(col0, 0) : max(col0 + cols, 0)] = True
    assert np.all(m.hits[inside] == 2) and np.all(m.hits[~inside] == 0)
    assert (
        np.all(m.train_hits[inside] == (2 if training else 0)) and m.train_hits[~inside].sum() == 0
    )
    assert np.all(np.isfinite(m.uncertainty))
    np.testing.assert_allclose(m.uncertainty[inside], u, rtol=1e-5, atol=1e-6)
    assert np.all(m.uncertainty[~inside] == 0)
    assert np.all(m.argmax()[inside] == label) and np.all(m.argmax()[~inside] == 0)


@pytest.mark.parametrize("version", [1, 2])
def test_int16_snapshots_are_read_at_the_new_scale(version: int) -> None:
    # Versions 1 (offsets from the prior) and 2 (offsets from the leader) stored int16 evidence
    # at 1600 units per nat; loading re-expresses it relative to the leader at 2^16 per nat.
    import io

    raw = [[[3200]], [[-800]], [[-32768]]] if version == 1 else [[[0]], [[-4000]], [[-32768]]]
    buf = io.BytesIO()
    np.savez_compressed(
        buf,
        version=np.int64(version),
        evidence_scale=np.float64(1600.0),
        evidence=np.array(raw, np.int16),
        uncertainty=np.zeros((1, 1), np.float32),
        hits=np.ones((1, 1), np.uint16),
        train_hits=np.zeros((1, 1), np.uint16),
    )
    back = SemanticMap.from_npz_bytes(buf.getvalue())
    assert back.evidence.dtype == np.int32
    np.testing.assert_allclose(back.log_odds(Window(0, 0, 1, 1))[:, 0, 0], [0, -2.5, -20.48],
                               atol=1e-5)
    assert back.argmax()[0, 0] == 0
    # A snapshot of today's format round-trips exactly; the old scale with the new version
    # number is refused.
    again = SemanticMap.from_npz_bytes(back.to_npz_bytes())
    assert np.array_equal(again.evidence, back.evidence)
    wrong = io.BytesIO()
    np.savez_compressed(wrong, version=np.int64(3), evidence_scale=np.float64(1600.0),
                        evidence=np.zeros((3, 1, 1), np.int16))
    with pytest.raises(ValueError, match="unsupported"):
        SemanticMap.from_npz_bytes(wrong.getvalue())


@given(
    row=st.integers(0, 5000),
    col=st.integers(0, 5000),
    side=st.integers(1, 401),
    res=st.sampled_from([0.05, 0.15, 0.3, 0.6, 1.0]),
)
def test_pose_cell_inverts_the_footprint_centre_and_owns_its_edges(
    row: int, col: int, side: int, res: float
) -> None:
    # The one rule from a metric position to a cell: the planner's poses come back to their
    # cell for either footprint parity, and a point on a cell edge belongs to the cell that
    # starts there, a point just before it to the one before.
    x, y = footprint_center_xy(row, col, side, res)
    assert pose_cell(x, y, res) == (row, col)
    assert pose_cell(col * res, row * res, res) == (row, col)
    assert pose_cell((col + 0.999) * res, (row + 0.999) * res, res) == (row, col)
    if row and col:
        assert pose_cell((col - 1e-3) * res, (row - 1e-3) * res, res) == (row - 1, col - 1)
