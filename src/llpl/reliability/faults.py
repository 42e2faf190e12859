"""Gate fault injection: candidates with known faults go through the real update path (Updater.update:
hold-out split, screening, memory update, gate, knowledge store) and must be rejected with the incumbent
left byte-identical in the store; genuinely better candidates must be accepted (the gate is not "always
reject").

The fault replaces the training step (`agem_fit` inside llpl.learn.lifelong, patched for the duration of one
update). The candidate is the incumbent's copy, as in a real update, with its output changed to a known
amount of error against the exact inverse-dynamics label of the kinematic arcs, delta = atan(L r / v):

  worse by p:    e_c = sqrt(1 + p) e_i  (MSE exactly (1 + p) times the incumbent's on every set and slice)
  better:        e_c = sqrt(0.7) e_i + noise of 10 % of the incumbent's RMS error (per seed)
  slice-trade:   e_c = sqrt(0.5) e_i everywhere except one speed x curvature slice, where e_c = sqrt(3) e_i
                 (better on average; the trial records whether it really was)
  nan-weights:   one weight of the first layer set to NaN (real weights, every output NaN)
  agem:          no fault: the real A-GEM update on consistent data (informational: how often a real
                 update passes)

e_i is the incumbent's error and e_c the candidate's.
"""

from __future__ import annotations

import shutil
import tempfile
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path as FsPath

import numpy as np
import torch

from llpl.reliability.crash import L, arcs, new_store
from llpl.reliability.crash import _state as _store_state

CASES = ("worse-1%", "worse-5%", "worse-50%", "nan-weights", "slice-trade", "better", "agem")
EXPECT = {c: ("accept" if c in ("better", "agem") else "reject") for c in CASES}
TARGET_SLICE = 7  # speed [7.5, 12.5) m/s x curvature [-0.005, 0.005) 1/m: ~12 % of the arcs


@dataclass(frozen=True)
class FaultConfig:
    seeds: int = 20  # trials per case
    samples: int = 4000  # incremental data per update (40 s at 100 Hz): held-out slices get >= 50 samples
    agem_epochs: int = 15


def truth(s: np.ndarray) -> np.ndarray:
    """The exact label of the kinematic arcs: r = v tan(delta) / L  =>  delta = atan(L r / v) [rad]."""
    return np.arctan(L * s[:, 1] / np.maximum(s[:, 0], 1e-3))


def _factor(case: str, s: np.ndarray) -> np.ndarray:
    from llpl.learn.gate import GateConfig, slice_ids

    n = len(s)
    if case.startswith("worse-"):
        p = float(case[len("worse-") : -1]) / 100.0
        return np.full(n, np.sqrt(1.0 + p))
    if case == "better":
        return np.full(n, np.sqrt(0.7))
    if case == "slice-trade":
        ids = slice_ids(s, GateConfig())
        return np.where(ids == TARGET_SLICE, np.sqrt(3.0), np.sqrt(0.5))
    raise ValueError(case)


def _install_fault(net, case: str, mean: np.ndarray, std: np.ndarray, seed: int) -> None:
    """Make the candidate network's output the faulty one (see the module doc)."""
    if case == "nan-weights":
        with torch.no_grad():
            net.body[0].weight[0, 0] = float("nan")
        return
    incumbent_forward = net.forward  # the copy still has the incumbent's weights

    def forward(z: torch.Tensor) -> torch.Tensor:
        base = incumbent_forward(z).double().numpy()
        s = z.double().numpy() * std + mean  # back to raw features
        tr = truth(s)
        err = _factor(case, s) * (base - tr)
        if case == "better":
            rms = float(np.sqrt(np.mean((base - tr) ** 2)))
            err = err + 0.1 * rms * np.random.default_rng(seed).standard_normal(len(s))
        return torch.as_tensor(tr + err, dtype=torch.float32)

    net.forward = forward


@contextmanager
def _faulty_training(case: str, mean, std, seed: int):
    from llpl.learn import lifelong

    real = lifelong.agem_fit

    def fit(net, z_new, d_new, z_mem, d_mem, config, generator, *selection):
        _install_fault(net, case, mean, std, seed)
        return {"epochs": 0, "steps": 0, "fault": case}

    if case != "agem":
        lifelong.agem_fit = fit
    try:
        yield
    finally:
        lifelong.agem_fit = real


def fault_trial(folder: FsPath, case: str, seed: int, config: FaultConfig = FaultConfig()) -> dict:
    from llpl.learn.agem import AgemConfig
    from llpl.learn.lifelong import LifelongConfig, Updater, open_lineage

    new_store(folder, seed).close()
    store, policy = open_lineage(folder)
    before = _store_state(store)
    db_before = store.versions()[0]["sha256"]
    # A-GEM: the faults are installed in its training step (`_faulty_training`); the gate judges either update
    cfg = LifelongConfig(method="llpl", update="agem", agem=AgemConfig(epochs=config.agem_epochs))
    up = Updater(policy, store.memory(), cfg, torch.Generator().manual_seed(seed), store)
    data = arcs(config.samples, np.random.default_rng(1000 + seed), t0=100.0)
    n = policy.normaliser
    with _faulty_training(case, n.mean.copy(), n.std.copy(), seed):
        res = up.update(data)
    after = _store_state(store)
    held = res.record.get("gate", {}).get("held-out", {})
    ratio = held.get("mse_candidate", np.nan) / held.get("mse_incumbent", np.nan) if held else np.nan
    out = {
        "case": case,
        "seed": seed,
        "accepted": bool(res.accepted),
        "incumbent_identical": after == before and store.versions()[0]["sha256"] == db_before,
        "policy_in_force_is_incumbent": up.policy is policy,
        "heldout_mse_ratio": float(ratio),
        "reasons": list(res.record.get("gate_reasons", []))[:3],
    }
    store.close()
    return out


def _median(values) -> float:
    finite = [v for v in values if np.isfinite(v)]  # NaN: the candidate's outputs were not finite
    return float(np.median(finite)) if finite else float("nan")


def run_faults(config: FaultConfig = FaultConfig(), base: FsPath | None = None, progress=None) -> dict:
    """Every case over `config.seeds` seeds; figures per case."""
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    if base is not None:
        FsPath(base).mkdir(parents=True, exist_ok=True)
    tmp = FsPath(tempfile.mkdtemp(prefix="llpl-faults-", dir=base))
    rows, per_case = [], {}
    total = len(CASES) * config.seeds
    try:
        for i, case in enumerate(CASES):
            for seed in range(config.seeds):
                folder = tmp / f"{case}-{seed}"
                rows.append(fault_trial(folder, case, seed, config))
                shutil.rmtree(folder, ignore_errors=True)
                if progress is not None:
                    progress((i * config.seeds + seed + 1) / total)
            tc = [r for r in rows if r["case"] == case]
            rejected = [r for r in tc if not r["accepted"]]
            per_case[case] = {
                "expect": EXPECT[case],
                "trials": len(tc),
                "rejected": len(rejected),
                "accepted": len(tc) - len(rejected),
                # for rejections: the store's incumbent (id, bytes, memory) and the policy in force unchanged
                "incumbent_identical": sum(
                    r["incumbent_identical"] and r["policy_in_force_is_incumbent"] for r in rejected
                ),  # fmt: skip
                "median_heldout_mse_ratio": _median([r["heldout_mse_ratio"] for r in tc]),
                "better_on_average": sum(r["heldout_mse_ratio"] < 1.0 for r in tc),
            }
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return {"cases": per_case, "trials": rows, "seconds": time.perf_counter() - t0}
