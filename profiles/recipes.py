"""How each shipped profile is built from its bell list: ``build(id)`` regenerates it, and a test
checks that the checked-in ``profiles/<id>.json`` is exactly what this gives."""

from __future__ import annotations

from importlib import resources
from pathlib import Path
from typing import Any

from .calibrate import calibrate
from .generate import generate
from .store import Instrument

RECIPES: dict[str, dict[str, Any]] = {
    "canberra": dict(
        source="canberra_bells.csv",
        name="National Carillon, Canberra",
        place="Aspen Island, Canberra, Australia",
        transposition_semitones=-1,
        reference_bell=4,
        # MODEL.md §5: bell 9's sweep (0.8 N/cm both ways, down 1 N above up), bells 4 and 7
        # "in periodic motion for as long as 3 seconds"
        targets=dict(
            sweep=dict(bell=9, speed_m_s=0.0035, slope_n_per_m=80.0, offset_n=1.0),
            free_motion=[dict(bell=4, moving_s=3.0), dict(bell=7, moving_s=3.0)],
        ),
        notes=[
            "55-bell state (2004-2019): bourdon F#3 (6 t, stated), top C#8 (7 kg, stated); "
            "other weights, diameters and clapper masses are estimates (canberra_bells.csv).",
            "Spring layout from the Wollongong papers: forward 1-27, none 28-34, return "
            "35-55. Calibrated to MODEL.md §4 (bell 4: 10 N at the baton, clapper on the "
            "bell 155 N without its spring).",
        ],
    ),
    "loughborough": dict(
        source="loughborough_bells.csv",
        name="Loughborough War Memorial Carillon",
        place="Queen's Park, Loughborough, England",
        transposition_semitones=-4,
        reference_bell=None,
        notes=[
            "47 Taylor bells (1923): bourdon G#3 4,210 kg (stated), sounding A3 and B3 "
            "absent; other weights are estimates (loughborough_bells.csv).",
            "Spring layout by weight as at Canberra (forward from 100 kg, none from 45 kg, "
            "return above); forward springs shaped like Canberra bell 4's.",
        ],
    ),
}


def source_path(id: str) -> Path:
    return Path(str(resources.files("profiles") / "sources" / RECIPES[id]["source"]))


def build(id: str) -> Instrument:
    """Generate and calibrate shipped profile ``id`` from its bell list."""
    r = dict(RECIPES[id])
    src = source_path(id)
    del r["source"]
    inst = generate(src, id=id, **r)
    calibrated, _fit = calibrate(inst)
    return calibrated
