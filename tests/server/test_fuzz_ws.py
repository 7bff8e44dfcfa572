"""The browsers' WebSocket fuzzed harder than
``test_rooms_inprocess.test_fuzzed_input_never_breaks_the_server``: arbitrary nested JSON,
messages at and over the 64 KiB limit, nesting 10,000 deep, awkward unicode and numbers,
duplicate keys, and every field of every known type given a value of the wrong type, for every
role, against the whole app served in this process with its engine child
(``tests/server/inprocess.py``). Each refused message gets one ``error`` naming the field or the
reason; the connection stays open; the room plays on; the server logs no error and no
traceback."""

from __future__ import annotations

import json
from collections.abc import Iterator
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from server.app import messages as M

from .inprocess import Site, serve_with_engine
from .serving import play
from .wsclient import Peer

ROLES = M.ROLES
NOT_AN_OBJECT = "a message is a JSON object with a string 'type'"


@pytest.fixture(scope="module")
def site(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Site]:
    """The app with its default room's engine child (the room plays on: strikes); at the end it
    has logged no error and no traceback, and its engine never exited."""
    with serve_with_engine(tmp_path_factory.mktemp("fuzz_ws")) as s:
        yield s


@pytest.fixture(scope="module")
def peers(site: Site) -> Iterator[dict[str, Peer]]:
    """One connection per role for the whole module: every example must leave it open."""
    made = {r: site.peer(r) for r in ROLES}
    for p in made.values():
        p.wait_for("welcome")
    yield made
    for p in made.values():
        p.close()


def _exchange(p: Peer, texts: list[str]) -> list[dict[str, Any]]:
    """Send the texts, then a ping; everything the server answered in between."""
    start = len(p.messages)
    for t in texts:
        p.ws.send(t)
    pong = p.round_trip()
    with p.changed:
        got = p.messages[start:]
    assert not p.closed.is_set(), (p.close_code, p.close_reason)
    return [m for m in got if m is not pong]


def _errors(p: Peer, texts: list[str]) -> list[str]:
    answered = _exchange(p, texts)
    errors = [m["message"] for m in answered if m["type"] == "error"]
    assert all(isinstance(e, str) and e for e in errors)
    assert not [e for e in errors if "failed inside the server" in e or "rate limit" in e]
    return errors


json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False) | st.text(max_size=20),
    lambda inner: (
        st.lists(inner, max_size=5) | st.dictionaries(st.text(max_size=8), inner, max_size=5)
    ),
    max_leaves=30,
)


@settings(
    max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(role=st.sampled_from(ROLES), values=st.lists(json_values, min_size=1, max_size=8))
def test_arbitrary_json_values_are_refused_by_shape(
    peers: dict[str, Peer], role: str, values: list[Any]
) -> None:
    # a bare value, or an object without a string 'type': one error each, saying so
    texts = [
        json.dumps(v)
        for v in values
        if not (isinstance(v, dict) and isinstance(v.get("type"), str))
    ]
    errors = _errors(peers[role], texts)
    assert errors == [NOT_AN_OBJECT] * len(texts)


@settings(
    max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    role=st.sampled_from(ROLES),
    kind=st.sampled_from(M.CLIENT_TYPES),
    field=st.text(min_size=1, max_size=12).filter(lambda f: f != "type"),
    value=json_values,
)
def test_arbitrary_extra_fields_are_named(
    peers: dict[str, Peer], role: str, kind: str, field: str, value: Any
) -> None:
    fields = M._client_models()[kind].model_fields
    if field in fields:
        return  # an arbitrary value for a real field: test_wrong_types_are_named covers them
    errors = _errors(peers[role], [json.dumps({"type": kind, field: value})])
    assert len(errors) == 1
    if kind in M.PERMISSIONS[role]:
        # the first problem pydantic reports: a missing field or the extra one, named
        assert errors[0].startswith(f"{kind}: '") and (
            "extra" in errors[0] or "required" in errors[0]
        ), errors[0]
    else:
        assert f"may not send '{kind}'" in errors[0]


# a value of every JSON type that a field of each Python type must not take (strict models)
WRONG: dict[str, list[Any]] = {
    "int": ["7", 1.5, True, None, [1], {"a": 1}],
    "float": ["1.0", True, None, [1.0], {"a": 1.0}, "NaN"],
    "bool": [1, 0, "true", None, [True]],
    "str": [1, 2.5, False, None, ["press"], {"a": "b"}],
}
VALID: dict[str, dict[str, Any]] = {
    "ping": {"id": 1, "client_t": 0.0},
    "subscribe": {"state": True},
    "resync": {"from_seq": 1},
    "force": {"bell": 28, "action": "press", "force_n": 10.0},
    "stroke": {"bell": 28, "peak_n": 10.0, "press_s": 0.1},
    "note": {"key": 60, "velocity": 64},
    "cue": {"kind": "tick", "bpm": 120.0},
    "recording": {"action": "stop", "title": "x"},
}
FIELD_TYPES = {
    "id": "int",
    "client_t": "float",
    "state": "bool",
    "from_seq": "int",
    "bell": "int",
    "action": "str",
    "force_n": "float",
    "peak_n": "float",
    "press_s": "float",
    "key": "int",
    "velocity": "int",
    "kind": "str",
    "bpm": "float",
    "title": "str",
}


def _wrong_type_cases() -> list[tuple[str, str, Any]]:
    cases: list[tuple[str, str, Any]] = []
    for kind, fields in VALID.items():
        assert set(fields) == set(M._client_models()[kind].model_fields) - {"type"}
        for name in fields:
            for bad in WRONG[FIELD_TYPES[name]]:
                if name == "title" and bad is None:
                    continue  # a recording's title is optional
                cases.append((kind, name, bad))
    return cases


WRONG_TYPE_CASES = _wrong_type_cases()


@pytest.mark.parametrize("role", ROLES)
def test_wrong_types_are_named(peers: dict[str, Peer], role: str) -> None:
    p = peers[role]
    mine = [c for c in WRONG_TYPE_CASES if c[0] in M.PERMISSIONS[role]]
    for i in range(0, len(mine), 20):  # in batches well under the rate limit's burst
        chunk = mine[i : i + 20]
        texts = [json.dumps({"type": k, **VALID[k], name: bad}) for k, name, bad in chunk]
        errors = _errors(p, texts)
        assert len(errors) == len(chunk)
        for (kind, name, bad), err in zip(chunk, errors, strict=True):
            assert err.startswith(f"{kind}: '{name}' "), (kind, name, bad, err)
    others = [k for k in M.CLIENT_TYPES if k not in M.PERMISSIONS[role]]
    errors = _errors(p, [json.dumps({"type": k, **VALID[k], "bell": "x"}) for k in others])
    assert len(errors) == len(others)
    for k, err in zip(others, errors, strict=True):
        assert err.startswith(f"a {role} may not send '{k}'"), err


def _padded(total_bytes: int, char: str) -> str:
    """A ping with an extra ``pad`` field, ``total_bytes`` long in UTF-8."""
    head = '{"type":"ping","id":1,"client_t":0,"pad":"'
    room = total_bytes - len(head) - 2
    width = len(char.encode())
    text = head + char * (room // width) + "x" * (room % width) + '"}'
    assert len(text.encode()) == total_bytes
    return text


@settings(
    max_examples=16, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    role=st.sampled_from(ROLES),
    size=st.integers(M.MAX_MESSAGE_BYTES - 64, M.MAX_MESSAGE_BYTES + 64)
    | st.sampled_from([M.MAX_MESSAGE_BYTES, M.MAX_MESSAGE_BYTES + 1, 500_000]),
    char=st.sampled_from(["x", "é", "\u202e", "鐘", "\U0001f514"]),
)
def test_messages_near_and_over_the_size_limit(
    peers: dict[str, Peer], role: str, size: int, char: str
) -> None:
    errors = _errors(peers[role], [_padded(size, char)])
    if size <= M.MAX_MESSAGE_BYTES:  # parsed: the extra field is named
        assert errors == ["ping: 'pad' extra inputs are not permitted"]
    else:  # counted in bytes, not characters
        assert errors == [f"message of {size} bytes exceeds {M.MAX_MESSAGE_BYTES}"]


def test_a_frame_over_a_mebibyte_closes_that_connection_only(
    site: Site, peers: dict[str, Peer]
) -> None:
    big = site.peer("listener")
    try:
        big.wait_for("welcome")
        big.send(_padded((1 << 20) + 1, "x"))
        assert big.wait_closed() == M.CLOSE_CODES["too_big"] == 1009
    finally:
        big.close()
    for p in peers.values():  # the others carry on
        assert p.round_trip()["type"] == "pong"


def _deep(open_: str, close: str, depth: int) -> str:
    return open_ * depth + close * depth


DEEP = "not JSON: nested too deeply"
HAND_BUILT: list[tuple[str, str]] = [
    # (text, what the one error must contain; "" for no error at all)
    (_deep("[", "]", 10_000), DEEP),
    ('{"a":' * 10_000 + "1" + "}" * 10_000, DEEP),
    ('{"type":"ping","id":' + _deep("[", "]", 5_000) + ',"client_t":0}', DEEP),
    ('{"type":"ping","id":1,"client_t":0,"x":' + '{"a":' * 2_000 + "0" + "}" * 2_000 + "}", DEEP),
    ('{"type":"ping","id":' + "9" * 5_000 + ',"client_t":0}', "not JSON: Exceeds the limit"),
    ('{"type":"ping","id":1,"client_t":1e400}', "ping: 'client_t' input should be a finite"),
    ('{"type":"ping","id":1e400,"client_t":0}', "ping: 'id' input should be a valid integer"),
    ('{"type":"ping","id":1,"client_t":-1e400}', "ping: 'client_t' input should be a finite"),
    ('{"type":"ping","id":1,"client_t":NaN}', "ping: 'client_t' input should be a finite"),
    ('{"type":"ping","id":1,"client_t":Infinity}', "ping: 'client_t' input should be a finite"),
    (
        '{"type":"ping","id":' + str(10**300) + ',"client_t":0}',
        "ping: 'id' input should be less than or equal to",
    ),
    ('{"type":"ping","id":-1,"client_t":0}', "ping: 'id' input should be greater than or equal"),
    ('{"type":"resync","from_seq":' + str(2**64) + "}", "resync: 'from_seq' input should be"),
    ('{"type":"\\ud800"}', "unknown message type '\\ud800'"),
    ('{"type":"\\udfff\\ud800x"}', "unknown message type"),
    ('{"type":"\\u202eping"}', "unknown message type '\\u202eping'"),
    ('{"type":"ping\\u0000"}', "unknown message type 'ping\\x00'"),
    ('{"type":"' + "\u05e9\u05dc\u05d5\u05dd" * 50 + '"}', "unknown message type"),
    ('{"type":"ping","id":1,"client_t":"\\ud800"}', "ping: 'client_t' input should be"),
    ('{"type":"recording","action":"stop","title":"\\ud800"}', "recording: 'title'"),
    ('{"type":"ping","type":5}', NOT_AN_OBJECT),  # duplicate keys: the last one counts
    ('{"type":5,"type":"warp"}', "unknown message type 'warp'"),
    ('{"type":"ping","id":1,"id":"one","client_t":0}', "ping: 'id' input should be"),
    ("\ufeff{}", "not JSON"),
    ("", "not JSON"),
    ("[]", NOT_AN_OBJECT),
    ('{"type":"ping","id":1,"client_t":0}' * 2, "not JSON"),
    ('{"type":"ping","id":1,"client_t":0,}', "not JSON"),
    ("\u0000", "not JSON"),
    # accepted, and answered with a pong: -0, a value repeated, NUL and RTL in a key's text
    ('{"type":"ping","id":-0,"client_t":-0.0}', ""),
    ('{"type":"ping","id":"x","id":3,"client_t":1e-320}', ""),
]


@pytest.mark.parametrize("role", ROLES)
def test_hand_built_nasties(peers: dict[str, Peer], role: str) -> None:
    p = peers[role]
    for text, needle in HAND_BUILT:
        answered = _exchange(p, [text])
        errors = [m["message"] for m in answered if m["type"] == "error"]
        kind = needle.split(":", 1)[0]
        if kind in M.CLIENT_TYPES and kind not in M.PERMISSIONS[role]:
            needle = f"a {role} may not send '{kind}'"  # the role is checked first
        if needle:
            assert len(errors) == 1 and needle in errors[0], (text[:80], errors)
            assert all(len(e) < 1000 for e in errors)  # the error does not echo the input
        else:  # (what the room sends anyway, a health every 0.5 s, is no answer)
            replies = [m["type"] for m in answered if m["type"] in ("pong", "error")]
            assert errors == [] and replies == ["pong"], answered


def test_unicode_titles_are_kept_and_the_room_plays_on(site: Site, peers: dict[str, Peer]) -> None:
    performer, listener = peers["performer"], peers["listener"]
    title = "\u202e\u05e9\u05dc\u05d5\u05dd \u0000 <b>鐘</b> \U0001f514"
    performer.send({"type": "recording", "action": "start", "title": title})
    started = performer.wait_for("recording", lambda m: m.get("state") == "recording")
    assert started["title"] == title and started["by"] == "performer", started
    seq = max((m["seq"] for m in listener.of("strike")), default=0)
    play(performer, 12)
    heard = listener.wait_for("strike", lambda m: m["bell"] == 12 and m["seq"] > seq)
    assert heard["source"] == "engine"
    performer.send({"type": "recording", "action": "stop"})
    performer.round_trip()
    for p in peers.values():
        p.round_trip()
        assert not p.closed.is_set()
    assert site.alive()
