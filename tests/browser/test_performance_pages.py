"""A MIDI file played into the room from the performer's page, in headless Chromium against a
real ``carillon serve``: the file picker with transpose and fold, the notes outside the
instrument and the errors as the page shows them, Stop; and on the teacher's page the
performance's notes as a reference lane on the piano roll beside what sounds, each strike's
timing against its nearest reference note and the figure in the timing panel."""

from __future__ import annotations

import re
from collections.abc import Iterator
from typing import Any

import httpx
import pytest
from playwright.sync_api import Browser, FilePayload, Page, expect

from server.tools.serve_process import ServeProcess
from tests.browser.conftest import OpenPage, PageErrors, new_context
from tests.server.pieces import WESTMINSTER, midi_bytes

# Chromium logs every refused request as a console error: the unreadable file the test posts on
# purpose is expected, nothing else is
EXPECTED_REFUSAL = re.compile(
    r"console\.error: Failed to load resource: the server responded "
    r"with a status of 400 .*'url': 'http://[^/']+/api/rooms/main/performances"
)


@pytest.fixture
def refused_player(chromium: Browser, served: ServeProcess) -> Iterator[Page]:
    """The performer's page, where the one refusal the test provokes is no error."""
    context = new_context(chromium)
    errors = PageErrors()
    page = context.new_page()
    errors.watch(page)
    page.goto(served.invites["performer"])
    page.wait_for_function("window.carillon && carillon.connected && carillon.keys > 0")
    yield page
    context.close()
    unexpected = [e for e in errors if not EXPECTED_REFUSAL.search(e)]
    assert not unexpected, "\n".join(unexpected)


def performing(open_page: OpenPage) -> Page:
    page = open_page("performer")
    page.wait_for_function("window.carillon && carillon.connected && carillon.keys > 0")
    return page


def teaching(open_page: OpenPage) -> Page:
    page = open_page("teacher")
    page.wait_for_function("window.carillon && window.carillon.ready && window.carillon.frames > 0")
    return page


def choose(page: Page, body: bytes, name: str = "piece.mid") -> None:
    page.set_input_files(
        "#perf-file", files=FilePayload(name=name, mimeType="audio/midi", buffer=body)
    )


def performance(page: Page) -> dict[str, Any]:
    return page.evaluate("window.carillon.performance")  # type: ignore[no-any-return]


def nothing_plays(served: ServeProcess) -> bool:
    r = httpx.get(
        f"{served.base_url}/api/rooms/main/performances",
        headers={"Authorization": f"Bearer {served.token('teacher')}"},
    )
    return r.status_code == 200 and r.json() is None


def test_the_teacher_sees_the_performances_notes_and_the_timing_of_what_sounds(
    open_page: OpenPage, served: ServeProcess
) -> None:
    teacher = teaching(open_page)
    player = performing(open_page)
    expect(teacher.locator("#performance-timing")).to_contain_text("no performance")
    choose(player, midi_bytes(WESTMINSTER, 0.3))
    player.click("#perf-play")
    # what falls outside Canberra (G3 up): the Cs and Fs of the quarters, dropped
    expect(player.locator("#perf-outside")).to_have_text(
        "8 of 16 notes outside canberra: C3 ×3, F3 ×5 dropped"
    )
    expect(player.locator("#perf-state")).to_contain_text("playing")
    # the teacher's roll: the eight notes kept, as a reference lane on engine time
    teacher.wait_for_function("window.carillon.performance.reference === 8")
    teacher.wait_for_function("window.carillon.performance.drawnReference.length > 0")
    expect(teacher.locator("#performance-state")).to_contain_text("8 notes")
    # the roll draws each strike beside its reference note, with its offset (while in view)
    teacher.wait_for_function("window.carillon.performance.drawn.some((d) => d.offsetMs !== null)")
    # it ends by itself; every note sounded, each timed against its reference note
    expect(player.locator("#perf-state")).to_contain_text("finished", timeout=60_000)
    teacher.wait_for_function("window.carillon.performance.n >= 8", timeout=60_000)
    shown = performance(teacher)
    assert shown["state"] == "finished" and shown["notes"] == 8
    assert {o["bell"] for o in shown["offsets"]} == {1, 2}  # G3 and A3
    # on time: each stroke began its press-to-strike time (the model's, from rest) ahead of
    # its note; a bass bell struck again while it still moves sounds some 20 ms sooner
    assert all(abs(o["offset_ms"]) < 40.0 for o in shown["offsets"]), shown["offsets"]
    assert abs(shown["mean"]) < 40.0
    sign = "+" if shown["mean"] >= 0 else ""
    expect(teacher.locator("#performance-timing")).to_contain_text(
        f"against the performance: {shown['n']} notes, mean {sign}{shown['mean']:.1f} ms"
    )
    assert nothing_plays(served)


def test_fold_stop_and_the_errors_the_performer_sees(
    refused_player: Page, served: ServeProcess
) -> None:
    player = refused_player
    player.click("#perf-play")
    expect(player.locator("#perf-error")).to_have_text("performance: choose a MIDI file first")
    choose(player, b"not a MIDI file at all", "bad.mid")
    player.click("#perf-play")
    expect(player.locator("#perf-error")).to_contain_text(
        "performance: the MIDI file: not a readable MIDI file"
    )
    choose(player, midi_bytes(WESTMINSTER * 4, 0.3))  # 19 s
    player.fill("#perf-transpose", "60")
    player.click("#perf-play")
    expect(player.locator("#perf-error")).to_contain_text("transpose must be a whole number")
    player.fill("#perf-transpose", "0")
    player.check("#perf-fold")
    player.click("#perf-play")
    expect(player.locator("#perf-outside")).to_have_text(
        "32 of 64 notes outside canberra: C3 ×12 → C4, F3 ×20 → F4 folded"
    )
    expect(player.locator("#perf-state")).to_contain_text("playing")
    expect(player.locator("#perf-stop")).to_be_enabled()
    player.click("#perf-stop")
    expect(player.locator("#perf-state")).to_contain_text("stopped after")
    expect(player.locator("#perf-state")).to_contain_text("(by the performer)")
    expect(player.locator("#perf-stop")).to_be_disabled()
    assert nothing_plays(served)
