"""Knowledge evaluation and the episodic memory, paper eq. (12)-(20).

Before an update the incremental data D_i is screened against the episodic memory M_{i-1} (eq. 12-13): a
sample is kept if it is novel, or if it is similar to memory samples but evaluates no worse than all of them
(lower control effort, eq. 19). After the update the memory itself is refreshed (eq. 16-20): what it does
not represent is added, and where a new sample contradicts memory samples the better one stays.

Similarity, eq. (12) and (16): sim(s_k, s_j) = ||z_k - z_j||^2 on *standardised* features z = (s - mean) / std
(the policy's normaliser; raw speed in m/s and d_yaw in rad differ by two orders of magnitude).
Small sim means similar.

"Similar" (the paper compares with "similar" memory samples without saying which): the memory samples within
the threshold of s_k, i.e. the ball {j : sim(s_k, s_j) < eta}, found with a k-d tree (scipy's cKDTree), never
all pairs. A sample with nothing in its ball (sim >= eta to every memory sample) is novel. The boundary
sim == eta counts as novel, which removes the overlap between eq. (13)'s ">=" and "<=".

Eq. (13) read literally ("sim <= eta_D and delta_k^2 <= delta_j^2 for all s_j in M") cannot hold for any
realistic memory; the intended reading, used here, is "delta_k^2 <= delta_j^2 for all *similar* s_j". Ties
(equal evaluation) are kept, as the paper's "<=" says; so an exact repeat of a memory sample passes screening,
but it changes nothing in the memory (a tie keeps the memory sample, see update_memory).

The evaluation EVAL(s, delta) is pluggable: control effort delta^2 (eq. 19, the paper's choice) or
lateral acceleration (v r)^2 (the paper's alternative for ride comfort). Memory.score holds EVAL of each
memory sample, computed when it entered; it must come from the same function the screening uses.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from llpl.data.features import FEATURES, Samples

SPEED, YAW_RATE = FEATURES.index("speed"), FEATURES.index("yaw_rate")

Evaluate = Callable[[np.ndarray, np.ndarray], np.ndarray]


# --- evaluation
def control_effort(s: np.ndarray, delta: np.ndarray) -> np.ndarray:
    """EVAL = delta^2, eq. (19) [rad^2]. s (N, 4) is unused; the signature is the same for every EVAL."""
    return np.asarray(delta, dtype=float) ** 2


def lateral_acceleration(s: np.ndarray, delta: np.ndarray) -> np.ndarray:
    """EVAL = (v r)^2 [m^2/s^4]: steady-state lateral acceleration v * yaw rate, the paper's comfort
    alternative to eq. (19). delta is unused."""
    s = np.asarray(s, dtype=float)
    return (s[:, SPEED] * s[:, YAW_RATE]) ** 2


EVALUATORS: dict[str, Evaluate] = {
    "control_effort": control_effort,
    "lateral_acceleration": lateral_acceleration,
}


# --- memory
@dataclass
class Memory:
    """The episodic memory M: raw features, labels and their evaluation.

    ids and version link rows to a knowledge store (llpl.learn.store): the row id and the policy version
    that added the sample; -1 for samples not stored yet. Operations here keep the ids of the samples that
    survive and give -1 to new ones, so the store can write only the difference.
    """

    s: np.ndarray  # (M, 4) raw features, FEATURES order [m/s, rad/s, m, rad]
    delta: np.ndarray  # (M,) steering label [rad]
    score: np.ndarray  # (M,) EVAL of each sample (eq. 19 by default), lower is better
    ids: np.ndarray | None = field(default=None)  # (M,) int64 store row id, -1 = not stored
    version: np.ndarray | None = field(default=None)  # (M,) int64 version that added it, -1 = unknown
    # (key, z, tree) of the last standardisation the memory was searched in; arrays are treated as immutable
    _tree_cache: tuple | None = field(default=None, init=False, repr=False, compare=False)

    def __post_init__(self):
        self.s = np.asarray(self.s, dtype=float)
        if self.s.size == 0 and self.s.ndim != 2:
            self.s = self.s.reshape(0, len(FEATURES))
        if self.s.ndim != 2:
            raise ValueError(f"memory features must be (M, d), got shape {self.s.shape}")
        self.delta = np.asarray(self.delta, dtype=float).reshape(-1)
        self.score = np.asarray(self.score, dtype=float).reshape(-1)
        m = len(self.delta)
        if len(self.s) != m or len(self.score) != m:
            raise ValueError(
                f"memory columns differ in length: s {len(self.s)}, delta {m}, score {len(self.score)}"
            )
        for name in ("ids", "version"):
            v = getattr(self, name)
            v = np.full(m, -1, dtype=np.int64) if v is None else np.asarray(v, dtype=np.int64).reshape(-1)
            if len(v) != m:
                raise ValueError(f"memory {name} has {len(v)} entries for {m} samples")
            setattr(self, name, v)

    def __len__(self) -> int:
        return len(self.delta)

    @staticmethod
    def empty(dim: int = len(FEATURES)) -> Memory:
        return Memory(np.zeros((0, dim)), np.zeros(0), np.zeros(0))

    @staticmethod
    def from_samples(s: np.ndarray, delta: np.ndarray, evaluate: Evaluate = control_effort) -> Memory:
        s = np.asarray(s, dtype=float)
        return Memory(s, delta, evaluate(s, np.asarray(delta, dtype=float)))

    def subset(self, idx) -> Memory:
        return Memory(self.s[idx], self.delta[idx], self.score[idx], self.ids[idx], self.version[idx])

    @staticmethod
    def concat(parts: list[Memory]) -> Memory:
        parts = [p for p in parts if len(p)]
        if not parts:
            return Memory.empty()
        return Memory(
            *(
                np.concatenate([getattr(p, f) for p in parts])
                for f in ("s", "delta", "score", "ids", "version")
            )
        )


# --- geometry
def standardise(s: np.ndarray, mean, std) -> np.ndarray:
    """z = (s - mean) / std, the space in which eq. (12) and (16) measure similarity."""
    std = np.asarray(std, dtype=float)
    if not (np.isfinite(std).all() and (std > 0).all()):
        raise ValueError(f"std must be finite and > 0 in every feature, got {std}")
    return (np.asarray(s, dtype=float) - np.asarray(mean, dtype=float)) / std


def _tree(z: np.ndarray) -> cKDTree:
    # unbalanced, non-compact: ~2x faster to build on 50k samples, queries as fast (measured)
    return cKDTree(z, balanced_tree=False, compact_nodes=False)


def _memory_tree(memory: Memory, mean, std) -> tuple[np.ndarray, cKDTree]:
    """(z_mem, tree) of the memory in the given standardisation, cached on the Memory: screening and the
    memory update of one step use the same memory, and building a 50k tree costs ~25 ms."""
    key = (np.asarray(mean, dtype=float).tobytes(), np.asarray(std, dtype=float).tobytes(), memory.s.shape)
    if memory._tree_cache is None or memory._tree_cache[0] != key:
        z = standardise(memory.s, mean, std)
        memory._tree_cache = (key, z, _tree(z))
    return memory._tree_cache[1], memory._tree_cache[2]


def _pairs_within(tree: cKDTree, z_tree: np.ndarray, z_query: np.ndarray, eta: float):
    """All (query row, tree row, sim) with sim = ||z_q - z_t||^2 < eta: a sparse distance matrix between
    two trees (no all-pairs computation). The tree search includes the boundary; sim is recomputed so the
    test is the strict sim < eta."""
    if len(z_query) == 0 or len(z_tree) == 0 or not eta > 0:
        e = np.zeros(0, dtype=np.int64)
        return e, e, np.zeros(0)
    pairs = _tree(z_query).sparse_distance_matrix(tree, math.sqrt(eta), output_type="ndarray")
    rows, cols = pairs["i"].astype(np.int64), pairs["j"].astype(np.int64)
    sim = ((z_query[rows] - z_tree[cols]) ** 2).sum(axis=1)  # eq. (12)
    ok = sim < eta
    return rows[ok], cols[ok], sim[ok]


def _min_per_row(n: int, rows: np.ndarray, values: np.ndarray) -> np.ndarray:
    out = np.full(n, np.inf)
    np.minimum.at(out, rows, values)
    return out


def _check_samples(s: np.ndarray, delta: np.ndarray, what: str) -> tuple[np.ndarray, np.ndarray]:
    s = np.asarray(s, dtype=float)
    delta = np.asarray(delta, dtype=float).reshape(-1)
    if s.ndim != 2 or len(s) != len(delta):
        raise ValueError(f"{what}: features {s.shape} and labels {delta.shape} do not match")
    bad = ~(np.isfinite(s).all(axis=1) & np.isfinite(delta))
    if bad.any():
        raise ValueError(f"{what}: non-finite feature or label in row {int(np.flatnonzero(bad)[0])}")
    return s, delta


# --- eq. (12)-(13)
def screen(
    s_new: np.ndarray,
    delta_new: np.ndarray,
    memory: Memory,
    mean,
    std,
    eta_D: float,
    evaluate: Evaluate = control_effort,
) -> np.ndarray:
    """Eq. (12)-(13): mask (N,) of the incremental samples kept for the update, D_i*.

    Kept: novel samples (sim >= eta_D to every memory sample), and similar samples (some memory samples with
    sim < eta_D) whose EVAL is no worse than that of ALL those similar memory samples. With an empty memory
    everything is novel.
    """
    s_new, delta_new = _check_samples(s_new, delta_new, "incremental data")
    n = len(delta_new)
    if len(memory) == 0 or n == 0:
        return np.ones(n, dtype=bool)
    z_mem, tree = _memory_tree(memory, mean, std)
    rows, cols, _ = _pairs_within(tree, z_mem, standardise(s_new, mean, std), eta_D)
    best_similar = _min_per_row(n, rows, memory.score[cols])  # inf where novel
    return evaluate(s_new, delta_new) <= best_similar  # delta_k^2 <= delta_j^2 for all similar j


# --- eq. (16)-(20)
def update_memory(
    memory: Memory,
    s_kept: np.ndarray,
    delta_kept: np.ndarray,
    mean,
    std,
    eta_M: float,
    evaluate: Evaluate = control_effort,
) -> tuple[Memory, dict]:
    """Eq. (16)-(20): the memory M_i after learning the screened data D_i* (s_kept, delta_kept).

    For each kept sample k, S_k = memory samples with sim(s_k, s_j) < eta_M (eq. 16, 18):
    - S_k empty: k is not represented -> added;
    - k evaluates strictly better than every sample of S_k: eq. (17) selects k -> S_k is replaced by k;
    - otherwise a memory sample is at least as good -> the memory keeps it and k is rejected.
    These decisions use M_{i-1}, so they do not depend on the order of the data. Then, so that the memory
    stays evenly spread (the paper's aim for eq. 16) and a 100 Hz log does not add runs of near-copies, the
    new samples are thinned among themselves best-first: a sample within eta_M of a better one added in the
    same update is represented by it and dropped ("thinned"). Every added sample is thus >= eta_M from every
    other sample of M_i. Among samples of equal EVAL the earlier in the data goes first, so with ties (EVAL =
    delta^2 ties for delta and -delta, and for every delta = 0) which of them enters depends on the order.

    Returns (M_i, stats) with stats: candidates, added (novel), replaced (new samples that replaced memory
    samples), removed (memory samples replaced), rejected (memory better), thinned, size.
    """
    s_kept, delta_kept = _check_samples(s_kept, delta_kept, "screened data")
    n = len(delta_kept)
    score_k = evaluate(s_kept, delta_kept)
    z_k = standardise(s_kept, mean, std)
    if len(memory):
        z_mem, tree = _memory_tree(memory, mean, std)
        rows, cols, _ = _pairs_within(tree, z_mem, z_k, eta_M)
    else:
        rows = cols = np.zeros(0, dtype=np.int64)
    best_in_S = _min_per_row(n, rows, memory.score[cols] if len(cols) else np.zeros(0))
    has_S = np.zeros(n, dtype=bool)
    has_S[rows] = True
    wins = score_k < best_in_S  # eq. (17): k = argmin EVAL over S_k u {k}; ties keep the memory sample
    rejected = has_S & ~wins

    # best-first thinning among the candidates that would enter the memory. Neighbours are looked up only
    # for the samples taken (each blocks its ball): all candidate pairs would be O(N^2) in memory when the
    # data cluster (straight driving at a constant speed gives thousands of near-identical samples; 10k of
    # them took 0.7 GB), while taken samples are >= eta_M apart, so each sample lies in few of their balls.
    cand = np.flatnonzero(wins)
    z_c = z_k[cand]
    tree_c = _tree(z_c) if len(cand) else None
    radius = math.sqrt(eta_M) if eta_M > 0 else 0.0
    order = np.lexsort((cand, score_k[cand]))  # lowest EVAL first, ties by position in the data
    taken = np.zeros(len(cand), dtype=bool)
    blocked = np.zeros(len(cand), dtype=bool)
    for i in order.tolist():
        if blocked[i]:
            continue
        taken[i] = True
        if radius > 0:
            nb = np.asarray(tree_c.query_ball_point(z_c[i], radius), dtype=np.int64)
            sim = ((z_c[nb] - z_c[i]) ** 2).sum(axis=1)  # eq. (12), strict sim < eta_M as in _pairs_within
            blocked[nb[sim < eta_M]] = True  # includes i itself (sim 0), harmless: it is taken
    enter = cand[taken]

    enter_mask = np.zeros(n, dtype=bool)
    enter_mask[enter] = True
    drop = np.zeros(len(memory), dtype=bool)
    pair_enters = enter_mask[rows]
    drop[cols[pair_enters]] = True  # memory samples replaced by a better new one
    new = Memory.from_samples(s_kept[enter], delta_kept[enter], evaluate)
    result = Memory.concat([memory.subset(~drop), new]) if len(memory) else new
    if len(result) == 0:
        result = Memory.empty(s_kept.shape[1] if s_kept.ndim == 2 else len(FEATURES))
    stats = {
        "candidates": n,
        "added": int((enter_mask & ~has_S).sum()),
        "replaced": int((enter_mask & has_S).sum()),
        "removed": int(drop.sum()),
        "rejected": int(rejected.sum()),
        "thinned": int(len(cand) - len(enter)),
        "size": len(result),
    }
    return result, stats


# --- initial memory
def initial_memory(
    demo_samples: Samples,
    size: int | float | None = None,
    rng: np.random.Generator | None = None,
    *,
    fraction: float | None = None,
    evaluate: Evaluate = control_effort,
) -> Memory:
    """Algorithm 1 line 2: M initialised with random samples of the demonstration D_d, drawn uniformly
    without replacement (also direct LLL's memory share of each drive's data).

    size: a number of samples (int) or a fraction of D_d (float in (0, 1], rounded); or pass fraction=.
    (The paper samples it "with knowledge evaluation"; here it is not thinned: the default thresholds are
    quantiles of the memory's own nearest-neighbour distances, so thinning first would move them.)
    """
    rng = rng if rng is not None else np.random.default_rng(0)
    n = len(demo_samples)
    if fraction is None and isinstance(size, float):
        fraction, size = size, None
    if fraction is not None:
        if not 0.0 < fraction <= 1.0:
            raise ValueError(f"fraction must be in (0, 1], got {fraction}")
        size = int(round(fraction * n))
    if size is None:
        raise ValueError("initial_memory needs a size or a fraction")
    if not 0 <= int(size) <= n:
        raise ValueError(f"memory size {size} outside [0, {n}] (the demonstration has {n} samples)")
    idx = np.sort(rng.choice(n, size=int(size), replace=False))
    return Memory.from_samples(demo_samples.s[idx], demo_samples.delta[idx], evaluate)


# --- thresholds
def nn_sq_distances(z: np.ndarray) -> np.ndarray:
    """Squared distance from every row of z to its nearest other row (through the tree)."""
    if len(z) < 2:
        raise ValueError(f"need at least 2 samples for nearest-neighbour distances, got {len(z)}")
    d, _ = cKDTree(z).query(z, k=2)
    return d[:, 1] ** 2


def default_thresholds(
    s_std: np.ndarray,
    fraction: float = 0.1,
    quantile_D: float = 0.5,
    quantile_M: float = 0.5,
    max_samples: int = 20_000,
    rng: np.random.Generator | None = None,
) -> tuple[float, float]:
    """(eta_D, eta_M) from the density of the standardised demonstration s_std (N, 4).

    Why data-derived: a fixed threshold means nothing without the data's density; in feasibility runs made
    before this code (not in the tree) a fixed 0.05 on squared standardised distance kept nearly every
    sample (docs/results.md, section "The double lane change", measures what other quantiles trade). Why on a
    memory-sized random subset (`fraction`, the memory's share of D_d) rather than on all of D_d: at 100 Hz a
    sample's nearest neighbour is the sample 10 ms before it, so all-pairs nearest-neighbour distances
    measure the sampling rate, not how densely the memory covers the state space. The memory is what new
    data is compared with, so its own spacing is the scale: with the median NN squared distance (quantile
    0.5) a new sample counts as "similar" when it lies closer to the memory than a typical memory sample lies
    to its neighbour, and the memory becomes a packing with about the initial memory's spacing, so its size
    stays bounded in a region that is driven again and again.
    """
    s_std = np.asarray(s_std, dtype=float)
    if s_std.ndim != 2 or len(s_std) < 4:
        raise ValueError(f"need standardised samples of shape (N >= 4, d), got {s_std.shape}")
    rng = rng if rng is not None else np.random.default_rng(0)
    m = int(np.clip(round(fraction * len(s_std)), 2, max_samples))
    z = s_std[rng.choice(len(s_std), size=min(m, len(s_std)), replace=False)]
    d2 = nn_sq_distances(z)
    d2 = d2[d2 > 0] if (d2 > 0).any() else d2  # exact duplicates would pull the quantile to 0
    return float(np.quantile(d2, quantile_D)), float(np.quantile(d2, quantile_M))
