import os

# Two shared cores: one BLAS/OpenMP thread per test worker (more threads fight each other: a critic test
# took 677 s oversubscribed). Set before numpy and torch are imported.
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("MPLBACKEND", "Agg")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402

torch.set_num_threads(1)


@pytest.fixture(scope="session")
def bmw():
    from llpl.vehicle import load_vehicle

    return load_vehicle("bmw_320i")


@pytest.fixture
def rng():
    return np.random.default_rng(0)
