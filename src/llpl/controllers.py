"""Controllers by name: one registry used by every command and experiment."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path as FsPath

from llpl.types import Controller
from llpl.vehicle.params import Vehicle


def _stanley(vehicle: Vehicle) -> Controller:
    from llpl.baselines.geometric import Stanley

    return Stanley(vehicle)


def _pure_pursuit(vehicle: Vehicle) -> Controller:
    from llpl.baselines.geometric import PurePursuit

    return PurePursuit(vehicle)


def _mpc(vehicle: Vehicle) -> Controller:
    from llpl.baselines.mpc import MPC

    return MPC(vehicle)


REGISTRY: dict[str, Callable[[Vehicle], Controller]] = {
    "stanley": _stanley,
    "pure-pursuit": _pure_pursuit,
    "mpc": _mpc,
}


def make_controller(
    name: str, vehicle: Vehicle, fallback: str | None = None, fallback_hold: float | None = None
) -> Controller:
    """A controller by registry name (stanley, pure-pursuit, mpc), or a learned policy given as the path of
    a policy file or knowledge store; `fallback` (a registry name) takes over from a policy wherever its
    input is out of distribution (`llpl.policy.controller`, step 4), and keeps the command until the input
    has been back in distribution for `fallback_hold` seconds (None: `SafetyConfig`'s default)."""
    if fallback_hold is not None and fallback is None:
        raise ValueError("a fallback hold needs a fallback controller (--fallback)")
    if fallback is not None and fallback not in REGISTRY:
        raise ValueError(f"unknown fallback controller {fallback!r}; choose one of {', '.join(REGISTRY)}")
    if name in REGISTRY:
        if fallback is not None:
            raise ValueError(f"a fallback hands over from a learned policy; {name!r} is not one")
        return REGISTRY[name](vehicle)
    if FsPath(name).exists():
        from llpl.policy.controller import load_policy_controller
        from llpl.policy.safety import SafetyConfig

        backup = REGISTRY[fallback](vehicle) if fallback is not None else None
        hold = {} if fallback_hold is None else {"fallback_hold": fallback_hold}
        safety = SafetyConfig.for_vehicle(vehicle, **hold)
        return load_policy_controller(name, vehicle, safety=safety, fallback=backup)
    if FsPath(name).suffix or "/" in name or "\\" in name:  # meant as a path: say what is missing
        raise ValueError(f"{name}: no such policy file or knowledge store")
    raise ValueError(f"unknown controller {name!r}; choose one of {', '.join(REGISTRY)} or a policy path")
