import os

import numpy as np
import pytest

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("MPLBACKEND", "Agg")


@pytest.fixture(scope="session")
def bmw():
    from llpl.vehicle import load_vehicle

    return load_vehicle("bmw_320i")


@pytest.fixture
def rng():
    return np.random.default_rng(0)
