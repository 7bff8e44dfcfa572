"""Fixtures for the bridge's tests: no test may leave a channel open."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from hw_bridge.channel import open_channels


@pytest.fixture(autouse=True)
def no_channel_left_open() -> Iterator[None]:
    """Fail any test that leaves a channel open, after closing them so the next starts clean."""
    yield
    leaked = open_channels()
    for channel in leaked:
        channel.close()
    if leaked:
        pytest.fail(f"the test left {len(leaked)} channel(s) open: {leaked}", pytrace=False)
