"""The pages together, as a performance happens: a key pressed on the player's page strikes a
bell that an open listener's page receives, schedules and renders to sound."""

from __future__ import annotations

from .conftest import OpenPage
from .test_player import LOWER_ROW, bells_of, last_seq, performing, wait_strike


def test_a_key_on_the_player_page_is_heard_on_the_listener_page(open_page: OpenPage) -> None:
    listener = open_page("listener")
    listener.wait_for_selector("#listen:enabled")
    listener.click("#listen")
    listener.wait_for_function("carillon.listening")
    assert listener.evaluate("carillon.peak") < 1e-4  # nothing heard yet

    player = performing(open_page)
    base = player.evaluate("carillon.octave.base")
    keys = {b["key_midi"]: b["bell"] for b in bells_of(player)}
    letter, key = next((c, base + i) for i, c in enumerate(LOWER_ROW) if base + i in keys)
    before = last_seq(player)
    player.keyboard.press(letter)
    strike = wait_strike(player, keys[key], before)

    listener.wait_for_function("(seq) => carillon.seqs.includes(seq)", arg=strike["seq"])
    heard = listener.evaluate("(seq) => carillon.log.find((e) => e.seq === seq)", strike["seq"])
    assert heard["bell"] == keys[key]
    assert heard["played"], f"the listener did not schedule it: {heard}"
    listener.wait_for_function("carillon.peak > 1e-3")  # rendered through the AudioWorklet
