"""The map's class evidence behaves like exact log-odds fusion (the paper's Sec. III-A).

The reference here is float64 per-class binary log-odds written out from the paper's update,
sharing none of the map's code, rounding or clamping: prior logit(1/K), each measurement
clipped to [0.01, 0.99] and renormalised, then l_k += logit(p_k) - l0, summed with math.fsum.
The map must (a) give the same argmax wherever the exact gap between the two best classes is
at least 0.05 nat, (b) give that argmax whatever the order of the views, and (c) keep the order
of any two classes in `probabilities()` whose exact gap is at least 0.05 nat and which are
within 500 nat of the leader.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from service.maps.semantic_map import SemanticMap, Window

K = 7
A, B = 3, 2
GAP = 0.05  # nat: the exact gap from which the map must agree with exact fusion
NEAR = 500.0  # nat: classes this close to the leader keep their order in probabilities()

Views = npt.NDArray[np.float32]  # [n_views, K, cells]: one class distribution per view and cell


def exact_log_odds(views: Views) -> npt.NDArray[np.float64]:
    """Exact float64 log-odds [K, cells] of each cell after all its views, in order."""
    _n, k, cells = views.shape
    l0 = math.log(1.0 / (k - 1))
    c = np.clip(views.astype(np.float64), 0.01, 0.99)
    c /= c.sum(axis=1, keepdims=True)
    terms = np.log(c) - np.log1p(-c) - l0  # [n, K, cells]
    out = np.empty((k, cells))
    for i in range(k):
        for j in range(cells):
            out[i, j] = l0 + math.fsum(terms[:, i, j].tolist())
    return out


def fused(views: Views, order: Sequence[int] | None = None) -> SemanticMap:
    """A 1 x cells map that fused each view (all cells at once), in ``order`` if given."""
    n, k, cells = views.shape
    m = SemanticMap(1, cells, k, preallocate=False)
    zeros = np.zeros((1, cells), np.float32)
    for i in order if order is not None else range(n):
        m.fuse(Window(0, 0, 1, cells), views[i][:, None, :], zeros, training=False)
    return m


def confident(cls: int, p: float, k: int = K) -> npt.NDArray[np.float32]:
    """A view that gives ``cls`` probability ``p`` and shares the rest evenly."""
    v = np.full(k, (1.0 - p) / (k - 1), np.float32)
    v[cls] = p
    return v


def runs(*parts: tuple[int, npt.NDArray[np.float32]]) -> Views:
    """One cell's views: ``count`` copies of each view, in the order given."""
    return np.stack([v for count, v in parts for _ in range(count)])[:, :, None]


def check_against_exact(views: Views, m: SemanticMap) -> None:
    """(a) and (c) for every cell of a map that fused ``views``."""
    ref = exact_log_odds(views)
    cells = views.shape[2]
    got = m.argmax()[0]
    probs = np.asarray(m.probabilities(Window(0, 0, 1, cells)))[:, 0, :]
    for j in range(cells):
        order = np.argsort(-ref[:, j], kind="stable")
        top, second = ref[order[0], j], ref[order[1], j]
        if top - second >= GAP:
            assert got[j] == order[0], (j, got[j], ref[:, j])
        near = ref[:, j] >= top - NEAR
        for a in np.flatnonzero(near):
            for b in np.flatnonzero(near):
                if ref[a, j] - ref[b, j] >= GAP:
                    assert probs[a, j] > probs[b, j], (j, a, b, probs[:, j], ref[:, j])


# -- the reproductions ---------------------------------------------------------------------


@pytest.mark.parametrize(
    ("parts", "winner", "gap"),
    [
        # 10 confident views of A, then 3 of B: A stays ahead by 7 views' worth.
        ([(10, confident(A, 0.97)), (3, confident(B, 0.97))], A, 51.9),
        ([(100, confident(A, 0.97)), (3, confident(B, 0.97))], A, 718.6),
        ([(3, confident(B, 0.97)), (10, confident(A, 0.97))], A, 51.9),
        ([(5, confident(A, 0.97)), (6, confident(B, 0.97)), (2, confident(A, 0.97))], A, 7.4),
    ],
)
def test_a_cell_never_forgets_its_confident_views(
    parts: list[tuple[int, npt.NDArray[np.float32]]], winner: int, gap: float
) -> None:
    views = runs(*parts)
    ref = exact_log_odds(views)[:, 0]
    assert np.argmax(ref) == winner and ref[winner] - np.sort(ref)[-2] == pytest.approx(
        gap, abs=0.05
    )
    m = fused(views)
    assert m.argmax()[0, 0] == winner
    check_against_exact(views, m)
    # Every order of the same views gives the same answer.
    rng = np.random.default_rng(0)
    for _ in range(5):
        assert fused(views, rng.permutation(len(views))).argmax()[0, 0] == winner


def _two_way(a: float, b: float) -> npt.NDArray[np.float32]:
    v = np.full(K, (1.0 - a - b) / (K - 2), np.float32)
    v[A], v[B] = a, b
    return v


def test_moderate_views_in_two_runs_keep_the_exact_winner() -> None:
    views = runs((30, _two_way(0.6, 0.35)), (25, _two_way(0.35, 0.6)))
    ref = exact_log_odds(views)[:, 0]
    assert ref[A] - ref[B] == pytest.approx(5.1, abs=0.05)
    m = fused(views)
    assert m.argmax()[0, 0] == A
    check_against_exact(views, m)


def test_ten_thousand_near_tied_views_keep_the_exact_winner() -> None:
    # Each view favours A by 2.2e-4 nat; after 10 000 views A leads by 2.2 nat.
    views = runs((10_000, _two_way(0.35000, 0.34995)))
    ref = exact_log_odds(views)[:, 0]
    assert ref[A] - ref[B] == pytest.approx(2.2, abs=0.05)
    m = fused(views)
    assert m.argmax()[0, 0] == A
    assert m.argmax(real_classes_only=True)[0, 0] == A
    check_against_exact(views, m)


@pytest.mark.parametrize("views", [400, 10_000])
def test_a_close_second_stays_above_the_hopeless_classes(views: int) -> None:
    # Views of (A 0.6, B 0.35): B falls behind A by 1.02 nat a view, the classes the views never
    # favoured by 5 nat a view. The stored log-odds keep B above them however far behind; so
    # does probabilities() while B is within 500 nat of A (400 views: 410 nat behind).
    seq = runs((views, _two_way(0.6, 0.35)))
    m = fused(seq)
    ref = exact_log_odds(seq)[:, 0]
    others = [c for c in range(K) if c not in (A, B)]
    assert m.argmax()[0, 0] == A
    assert all(ref[B] - ref[c] > GAP for c in others)
    lo = m.log_odds(Window(0, 0, 1, 1))[:, 0, 0]
    assert all(lo[B] > lo[c] for c in others)
    exact = ref - ref.max()
    above_floor = exact > -32_000.0  # 10 000 views put the others 50 000 nat behind: floored
    np.testing.assert_allclose(lo[above_floor], exact[above_floor], atol=views * 1.2 / 2**16)
    p = np.asarray(m.probabilities(Window(0, 0, 1, 1)))[:, 0, 0]
    assert p[A] > p[B]
    if views == 400:
        assert ref[A] - ref[B] < NEAR
        assert all(p[B] > p[c] for c in others), p


# -- property tests: any sequence of up to 1000 views ----------------------------------------


@st.composite
def view_sequences(draw: st.DrawFn) -> Views:
    """Up to 1000 views for each of 8 cells: random distributions of several sharpness, and
    runs of confident views of changing classes (the adversarial kind)."""
    seed = draw(st.integers(0, 2**32 - 1))
    n = draw(st.integers(1, 1000))
    kind = draw(st.sampled_from(["dirichlet", "confident runs", "mixed"]))
    rng = np.random.default_rng(seed)
    cells = 8
    views = np.empty((n, K, cells), np.float32)
    for j in range(cells):
        bias = rng.dirichlet(np.ones(K))
        conc = float(rng.choice([0.05, 0.3, 1.0, 5.0, 50.0]))
        noisy = rng.dirichlet(conc * (1 + 5 * bias), size=n).astype(np.float32)
        i, runs_ = 0, np.empty((n, K), np.float32)
        while i < n:  # runs of one confident class, lengths to a few hundred
            length = int(rng.integers(1, 300))
            cls = int(rng.choice([A, B, int(rng.integers(K))]))
            p = float(rng.choice([0.5, 0.9, 0.97, 0.999, 1.0]))
            runs_[i : i + length] = confident(cls, p)
            i += length
        if kind == "dirichlet":
            views[:, :, j] = noisy
        elif kind == "confident runs":
            views[:, :, j] = runs_
        else:
            pick = rng.random(n) < 0.5
            views[:, :, j] = np.where(pick[:, None], noisy, runs_)
    return views


@settings(max_examples=40, deadline=None)
@given(views=view_sequences(), seed=st.integers(0, 2**32 - 1))
def test_any_sequence_of_views_fuses_as_exact_log_odds_in_any_order(
    views: Views, seed: int
) -> None:
    m = fused(views)
    check_against_exact(views, m)  # (a) and (c)
    # (b): the same views in another order, and reversed, give the same argmax wherever the
    # exact gap is at least 0.05 nat.
    ref = exact_log_odds(views)
    top2 = np.sort(ref, axis=0)[-2:]
    decided = top2[1] - top2[0] >= GAP
    first = m.argmax()[0]
    rng = np.random.default_rng(seed)
    for order in (rng.permutation(len(views)), np.arange(len(views))[::-1]):
        other = fused(views, order).argmax()[0]
        assert np.array_equal(other[decided], first[decided])


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 400), k=st.integers(2, 12))
def test_any_number_of_classes_fuses_as_exact_log_odds(seed: int, n: int, k: int) -> None:
    rng = np.random.default_rng(seed)
    views = rng.dirichlet(np.full(k, 0.3), size=(n, 4)).transpose(0, 2, 1).astype(np.float32)
    check_against_exact(views, fused(views))
