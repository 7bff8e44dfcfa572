"""``carillon screenshots`` remakes the pages' pictures from a real run."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from playwright.sync_api import Browser

from server.cli import main
from server.tools.screenshots import take


def test_a_page_is_shot_from_a_real_run(tmp_path: Path, chromium: Browser) -> None:
    # the browser of this folder's tests (one Playwright per process), as the command's own
    assert take(tmp_path, ["listener"], browser=chromium) == [tmp_path / "listener.png"]
    pixels = np.asarray(Image.open(tmp_path / "listener.png").convert("RGB"))
    assert pixels.shape[1] == 1280 and pixels.shape[0] >= 700
    assert len(np.unique(pixels.reshape(-1, 3), axis=0)) > 100  # a drawn page, not a blank


def test_an_unknown_page_is_named(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["screenshots", "--out", str(tmp_path), "organ"]) == 2
    assert "unknown page(s) organ" in capsys.readouterr().err
    assert not list(tmp_path.iterdir())
