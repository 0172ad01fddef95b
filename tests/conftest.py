"""Shared settings: quiet Warp, CPU only, a per-session object-asset cache."""

import importlib.util
import os
from pathlib import Path

import pytest

os.environ.setdefault("CONQUER_CACHE", os.path.join(os.path.dirname(__file__), "..", ".pytest_cache", "conquer"))


@pytest.fixture(scope="session", autouse=True)
def quiet_warp():
    from conquer_sim import quiet_warp

    quiet_warp()
    yield


def load_benchmark(name: str):
    """The script `benchmarks/<name>.py` as a module (the scripts are not a package)."""
    spec = importlib.util.spec_from_file_location(name, Path(__file__).resolve().parents[1] / "benchmarks"
                                                  / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module
