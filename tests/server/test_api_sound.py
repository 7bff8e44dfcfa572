"""``GET /api/rooms/{room}/sound`` on a small app: any role of the room reads the voices, the
refusals name why, and the document holds what ``server.sound.model`` computes (the browser's
recomputation of the modes from it is checked in Chromium by tests/browser/test_sound_parity.py).
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pytest
from fastapi import FastAPI
from starlette.exceptions import StarletteDeprecationWarning

import profiles
from server.app import api_sound
from server.app.auth import ROLES, Authority
from server.app.settings import Settings
from server.sound import model as sound

with warnings.catch_warnings():  # starlette 1.x asks for httpx2; httpx is what we have
    warnings.simplefilter("ignore", StarletteDeprecationWarning)
    from fastapi.testclient import TestClient


class Rooms:
    """Stands in for the RoomManager: rooms by id, each with its instrument."""

    def __init__(self, **rooms: profiles.Instrument) -> None:
        self.rooms = {k: SimpleNamespace(instrument=v) for k, v in rooms.items()}

    def get(self, room: str) -> Any:
        return self.rooms.get(room)

    async def find(self, room: str) -> Any:  # (a RoomManager's: no cluster here)
        return self.get(room)


@pytest.fixture(scope="module")
def canberra() -> profiles.Instrument:
    return profiles.load("canberra")


@pytest.fixture(scope="module")
def loughborough() -> profiles.Instrument:
    return profiles.load("loughborough")


class Api:
    def __init__(self, tmp_path: Path, rooms: Rooms) -> None:
        app = FastAPI()
        app.state.settings = Settings(data_dir=tmp_path, port=8000)
        app.state.authority = Authority("secret", 3600)
        app.state.rooms = rooms
        app.include_router(api_sound.router)
        self.app = app
        self.client = TestClient(app)

    def auth(self, role: str, room: str = "main") -> dict[str, str]:
        return {"Authorization": f"Bearer {self.app.state.authority.issue(role, room)}"}


@pytest.fixture
def api(tmp_path: Path, canberra: profiles.Instrument) -> Api:
    return Api(tmp_path, Rooms(main=canberra))


def test_every_role_gets_the_voices(api: Api, canberra: profiles.Instrument) -> None:
    expect = json.loads(json.dumps(sound.voices(canberra)))
    for role in ROLES:
        r = api.client.get("/api/rooms/main/sound", headers=api.auth(role))
        assert r.status_code == 200, (role, r.text)
        assert r.headers["content-type"] == "application/json"
        assert r.json() == expect
    # the token may come as a query parameter too (as on the pages' links)
    token = api.app.state.authority.issue("listener", "main")
    assert api.client.get(f"/api/rooms/main/sound?token={token}").json() == expect


def test_refusals_say_why(api: Api) -> None:
    r = api.client.get("/api/rooms/main/sound")
    assert r.status_code == 401 and "no token" in r.json()["detail"]
    r = api.client.get("/api/rooms/main/sound", headers={"Authorization": "Bearer forged"})
    assert r.status_code == 401 and "not one this server signed" in r.json()["detail"]
    r = api.client.get("/api/rooms/nave/sound", headers=api.auth("listener", "nave"))
    assert r.status_code == 404 and r.json()["detail"] == "there is no room 'nave'"
    r = api.client.get("/api/rooms/nave/sound", headers=api.auth("editor"))
    assert r.status_code == 403 and "not 'nave'" in r.json()["detail"]
    r = api.client.get(
        "/api/rooms/main/sound",
        headers={**api.auth("listener"), "Origin": "http://elsewhere.example"},
    )
    assert r.status_code == 403 and "origin" in r.json()["detail"]


def test_a_new_instrument_gives_new_voices(
    tmp_path: Path, canberra: profiles.Instrument, loughborough: profiles.Instrument
) -> None:
    rooms = Rooms(main=canberra, lesson=canberra)
    api = Api(tmp_path, rooms)
    first = api.client.get("/api/rooms/main/sound", headers=api.auth("listener")).json()
    assert first["instrument"] == "canberra" and len(first["bells"]) == 55
    rooms.rooms["main"].instrument = loughborough  # a profile applied to the room
    second = api.client.get("/api/rooms/main/sound", headers=api.auth("listener")).json()
    assert second["instrument"] == "loughborough" and len(second["bells"]) == 47
    lesson = api.client.get("/api/rooms/lesson/sound", headers=api.auth("teacher", "lesson")).json()
    assert lesson == first


@pytest.mark.parametrize("name", ["canberra", "loughborough"])
def test_the_voices_hold_what_sound_computes(name: str) -> None:
    inst = profiles.load(name)
    v = sound.voices(inst)
    assert v["version"] == sound.VOICES_VERSION and v["instrument"] == inst.id
    assert v["model"] == {
        k: getattr(sound, k)
        for k in (
            "NOMINAL_AMPLITUDE",
            "SPLASH_Q",
            "SPLASH_MIN_S",
            "SPLASH_MAX_S",
            "DROP_BELOW_DB",
            "CULL_DB",
            "NYQUIST_SHARE",
            "TOP_OCTAVE_SEMITONES",
        )
    }
    ac = inst.acoustics
    drawn = {"beat_hz", "doublet_db"}  # the bells' own draws come per bell instead
    assert v["acoustics"]["partials"] == [p.model_dump(exclude=drawn) for p in ac.partials]
    for key in ("t60_max_s", "splash_db", "splash_s", "resting_damping_factor"):
        assert v["acoustics"][key] == getattr(ac, key)
    assert [b["bell"] for b in v["bells"]] == [b.bell for b in inst.bells]
    for entry, bell in zip(v["bells"], inst.bells, strict=True):
        assert entry["strike_hz"] == sound.strike_hz(inst, bell.bell)
        assert entry["top_octave"] == sound.in_top_octave(inst, bell.bell)
        assert entry["reference_contact_s"] == sound.reference_contact_s(inst, bell.bell)
        assert entry["t60_s"] == bell.sound.t60_s
        draws = sound.bell_draws(inst, bell.bell)
        assert entry["doublets"] == {k: list(d) for k, d in draws.doublets.items()}
        assert entry["clang"] == [list(c) for c in draws.clang]
        assert len(entry["clang"]) == ac.clang_modes
        assert set(entry["doublets"]) == {p.name for p in ac.partials if p.beat_hz}
        assert (entry["note"], entry["midi"]) == (bell.note, bell.midi)
    assert sum(b["top_octave"] for b in v["bells"]) == len(
        {b.midi for b in inst.bells if max(x.midi for x in inst.bells) - b.midi < 12}
    )
    json.dumps(v, allow_nan=False)  # plain JSON
