"""What a shared room sends through Redis, as bytes and back (``server.app.cluster.entries``,
``keys``): pure, no Redis."""

from __future__ import annotations

from server.app.cluster import entries
from server.app.cluster.keys import RoomKeys, process_id


def test_a_stream_entry_reads_back_as_it_was_added() -> None:
    end = entries.Entry("end", 7, '{"type":"strike_end"}', '{"type":"strike","seq":7}')
    kind, seq, text, whole = end.args()
    fields = {b"kind": kind.encode(), b"seq": seq.encode(), b"text": text.encode()}
    fields[b"whole"] = whole.encode()
    assert entries.Entry.read(fields) == end
    strike = entries.Entry("strike", 8, '{"type":"strike","seq":8}')
    fields = {b"kind": b"strike", b"seq": b"8", b"text": strike.text.encode()}  # no whole
    assert entries.Entry.read(fields) == strike


def test_events_and_commands_read_back() -> None:
    assert entries.read_event(entries.event("{}", ("performer", "teacher"))) == (
        "{}",
        ("performer", "teacher"),
    )
    assert entries.read_event(entries.event('{"a":1}', None)) == ('{"a":1}', None)
    assert entries.read_command(entries.command("teacher", '{"type":"cue"}')) == (
        "teacher",
        '{"type":"cue"}',
    )


def test_a_rooms_keys_and_process_ids() -> None:
    keys = RoomKeys("lesson-2")
    assert keys.owner == "carillon:room:{lesson-2}:owner"
    assert keys.strikes == "carillon:room:{lesson-2}:strikes"
    assert {keys.state, keys.events, keys.input, keys.engine} == {
        f"carillon:room:{{lesson-2}}:{k}" for k in ("state", "events", "input", "engine")
    }
    assert process_id() != process_id()  # two apps of one process are two owners
