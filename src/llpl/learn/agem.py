"""Average Gradient Episodic Memory (A-GEM, Chaudhry et al. 2019), paper eq. (9)-(11).

Eq. (9): learn the new data D_t without increasing the loss on the episodic memory M. A-GEM turns the loss
constraint into a constraint on the step direction, eq. (10):

    min_g~ ||g~ - g||^2   s.t.   g~ . g_ref >= 0,

with g the gradient of the loss on a batch of new data and g_ref the gradient on a random memory batch. Its
closed-form solution, eq. (11), projects g onto the half-space where it does not oppose g_ref:

    g~ = g - (g . g_ref) / (g_ref . g_ref) g_ref     only when g . g_ref < 0 (else g~ = g).

`project_gradient` is that formula on flat tensors; `agem_fit` is a thin loop around it.

Optimiser: the paper's A-GEM is a projected *gradient* step. Here the projected gradient g~ is written into
the parameters' .grad and handed to the configured optimiser. With "sgd" (the default) and no weight decay
that is exactly A-GEM. With `weight_decay` > 0 torch's SGD adds weight_decay * theta to g~ after the
projection, so the step is -lr (g~ + weight_decay theta), whose decay term is not projected: it may oppose
g_ref. With "adam" Adam rescales g~ per parameter with its moment estimates, so the step actually taken is
not guaranteed to satisfy g~ . g_ref >= 0 - only its input is (feasibility runs made before this code,
not in the tree, used A-GEM with Adam at lr 3e-4 for 30 epochs a revisit; it needs fewer epochs, and
forgets: see `AgemConfig.optimiser`).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import torch

OPTIMISERS = ("adam", "sgd")


def project_gradient(g: torch.Tensor, g_ref: torch.Tensor, eps: float = 1e-12) -> torch.Tensor:
    """Eq. (11): g~ for flat gradients g, g_ref (P,). Returns g itself when no projection is needed.

    Guard: when |g_ref|^2 < eps, g is returned unchanged. Only g_ref = 0 needs it (0 / 0: no direction to
    protect); a small g_ref cannot blow g~ up, since the removed term's norm |g . g_ref| / |g_ref| never
    exceeds |g| (Cauchy-Schwarz). eps = 1e-12 also skips the projection for a g_ref below 1e-6 in norm (the
    memory fitted there, or a degenerate batch).
    """
    dot = torch.dot(g, g_ref)
    ref_sq = torch.dot(g_ref, g_ref)
    if ref_sq < eps or dot >= 0:
        return g
    return g - (dot / ref_sq) * g_ref


@dataclass(frozen=True)
class AgemConfig:
    epochs: int = 50  # passes over the new data D_t (the epoch selection keeps the best of them)
    batch_size: int = 256  # new-data minibatch [samples]
    memory_batch_size: int = 1024  # memory batch for g_ref, drawn afresh every step [samples]
    lr: float = 0.02  # optimiser step size
    # "sgd": exact A-GEM (the step is the projected gradient; with weight_decay > 0 plus the decay, which is
    # not projected: see the module doc); "adam": the projected gradient fed to Adam,
    # which rescales it per parameter (see the module doc). Measured on a DLC drive's data (16 s): Adam at lr
    # 3e-4 halved the held-out error but tripled the memory's (even lr 1e-5 doubled it); SGD at 0.02 with a
    # memory batch of 1024 cut the held-out error by a third for +18 % on the memory. On the 15/20 m/s
    # demonstration's policies, Adam's first steps at 1e-3 raised the memory's MSE 5,000-fold (1.4e-7 to 7e-4
    # rad^2) even with the projection applied to Adam's own step.
    optimiser: str = "sgd"
    weight_decay: float = 0.0
    # Why 50 epochs (the epoch selection of `agem_fit` keeps the best of them): a candidate re-drives the
    # stretch worse at first and better only after enough steps. On the 15/20 m/s demonstration's DLC at
    # 12 m/s the update widens the input range to 12 m/s, so the network is asked there directly instead of
    # at the nearest demonstrated speed; after one epoch the candidates drove the stretch 18-34 % worse than
    # the incumbent, after 30 still 2-4 % worse (every epoch re-driven, seeds 1, 3, 4, hand-run), and the
    # gate refused them. 2nd revisit against the initial policy, 5 seeds, median [min, max], updates
    # accepted of 10 (`dlc_revisits.run` of `configs()["dlc_gap"]` without the ceiling): 30 epochs 0 %
    # [-7.3, 0], 3; 45: -7.0 % [-10.3, 0], 5; 50: -7.0 % [-11.4, 0], 5; 60: -7.7 % [-12.7, 0], 5; 100:
    # -9.3 % [-24.1, 0], 6; 200: -7.7 % [-20.1, -6.0], 7. The paper's demonstration: 30 +0.2 % [0, +1.2],
    # 60 +0.1 % [0, +0.8], 100 0 % [-0.2, +0.7]. A faster step does not do it: lr 0.04 or 0.06, or SGD
    # momentum 0.5 or 0.8 (a patched optimiser, hand-run; 30 epochs), left every seed's updates refused but
    # one (nothing learned within the memory bound, or worse in the closed loop); nor a memory batch of 256
    # (0 % at 30 and at 60 epochs).
    # Each epoch costs what it costs (the 1024-sample memory gradient is most of a step), so 50 kept the
    # benchmark's update at 0.76 s against 0.47 s with 30 and 0.91 s with 60 (side by side, hand-run), < 1 s;
    # 0.65 s since the epoch selection checks the memory only for the epoch it keeps (`_select_epoch`).

    def __post_init__(self):
        if self.optimiser not in OPTIMISERS:
            raise ValueError(f"optimiser must be one of {OPTIMISERS}, got {self.optimiser!r}")
        if self.epochs < 0 or self.batch_size < 1 or self.memory_batch_size < 1:
            raise ValueError("epochs must be >= 0 and batch sizes >= 1")
        if not self.lr > 0 or self.weight_decay < 0:
            raise ValueError(f"lr must be > 0 and weight_decay >= 0, got {self.lr}, {self.weight_decay}")


def _flat_grad(loss: torch.Tensor, params: list[torch.Tensor]) -> torch.Tensor:
    grads = torch.autograd.grad(loss, params, allow_unused=True)
    return torch.cat(
        [(torch.zeros_like(p) if g is None else g).reshape(-1) for p, g in zip(params, grads, strict=True)]
    )


def _mse(net: torch.nn.Module, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    return ((net(x).reshape(-1) - y.reshape(-1)) ** 2).mean()  # eq. (15)


def _as_tensor(a, dtype) -> torch.Tensor:
    return torch.as_tensor(a, dtype=dtype)


def agem_fit(
    net: torch.nn.Module,
    X_new,
    y_new,
    X_mem,
    y_mem,
    config: AgemConfig = AgemConfig(),
    generator: torch.Generator | None = None,
    validation: tuple | None = None,
    memory_tolerance: tuple[float, float] | None = None,
) -> dict:
    """Update `net` in place on the new data with A-GEM against the memory (eq. 9-11, MSE loss eq. 15).

    X_new (N, d), y_new (N,), X_mem (M, d), y_mem (M,): *standardised* inputs (tensors or arrays) and steering
    labels [rad]. An empty memory means nothing to protect: plain fine-tuning (stats["projections"] == 0).

    Epoch selection: A-GEM keeps each step from opposing one memory batch, not the finished update from
    forgetting or from fitting noise. With `validation` = (X_val, y_val), new data held out of the fit, `net`
    ends with the parameters of the epoch (0: unchanged) with the lowest validation MSE among the epochs whose
    MSE on the whole memory stays within `memory_tolerance` = (rel, abs) of epoch 0's: at most
    mse_0 (1 + rel) + abs [rad^2] (None: no limit; the update gate's memory bound is the natural choice).

    Returns stats: steps, projections (steps where g . g_ref < 0), loss_new / loss_mem (mean batch loss per
    epoch), best_epoch, val_mse (per epoch, from 0) and epochs when validating, seconds.
    """
    g_rng = generator if generator is not None else torch.Generator().manual_seed(0)
    params = [p for p in net.parameters() if p.requires_grad]
    dtype = params[0].dtype
    X_new, y_new = _as_tensor(X_new, dtype), _as_tensor(y_new, dtype).reshape(-1)
    X_mem, y_mem = _as_tensor(X_mem, dtype), _as_tensor(y_mem, dtype).reshape(-1)
    if len(X_new) != len(y_new) or len(X_mem) != len(y_mem):
        raise ValueError(
            f"inputs and labels differ in length: new {len(X_new)} vs {len(y_new)}, "
            f"memory {len(X_mem)} vs {len(y_mem)}"
        )
    if config.optimiser == "adam":
        opt = torch.optim.Adam(params, lr=config.lr, weight_decay=config.weight_decay)
    else:
        opt = torch.optim.SGD(params, lr=config.lr, weight_decay=config.weight_decay)
    n, m = len(y_new), len(y_mem)
    steps = projections = 0
    loss_new_curve: list[float] = []
    loss_mem_curve: list[float] = []
    t0 = time.perf_counter()
    was_training = net.training
    net.train()
    select = validation is not None and len(validation[1]) > 0
    if select:
        X_val, y_val = _as_tensor(validation[0], dtype), _as_tensor(validation[1], dtype).reshape(-1)
        limit = math.inf
        if memory_tolerance is not None and m:
            with torch.no_grad():
                limit = float(_mse(net, X_mem, y_mem)) * (1.0 + memory_tolerance[0]) + memory_tolerance[1]

        def val_mse() -> float:
            with torch.no_grad():
                return float(_mse(net, X_val, y_val))

        # every epoch's parameters (a few thousand numbers each); the memory bound is checked afterwards,
        # in the order of the validation MSE, only until one epoch meets it: the same epoch as checking
        # every epoch as it ends, for one or two passes over the memory instead of one per epoch
        val_curve, states = [val_mse()], [_state(net)]
    for _ in range(config.epochs if n else 0):
        perm = torch.randperm(n, generator=g_rng)
        sum_new = sum_mem = 0.0
        batches = 0
        for i in range(0, n, config.batch_size):
            b = perm[i : i + config.batch_size]
            loss = _mse(net, X_new[b], y_new[b])
            g = _flat_grad(loss, params)  # dl(f_theta, D_t)/dtheta
            if m:
                # a fresh random memory batch every step (A-GEM's M in eq. 9), drawn with replacement (cheap
                # on a 50k memory); the whole memory when it is no larger than one batch
                if m <= config.memory_batch_size:
                    mb = slice(None)
                else:
                    mb = torch.randint(0, m, (config.memory_batch_size,), generator=g_rng)
                loss_ref = _mse(net, X_mem[mb], y_mem[mb])
                g_ref = _flat_grad(loss_ref, params)  # dl(f_theta, M)/dtheta
                g_tilde = project_gradient(g, g_ref)  # eq. (10)-(11)
                projections += int(g_tilde is not g)
                sum_mem += float(loss_ref.detach())
            else:
                g_tilde = g
            offset = 0
            for p in params:  # write g~ back as the parameters' gradient
                k = p.numel()
                p.grad = g_tilde[offset : offset + k].view_as(p).clone()
                offset += k
            opt.step()
            steps += 1
            batches += 1
            sum_new += float(loss.detach())
        loss_new_curve.append(sum_new / batches)
        if m:
            loss_mem_curve.append(sum_mem / batches)
        if select:
            val_curve.append(val_mse())
            states.append(_state(net))
    net.train(was_training)
    stats = {
        "steps": steps,
        "projections": projections,
        "loss_new": loss_new_curve,
        "loss_mem": loss_mem_curve,
    }
    if select:
        best_epoch = _select_epoch(net, states, val_curve, X_mem, y_mem, limit)
        net.load_state_dict(states[best_epoch])
        stats.update({"best_epoch": best_epoch, "val_mse": val_curve, "epochs": len(val_curve) - 1})
    stats["seconds"] = time.perf_counter() - t0
    return stats


def _select_epoch(net, states: list, val_curve: list, X_mem, y_mem, limit: float) -> int:
    """The epoch with the lowest validation MSE (the earliest of equals) among those below epoch 0's and with
    the memory's MSE within `limit`; 0 when there is none. Leaves `net` with arbitrary parameters."""
    better = sorted((v, e) for e, v in enumerate(val_curve) if e > 0 and v < val_curve[0])
    for _, e in better:
        if not math.isfinite(limit):
            return e
        net.load_state_dict(states[e])
        with torch.no_grad():
            if float(_mse(net, X_mem, y_mem)) <= limit:
                return e
    return 0


def _state(net: torch.nn.Module) -> dict:
    return {k: v.detach().clone() for k, v in net.state_dict().items()}
