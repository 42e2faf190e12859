"""Controllers by name: one registry used by every command and experiment."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path as FsPath

from llpl.track.path import Path
from llpl.types import Controller
from llpl.vehicle.params import Vehicle


def _stanley(vehicle: Vehicle, path: Path) -> Controller:
    from llpl.baselines.geometric import Stanley

    return Stanley(vehicle)


def _pure_pursuit(vehicle: Vehicle, path: Path) -> Controller:
    from llpl.baselines.geometric import PurePursuit

    return PurePursuit(vehicle)


def _mpc(vehicle: Vehicle, path: Path) -> Controller:
    from llpl.baselines.mpc import MPC

    return MPC(vehicle)


REGISTRY: dict[str, Callable[[Vehicle, Path], Controller]] = {
    "stanley": _stanley,
    "pure-pursuit": _pure_pursuit,
    "mpc": _mpc,
}


def make_controller(name: str, vehicle: Vehicle, path: Path) -> Controller:
    """A controller by registry name (stanley, pure-pursuit, mpc), or a learned policy given as the path of
    a policy file or knowledge store."""
    if name in REGISTRY:
        return REGISTRY[name](vehicle, path)
    if FsPath(name).exists():
        from llpl.policy.controller import load_policy_controller

        return load_policy_controller(name, vehicle)
    raise ValueError(f"unknown controller {name!r}; choose one of {', '.join(REGISTRY)} or a policy path")
