"""Fixtures shared by the test files. pytest puts this folder on sys.path (rootdir-relative
imports, no package), so test files also import fake_store, realdata and each other by name."""
from __future__ import annotations

import pytest

from fake_store import make_fake_store


@pytest.fixture(scope="session")
def fake_store(tmp_path_factory):
    """fake_store(name="fake.zarr", **kw): a new fake store (tests/fake_store.py's make_fake_store
    arguments) in a fresh temporary folder; session-scoped, so module fixtures can build on it."""
    def make(name: str = "fake.zarr", **kw):
        return make_fake_store(tmp_path_factory.mktemp("fake") / name, **kw)
    return make
