"""Every top-level package declares a clean public API via ``__all__``."""

from __future__ import annotations

import importlib

import pytest

PACKAGES = ["dynamics", "hw_bridge", "server", "web", "profiles"]


@pytest.mark.parametrize("name", PACKAGES)
def test_all_is_declared_and_resolves(name: str) -> None:
    module = importlib.import_module(name)
    assert hasattr(module, "__all__"), f"{name} has no __all__"
    exported = list(module.__all__)
    assert all(isinstance(item, str) for item in exported), f"{name}.__all__ holds non-strings"
    missing = [item for item in exported if not hasattr(module, item)]
    assert missing == [], f"{name}.__all__ names that do not resolve: {missing}"
    duplicates = sorted({item for item in exported if exported.count(item) > 1})
    assert duplicates == [], f"{name}.__all__ has duplicates: {duplicates}"
