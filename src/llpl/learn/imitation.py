"""Inverse-dynamics imitation learning, eq. (8): pi = argmin_theta 1/N sum ||pi_theta(s_k) - delta_k||^2.

The labels are the steering angles the demonstrator actually applied and the inputs are where the vehicle
actually went within the window (eq. 5-6), so an imperfect demonstration is still a perfect example of its
own inverse dynamics. One function, top to bottom: standardise, split by time blocks, Adam on minibatches,
early stopping on the validation loss, restore the best weights.

Why time blocks for validation: consecutive samples 10 ms apart are nearly identical, so a random split
would validate on copies of the training data and never stop early.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass

import numpy as np
import torch

from llpl.data.features import DEFAULT_WINDOW, Samples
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

    def __post_init__(self):
        if not 0.0 < self.val_fraction < 1.0:
            raise ValueError(f"val_fraction must be in (0, 1), got {self.val_fraction}")
        if self.batch < 1 or self.max_epochs < 1 or self.patience < 1 or self.stride < 1:
            raise ValueError("batch, max_epochs, patience and stride must be >= 1")


def time_blocks(t: np.ndarray, block: float) -> np.ndarray:
    """Block id of each sample: `block`-second slices of time, restarting a new run where t goes back
    (logs concatenated one after the other)."""
    t = np.asarray(t, dtype=float)
    run = np.concatenate([[0], np.cumsum(np.diff(t) < 0)])
    start = np.zeros_like(t)
    for r in np.unique(run):
        m = run == r
        start[m] = t[m][0]
    local = np.floor((t - start) / block).astype(np.int64)
    return run * (local.max(initial=0) + 1) + local


def block_split(t: np.ndarray, config: ILConfig, generator: torch.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(train_idx, val_idx): whole time blocks, a random val_fraction of them held out."""
    ids = time_blocks(t, config.block)
    uniq = np.unique(ids)
    if len(uniq) < 2:
        raise ValueError(f"need at least two {config.block} s blocks of data for validation, got {len(uniq)}")
    n_val = max(1, int(round(config.val_fraction * len(uniq))))
    perm = torch.randperm(len(uniq), generator=generator).numpy()
    val_blocks = uniq[perm[:n_val]]
    is_val = np.isin(ids, val_blocks)
    return np.flatnonzero(~is_val), np.flatnonzero(is_val)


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
) -> tuple[Policy, dict]:
    """Eq. (8) on `samples`; returns the policy and training statistics.

    steer_max: output limit [rad] (default: the largest |delta| in the data, the demonstrator's range);
    window: the features' dt [s] (default: samples.meta["window"]). `net` continues from existing weights
    (the `il` comparison scheme retrains from the initial policy) with `normaliser`, the standardisation
    those weights were trained with; otherwise weights start from `generator` and the normaliser is fitted.
    """
    torch.set_num_threads(1)  # 2 shared cores: one thread is faster than two fighting (architecture.md)
    g = generator if generator is not None else torch.Generator().manual_seed(0)
    if len(samples) < 100:
        raise ValueError(f"imitation needs at least 100 samples, got {len(samples)}")
    if not np.isfinite(samples.delta).all():
        row = int(np.flatnonzero(~np.isfinite(samples.delta))[0])
        raise ValueError(f"non-finite steering label delta in row {row}")
    window = float(window if window is not None else samples.meta.get("window", DEFAULT_WINDOW))
    if steer_max is None:
        steer_max = float(np.max(np.abs(samples.delta))) * 1.05
    t0 = time.perf_counter()
    tr, va = block_split(samples.t, config, g)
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
    best, best_state, best_epoch, history = float("inf"), None, 0, []
    for epoch in range(config.max_epochs):
        net.train()
        perm = torch.randperm(len(y_tr), generator=g)
        for i in range(0, len(perm), config.batch):
            b = perm[i : i + config.batch]
            loss = ((net(z_tr[b]) - y_tr[b]) ** 2).mean()  # eq. (8)
            opt.zero_grad()
            loss.backward()
            opt.step()
        net.eval()
        val = mse(net, z_va, y_va)
        history.append(val)
        if val < best:
            best, best_epoch = val, epoch
            best_state = {k: v.clone() for k, v in net.state_dict().items()}
        elif epoch - best_epoch >= config.patience:
            break
    net.load_state_dict(best_state)
    net.eval()
    stats = {
        "samples": len(samples),
        "train_samples": len(tr),
        "val_samples": len(va),
        "epochs": len(history),
        "best_epoch": best_epoch,
        "val_mse": best,
        "history": history,  # validation MSE per epoch
        "val_rmse": float(np.sqrt(best)),
        "train_mse": mse(net, z_tr, y_tr),
        "seconds": time.perf_counter() - t0,
        "config": asdict(config),
    }
    il_meta = {k: v for k, v in stats.items() if k != "history"}
    policy = Policy(net, norm, window, {"trained_by": "imitation", "il": il_meta})
    return policy, stats
