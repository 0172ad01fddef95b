"""Shared settings: quiet Warp, CPU only, a per-session object-asset cache."""

import os

import pytest

os.environ.setdefault("CONQUER_CACHE", os.path.join(os.path.dirname(__file__), "..", ".pytest_cache", "conquer"))


@pytest.fixture(scope="session", autouse=True)
def quiet_warp():
    from conquer_sim import quiet_warp

    quiet_warp()
    yield
