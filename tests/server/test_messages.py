"""The browser message schema: validation, permissions, and the generated JavaScript."""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from server.app import messages as M
from server.link import protocol as link

ROOT = Path(__file__).resolve().parents[2]


def test_generated_javascript_is_in_sync() -> None:
    on_disk = (ROOT / "web" / "js" / "protocol.js").read_text(encoding="utf-8")
    assert on_disk == M.javascript(), "run: python -m server.app.messages > web/js/protocol.js"


def _exported(name: str) -> object:
    """A constant of the generated web/js/protocol.js, read back as JSON."""
    text = (ROOT / "web" / "js" / "protocol.js").read_text(encoding="utf-8")
    line = next(x for x in text.splitlines() if x.startswith(f"export const {name} = "))
    value = line.split(" = ", 1)[1].rstrip(";")
    if value.startswith("Object.freeze("):
        value = value[len("Object.freeze(") : -1]
    return json.loads(value)


def test_generated_javascript_carries_every_message_and_its_fields() -> None:
    client = _exported("CLIENT_MESSAGES")
    server = _exported("SERVER_MESSAGES")
    assert isinstance(client, dict) and isinstance(server, dict)
    assert list(client) == list(M.CLIENT_TYPES) and list(server) == list(M.SERVER_TYPES)
    assert _exported("SERVER_TYPES") == list(M.SERVER_TYPES)
    # names, types and ranges, from the pydantic models and the msgspec structs
    assert client["force"] == {
        "bell": {"type": "integer", "required": True, "min": 1, "max": 128},
        "action": {
            "type": "string",
            "enum": ["press", "hold", "release", "drag"],
            "required": True,
        },
        "force_n": {"type": "number", "required": False, "min": 0.0, "max": 500.0},
    }
    assert client["cue"]["bpm"] == {
        "type": "number",
        "required": False,
        "min": 20.0,
        "max": 300.0,
        "default": 120.0,
    }
    assert client["recording"]["title"]["max_length"] == 200
    assert client["recording"]["title"]["nullable"] is True
    for kind, model in M._client_models().items():  # every field, but the tag
        assert list(client[kind]) == [f for f in model.model_fields if f != "type"]
    assert list(server["strike"]) == [
        "room",
        "seq",
        "server_t",
        "bell",
        "t",
        "velocity_m_s",
        "contact_s",
        "still_moving",
        "resting",
        "engine_seq",
        "source",
    ]
    assert server["strike"]["seq"] == {"type": "integer", "required": True, "min": 1}
    assert server["strike"]["engine_seq"] == {"type": "integer", "required": True, "nullable": True}
    assert server["strike"]["source"]["enum"] == ["engine", "replay"]
    assert server["pong"]["engine_t"] == {"type": "number", "required": True, "nullable": True}
    assert server["recording"]["stopped_by"]["required"] is False  # only once stopped
    # cue: the engine's (t) and the server's announcement (kind, bpm, t, by, announce)
    assert server["cue"]["t"]["required"] is True
    assert {f for f, s in server["cue"].items() if not s["required"]} == {
        "kind",
        "bpm",
        "by",
        "announce",
    }
    assert set(server["fault"]) == {"t", "raised", "cleared", "device", "missed_ticks"}
    assert set(server["health"]) == {
        "t",
        "loop",
        "strikes",
        "errors",
        "overflows",
        "device",
        "redis",
    }
    assert _exported("CLIENT_FIELDS") == {k: ["type", *v] for k, v in client.items()}


STRIKE = link.Strike(
    seq=41, bell=28, t=12.5, velocity_m_s=1.25, contact_s=0.0009, still_moving=False, resting=True
)


def test_the_browsers_strike_is_the_links_plus_the_rooms_fields() -> None:
    link_fields = set(link.Strike.__struct_fields__)
    assert set(M.Strike.__struct_fields__) == link_fields | {
        "room",
        "server_t",
        "engine_seq",
        "source",
    }
    out = M.Strike.of(STRIKE, "main", 7, 100.25)
    assert json.loads(M.dumps(out)) == {
        "type": "strike",
        "room": "main",
        "seq": 7,
        "server_t": 100.25,
        "bell": 28,
        "t": 12.5,
        "velocity_m_s": 1.25,
        "contact_s": 0.0009,
        "still_moving": False,
        "resting": True,
        "engine_seq": 41,
        "source": "engine",
    }
    # the wire's order since version 1: load tools read these without parsing the JSON
    assert M.dumps(out).startswith('{"type":"strike","room":"main","seq":7,"server_t":100.25,')
    # a recorded strike (a dict) makes the same message
    assert M.Strike.of(dict(STRIKE), "main", 7, 100.25) == out


def test_server_messages_keep_their_documented_shapes() -> None:
    def wire(msg: object) -> dict[str, object]:
        value = json.loads(M.dumps(msg))  # type: ignore[arg-type]
        assert isinstance(value, dict)
        return value

    assert wire(M.Error(message="no", in_reply_to="force")) == {
        "type": "error",
        "message": "no",
        "in_reply_to": "force",
    }
    assert wire(M.Pong(id=3, client_t=1.5, server_t=2.0, engine_t=None)) == {
        "type": "pong",
        "id": 3,
        "client_t": 1.5,
        "server_t": 2.0,
        "engine_t": None,
    }
    assert wire(M.Select(bell=4, t=None)) == {"type": "select", "bell": 4, "t": None}
    assert wire(M.EngineChanged(connected=False)) == {
        "type": "engine",
        "connected": False,
        "sched": None,
    }
    assert wire(M.Recording(id=2, by="teacher", title=None)) == {
        "type": "recording",
        "id": 2,
        "by": "teacher",
        "title": None,
        "state": "recording",
    }
    assert (
        wire(M.Recording(id=2, by="teacher", state="stopped", stopped_by="performer"))["stopped_by"]
        == "performer"
    )
    assert wire(M.CueAnnounce(kind="tick", bpm=120.0, t=None, by="teacher")) == {
        "type": "cue",
        "kind": "tick",
        "bpm": 120.0,
        "t": None,
        "by": "teacher",
        "announce": True,
    }
    w = wire(M.welcome("listener", "main", {}, 5, {}, None, False, {}))
    assert list(w) == [
        "type",
        "version",
        "role",
        "room",
        "may_send",
        "instrument",
        "last_seq",
        "engine",
        "recording",
        "state_stream",
        "limits",
    ]
    assert w["may_send"] == ["ping", "subscribe", "resync"] and w["version"] == 1
    page = json.loads(M.strikes_page(1, 1, None, 7, [M.dumps(M.Strike.of(STRIKE, "r", 7, 1.0))]))
    assert page["type"] == "strikes" and page["next_seq"] is None
    assert page["strikes"][0]["seq"] == 7


def test_one_dumps_and_one_finite_helper() -> None:
    assert M.dumps is link.dumps and M.jsonable is link.jsonable
    assert not hasattr(M, "finite")
    assert (
        link.dumps({"x": float("nan"), "y": np.float32(0.5), "z": np.arange(2)})
        == '{"x":null,"y":0.5,"z":[0,1]}'
    )
    # a lone surrogate (a browser's, echoed in an error) is written escaped, as JSON allows
    assert (
        link.dumps(M.Error(message="'\ud800'"))
        == '{"type":"error","message":"\'\\ud800\'","in_reply_to":null}'
    )
    assert link.dumps({"t": "鐘"}) == '{"t":"鐘"}'  # else UTF-8
    assert link.jsonable(float("inf")) is None and link.jsonable(1.5) == 1.5
    assert link.jsonable({"a": [np.float64("nan"), 2]}) == {"a": [None, 2]}
    assert link.jsonable(link.Fault(t=1.0, raised=[], cleared=[])) == {
        "type": "fault",
        "t": 1.0,
        "raised": [],
        "cleared": [],
    }


def test_link_messages_round_trip_and_refuse_by_name() -> None:
    assert link.decode_engine(link.dumps(STRIKE)) == STRIKE
    assert STRIKE["bell"] == 28 and STRIKE.get("nothing") is None and STRIKE.type == "strike"
    assert dict(STRIKE)["type"] == "strike"
    timer = link.Fault(t=1.0, raised=["TIMER"], cleared=[], missed_ticks=3)
    assert json.loads(link.dumps(timer)) == {
        "type": "fault",
        "t": 1.0,
        "raised": ["TIMER"],
        "cleared": [],
        "missed_ticks": 3,
    }
    assert link.decode_engine(link.dumps(timer)) == timer
    assert link.decode_command('{"type":"force","bell":4,"action":"release"}') == link.ForceCommand(
        bell=4, action="release", force_n=0.0
    )
    refused: list[tuple[dict[str, Any], str]] = [
        ({"type": "force", "bell": 4, "action": "press"}, "force: 'force_n' is required"),
        ({"type": "force", "bell": 4, "action": "press", "force_n": 1e6}, "$.force_n"),
        ({"type": "stroke", "bell": 0, "peak_n": 1.0, "press_s": 0.1}, "$.bell"),
        ({"type": "note", "key": 4, "velocity": True}, "$.velocity"),
        ({"type": "nonsense"}, "nonsense"),
    ]
    for bad, needle in refused:
        with pytest.raises(link.LinkError, match=re.escape(needle)):
            link.decode_command(bad)
    with pytest.raises(link.LinkError, match="expected 'hello' first"):
        link.parse_hello(link.dumps(STRIKE))
    with pytest.raises(link.LinkError, match="link version 2"):
        link.parse_hello(
            '{"type":"hello","version":2,"token":"t","engine":"e","profile":"p","bells":[1]}'
        )


def test_a_browser_command_is_the_links_command() -> None:
    msg = M.parse('{"type":"force","bell":4,"action":"hold"}', "performer")
    assert M.to_engine(msg) == link.ForceCommand(bell=4, action="hold", force_n=0.0)
    cue = M.parse('{"type":"cue","kind":"metronome","bpm":90}', "teacher")
    assert M.to_engine(cue) == link.CueCommand(kind="metronome", bpm=90.0)


def test_every_client_type_has_a_model_and_a_role() -> None:
    assert set(M._client_models()) == set(M.CLIENT_TYPES)
    allowed = {t for types in M.PERMISSIONS.values() for t in types}
    assert allowed == set(M.CLIENT_TYPES)


@pytest.mark.parametrize(
    "role,kind,ok",
    [
        ("performer", "force", True),
        ("listener", "force", False),
        ("teacher", "force", False),
        ("teacher", "cue", True),
        ("performer", "cue", False),
        ("listener", "ping", True),
        ("editor", "recording", False),
        ("teacher", "recording", True),
    ],
)
def test_permissions(role: str, kind: str, ok: bool) -> None:
    examples: dict[str, dict[str, Any]] = {
        "force": {"bell": 4, "action": "press", "force_n": 20.0},
        "cue": {"kind": "tick"},
        "ping": {"id": 1, "client_t": 0.5},
        "recording": {"action": "start"},
    }
    text = json.dumps({"type": kind, **examples[kind]})
    if ok:
        assert M.parse(text, role).type == kind
    else:
        with pytest.raises(M.MessageError, match=f"a {role} may not send '{kind}'"):
            M.parse(text, role)


@pytest.mark.parametrize(
    "text,needle",
    [
        ("{", "not JSON"),
        ("[1]", "JSON object with a string 'type'"),
        ('{"type": "fly"}', "unknown message type 'fly'"),
        ('{"type": "force", "bell": 0, "action": "press"}', "force: 'bell'"),
        ('{"type": "force", "bell": 4, "action": "shove"}', "force: 'action'"),
        ('{"type": "force", "bell": 4, "action": "press", "force_n": 1e9}', "force: 'force_n'"),
        (
            '{"type": "force", "bell": 4, "action": "press", "force_n": 5, "extra": 1}',
            "force: 'extra'",
        ),
        ('{"type": "stroke", "bell": 4, "peak_n": 10, "press_s": NaN}', "stroke: 'press_s'"),
        ('{"type": "force", "bell": "4", "action": "press"}', "force: 'bell'"),
    ],
)
def test_refusals_name_what_is_wrong(text: str, needle: str) -> None:
    with pytest.raises(M.MessageError) as e:
        M.parse(text, "performer")
    assert needle in str(e.value)


@pytest.mark.parametrize("action", ["press", "drag"])
def test_a_press_or_drag_without_a_force_is_refused_by_name(action: str) -> None:
    """Not taken as 0 N: a press needs its force."""
    with pytest.raises(M.MessageError) as e:
        M.parse(json.dumps({"type": "force", "bell": 4, "action": action}), "performer")
    assert str(e.value) == f"force: 'force_n' field required to {action}"
    with pytest.raises(M.MessageError, match="force: 'force_n' input should be a valid number"):
        M.parse(
            json.dumps({"type": "force", "bell": 4, "action": action, "force_n": None}), "performer"
        )
    msg = M.parse(
        json.dumps({"type": "force", "bell": 4, "action": action, "force_n": 0}), "performer"
    )
    assert msg.force_n == 0.0  # a force of 0 N said outright is a force


@pytest.mark.parametrize("action", ["hold", "release"])
def test_hold_and_release_need_no_force(action: str) -> None:
    msg = M.parse(json.dumps({"type": "force", "bell": 4, "action": action}), "performer")
    assert msg.model_dump() == {"type": "force", "bell": 4, "action": action, "force_n": 0.0}


def test_oversize_is_refused() -> None:
    text = json.dumps({"type": "ping", "id": 1, "client_t": 0.0, "pad": "x" * M.MAX_MESSAGE_BYTES})
    with pytest.raises(M.MessageError, match="exceeds"):
        M.parse(text, "listener")


json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=20),
    lambda inner: (
        st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4)
    ),
    max_leaves=12,
)


@settings(max_examples=300, deadline=None)
@given(
    st.sampled_from(M.CLIENT_TYPES),
    st.dictionaries(
        st.sampled_from(
            [
                "bell",
                "action",
                "force_n",
                "peak_n",
                "press_s",
                "key",
                "velocity",
                "id",
                "client_t",
                "state",
                "from_seq",
                "kind",
                "bpm",
                "title",
                "x",
            ]
        ),
        json_values,
        max_size=5,
    ),
    st.sampled_from(M.ROLES),
)
def test_fuzzed_messages_parse_or_are_refused_cleanly(
    kind: str, fields: dict[str, object], role: str
) -> None:
    text = json.dumps({**fields, "type": kind})
    try:
        msg = M.parse(text, role)
    except M.MessageError as e:
        assert str(e)
    else:
        assert msg.type == kind and kind in M.PERMISSIONS[role]
