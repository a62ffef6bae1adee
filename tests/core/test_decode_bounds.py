"""Every decode of a stored or uploaded PNG is bounded by its header: image data that
inflates past what the header promises is refused before it is inflated in full, on every
path (frames already were; evaluation images, pretraining pairs, training data too)."""

from __future__ import annotations

import time

import pytest

from service.core.errors import Unprocessable
from service.core.images import decode_label_png, decode_rgb_png
from tests.support.pngs import lying_png


@pytest.mark.parametrize("decode", [decode_rgb_png, decode_label_png])
def test_a_png_that_lies_about_its_size_is_refused_without_inflating_it(decode: object) -> None:
    liar = lying_png(512 << 20)  # 1 x 1 in the header, 512 MiB of image data
    assert len(liar) < 1 << 20
    started = time.perf_counter()
    with pytest.raises(Unprocessable, match="inflates to more than"):
        decode(liar)  # type: ignore[operator]
    assert time.perf_counter() - started < 2.0  # refused early, not after 512 MiB
