"""The browser message schema: validation, permissions, and the generated JavaScript."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from server import messages as M

ROOT = Path(__file__).resolve().parents[2]


def test_generated_javascript_is_in_sync() -> None:
    on_disk = (ROOT / "web" / "js" / "protocol.js").read_text(encoding="utf-8")
    assert on_disk == M.javascript(), "run: python -m server.messages > web/js/protocol.js"


def test_every_client_type_has_a_model_and_a_role() -> None:
    assert set(M._client_models()) == set(M.CLIENT_TYPES)
    allowed = {t for types in M.PERMISSIONS.values() for t in types}
    assert allowed == set(M.CLIENT_TYPES)


@pytest.mark.parametrize("role,kind,ok", [
    ("performer", "force", True), ("listener", "force", False), ("teacher", "force", False),
    ("teacher", "cue", True), ("performer", "cue", False), ("listener", "ping", True),
    ("editor", "recording", False), ("teacher", "recording", True),
])
def test_permissions(role: str, kind: str, ok: bool) -> None:
    examples = {"force": {"bell": 4, "action": "press", "force_n": 20.0},
                "cue": {"kind": "tick"}, "ping": {"id": 1, "client_t": 0.5},
                "recording": {"action": "start"}}
    text = json.dumps({"type": kind, **examples[kind]})
    if ok:
        assert M.parse(text, role).type == kind
    else:
        with pytest.raises(M.MessageError, match=f"a {role} may not send '{kind}'"):
            M.parse(text, role)


@pytest.mark.parametrize("text,needle", [
    ("{", "not JSON"),
    ("[1]", "JSON object with a string 'type'"),
    ('{"type": "fly"}', "unknown message type 'fly'"),
    ('{"type": "force", "bell": 0, "action": "press"}', "force: 'bell'"),
    ('{"type": "force", "bell": 4, "action": "shove"}', "force: 'action'"),
    ('{"type": "force", "bell": 4, "action": "press", "force_n": 1e9}', "force: 'force_n'"),
    ('{"type": "force", "bell": 4, "action": "press", "force_n": 5, "extra": 1}',
     "force: 'extra'"),
    ('{"type": "stroke", "bell": 4, "peak_n": 10, "press_s": NaN}', "stroke: 'press_s'"),
    ('{"type": "force", "bell": "4", "action": "press"}', "force: 'bell'"),
])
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
        M.parse(json.dumps({"type": "force", "bell": 4, "action": action, "force_n": None}),
                "performer")
    msg = M.parse(json.dumps({"type": "force", "bell": 4, "action": action, "force_n": 0}),
                  "performer")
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
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner,
                                                                max_size=4),
    max_leaves=12)


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(M.CLIENT_TYPES), st.dictionaries(
    st.sampled_from(["bell", "action", "force_n", "peak_n", "press_s", "key", "velocity", "id",
                     "client_t", "state", "from_seq", "kind", "bpm", "title", "x"]),
    json_values, max_size=5), st.sampled_from(M.ROLES))
def test_fuzzed_messages_parse_or_are_refused_cleanly(kind: str, fields: dict[str, object],
                                                      role: str) -> None:
    text = json.dumps({**fields, "type": kind})
    try:
        msg = M.parse(text, role)
    except M.MessageError as e:
        assert str(e)
    else:
        assert msg.type == kind and kind in M.PERMISSIONS[role]
