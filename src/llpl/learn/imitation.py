"""Inverse-dynamics imitation learning, eq. (8): pi = argmin_theta 1/N sum ||pi_theta(s_k) - delta_k||^2.

The labels are the steering angles the demonstrator actually applied and the inputs are where the vehicle
actually went within the window (eq. 5-6), so an imperfect demonstration is still a perfect example of its
own inverse dynamics. One function, top to bottom: standardise, split by time blocks, Adam on minibatches,
early stopping on the validation loss, restore the best weights.

Why time blocks for validation: consecutive samples 10 ms apart are nearly identical, so a random split
would validate on copies of the training data and never stop early.

The monotone prior (`ILConfig.monotone`, on by default; 0 gives eq. 8 alone). A demonstration covers a
thin part of the input space, and between and beyond its samples an MLP's output is an accident of
extrapolation: a short demonstration's policy steered the wrong way at a yaw rate to one side and a request
to the other, a pair its two minutes lacked. One thing is known everywhere without a vehicle parameter: at
the same speed and yaw rate, a sharper arc to the left never takes less steering to the left. The loss adds
`monotone` x the mean squared violation of that on probe pairs, the same (v, r) with two arcs a small step
apart (`arc_probes`), drawn over the training range widened by `monotone_extent` of its span on each side.
Every request the controller makes is such an arc (`llpl.policy.controller`), so the prior shapes exactly
the inputs the policy is asked about. Measured (IL seeds 0-4, MB plant, `llpl reproduce --only robustness`:
the DLC from the path and 0.8 m off, 1 m beside a straight at 5 / 7.5 / 12 / 20 m/s, the DLC on a 0.2 s
servo and with a 50 ms dead time; drives failed of 40): see docs/architecture.md.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass

import numpy as np
import torch

from llpl.data.features import DEFAULT_WINDOW, FEATURES, Samples, arc_features_batch
from llpl.data.schema import STEER_MAX_RANGE
from llpl.policy.mlp import HIDDEN, Normaliser, Policy, PolicyNet


@dataclass(frozen=True)
class ILConfig:
    # measured (10 min human demonstration, MB plant, DLC at 12 m/s, IL seeds 1 and 2): lr 1e-3 with
    # patience 15 stopped early and drove out of the lane (0.83 and 1.47 m mean |e_y|); lr 3e-4 with
    # patience 60 reached a lower validation loss and stayed in at 0.041 and 0.050 m
    lr: float = 3e-4  # Adam step size
    batch: int = 256  # minibatch size [samples]
    max_epochs: int = 200
    patience: int = 60  # epochs without a validation improvement before stopping
    stride: int = 1  # use every stride-th sample (at 100 Hz neighbours are near-copies; 2 halves the cost)
    val_fraction: float = 0.2  # share of time blocks held out
    block: float = 10.0  # validation block length [s]
    weight_decay: float = 0.0
    hidden: tuple[int, ...] = HIDDEN
    monotone: float = 100.0  # weight of the monotone prior (module doc); 0: eq. (8) alone
    monotone_extent: float = 0.5  # probes reach this share of the training range beyond it on each side

    def __post_init__(self):
        if not 0.0 < self.val_fraction < 1.0:
            raise ValueError(f"val_fraction must be in (0, 1), got {self.val_fraction}")
        if self.batch < 1 or self.max_epochs < 1 or self.patience < 1 or self.stride < 1:
            raise ValueError("batch, max_epochs, patience and stride must be >= 1")
        if not (self.monotone >= 0 and self.monotone_extent >= 0):
            raise ValueError("monotone and monotone_extent must be >= 0")
        if not self.hidden or any(not isinstance(h, int) or h < 1 for h in self.hidden):
            raise ValueError(f"hidden must list one or more layer widths >= 1, got {list(self.hidden)}")


def time_blocks(t: np.ndarray, block: float) -> np.ndarray:
    """Block id of each sample: `block`-second slices of time, restarting a new run where t goes back
    (logs concatenated one after the other)."""
    t = np.asarray(t, dtype=float)
    if not len(t):
        return np.zeros(0, dtype=np.int64)
    run = np.concatenate([[0], np.cumsum(np.diff(t) < 0)])
    start = np.zeros_like(t)
    for r in np.unique(run):
        m = run == r
        start[m] = t[m][0]
    local = np.floor((t - start) / block).astype(np.int64)
    return run * (local.max(initial=0) + 1) + local


class TooFewBlocks(ValueError):
    """Data too short to split into whole time blocks (`block_split`)."""


def block_split(
    t: np.ndarray, fraction: float, block: float, generator: torch.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """(train_idx, val_idx): whole time blocks of `block` seconds, a random `fraction` of them held out
    (rounded, at least one, and at most all blocks but one: something is left to train on). `TooFewBlocks`
    for fewer than two blocks."""
    ids = time_blocks(t, block)
    uniq = np.unique(ids)
    if len(uniq) < 2:
        raise TooFewBlocks(f"need at least two {block} s blocks of data for validation, got {len(uniq)}")
    n_val = min(max(1, int(round(fraction * len(uniq)))), len(uniq) - 1)
    perm = torch.randperm(len(uniq), generator=generator).numpy()
    val_blocks = uniq[perm[:n_val]]
    is_val = np.isin(ids, val_blocks)
    return np.flatnonzero(~is_val), np.flatnonzero(is_val)


def arc_probes(
    normaliser: Normaliser, window: float, n: int, extent: float, rng: np.random.Generator
) -> tuple[torch.Tensor, torch.Tensor]:
    """n probe pairs (z_a, z_b), standardised: the same speed and yaw rate, drawn uniformly over the
    training range widened by `extent` of its span on each side (speed at least 1 m/s), with the arc whose
    heading change d_yaw is drawn likewise (z_a) and the arc 2 % of the d_yaw span sharper to the left (z_b).
    d_lat is each arc's own (`llpl.data.features.arc_features`)."""
    lo, hi = normaliser.lo, normaliser.hi
    span = hi - lo
    a, b = lo - extent * span, hi + extent * span
    v = rng.uniform(max(a[0], 1.0), max(b[0], 1.0 + 1e-6), n)
    r = rng.uniform(a[1], b[1], n)
    d_yaw = rng.uniform(a[3], b[3], n)
    pairs = []
    for dy in (d_yaw, d_yaw + 0.02 * span[3]):  # the arc of heading change dy over v * window
        s = arc_features_batch(v, r, dy / (v * window), window)
        pairs.append(torch.as_tensor(normaliser(s), dtype=torch.float32))
    return pairs[0], pairs[1]


def monotone_penalty(net: PolicyNet, z_a: torch.Tensor, z_b: torch.Tensor) -> torch.Tensor:
    """Mean squared violation [rad^2] of "the sharper arc to the left takes at least as much steering to
    the left": relu(pi(z_a) - pi(z_b))^2."""
    return torch.relu(net(z_a) - net(z_b)).square().mean()


def mse(net: PolicyNet, z: torch.Tensor, y: torch.Tensor, batch: int = 8192) -> float:
    """Eq. (15) on a whole set, in chunks, without gradients."""
    with torch.no_grad():
        total = sum(
            float(((net(z[i : i + batch]) - y[i : i + batch]) ** 2).sum()) for i in range(0, len(y), batch)
        )
    return total / max(len(y), 1)


def train_il(
    samples: Samples,
    config: ILConfig = ILConfig(),
    generator: torch.Generator | None = None,
    steer_max: float | None = None,
    window: float | None = None,
    net: PolicyNet | None = None,
    normaliser: Normaliser | None = None,
    progress: Callable[[int, int, float], None] | None = None,
) -> tuple[Policy, dict]:
    """Eq. (8) on `samples`; returns the policy and training statistics.

    steer_max: output limit [rad] (default: 1.05 times the largest |delta| in the data, the demonstrator's
    range with a margin);
    window: the features' dt [s] (default: samples.meta["window"]). `net` continues from existing weights
    (the `il` comparison scheme retrains from the initial policy) with `normaliser`, the standardisation
    those weights were trained with; otherwise weights start from `generator` and the normaliser is fitted.
    `progress(epoch, max_epochs, best validation MSE)` is called after each epoch (epochs counted from 1).
    """
    torch.set_num_threads(1)  # 2 shared cores: one thread is faster than two fighting (architecture.md)
    g = generator if generator is not None else torch.Generator().manual_seed(0)
    if len(samples) < 100:
        raise ValueError(f"imitation needs at least 100 samples, got {len(samples)}")
    if not np.isfinite(samples.delta).all():
        row = int(np.flatnonzero(~np.isfinite(samples.delta))[0])
        raise ValueError(f"non-finite steering label delta in row {row}")
    bad = ~np.isfinite(samples.s).all(axis=1)  # every row (training and validation), before the split
    if bad.any():
        row = int(np.flatnonzero(bad)[0])
        col = FEATURES[int(np.flatnonzero(~np.isfinite(samples.s[row]))[0])]
        raise ValueError(f"non-finite feature '{col}' in row {row}")
    window = float(window if window is not None else samples.meta.get("window", DEFAULT_WINDOW))
    if steer_max is None:  # the labels' range, within what a policy file may hold (`policy.mlp`)
        steer_max = min(float(np.max(np.abs(samples.delta))) * 1.05, STEER_MAX_RANGE[1])
    t0 = time.perf_counter()
    tr, va = block_split(samples.t, config.val_fraction, config.block, g)
    tr = tr[:: config.stride]
    if (net is None) != (normaliser is None):
        raise ValueError("continuing from weights needs both net and the normaliser they were trained with")
    norm = normaliser if normaliser is not None else Normaliser.fit(samples.s[tr])
    z = torch.as_tensor(norm(samples.s), dtype=torch.float32)  # (N, 4)
    y = torch.as_tensor(samples.delta, dtype=torch.float32)  # (N,)
    z_tr, y_tr, z_va, y_va = z[tr], y[tr], z[va], y[va]
    if net is None:
        torch.manual_seed(int(torch.randint(0, 2**31 - 1, (1,), generator=g)))  # nn.Linear init draws here
        net = PolicyNet(steer_max, hidden=config.hidden)
    opt = torch.optim.Adam(net.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    if config.monotone > 0:  # (drawn only then: with the prior off, training is eq. 8's alone, bit for bit)
        probe_rng = np.random.default_rng(int(torch.randint(0, 2**31 - 1, (1,), generator=g)))
        val_probes = arc_probes(norm, window, 4096, config.monotone_extent, probe_rng)  # fixed: validation
    best, best_state, best_epoch, best_mse, history = float("inf"), None, 0, float("inf"), []
    for epoch in range(config.max_epochs):
        net.train()
        perm = torch.randperm(len(y_tr), generator=g)
        if config.monotone > 0:  # one probe pair per training sample of the epoch
            z_a, z_b = arc_probes(norm, window, len(perm), config.monotone_extent, probe_rng)
        for i in range(0, len(perm), config.batch):
            b = perm[i : i + config.batch]
            loss = ((net(z_tr[b]) - y_tr[b]) ** 2).mean()  # eq. (8)
            if config.monotone > 0:
                loss = loss + config.monotone * monotone_penalty(net, z_a[i : i + config.batch],
                                                                 z_b[i : i + config.batch])  # fmt: skip
            opt.zero_grad()
            loss.backward()
            opt.step()
        net.eval()
        val = mse(net, z_va, y_va)
        history.append(val)
        if config.monotone > 0:  # early stopping on the objective trained: held-out MSE plus the prior
            with torch.no_grad():
                val = val + config.monotone * float(monotone_penalty(net, *val_probes))
        if val < best:
            best, best_epoch, best_mse = val, epoch, history[-1]
            best_state = {k: v.clone() for k, v in net.state_dict().items()}
        elif epoch - best_epoch >= config.patience:
            break
        if progress is not None:
            progress(epoch + 1, config.max_epochs, best_mse)
    if best_state is None:  # every epoch's validation loss NaN: the training diverged
        raise ValueError(f"the validation loss was never finite ({history[:3]}...): training diverged")
    net.load_state_dict(best_state)
    net.eval()
    stats = {
        "samples": len(samples),
        "monotone_violation": _violation(net, norm, window, config),
        "train_samples": len(tr),
        "val_samples": len(va),
        "epochs": len(history),
        "best_epoch": best_epoch,
        "val_mse": best_mse,  # at the best epoch
        "val_objective": best,  # what chose it: val_mse plus the prior's penalty on held-out probes
        "history": history,  # validation MSE per epoch
        "val_rmse": float(np.sqrt(best_mse)),
        "train_mse": mse(net, z_tr, y_tr),
        "seconds": time.perf_counter() - t0,
        "config": asdict(config),
    }
    il_meta = {k: v for k, v in stats.items() if k != "history"}
    policy = Policy(net, norm, window, {"trained_by": "imitation", "il": il_meta})
    return policy, stats


def _violation(net: PolicyNet, norm: Normaliser, window: float, config: ILConfig) -> float:
    """The share of 4096 fresh probe pairs (over the range widened by `monotone_extent`, also with the
    prior off) where the trained policy steers less to the left for the sharper arc by more than 1 mrad:
    how far it is from monotone."""
    z_a, z_b = arc_probes(norm, window, 4096, config.monotone_extent, np.random.default_rng(0))
    with torch.no_grad():
        return float((net(z_a) - net(z_b) > 1e-3).float().mean())
