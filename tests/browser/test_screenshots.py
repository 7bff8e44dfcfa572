"""``carillon screenshots`` remakes the pages' pictures from a real run."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from server.cli import main


def test_the_command_shoots_a_page_from_a_real_run(tmp_path: Path,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["screenshots", "--out", str(tmp_path), "listener"]) == 0
    shot = tmp_path / "listener.png"
    assert capsys.readouterr().out.split() == [str(shot)]
    pixels = np.asarray(Image.open(shot).convert("RGB"))
    assert pixels.shape[1] == 1280 and pixels.shape[0] >= 700
    assert len(np.unique(pixels.reshape(-1, 3), axis=0)) > 100  # a drawn page, not a blank


def test_an_unknown_page_is_named(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["screenshots", "--out", str(tmp_path), "organ"]) == 2
    assert "unknown page(s) organ" in capsys.readouterr().err
    assert not list(tmp_path.iterdir())
