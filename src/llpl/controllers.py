"""Controllers by name: one registry used by every command and experiment."""

from __future__ import annotations

from collections.abc import Callable

from llpl.track.path import Path
from llpl.types import Controller
from llpl.vehicle.params import Vehicle


def _stanley(vehicle: Vehicle, path: Path) -> Controller:
    from llpl.baselines.geometric import Stanley

    return Stanley(vehicle)


def _pure_pursuit(vehicle: Vehicle, path: Path) -> Controller:
    from llpl.baselines.geometric import PurePursuit

    return PurePursuit(vehicle)


REGISTRY: dict[str, Callable[[Vehicle, Path], Controller]] = {
    "stanley": _stanley,
    "pure-pursuit": _pure_pursuit,
}


def make_controller(name: str, vehicle: Vehicle, path: Path) -> Controller:
    """A controller by registry name (stanley, pure-pursuit, mpc, ...)."""
    if name not in REGISTRY:
        raise ValueError(f"unknown controller {name!r}; choose one of {', '.join(REGISTRY)}")
    return REGISTRY[name](vehicle, path)
