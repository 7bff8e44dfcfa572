"""``carillon screenshots``: the pages as a person sees them, remade from a real run.

Starts ``carillon serve`` on a free loopback port (a fresh data directory), has a performer play
a tune over the room's WebSocket while a teacher keeps a metronome going, opens each page in
Debian's headless Chromium (Playwright), does what a person would (clicks Listen, picks a bell),
waits until the page shows the playing, and saves ``docs/screenshots/<page>.png``.
"""

from __future__ import annotations

import contextlib
import json
import tempfile
import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from websockets.sync.client import connect

from server.tools.serve_process import ServeProcess

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = [  # (the browser tests launch it the same way)
    "--autoplay-policy=no-user-gesture-required",  # the pages still ask for a click first
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",  # WebGL without a GPU
    "--disable-background-timer-throttling",
    "--disable-renderer-backgrounding",
]
VIEWPORT: Any = {"width": 1280, "height": 860}
# A carillon tune (the Westminster quarters, then a descending scale), as scale degrees of the
# clavier's naturals counted from a middle bell.
TUNE = [4, 2, 3, -1, -1, 3, 4, 2, 4, 3, 2, -1, 7, 6, 5, 4, 3, 2, 1, 0]
BPM = 100
NOTE_EVERY_S = 60.0 / BPM  # on the teacher's metronome (its phase is the engine's)


class Performance:
    """A performer playing ``TUNE`` over and over (note on, note off) until stopped."""

    def __init__(self, served: ServeProcess) -> None:
        self.ws = connect(
            served.ws_url("performer"),
            origin=served.origin,  # type: ignore[arg-type]
            compression=None,
            open_timeout=10,
            max_size=2**22,
        )
        welcome = self._first("welcome")
        naturals = [b["key_midi"] for b in welcome["instrument"]["bells"] if not b["sharp"]]
        middle = len(naturals) // 2
        self.keys = [naturals[middle + d] for d in TUNE]
        self.ws.send(json.dumps({"type": "subscribe", "state": False}))
        self.stopped = threading.Event()
        self._thread = threading.Thread(target=self._play, daemon=True)
        self._thread.start()
        threading.Thread(target=self._drain, daemon=True).start()

    def _drain(self) -> None:
        """Read what the room sends (its strikes): a reader that stops is cut off."""
        with contextlib.suppress(Exception):
            for _ in self.ws:
                pass

    def _first(self, kind: str) -> dict[str, Any]:
        while True:
            raw = self.ws.recv(timeout=30)
            if isinstance(raw, str) and json.loads(raw)["type"] == kind:
                return dict(json.loads(raw))

    def _play(self) -> None:
        i = 0
        while not self.stopped.wait(NOTE_EVERY_S):
            key = self.keys[i % len(self.keys)]
            velocity = 70 + (i * 23) % 57
            with contextlib.suppress(Exception):
                self.ws.send(json.dumps({"type": "note", "key": key, "velocity": velocity}))
                self.ws.send(json.dumps({"type": "note", "key": key, "velocity": 0}))
            i += 1

    def close(self) -> None:
        self.stopped.set()
        self._thread.join()
        self.ws.close()


def _until(page: Any, script: str, timeout_ms: float = 20_000) -> None:
    """Wait for the page to show something (a JavaScript condition); a page that never does
    is shot as it is, with a note on stderr."""
    try:
        page.wait_for_function(script, timeout=timeout_ms)
    except Exception as exc:
        import sys

        print(
            f"screenshots: {page.url.split('?')[0]}: waited for {script!r}: {exc}", file=sys.stderr
        )


def _player(page: Any) -> None:
    page.click("#sound-on")
    page.evaluate("carillon.showView()")
    _until(page, "() => carillon.strikes.length > 4 && carillon.frames > 10")
    _view_drawn(page.frame_locator("iframe.view3d"))
    _until(page, "() => carillon.strikes.length > 12")  # a few more notes: the view has drawn


def _listener(page: Any) -> None:
    page.wait_for_selector("#listen:enabled")
    page.click("#listen")
    _until(page, "() => carillon.listening && carillon.strikes > 8")


def _teacher(page: Any) -> None:
    page.fill("#bpm", str(BPM))
    page.click("#cue-metronome")
    _until(
        page,
        "() => carillon.strikes.length > 6 && carillon.loops.drawn > 0 "
        "&& carillon.timing.offsets.length > 3",
    )


def _editor(page: Any) -> None:
    _until(page, "() => carillon.curveVersion > 0 && carillon.strikeVersion > 0")


def _view3d(page: Any) -> None:
    _view_drawn(page)


def _view_drawn(where: Any) -> None:
    with contextlib.suppress(Exception):
        where.locator("canvas[width]:not([width='0'])").first.wait_for(timeout=30_000)
    with contextlib.suppress(Exception):  # the "software WebGL" notice of a GPU-less browser
        where.locator("[class*=closeButton]").first.click(timeout=5_000)


# name: (role, path, what a person does before the shot)
PAGES: dict[str, tuple[str, str, Callable[[Any], None]]] = {
    "player": ("performer", "/play/main", _player),
    "listener": ("listener", "/listen/main", _listener),
    "teacher": ("teacher", "/teach/main", _teacher),
    "editor": ("editor", "/edit/main", _editor),
    "view3d": ("listener", "/view/main/", _view3d),
}


@contextlib.contextmanager
def _server(data_dir: Path | None) -> Iterator[ServeProcess]:
    with contextlib.ExitStack() as stack:
        where = data_dir or Path(stack.enter_context(tempfile.TemporaryDirectory()))
        served = stack.enter_context(ServeProcess(where, "--no-realtime"))
        yield served


def take(out_dir: Path, pages: list[str] | None = None, browser: Any = None) -> list[Path]:
    """Shoot ``pages`` (default all) into ``out_dir`` with ``browser`` (a Playwright Browser;
    default: Debian's Chromium, launched here); the files written."""
    from playwright.sync_api import sync_playwright

    if browser is None and not CHROMIUM.exists():
        raise RuntimeError(
            f"{CHROMIUM} is missing: install Debian's chromium (apt-get install chromium)"
        )
    unknown = sorted(set(pages or ()) - set(PAGES))
    if unknown:
        raise ValueError(f"unknown page(s) {', '.join(unknown)} (pages: {', '.join(PAGES)})")
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    with contextlib.ExitStack() as stack:
        served = stack.enter_context(_server(None))
        if browser is None:
            p = stack.enter_context(sync_playwright())
            browser = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
            stack.callback(browser.close)
        performance = Performance(served)
        try:
            for name in pages or list(PAGES):
                role, path, prepare = PAGES[name]
                context = browser.new_context(viewport=VIEWPORT, bypass_csp=True)  # its waits: eval
                page = context.new_page()
                page.goto(f"{served.base_url}{path}?token={served.token(role)}")
                prepare(page)
                target = out_dir / f"{name}.png"
                page.screenshot(path=str(target), full_page=name != "view3d")
                written.append(target)
                context.close()
        finally:
            performance.close()
    return written
