"""A room's profile: the instrument it plays, as its engine reads it and as pages see it, and
another profile applied to the running engine."""

from __future__ import annotations

import asyncio
from pathlib import Path
from typing import Any

import profiles
from server.app import messages as M
from server.app.rooms.engine_link import EngineLink
from server.link import protocol as link

PROFILE_APPLY_TIMEOUT_S = 5.0


def hold_forces(instrument: profiles.Instrument) -> dict[int, float]:
    """Each bell's static force at the baton tip to hold it at full stroke (N): what a page
    scales its presses by. ~40 ms for 55 bells once compiled."""
    from dynamics.analysis import static_curve

    params = profiles.to_params(instrument)
    return {
        b.bell: float(static_curve(params, i, n_points=2).hold_force_n)
        for i, b in enumerate(instrument.bells)
    }


def describe(instrument: profiles.Instrument, hold_force_n: dict[int, float]) -> dict[str, Any]:
    """The instrument as pages see it (``welcome`` and ``profile_applied``)."""
    keys = {k["bell"]: k for k in profiles.keyboard(instrument)}
    return {
        "id": instrument.id,
        "name": instrument.name,
        "place": instrument.place,
        "transposition_semitones": instrument.keyboard.transposition_semitones,
        "bells": [
            {
                "bell": b.bell,
                "note": b.note,
                "midi": b.midi,
                "key": keys[b.bell]["key"],
                "key_midi": keys[b.bell]["key_midi"],
                "sharp": keys[b.bell]["sharp"],
                "weight_kg": b.weight_kg,
                "diameter_m": b.diameter_m,
                "hold_force_n": hold_force_n.get(b.bell),
            }
            for b in instrument.bells
        ],
    }


class Profile:
    """The room's instrument, its document at ``path`` (what the engine child process loads),
    each bell's hold force, and the clavier's keys (for refusing what it has not)."""

    def __init__(self, room_id: str, instrument: profiles.Instrument, data_dir: Path) -> None:
        self.instrument = instrument
        self.path = data_dir / "rooms" / f"{room_id}.json"
        self.hold_force_n: dict[int, float] = {}  # per bell, the force to hold full stroke
        self._keys_of: profiles.Instrument | None = None
        self._key_set: frozenset[int] = frozenset()
        self._pending: asyncio.Future[link.ProfileApplied | link.Error] | None = None

    async def start(self) -> None:
        self.hold_force_n = await asyncio.to_thread(hold_forces, self.instrument)

    async def save(self, instrument: profiles.Instrument | None = None) -> None:
        """The room's profile file (the engine child reads it): ``instrument``, or the room's."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        await asyncio.to_thread(profiles.save, instrument or self.instrument, self.path)

    def describe(self) -> dict[str, Any]:
        return describe(self.instrument, self.hold_force_n)

    def _keys(self) -> frozenset[int]:
        """The clavier's written keys (kept per instrument: a performer sends many notes)."""
        if self._keys_of is not self.instrument:
            self._keys_of = self.instrument
            self._key_set = frozenset(k["key_midi"] for k in profiles.keyboard(self.instrument))
        return self._key_set

    def refusal(self, msg: Any) -> M.Error | None:
        """An error for a client's command naming a bell or key this instrument lacks."""
        kind = msg.type
        if kind in ("force", "stroke") and all(b.bell != msg.bell for b in self.instrument.bells):
            return M.error(f"{kind}: there is no bell {msg.bell} in {self.instrument.id}", kind)
        if kind == "note" and msg.key not in self._keys():
            return M.error(
                f"note: key {msg.key} is not on the clavier of {self.instrument.id}", kind
            )
        return None

    async def apply(self, instrument: profiles.Instrument, engine: EngineLink) -> str:
        """Give the running engine a new profile; how: the same bells, ``"live"`` (no
        restart); other bells (another instrument), ``"restarted"`` on it; no engine child
        process, ``"stored"``. ``ValueError`` if the engine refuses it."""
        same_bells = [b.bell for b in instrument.bells] == [b.bell for b in self.instrument.bells]
        await self.save(instrument)
        if same_bells and engine.connected:
            loop = asyncio.get_running_loop()
            self._pending = loop.create_future()
            await engine.send(link.Profile(profile=profiles.store.to_document(instrument)))
            try:
                reply = await asyncio.wait_for(self._pending, PROFILE_APPLY_TIMEOUT_S)
            finally:
                self._pending = None
            if reply["type"] == "error":
                raise ValueError(f"the engine refused the profile: {reply.get('message')}")
            how = "live"
        elif engine.process is not None:
            await engine.restart()
            how = "restarted"
        else:
            how = "stored"
        self.instrument = instrument
        self.hold_force_n = await asyncio.to_thread(hold_forces, instrument)
        return how

    def engine_reply(self, msg: link.ProfileApplied | link.Error) -> None:
        """The engine's ``profile_applied``, or an ``error``: the answer to a live apply when
        it is one to the ``profile`` command."""
        fut = self._pending
        if (
            fut is not None
            and not fut.done()
            and (msg["type"] == "profile_applied" or msg.get("command") == "profile")
        ):
            fut.set_result(msg)
