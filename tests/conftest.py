"""Shared fixtures: a per-session compiled-library cache and store, and the demo preset's flight."""

from __future__ import annotations

import os

import pytest

from cop_app.config import load_preset


@pytest.fixture(scope="session", autouse=True)
def _cache_env(tmp_path_factory):
    """Compiled libraries go to $COP_STUDIO_CACHE when set (CI keeps one across tests)."""
    os.environ.setdefault("COP_STUDIO_CACHE", str(tmp_path_factory.mktemp("cop-cache")))
    yield


@pytest.fixture(scope="session")
def demo_preset():
    return load_preset("demo")


@pytest.fixture(scope="session")
def paper_preset():
    return load_preset("paper")


@pytest.fixture(scope="session")
def demo_flight(demo_preset):
    from cop_app.core.flight import get_flight

    return get_flight(demo_preset)
