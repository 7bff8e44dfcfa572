"""What a shared room sends through Redis, as bytes and back (pure).

* A stream entry: a numbered strike (``kind`` ``strike``, ``seq``, ``text``: the message every
  client gets, as it is sent) or the end of one (``kind`` ``end``, ``seq`` of the strike it ends,
  ``text`` the ``strike_end``, ``whole`` the strike made whole, as a resync hands it out); ``by``:
  the process that added it.
* An event of the room's pub/sub: the text of a broadcast and the roles it is for (None: all).
* A command for the owner's engine: the sender's role and its message, validated again there.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class Entry:
    kind: str  # "strike" or "end"
    seq: int
    text: str
    whole: str = ""  # of an "end": the strike it ends, whole
    by: str = ""  # the process that added it (its clients had it at once)

    def args(self) -> list[str]:
        """Four arguments of the fenced XADD (``share.PUBLISH``)."""
        return [self.kind, str(self.seq), self.text, self.whole]

    @classmethod
    def read(cls, fields: Mapping[Any, Any]) -> Entry:
        """An entry as the stream gives it back (its fields' names and values as bytes)."""
        return cls(
            _text(fields[b"kind"]),
            int(fields[b"seq"]),
            _text(fields[b"text"]),
            _text(fields.get(b"whole", b"")),
            _text(fields.get(b"by", b"")),
        )


def _text(value: bytes | str) -> str:
    return value.decode() if isinstance(value, bytes) else value


def event(text: str, roles: tuple[str, ...] | None) -> bytes:
    return json.dumps({"roles": roles, "text": text}).encode()


def read_event(data: bytes | str) -> tuple[str, tuple[str, ...] | None]:
    raw = json.loads(data)
    roles = raw.get("roles")
    return str(raw["text"]), None if roles is None else tuple(roles)


def command(role: str, text: str) -> bytes:
    return json.dumps({"role": role, "text": text}).encode()


def read_command(data: bytes | str) -> tuple[str, str]:
    raw = json.loads(data)
    return str(raw["role"]), str(raw["text"])
