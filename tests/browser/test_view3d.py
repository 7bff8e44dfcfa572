"""The 3D view in real Chromium: viser's page through the app's relay draws the tower's bells and
their action (a non-blank WebGL canvas), opaque as soon as its scene has arrived, over one
socket that stays up; batons held part way down, and strikes with their batons held, visibly
change it, and it comes back to rest after each release."""

from __future__ import annotations

import io
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pytest
from PIL import Image
from playwright.sync_api import Browser, Page

from server.tools.serve_process import ServeProcess
from tests.server.serving import peer
from tests.server.wsclient import Peer

from .conftest import PageErrors, new_context

SCENE_CANVAS = "canvas[width]:not([width='0'])"
# the panel's label, from the scene's replay: the scene has arrived and is being drawn
SCENE_ARRIVED = r"() => /: \d+ bells/.test(document.body.innerText)"
# Kept from the page's start (an init script): the number of animation frames from the first
# in which the scene had arrived until the canvas is fully opaque (-1: not within 10), so that
# it is measured as it happens, whenever a test reads it
FRAMES_TO_OPAQUE = f"""(() => {{
    window.__framesToOpaque = null;
    let frames = null;  // since the scene arrived
    const watch = () => {{
        if (frames === null && /: \\d+ bells/.test(document.body?.innerText ?? "")) frames = 0;
        if (frames !== null) {{
            const canvas = document.querySelector("{SCENE_CANVAS}");
            if (canvas && getComputedStyle(canvas).opacity === "1") {{
                window.__framesToOpaque = frames;
                return;
            }}
            if (++frames >= 10) {{
                window.__framesToOpaque = -1;
                return;
            }}
        }}
        requestAnimationFrame(watch);
    }};
    requestAnimationFrame(watch);
}})();"""


@dataclass
class View:
    """The 3D view's page and what its viser client said of its socket (its console)."""

    page: Page
    sockets: list[str] = field(default_factory=list)  # "Connected! …", "Disconnected! …"


def canvas_pixels(page: Page) -> np.ndarray:
    """The canvas as drawn: a shot of the page clipped to its box (a locator's shot first waits
    for the element to hold still over two animation frames, seconds at a frame a second)."""
    box = page.locator(SCENE_CANVAS).first.bounding_box()
    assert box is not None, "the 3D view's canvas is not shown"
    png = page.screenshot(clip=box)
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=np.int16)


@pytest.fixture(scope="module")
def view(chromium: Browser, served: ServeProcess) -> Iterator[View]:
    """One view for the module's tests (the first only reads it; loading viser's page and its
    scene in software WebGL takes seconds)."""
    context = new_context(chromium, 800, 500)
    context.add_init_script(FRAMES_TO_OPAQUE)
    errors = PageErrors()
    try:
        page = context.new_page()
        # software WebGL draws this page about once a second, and less with the cores busy:
        # each screenshot waits for frames, so the page's waits get twice Playwright's 30 s
        page.set_default_timeout(60_000)
        errors.watch(page)
        view = View(page)
        page.on(
            "console",
            lambda m: (
                view.sockets.append(m.text)
                if m.text.startswith(("Connected!", "Disconnected!"))
                else None
            ),
        )
        # fixedDpr: viser's own setting (read from the page's query) that pins the canvas's
        # pixel ratio. Left adaptive, viser lowers it to 0.875 once frames come at under 38 a
        # second for 2.5 s running, as while every bell is struck, and the view back at rest
        # is a blurrier render: 20.5 % of it differs, the grid's width from y = 133 down. The
        # relay's redirect once dropped the setting (issue 12): checked to be kept
        page.goto(f"{served.base_url}/view/main/?token={served.token('listener')}&fixedDpr=1")
        assert "fixedDpr=1" in page.url, page.url
        yield view
    finally:
        context.close()
    assert not errors, "\n".join(errors)


def changed_fraction(page: Page, before: np.ndarray) -> float:
    return float((np.abs(canvas_pixels(page) - before).sum(axis=2) > 12).mean())


def settled(page: Page) -> np.ndarray:
    """The canvas once two shots in a row agree (the page's first frames and notices are over)."""
    shot = canvas_pixels(page)
    for _ in range(100):
        page.wait_for_timeout(100)  # a frame of the browser's own drawing between shots
        again = canvas_pixels(page)
        if float((np.abs(again - shot).sum(axis=2) > 12).mean()) == 0.0:
            return again
        shot = again
    raise AssertionError("the 3D view never came to rest")


def press_every_baton(performer: Peer, bells: list[dict[str, Any]], factor: float) -> None:
    """Every baton pressed and held at ``factor`` × the force that holds it at full stroke."""
    for b in bells:
        performer.send(
            {
                "type": "force",
                "bell": b["bell"],
                "action": "press",
                "force_n": factor * b["hold_force_n"],
            }
        )
    performer.round_trip()


def release_every_baton(performer: Peer, bells: list[dict[str, Any]]) -> None:
    for b in bells:
        performer.send({"type": "force", "bell": b["bell"], "action": "release"})
    performer.round_trip()


def until_changed(page: Page, still: np.ndarray) -> float:
    """How much of the canvas differs from ``still`` once it does (down the batons go, then
    stay: the larger of two looks), or 0 after a bounded wait."""
    for _ in range(100):
        changed = changed_fraction(page, still)
        if changed > 1e-4:
            page.wait_for_timeout(300)  # a frame of the browser's own drawing
            return max(changed, changed_fraction(page, still))
        page.wait_for_timeout(100)
    return 0.0


def until_at_rest(page: Page, still: np.ndarray) -> float:
    """How much still differs once the canvas is back to ``still`` (bounded)."""
    changed = 1.0
    for _ in range(100):
        changed = changed_fraction(page, still)
        if changed < 1e-4:
            break
        page.wait_for_timeout(100)
    return changed


def where_it_differs(page: Page, still: np.ndarray) -> str:
    """For a failure's message: the canvas's size then and now, the box around the pixels that
    differ, and the page's text (an overlay or notice says what it is)."""
    now = canvas_pixels(page)
    if now.shape != still.shape:
        return f"the canvas was {still.shape[1]}x{still.shape[0]}, is {now.shape[1]}x{now.shape[0]}"
    rows, cols = np.nonzero(np.abs(now - still).sum(axis=2) > 12)
    box = f"x {cols.min()}-{cols.max()}, y {rows.min()}-{rows.max()}" if rows.size else "none"
    text = " ".join((page.inner_text("body") or "").split())[:300]
    return f"{now.shape[1]}x{now.shape[0]} canvas, differing within {box}; page text: {text!r}"


def assert_at_rest(page: Page, still: np.ndarray, when: str) -> None:
    back = until_at_rest(page, still)
    print(f"{when} {back:.1e} of the 3D view differs from rest")
    assert back < 1e-4, (
        f"{when} {back:.1e} of the 3D view still differs from rest: {where_it_differs(page, still)}"
    )


def test_the_view_is_opaque_as_soon_as_its_scene_arrives(view: View) -> None:
    """viser's page holds the canvas at 5 % opacity while it loads an environment image and
    fades it in over five frames: in software WebGL the view was washed out for 10-20 s after
    its scene had arrived (docs/scene.md). The scene asks for none."""
    page = view.page
    page.wait_for_function(SCENE_ARRIVED, polling="raf", timeout=60_000)
    page.wait_for_function("window.__framesToOpaque !== null", polling="raf")
    frames = page.evaluate("window.__framesToOpaque")
    opacity = page.evaluate(f'getComputedStyle(document.querySelector("{SCENE_CANVAS}")).opacity')
    assert 0 <= frames <= 3, f"the canvas's opacity is {opacity} after its scene arrived"
    assert [t.split()[0] for t in view.sockets] == ["Connected!"], view.sockets


def test_the_view_draws_the_bells_and_held_batons_and_strikes_move_it(
    view: View, served: ServeProcess
) -> None:
    page = view.page
    page.wait_for_function(
        "() => [...document.querySelectorAll('canvas')].some((c) => c.width > 100)", timeout=30_000
    )
    # the "software WebGL" notice of a GPU-less browser lies over the canvas: closed, as a
    # person would (a click on the element itself: at a frame a second its slide-in animation
    # keeps it from ever looking still to Playwright's pointer)
    page.wait_for_selector("[class*=closeButton]", state="attached", timeout=30_000)
    page.evaluate("document.querySelector('[class*=closeButton]').click()")
    page.wait_for_selector("[class*=closeButton]", state="detached", timeout=30_000)
    still = settled(page)
    assert still.std() > 3.0, "the 3D view's canvas is blank"
    assert len(np.unique(still.reshape(-1, 3), axis=0)) > 50  # shaded meshes, not a flat fill

    # A strike's flash lasts 0.15 s (docs/scene.md) and a struck baton is back within a second,
    # while software WebGL draws this page about once a second: so the batons are held down.
    performer = peer(served, "performer")
    try:
        bells = performer.wait_for("welcome")["instrument"]["bells"]
        # first at 0.6 of their holding force: part of the way down, the clappers short of the
        # bells, so the view changes by the action's motion alone
        press_every_baton(performer, bells, 0.6)
        moved = until_changed(page, still)
        print(f"batons held part way changed {moved:.1e} of the 3D view")
        assert moved > 1e-4, f"batons held down changed {moved:.1e} of the 3D view"
        release_every_baton(performer, bells)
        assert_at_rest(page, still, "after the release")
        assert not performer.of("strike"), "a baton held part way struck its bell"
        # then at 1.5: every bell struck, its baton held at full stroke, its clapper on it
        press_every_baton(performer, bells, 1.5)
        assert performer.wait(
            lambda: len({m["bell"] for m in performer.of("strike")}) == len(bells), 30.0
        )
        struck = until_changed(page, still)
        print(f"batons struck and held changed {struck:.1e} of the 3D view")
        assert struck > moved, (struck, moved)
        release_every_baton(performer, bells)
        assert_at_rest(page, still, "after the strikes")
    finally:
        performer.close()
    # one socket, opened once and never dropped: the view was never in its disconnected look
    assert [t.split()[0] for t in view.sockets] == ["Connected!"], view.sockets
