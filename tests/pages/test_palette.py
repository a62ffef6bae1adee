"""The pages' colours, measured: WCAG 2 contrast of every text/background pair the shared
base and the pages use (AA: 4.5:1 for text, 3:1 for the focus ring and other non-text), and
every pair of class colours kept apart under normal vision and the three dichromacies
(Machado et al. 2009, severity 1) by a CIEDE2000 difference of at least :data:`MIN_DELTA_E`.

Issue 24 item 12: the tree button was white on pure green (1.37:1), the header's focus ring
(the browser's own) about 1.2:1, the live pill 3.3:1; under protanopia the Potsdam tree and
car are 4.3 apart. The Potsdam colours stay the class table's (exported label PNGs keep the
dataset's convention) and an option on the pages; the pages draw with the display palette
of /static/ipp.js by default.

``python -m tests.pages.test_palette`` prints the figures."""

from __future__ import annotations

import itertools
import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from mission_sim.world.classes import CLASS_COLORS
from tests.pages.colour import VISIONS, ciede2000, contrast, over, parse, simulate
from tests.support.browser import chromium_page, needs_chromium
from tests.support.palettes import DISPLAY, POTSDAM, css_colours, display_palette

AA_TEXT, AA_NON_TEXT = 4.5, 3.0
# CIEDE2000 of 15 is well past "clearly different" (about 5 for side-by-side patches, 10
# for categories on a map, where the patches are small and apart); the display palette's
# smallest difference over the four visions is 17.4.
MIN_DELTA_E = 15.0


def real_classes(colours: dict[str, Any]) -> dict[str, Any]:
    return {name: rgb for name, rgb in colours.items() if name != "void"}


def ink_on(rgb: Any) -> str:
    """The shared script's rule for a label on a colour with no ink of its own (the area's
    classes in the Potsdam option): black or white, whichever contrasts more."""
    return "#000000" if contrast(rgb, "#000") >= contrast(rgb, "#fff") else "#ffffff"


def old_ink(rgb: Any) -> str:
    """The annotator page's rule before: a luma threshold (white on pure green)."""
    r, g, b = rgb
    return "#111111" if 0.299 * r + 0.587 * g + 0.114 * b > 150 else "#ffffff"


def text_pairs() -> dict[str, tuple[str | tuple[int, int, int], str | tuple[int, int, int]]]:
    """(text, background) of the text the pages draw, from the shared base's properties."""
    c = css_colours()
    header = parse(c["header"])
    return {
        "text on page": (c["fg"], c["bg"]),
        "text on card": (c["fg"], c["card"]),
        "muted on page": (c["muted"], c["bg"]),
        "muted on card": (c["muted"], c["card"]),
        "button label": (c["accent-ink"], c["accent"]),
        "link-coloured text on card": (c["accent"], c["card"]),
        "error on card": (c["error"], c["card"]),
        "error on page": (c["error"], c["bg"]),
        "header text": (c["header-ink"], c["header"]),
        "header muted": (c["header-muted"], c["header"]),
        "header error": (c["header-error"], c["header"]),
        "live pill": (c["live-ink"], c["live"]),
        "offline pill": (c["header-ink"], over((255, 255, 255), 0.2, header)),
        "unreachable banner": (c["banner-ink"], c["banner"]),
        "note": (c["fg"], c["note"]),
    }


def ring_pairs() -> dict[str, tuple[str, str]]:
    """(focus ring, what it is drawn on)."""
    c = css_colours()
    return {
        "focus ring on page": (c["focus"], c["bg"]),
        "focus ring on card": (c["focus"], c["card"]),
        "focus ring on header": (c["focus-on-dark"], c["header"]),
    }


def smallest_difference(colours: dict[str, Any], vision: str) -> tuple[float, str, str]:
    """The closest pair of ``colours`` as seen with ``vision``: (CIEDE2000, name, name)."""
    return min(
        (ciede2000(simulate(colours[a], vision), simulate(colours[b], vision)), a, b)
        for a, b in itertools.combinations(colours, 2)
    )


def test_labels_on_class_colours_pass_aa_in_both_palettes() -> None:
    for name, entry in display_palette().items():
        ratio = contrast(entry["ink"], tuple(entry["color"]))
        assert ratio >= AA_TEXT, f"display {name}: {ratio:.2f}:1"
    for name, rgb in POTSDAM.items():
        ratio = contrast(ink_on(rgb), rgb)
        assert ratio >= AA_TEXT, f"Potsdam {name}: {ratio:.2f}:1"
    # The check can fail: the old rule put white on the Potsdam tree at 1.37:1.
    tree = POTSDAM["tree"]
    assert old_ink(tree) == "#ffffff" and contrast("#fff", tree) < 1.4


def test_text_pill_and_focus_ring_pass_aa() -> None:
    for what, (fg, bg) in text_pairs().items():
        assert contrast(fg, bg) >= AA_TEXT, f"{what}: {contrast(fg, bg):.2f}:1"
    for what, (ring, bg) in ring_pairs().items():
        assert contrast(ring, bg) >= AA_NON_TEXT, f"{what}: {contrast(ring, bg):.2f}:1"
    # The check can fail: the pill was white on #16a34a, the browser's ring #101010.
    assert contrast("#fff", "#16a34a") < AA_TEXT
    assert contrast("#101010", css_colours()["header"]) < AA_NON_TEXT


@pytest.mark.parametrize("vision", VISIONS)
def test_class_colours_stay_apart_under_colour_vision_deficiencies(vision: str) -> None:
    delta, a, b = smallest_difference(real_classes(DISPLAY), vision)
    assert delta >= MIN_DELTA_E, f"{vision}: {a} and {b} are only {delta:.1f} apart"


def test_the_potsdam_colours_are_what_the_threshold_rejects() -> None:
    # The measure tells the palettes apart: Potsdam tree and car collapse for a protanope.
    delta, a, b = smallest_difference(real_classes(POTSDAM), "protanopia")
    assert delta < MIN_DELTA_E and {a, b} == {"tree", "car"}


def test_the_class_table_keeps_the_potsdam_colours_for_exported_labels() -> None:
    # Exported label PNGs are drawn with the class table's colours: the dataset's own.
    assert [
        POTSDAM[n]
        for n in ("impervious surfaces", "building", "low vegetation", "tree", "car", "clutter")
    ] == [CLASS_COLORS[i] for i in range(1, 7)]
    assert set(DISPLAY) == set(POTSDAM)  # the display palette names every Potsdam class
    assert all(DISPLAY[n] != POTSDAM[n] for n in real_classes(POTSDAM))


# ---- the same, read off the pages in a real headless Chromium ----


@pytest.fixture
def server(tmp_path: Path) -> Iterator[Any]:
    from tests.support.servers import live_server

    with live_server(tmp_path / "data") as live:
        yield live


def _rgb(css: str) -> tuple[int, int, int]:
    return parse(css)


@needs_chromium
@pytest.mark.browser
def test_the_pages_draw_the_chosen_palette_with_readable_labels_and_ring(server: Any) -> None:
    from playwright.sync_api import expect

    from tests.support.seed import seed_labelling_mission

    with server.session() as session:
        seed_labelling_mission(session, tasks=1, queries_per_task=3, size=32)
        session.commit()
    token = server.token("annotator")
    errors: list[str] = []
    with chromium_page(errors) as page:
        page.goto(f"{server.base_url}/labeling/")
        # The header's focus ring: the base's light ring, 3:1 or more on the dark header.
        page.focus("#palette")
        page.keyboard.press("Shift+Tab")
        page.keyboard.press("Tab")
        ring = page.evaluate(
            "(() => { const s = getComputedStyle(document.activeElement);"
            " return [document.activeElement.id, s.outlineStyle, s.outlineWidth,"
            " s.outlineColor]; })()"
        )
        header = page.evaluate("getComputedStyle(document.querySelector('header')).backgroundColor")
        assert ring[:3] == ["palette", "solid", "3px"], ring
        assert contrast(_rgb(ring[3]), _rgb(header)) >= AA_NON_TEXT

        page.fill("#token", token)
        page.click("#start")
        buttons = page.locator("#classes button")
        expect(buttons).to_have_count(6)
        styles = (
            "[...document.querySelectorAll('#classes button')].map((b) => [b.textContent,"
            " getComputedStyle(b).color, getComputedStyle(b).backgroundColor])"
        )
        for choice, colours in (("display", DISPLAY), ("potsdam", POTSDAM)):
            page.select_option("#palette", choice)
            expect(page.locator("html")).to_have_attribute("data-palette", choice)
            shown = page.evaluate(styles)
            for label, ink, background in shown:
                name = re.sub(r"^\d\s*", "", label).strip()
                assert _rgb(background) == colours[name], (choice, name, background)
                assert contrast(_rgb(ink), _rgb(background)) >= AA_TEXT, (choice, name, ink)
        # The choice is kept for the browser: a reload shows the same palette.
        page.reload()
        expect(page.locator("#palette")).to_have_value("potsdam")
    assert errors == []


def main() -> None:
    """Print the figures of both palettes and of the pages' colour pairs."""
    old = {
        "pill (white on #16a34a)": ("#ffffff", "#16a34a"),
        "header ring (browser's #101010)": ("#101010", "#1d2330"),
        "Potsdam tree button (white on green)": ("#ffffff", POTSDAM["tree"]),
        "muted on page (#667085)": ("#667085", "#f4f5f7"),
    }
    for what, (fg, bg) in old.items():
        print(f"old {what}: {contrast(fg, bg):.2f}:1")
    for what, (fg, bg) in {**text_pairs(), **ring_pairs()}.items():
        print(f"new {what}: {contrast(fg, bg):.2f}:1")
    for name, entry in display_palette().items():
        print(f"display {name}: ink {contrast(entry['ink'], tuple(entry['color'])):.2f}:1")
    for label, colours in (("Potsdam", POTSDAM), ("display", DISPLAY)):
        for vision in VISIONS:
            delta, a, b = smallest_difference(real_classes(colours), vision)
            print(f"{label} {vision}: smallest CIEDE2000 {delta:.1f} ({a} / {b})")


if __name__ == "__main__":
    main()
