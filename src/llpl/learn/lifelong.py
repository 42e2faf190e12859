"""The lifelong loop, Algorithm 1: drive, collect incremental data, evaluate it against the episodic memory,
update (by rehearsal, or A-GEM as the paper), gate, persist, swap.

`LifelongController` wraps a `PolicyController`. Every control step it drives (Alg. 1 lines 5-6) and records
what the sensors saw (line 7: speed, IMU yaw rate and the steering-angle sensor, the same streams a
demonstration log has). When `t_update` seconds have elapsed or the vehicle crosses a section boundary
(line 8), the buffer becomes a `Log`, `samples_from_log` turns it into samples with the *same feature code*
as the demonstration, and `Updater.update` runs lines 9-12:

  - split the incremental data D_i by time blocks: `holdout_fraction` of it is held out for the gate
    (the candidate never trains on it);
  - method "llpl": D_i* = screen(D_i, M) (eq. 12-13, `learn.knowledge`), the paper's A-GEM on D_i* against
    M (eq. 9-11, 14-15, `learn.agem`), M <- update_memory(M, D_i*) (eq. 16-20);
  - method "lll" (the paper's direct LLL): A-GEM on all of D_i, M <- M + a random 10 % of D_i;
  - with `update="rehearsal"` (the default) either of the two trains on M plus the kept data instead (eq. 8
    from the incumbent's weights), the memory trained on rather than only protected; `update="agem"` is
    the paper's A-GEM step, `as_in_the_paper` its whole scheme; with `update="best"` both
    candidates are trained, each goes to the gate, and the accepted one that re-drives the stretch best
    is kept (`_merit`);
  - method "il" (the paper's offline IL retraining): eq. (8) on the demonstration plus everything driven,
    from the initial policy's weights (a cut-down schedule from scratch drove out of the lane);
  - the gate (`learn.gate`) compares candidate and incumbent on the held-out data and the memory (and an
    optional closed-loop check); the knowledge store records the accepted version with its memory and data
    in one transaction, or records the rejection with its reasons (`learn.store`);
  - an accepted candidate is published with `PolicyController.set_policy` (line 11);
  - the road's verdict (`road_check`, on by default; `Updater._road`): the drive after an accepted update,
    when it is of the same stretch, says whether the new version drives it better than its parent did. If
    it drove it worse, the version is rolled back (its parent and the parent's memory incumbent
    again, in the store too) before that drive's update, and the gate's re-drive of the stretch is from
    then on read with the model's optimism the road showed there (`road_margin`): the model can only vouch
    for what it has, and the road says where it has not.

The incumbent is never trained in place: the update works on a copy, so the policy driving the car is
always a complete one. In simulation the update runs synchronously between two control steps; with
`background=True` (a real vehicle) it runs in a `threading.Thread` and the swap is a single reference
assignment taken at the next control step.
"""

from __future__ import annotations

import math
import sys
import threading
import time
import warnings
from dataclasses import dataclass, field, replace

import numpy as np
import torch

from llpl.data.features import DEFAULT_RATE, Samples, samples_from_log
from llpl.files import to_jsonable
from llpl.learn.agem import AgemConfig, agem_fit
from llpl.learn.gate import (
    CLOSED_LOOP_ABS,
    CLOSED_LOOP_TOL,
    GATE_MODEL,
    STRETCH_TOL,
    GateConfig,
    GateDecision,
    closed_loop_check,
    evaluate_gate,
    redrive_stretch,
)
from llpl.learn.imitation import ILConfig, TooFewBlocks, block_split, train_il
from llpl.policy.controller import PolicyController, TargetConfig
from llpl.policy.mlp import Policy
from llpl.types import Log, Observation

METHODS = ("llpl", "lll", "il")
UPDATES = ("agem", "rehearsal", "best")


@dataclass(frozen=True)
class LifelongConfig:
    method: str = "llpl"  # llpl | lll | il (the paper's three schemes)
    t_update: float = float("inf")  # driving time between updates [s] (Alg. 1 line 8)
    update_at_sections: bool = True  # also update when the vehicle enters a new path section
    min_samples: int = 200  # fewer new samples than this: wait for more data
    holdout_fraction: float = 0.2  # share of D_i held out for the gate (time blocks)
    # holdout block length [s]; with the gate at most the time min_samples span at 100 Hz. A stretch that
    # holds fewer than two blocks (one of hardly more than min_samples, or with sensor gaps), or whose split
    # leaves less than half a block to train on or to hold out, is a rejection, "skipped"
    holdout_block: float = 2.0
    memory_fraction: float = 0.1  # "lll": share of each execution added to the memory at random
    eta_D: float | None = None  # eq. (13) screening threshold (None: knowledge.default_thresholds)
    eta_M: float | None = None  # eq. (18) memory threshold
    # EVAL of eq. (17)/(19), what "better" means among similar samples: control_effort (delta^2, the paper's)
    # or lateral_acceleration ((v r)^2, the paper's comfort alternative); a key of knowledge.EVALUATORS
    evaluate: str = "control_effort"
    use_gate: bool = True
    # keep the A-GEM epoch that is best on validation blocks of the kept data (learn.agem.agem_fit). Measured
    # (DLC at 12 m/s on MB, seeds 0-4, 2nd revisit / initial; experiments.dlc_revisits.run with
    # RevisitConfig(lifelong=LifelongConfig(select_epoch=...)), without the ceiling): the paper's
    # demonstration 0.93-1.10 without, 0.93-1.07 with; a 15-20 m/s demonstration median 0.56 [0.41, 1.00]
    # without (4 of 10 updates rejected), 0.56 [0.42, 0.73] with (3 of 10 rejected; also `llpl reproduce
    # --only dlc_revisits --seeds 5 --demo-speeds 15,20`)
    select_epoch: bool = True
    # exact A-GEM (SGD on the projected gradient) with a large memory batch for g_ref (see AgemConfig)
    agem: AgemConfig = field(default_factory=AgemConfig)
    # the gate's settings (a config file's [lifelong.gate]); its defaults differ from GateConfig's own in the
    # memory's and the slices' bounds. Measured on DLC updates: exact A-GEM kept the memory's overall MSE
    # unchanged (2.520e-6 vs 2.525e-6 rad^2) while the held-out MSE fell 24x, yet the gate's default slice
    # check rejected it for slices going from 1.3 to 2.2 mrad RMS. A slice is "markedly worse" here only
    # beyond +25 % plus (3.2 mrad)^2; the closed-loop check judges the behaviour. The memory as a whole is
    # "forgotten" only beyond +25 % plus a rise of (1 mrad)^2: measured on a DLC drive of a policy whose
    # demonstration lacked the test speed (15-20 m/s only), exact A-GEM cut the held-out MSE from 27e-6 to
    # 9.5e-6 rad^2 and raised the memory's from 0.14e-6 to 0.76e-6 (0.37 to 0.87 mrad RMS: millimetres
    # over the feature window), which the relative bound alone rejected; accepted, the next drive's mean
    # |e_lat| fell from 0.191 to 0.081 m.
    gate: GateConfig = field(
        default_factory=lambda: GateConfig(memory_rel_tol=0.25, memory_abs_tol=1e-6, slice_abs_tol=1e-5)
    )
    il: ILConfig = field(default_factory=ILConfig)  # the "il" scheme's retraining on all data (eq. 8)
    # how "llpl" and "lll" train the candidate on the kept data: "rehearsal" (the default: eq. 8 on the memory
    # plus the kept data, from the incumbent's weights, with Adam and the `rehearsal` schedule: the memory is
    # trained on, not only protected), "agem" (the paper's eq. 9-11: the memory only constrains the step) or
    # "best" (both; the gate keeps the accepted one that re-drives the stretch best). Rehearsal is the
    # default because, with the gate, it keeps what a drive teaches where A-GEM's gain is refused: the DLC
    # from a 15/20 m/s demonstration (MB, 12 m/s, 5 seeds, 2nd revisit vs initial, `llpl reproduce --only
    # dlc_gap --seeds 5 --update U`) rehearsal -26.6 % [-31, -20], 7 of 10 accepted, A-GEM -6.1 % [-13, 0],
    # 3 of 10, best -23.8 %; the noisy field logs (6 seeds, held-out path vs IL-only) rehearsal -4.4 %
    # [-35, +3.8], A-GEM +1.6 % [-14, +44]; the whole `llpl reproduce`: README. The paper's scheme as written
    # is `as_in_the_paper` (the baselines and `--no-gate` run so). docs/results.md, "Rehearsal in every
    # experiment" and "What the gate costs, and what it keeps out"
    update: str = "rehearsal"
    # the schedule of update = "rehearsal": eq. (8) on the memory plus the kept data, from the incumbent
    rehearsal: ILConfig = field(
        default_factory=lambda: ILConfig(max_epochs=30, patience=30, block=2.0, monotone=0.0)
    )
    # the road's verdict (`Updater._road`): when a version accepted on a drive of a stretch then drives the
    # same stretch worse than its parent did (mean |e_lat| more than `road_tol` worse), it is
    # rolled back, its parent and the parent's memory incumbent again, and the gate's re-drive of that
    # stretch is from then on read with the model's optimism the road has shown there (`road_margin`)
    road_check: bool = True
    road_tol: float = 0.0  # [share]: how much worse the next drive may be before the road refuses a version

    def __post_init__(self):
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {self.method!r}")
        if self.update not in UPDATES:
            raise ValueError(f"update must be one of {UPDATES}, got {self.update!r}")
        if self.update == "best" and not self.use_gate:
            raise ValueError("update 'best' needs the gate (use_gate=True): the gate chooses the candidate")
        if not 0.0 <= self.holdout_fraction < 1.0:
            raise ValueError(f"holdout_fraction must be in [0, 1), got {self.holdout_fraction}")
        if not self.holdout_block > 0:
            raise ValueError(f"holdout_block must be > 0 s, got {self.holdout_block}")
        shortest = self.min_samples / DEFAULT_RATE  # [s]: the least driving an update runs on
        if self.use_gate and self.holdout_fraction > 0 and self.holdout_block > shortest:
            raise ValueError(
                f"holdout_block {self.holdout_block:g} s is longer than the shortest stretch an update runs "
                f"on (min_samples {self.min_samples} at {DEFAULT_RATE:g} Hz: {shortest:g} s), which then "
                "holds no two blocks for the gate's held-out split: lower holdout_block or raise min_samples"
            )
        if self.rehearsal.hidden != ILConfig().hidden:  # would be recorded in settings.toml, and ignored
            raise ValueError(
                f"rehearsal.hidden {list(self.rehearsal.hidden)}: rehearsal continues from the incumbent's "
                "weights, so its layers are the incumbent's; remove the key (il.hidden sets the layers of "
                "imitation and of IL retraining)"
            )
        from llpl.learn.knowledge import EVALUATORS

        if self.evaluate not in EVALUATORS:
            raise ValueError(f"evaluate must be one of {', '.join(EVALUATORS)}, got {self.evaluate!r}")


def as_in_the_paper(config: LifelongConfig) -> LifelongConfig:
    """The paper's Algorithm 1 as written: A-GEM (eq. 9-11) for its configured epochs without the epoch
    selection (which keeps an epoch only within the gate's memory bound, a gate of its own), and no update
    gate. The paper's baselines (direct LLL, IL retraining) run so, and `llpl reproduce --no-gate` runs
    every lineage so. Nor does it take the road's verdict (`road_check`), a gate of the driven stretch."""
    return replace(config, use_gate=False, select_epoch=False, update="agem", road_check=False)


@dataclass
class UpdateResult:
    accepted: bool
    version: int | None  # store version of the accepted candidate (None: rejected or no store)
    policy: Policy  # the policy in force after the update
    record: dict  # statistics: screened, kept, memory size, seconds, gate reasons


def _memory_cls():
    from llpl.learn.knowledge import Memory

    return Memory


class Updater:
    """Lines 9-12 of Algorithm 1 for one lineage: the incumbent policy, the memory M, the store.

    With a store, what the lineage fixed or gathered before is read back from it, so a restarted loop goes
    on as the first one would have (`_from_store`): eta_D and eta_M, the road's verdicts, and for "il" the
    initial policy (the lineage's first version) and what was driven (the stored data of every accepted
    update; a rejected update's data are not stored, so a restart retrains without them)."""

    def __init__(
        self,
        policy: Policy,
        memory,
        config: LifelongConfig = LifelongConfig(),
        generator: torch.Generator | None = None,
        store=None,
        demo: Samples | None = None,
        closed_loop=None,
        closed_loop_for=None,
    ):
        self.config = config
        self.policy = policy
        self.memory = self._scored(memory)
        self.generator = generator if generator is not None else torch.Generator().manual_seed(0)
        self.rng = np.random.default_rng(int(torch.randint(0, 2**31 - 1, (1,), generator=self.generator)))
        self.store = store
        self.demo = demo  # needed by "il" (retraining on all data)
        self.initial = policy.copy()  # "il" retrains from its weights
        self.driven: list[Samples] = []  # everything driven so far ("il")
        # optional closed-loop check for the gate: closed_loop(candidate, incumbent) -> (ok, details); or
        # closed_loop_for(drive) -> such a check of the stretch an update's data were driven on (its
        # `data.meta["drive"]`, None when they carry none), built once per update (`evolve`)
        self.closed_loop = closed_loop
        self.closed_loop_for = closed_loop_for
        self._lock = threading.Lock()  # one update at a time
        self._thresholds: tuple[float, float] | None = None  # fixed for the lineage once computed
        # the road's verdict (`_road`): the last accepted update's stretch, drive and parent, and the model's
        # optimism the road has shown per stretch [(stretch, factor)]; a store's history has both
        self._accepted: dict | None = None
        self._optimism: list[tuple[dict, float]] = []
        if store is not None:
            self._from_store()

    def _from_store(self) -> None:
        """What the store's history fixes for this loop: the thresholds of the lineage's first update that
        computed them (its record's eta_D and eta_M: computed again from today's memory they differ), the
        road's verdicts (`_road_history`) and, for "il", its starting point and the data driven so far."""
        rows = self.store.updates()
        first = next((u["record"] for u in rows if {"eta_D", "eta_M"} <= set(u["record"] or {})), None)
        if first is not None:
            self._thresholds = float(first["eta_D"]), float(first["eta_M"])
        self._road_history(rows)
        versions = self.store.versions() if self.config.method == "il" else []
        if versions:
            root = versions[0]["id"]  # the lineage's first version, the initial policy
            data, _ = self.store.load_version(root)
            self.initial = Policy.from_bytes(data, f"{self.store.path} (version {root})")
            self.driven = [self.store.data(("update",))]

    def _scored(self, memory):
        """The memory with EVAL (`config.evaluate`) of every sample: what a store holds is each sample's
        EVAL when it was added, and the lineage's EVAL decides (both EVALs are functions of s and delta)."""
        from llpl.learn.knowledge import EVALUATORS

        if memory is None or self.config.evaluate == "control_effort":  # what every memory is made with
            return memory
        memory = memory.subset(np.arange(len(memory)))  # a copy: the caller's memory is not changed
        memory.score = EVALUATORS[self.config.evaluate](memory.s, memory.delta)
        return memory

    def thresholds(self) -> tuple[float, float]:
        from llpl.learn.knowledge import default_thresholds

        c = self.config
        if c.eta_D is not None and c.eta_M is not None:
            return c.eta_D, c.eta_M
        if self._thresholds is None:
            # the memory is already the memory-sized share of the demonstration: use all of it (fraction 1)
            self._thresholds = default_thresholds(self.policy.normaliser(self.memory.s), fraction=1.0)
        d_default, m_default = self._thresholds
        return (c.eta_D if c.eta_D is not None else d_default, c.eta_M if c.eta_M is not None else m_default)

    def update(self, data: Samples) -> UpdateResult:
        with self._lock:
            return self._update(data)

    def judge(self, drive: dict | None) -> dict | None:
        """The road's verdict (`_road`) on the version in force from a drive no update follows: the last
        drive of a run, which would otherwise leave the last accepted version unjudged. The same verdict
        an update would have given first (a version that drove its stretch worse than its parent is
        rolled back, in the store too); None when there was nothing to judge."""
        with self._lock:
            switched = self._follow_store()
            road = self._road(drive)
        if road is not None:
            road.pop("baseline", None)
        if switched is not None:
            road = (road or {"rolled_back": False}) | {"store_incumbent": switched}
        return road

    def _follow_store(self) -> dict | None:
        """When the store's incumbent is no longer the version in force (an operator's `llpl policy rollback`
        while the loop drives), the store's incumbent and its memory take over, also when no update of the
        loop would be accepted (it had switched only on committing one). The road's verdict on the version
        that drove is then not given: the operator has judged it. Returns {"from", "to"} or None."""
        current = self.policy.meta.get("version")
        if self.store is None or current is None or self.store.incumbent_version() == current:
            return None
        self.policy, self.memory = self._store_incumbent()
        self._accepted = None
        return {"from": current, "to": self.policy.meta["version"]}

    def _update(self, data: Samples) -> UpdateResult:
        from llpl.learn import knowledge
        from llpl.learn.store import IncumbentChanged

        torch.set_num_threads(1)  # shared cores: small matrix products are 10x slower with two threads
        c = self.config
        t0 = time.perf_counter()
        drive = data.meta.get("drive")
        record = self._record_of(data)
        switched = self._follow_store()  # an operator's rollback while the loop drove: theirs steers on
        if switched is not None:
            record["store_incumbent"] = switched
        road = self._road(drive)  # may make the last version's parent incumbent again
        if road is not None:
            record["road"] = road
        if drive is not None:  # the stretch learned from and how well it was driven (for the road's verdict)
            # and the incumbent's own drive of it, what the candidate's next drive is compared with: this one,
            # or, when the road has just rolled back the version that drove it, the parent's drive before
            baseline = road.pop("baseline", drive) if road else drive
            record.update({"drive": drive, "baseline": baseline})
        incumbent = self.policy
        norm = incumbent.normaliser
        memory = self.memory
        # held-out blocks for the gate; the candidate trains on the rest
        if c.holdout_fraction > 0 and c.use_gate:
            try:
                tr, ho = self._heldout_split(data.t)
            except TooFewBlocks as e:  # too short a stretch to hold some of it out: nothing to judge it on
                record.update({"screened": 0, "kept": 0, "heldout": 0})
                reason = f"update skipped: {len(data)} samples, {e} (holdout_block)"
                return self._refused(record, memory, t0, reason, "skipped")
        else:
            tr, ho = np.arange(len(data)), np.zeros(0, dtype=int)
        train, heldout = data.subset(tr), data.subset(ho)
        if c.method == "llpl":
            eta_d, eta_m = self.thresholds()
            evaluate = knowledge.EVALUATORS[c.evaluate]
            # eq. (12)-(13)
            mask = knowledge.screen(train.s, train.delta, memory, norm.mean, norm.std, eta_d, evaluate)
            kept = train.subset(np.flatnonzero(mask))
            new_memory, mem_stats = knowledge.update_memory(
                memory, kept.s, kept.delta, norm.mean, norm.std, eta_m, evaluate
            )
            record.update({"eta_D": eta_d, "eta_M": eta_m, "memory_update": _record(mem_stats)})
        elif c.method == "lll":
            kept = train
            extra = knowledge.initial_memory(
                train, fraction=c.memory_fraction, rng=self.rng, evaluate=knowledge.EVALUATORS[c.evaluate]
            )
            new_memory = _memory_cls().concat([memory, extra])
        else:  # "il": offline retraining on the demonstration plus all data driven so far
            kept = train
            self.driven.append(train)
            new_memory = memory
        record.update(
            {
                "screened": len(train),
                "kept": len(kept),
                "heldout": len(heldout),
                # how well the incumbent already predicts its own drive: its RMS error on the held-out blocks
                "incumbent_residual": _rms(incumbent.predict(heldout.s) - heldout.delta)
                if len(heldout)
                else None,
                "candidate_memory_size": len(new_memory.delta),  # M_i if the gate accepts
            }
        )
        if not len(kept):  # a familiar stretch: the knowledge evaluation kept none of it, nothing to train on
            reason = (f"the knowledge evaluation kept none of the {len(train)} samples: the memory holds "
                      "them, or better ones (eq. 13)")  # fmt: skip
            return self._refused(record, memory, t0, reason, "nothing_kept")
        screening = time.perf_counter() - t0
        # one candidate per update ("best": A-GEM's and rehearsal's), each trained and judged on its own,
        # the closed-loop check built once for both (each policy drives it once)
        margin = self.road_margin(drive)
        check = self.closed_loop_for(drive) if self.closed_loop_for is not None else self.closed_loop
        tried = [self._candidate(how, incumbent, kept, memory, heldout, margin, check)
                 for how in self._updates()]  # fmt: skip
        passed = [t for t in tried if t["accepted"]]
        chosen = min(passed, key=_merit) if passed else tried[0]
        candidate, fit, accepted = chosen["policy"], chosen["fit"], chosen["accepted"]
        if accepted or len(tried) == 1:
            reasons, rejected_by = chosen["reasons"], chosen["rejected_by"]
        else:  # every candidate refused: all their reasons; the first's kind of refusal
            reasons = [f"{t['update']}: {r}" for t in tried for r in t["reasons"]]
            rejected_by = tried[0]["rejected_by"]
        record.update(
            {
                "update": chosen["update"],
                "fit": _record({k: v for k, v in fit.items() if k not in ("loss_new", "loss_mem", "config")}),
                "train_seconds": screening + sum(t["train_seconds"] for t in tried),
                "accepted": accepted,
                "memory_size": len((new_memory if accepted else memory).delta),  # what the lineage holds now
                "gate_reasons": reasons,
                "rejected_by": rejected_by,
                "gate": _record(chosen["gate"]),
            }
        )
        if len(tried) > 1:
            record["candidates"] = [_record(_summary(t)) for t in tried]
        version = None
        if accepted and self.store is not None:
            try:
                version = self.store.commit_update(
                    candidate.to_bytes(), candidate.meta, new_memory, kept, record,
                    metrics=_version_metrics(chosen["gate"]), parent=incumbent.meta.get("version"),
                )  # fmt: skip
                candidate.meta["version"] = version
            except IncumbentChanged as e:  # the operator's choice wins: continue from the store's incumbent
                accepted = False
                record.update({"accepted": False, "rejected_by": "store", "gate_reasons": [str(e)]})
                self.policy, self.memory = self._store_incumbent()
                record["memory_size"] = len(self.memory.delta)
        if accepted:
            if drive is not None:  # what the road's verdict on the next drive of this stretch compares with
                # the parent itself only without a store (with one, its version id is enough to roll back)
                parent = (incumbent, memory) if self.store is None else None
                self._accepted = {"baseline": baseline, "policy": candidate, "parent": parent,
                                  "parent_version": incumbent.meta.get("version"),
                                  "model": _loop_ratio(chosen["gate"])}  # fmt: skip
            self.policy, self.memory = candidate, new_memory
        elif self.store is not None:
            self.store.record_rejection(record)
        record["seconds"] = time.perf_counter() - t0
        record["version"] = version
        return UpdateResult(accepted, version, self.policy, record)

    def skip(self, data: Samples, reason: str) -> UpdateResult:
        """A stretch too short to update on, refused as "skipped" with `reason` (in the store's history
        too), so that no driven stretch leaves without a record."""
        record = self._record_of(data) | {"screened": 0, "kept": 0, "heldout": 0}
        return self._refused(record, self.memory, time.perf_counter(), reason, "skipped")

    def _record_of(self, data: Samples) -> dict:
        """What every update's record starts with: the method and the data it was given, with the steps the
        lifelong loop left out for a non-finite sensor value (`nonfinite`)."""
        record = {"method": self.config.method, "samples": len(data),
                  "t_start": float(data.t[0]) if len(data) else 0}  # fmt: skip
        if "nonfinite" in data.meta:
            record["nonfinite"] = int(data.meta["nonfinite"])
        return record

    def _refused(self, record: dict, memory, t0: float, reason: str, rejected_by: str) -> UpdateResult:
        """An update refused before any candidate was trained (nothing kept, or too short to judge): a
        rejection like the gate's, with the record's fields every update has, in the store's history too."""
        record.update({"train_seconds": time.perf_counter() - t0, "accepted": False,
                       "memory_size": len(memory.delta), "gate_reasons": [reason], "rejected_by": rejected_by,
                       "gate": {}})  # fmt: skip
        if self.store is not None:
            self.store.record_rejection(record)
        record["seconds"], record["version"] = time.perf_counter() - t0, None
        return UpdateResult(False, None, self.policy, record)

    def _road(self, drive: dict | None) -> dict | None:
        """The road's verdict on the version in force, from the drive that just ended (`drive`, as
        `ObservationRecorder.drive`): when that version was accepted on the drive before, of the same stretch,
        and now drove it more than `road_tol` worse in mean |e_lat| than its parent had (the baseline: the
        parent's drive of the stretch, the one the version learned from unless that was itself a rolled-back
        version's), it is rolled back (its parent and the parent's memory are incumbent again; in the store
        too, unless an operator has chosen another incumbent meanwhile), and the ratio of the road's change
        to the gate's re-drive's (the model's optimism on the stretch) is kept for `road_margin`. The drive's
        data are still learned from: they are the vehicle's true inverse dynamics, whichever policy steered.
        A version the road keeps has the verdict added to its metrics in the store ("road"), so that it is
        judged once, after a restart too. None when there was nothing to judge.

        Only the direct case is judged: a version whose next drive is of another stretch (a road's next
        section) is not compared later, since a rollback then would undo the updates of the stretches between.
        """
        last, self._accepted = self._accepted, None
        if not (self.config.road_check and drive and last and last.get("policy") is self.policy
                and _same_stretch(drive, last["baseline"])):  # fmt: skip
            return None
        before, after = last["baseline"]["lateral_mean_abs"], drive["lateral_mean_abs"]
        ratio = after / before if before > 0 else math.inf
        out = {"version": self.policy.meta.get("version"), "before": before, "after": after,
               "change": 100.0 * (ratio - 1.0), "model_change": None if last["model"] is None
               else 100.0 * (last["model"] - 1.0), "rolled_back": False}  # fmt: skip
        if not ratio > 1.0 + self.config.road_tol:
            # kept: in its metrics, so that a restarted loop does not judge it again (`_road_history`)
            if self.store is not None and out["version"] is not None:
                verdict = {k: out[k] for k in ("before", "after", "change", "model_change")}
                self.store.add_metrics(out["version"], {"road": verdict})
            return out
        stretch = {"path": drive["path"], "s": list(drive["s"])}
        factor = ratio / last["model"] if last["model"] is not None else None
        out |= {"stretch": stretch, "factor": factor}
        reason = (f"the road: it drove {drive['path']} {out['change']:+.2f} % in mean |e_lat| against its "
                  f"parent's drive ({after:.4g} m against {before:.4g} m)")  # fmt: skip
        if self.store is not None:
            # one transaction, with what the margin needs: a restarted loop reads it back (`_road_history`);
            # it checks that the version judged is still the store's incumbent: the operator's choice wins
            from llpl.learn.store import IncumbentChanged

            try:
                self.store.rollback(last["parent_version"], reason, {"stretch": stretch, "factor": factor},
                                    expected=self.policy.meta.get("version"))  # fmt: skip
            except IncumbentChanged:
                return out | {"reason": "the store's incumbent changed meanwhile: no rollback"}
            parent, memory = self._store_incumbent()
        else:
            parent, memory = last["parent"]
        if factor is not None:
            self._optimism.append((stretch, factor))
        self.policy, self.memory = parent, memory
        return out | {"rolled_back": True, "reason": reason, "to": parent.meta.get("version"),
                      "baseline": last["baseline"]}  # fmt: skip

    def _road_history(self, rows: list[dict]) -> None:
        """What the road's verdict knows, from the store's history (`rows`, `KnowledgeStore.updates`): the
        factors of its rollbacks and, when the last row is the accepted update that made the incumbent and
        the road has not judged that version yet (its metrics have no "road"), its baseline (so the loop's
        next drive is judged after a restart too, and a version the road kept is not judged again)."""
        for u in rows:
            rec = u["record"] or {}
            if u["kind"] == "rollback" and rec.get("factor") is not None and rec.get("stretch"):
                self._optimism.append((rec["stretch"], float(rec["factor"])))
        last = rows[-1] if rows else None
        rec = (last or {}).get("record") or {}
        if (last and last["kind"] == "update" and last["decision"] == "accepted" and rec.get("baseline")
                and last["version"] == self.policy.meta.get("version")
                and "road" not in self._stored_metrics(last["version"])):  # fmt: skip
            model = _loop_ratio(rec.get("gate") or {})
            self._accepted = {"baseline": rec["baseline"], "policy": self.policy, "parent": None,
                              "parent_version": last["parent"], "model": model}  # fmt: skip

    def _stored_metrics(self, version: int) -> dict:
        return next((v["metrics"] for v in self.store.versions() if v["id"] == version), {})

    def road_margin(self, drive: dict | None) -> float:
        """The model's optimism the road has shown on the stretch of `drive` (1: none seen): the largest
        ratio of the road's change in mean |e_lat| to the gate's re-drive's over the rollbacks there. The
        gate's re-drive then passes a candidate only if its mean |e_lat| on the model times this is within
        the check's own bound (`_with_margin`)."""
        factors = [f for d, f in self._optimism if drive and _same_stretch(d, drive)]
        return max(factors, default=1.0)

    def _store_incumbent(self):
        """(policy, memory) of the store's incumbent, as `open_lineage` loads them."""
        version, data, _ = self.store.incumbent()
        policy = Policy.from_bytes(data, f"{self.store.path} (version {version})")
        policy.meta["version"] = version
        return policy, self._scored(self.store.memory(version))

    def _updates(self) -> tuple[str, ...]:
        """The ways the candidates are trained: "il" retrains; the others by `update` ("best": both)."""
        if self.config.method == "il":
            return ("il",)
        return ("agem", "rehearsal") if self.config.update == "best" else (self.config.update,)

    def _candidate(
        self, how: str, incumbent: Policy, kept: Samples, memory, heldout: Samples, margin: float = 1.0,
        check=None,
    ) -> dict:  # fmt: skip
        """Train one candidate from the incumbent (`how`: agem | rehearsal | il) and put it to the gate
        (`margin`: the road's, `road_margin`; `check`: the update's closed-loop check, or None)."""
        c, t0 = self.config, time.perf_counter()
        if how == "il":  # offline retraining from the initial policy's weights on all data
            everything = Samples.concat(([self.demo] if self.demo is not None else []) + self.driven)
            start = self.initial.copy()
            candidate, fit = train_il(everything, c.il, self.generator, steer_max=incumbent.steer_max,
                                      window=incumbent.window, net=start.net,
                                      normaliser=start.normaliser.widen(everything.s))  # fmt: skip
        else:
            candidate = incumbent.copy()
            fit = self._fit(candidate, kept, memory, how)
            candidate.normaliser = incumbent.normaliser.widen(kept.s)
        # its version is the store's to give when it commits (until then it has none, not its parent's)
        candidate.meta = {**incumbent.meta, "trained_by": c.method, "parent": incumbent.meta.get("version"),
                          "version": None}  # fmt: skip
        if how != "il":
            candidate.meta["update"] = how
        candidate.refresh()
        seconds = time.perf_counter() - t0
        # no A-GEM epoch beat the incumbent on the validation blocks: nothing was learned, nothing to publish
        # (agem_fit's epochs count from 1; rehearsal's are counted so too; train_il's from 0, the first one)
        if c.use_gate and how == "agem" and fit.get("best_epoch") == 0:
            accepted, gate, rejected_by = False, {}, "nothing_learned"
            reasons = [f"no A-GEM epoch improved the validation blocks of the new data (MSE "
                       f"{fit['val_mse'][0]:.4g} rad^2 unchanged) within the memory bound"]  # fmt: skip
        else:  # the gate judges on the memory the candidate was constrained by, M_{i-1} (see learn.gate)
            d = self._gate(candidate, incumbent, heldout, memory, margin, check)
            accepted, reasons, gate, rejected_by = d.accepted, list(d.reasons), d.stats, d.rejected_by
        return {"update": how, "policy": candidate, "fit": fit, "train_seconds": seconds, "gate": gate,
                "accepted": accepted, "reasons": reasons, "rejected_by": rejected_by}  # fmt: skip

    def _fit(self, candidate: Policy, kept: Samples, memory, how: str) -> dict:
        """A-GEM on the kept data (eq. 9-11), or rehearsal (`_rehearse`) when `update` says so. With
        `select_epoch`, a share of the kept data's time blocks picks the A-GEM epoch to keep, among those
        the gate would not call forgetting (`agem_fit`)."""
        c, norm = self.config, candidate.normaliser
        if how == "rehearsal":
            return self._rehearse(candidate, kept, memory)
        fit_part, validation, tolerance = kept, None, None
        if c.select_epoch and c.holdout_fraction > 0:  # (a share of 0 holds nothing out to select by)
            try:
                f, v = self._blocks(kept.t)
            except TooFewBlocks:  # fewer than two blocks kept: nothing to validate on, fit everything
                f, v = np.arange(len(kept)), np.zeros(0, dtype=int)
            if len(f) and len(v):
                fit_part, val = kept.subset(f), kept.subset(v)
                validation = (norm(val.s), val.delta)
                tolerance = self.config.gate.tolerance("memory")
        return agem_fit(candidate.net, norm(fit_part.s), fit_part.delta, norm(memory.s), memory.delta, c.agem,
                        self.generator, validation, tolerance)  # fmt: skip

    def _rehearse(self, candidate: Policy, kept: Samples, memory) -> dict:
        """Eq. (8) on M + the kept data, continuing from the incumbent's weights (`candidate.net`, trained in
        place); the memory's rows, which carry no time, stand in as consecutive 10 ms samples so its
        validation blocks are whole groups of them. The epoch kept is the best on held-out blocks of both
        (with the default patience of 30 for 30 epochs, nothing stops early)."""
        c = self.config
        t_mem = np.arange(len(memory.delta)) * 0.01
        rows = Samples(memory.s, memory.delta, t_mem, {"window": candidate.window})
        _, stats = train_il(Samples.concat([rows, kept]), c.rehearsal, self.generator,
                            steer_max=candidate.steer_max, window=candidate.window, net=candidate.net,
                            normaliser=candidate.normaliser.widen(kept.s))  # fmt: skip
        # epochs counted from 1, as agem_fit's (0 would read as "nothing learned"); the gate judges
        return {**stats, "best_epoch": stats["best_epoch"] + 1, "val_mse": stats["history"]}

    def _blocks(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(rest, held out): a `holdout_fraction` of whole `holdout_block` time blocks held out."""
        return block_split(t, self.config.holdout_fraction, self.config.holdout_block, self.generator)

    def _heldout_split(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """`_blocks` of a drive for the gate, each side at least half a block long: a stretch of one block and
        a sliver had the gate judge on a single held-out sample, or the candidate train on one."""
        tr, ho = self._blocks(t)
        least = 0.5 * self.config.holdout_block * DEFAULT_RATE
        if min(len(tr), len(ho)) < least:
            raise TooFewBlocks(
                f"the {self.config.holdout_block:g} s blocks split it {len(tr)} to train on and {len(ho)} "
                f"held out: each side needs at least half a block ({least:.0f} samples)"
            )
        return tr, ho

    def _gate(self, candidate: Policy, incumbent: Policy, heldout: Samples, memory, margin: float = 1.0,
              check=None):  # fmt: skip
        if not self.config.use_gate:
            return GateDecision(True, ())

        closed = None
        if check is not None:  # run lazily: the gate calls it only after the offline checks pass

            def closed():
                return _with_margin(*check(candidate, incumbent), margin)

        return evaluate_gate(
            candidate.predict, incumbent.predict, heldout, memory, incumbent.steer_max,
            closed_loop=closed, config=self.config.gate,
        )  # fmt: skip


def _same_stretch(a: dict, b: dict) -> bool:
    near = all(abs(x - y) <= STRETCH_TOL for x, y in zip(a["s"], b["s"], strict=True))
    return a["path"] == b["path"] and near


def _with_margin(ok: bool, details, margin: float) -> tuple[bool, dict]:
    """A closed-loop check's verdict read with the road's margin (`Updater.road_margin`): the candidate's
    mean |e_lat| on the model times `margin` must be within the check's own bound (`closed_loop_check`:
    the incumbent's, 0.25 % better; a check that gives no bound: the incumbent's)."""
    if margin <= 1.0 or not isinstance(details, dict) or "candidate" not in details:
        return ok, details
    c, i = details["candidate"]["lateral_mean_abs"], details["incumbent"]["lateral_mean_abs"]
    details = {**details, "road_margin": margin}
    if ok and not c * margin <= details.get("bound", i):
        ok = False
        details["reason"] = (
            f"the road has seen the model {100 * (margin - 1):.1f} % optimistic on this stretch: the "
            f"candidate's mean |e_lat| {c:.4g} m on it is {100 * (c / i - 1):+.2f} % against the incumbent's "
            f"{i:.4g} m, {100 * (c * margin / i - 1):+.2f} % on the road by that"
        )
    return ok, details


def _loop_lateral(gate: dict) -> float | None:
    """The candidate's mean |e_lat| [m] in the gate's closed-loop drive (None: it was not driven)."""
    loop = gate.get("closed_loop")
    return (
        float(loop["candidate"]["lateral_mean_abs"])
        if isinstance(loop, dict) and "candidate" in loop
        else None
    )


def _loop_ratio(gate: dict) -> float | None:
    """The candidate's mean |e_lat| over the incumbent's in the gate's closed-loop drive (None: not driven,
    or a ratio that cannot be taken)."""
    c = _loop_lateral(gate)
    i = gate["closed_loop"]["incumbent"]["lateral_mean_abs"] if c is not None else 0.0
    return c / i if c and i > 0 else None


def _version_metrics(gate: dict) -> dict:
    """What the store keeps with an accepted version (`KnowledgeStore.commit_update`), from its gate's
    stats: the MSE [rad^2] on the held-out data and on the memory of it and of its parent, and mean |e_lat|
    [m] of both in the closed-loop re-drive; only what the gate measured ({} without the gate)."""
    out = {}
    for name, key in (("held-out", "heldout_mse"), ("memory", "memory_mse")):
        if name in gate:
            out[key], out[key + "_parent"] = gate[name]["mse_candidate"], gate[name]["mse_incumbent"]
    loop = gate.get("closed_loop")
    if isinstance(loop, dict) and "candidate" in loop:
        out["closed_loop_lateral"] = loop["candidate"]["lateral_mean_abs"]
        out["closed_loop_lateral_parent"] = loop["incumbent"]["lateral_mean_abs"]
    return out


def _merit(tried: dict) -> float:
    """How an accepted candidate ranks among several (lower is better): its mean |e_lat| in the gate's
    closed-loop drive where there was one, else its MSE on the held-out data, else on the memory."""
    gate = tried["gate"]
    lateral = _loop_lateral(gate)
    if lateral is not None:
        return lateral
    for name in ("held-out", "memory"):
        if name in gate:
            return float(gate[name]["mse_candidate"])
    return math.inf


def _summary(tried: dict) -> dict:
    """What an update record keeps of each candidate when there were several."""
    out = {k: tried[k] for k in ("update", "accepted", "rejected_by", "train_seconds")}
    out["heldout_mse"] = tried["gate"].get("held-out", {}).get("mse_candidate")
    out["closed_loop_lateral"] = _loop_lateral(tried["gate"])
    return out


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(x))))


def _record(obj):
    """An update's statistics as JSON types, arrays of more than 64 values as their shape only."""
    return to_jsonable(obj, max_array=64)


class ObservationRecorder:
    """Rebuilds the sensor streams a log would have (IMU and speed every step, steering at its own rate)
    from the observations the controller sees; `log()` drains the buffer into a `Log`."""

    def __init__(self, steering_period: float = 0.1):
        self.steering_period = steering_period  # [s]; the steering-angle sensor's 10 Hz by default
        self.clear()

    def clear(self) -> None:
        self.t: list[float] = []
        self.speed: list[float] = []
        self.yaw_rate: list[float] = []
        self.accel_x: list[float] = []
        self.accel_y: list[float] = []
        self.steer_t: list[float] = []
        self.steer: list[float] = []
        self.nonfinite = 0  # steps (or steering samples) left out for a non-finite value
        # the drive's own tracking (localisation against the reference path): what `drive()` sums up
        self.path_name: str | None = None
        self.s_first = self.s_last = math.nan  # arc length [m]
        self.lateral_abs_sum, self.lateral_n = 0.0, 0

    def __len__(self) -> int:
        return len(self.t)

    def add(self, obs: Observation) -> None:
        """Record one control step. A step with a non-finite time, speed, yaw rate or acceleration (a sensor
        dropout) is left out and counted (`nonfinite`): the stretch then has a 10 ms gap, which the features
        interpolate over, where a NaN would spoil every sample whose window or filter it reaches (2 s of
        them). A non-finite steering angle leaves out only that steering sample. The pose's errors against
        the reference path (localisation, not the sensor streams) are summed up for `drive()`."""
        if obs.path is not None and math.isfinite(obs.s) and math.isfinite(obs.e_lat):
            if not self.lateral_n:
                self.path_name, self.s_first = obs.path.name, obs.s
            self.s_last = obs.s
            self.lateral_abs_sum += abs(obs.e_lat)
            self.lateral_n += 1
        if not all(map(math.isfinite, (obs.t, obs.speed, obs.yaw_rate, obs.accel_x, obs.accel_y))):
            self.nonfinite += 1
            return
        self.t.append(obs.t)
        self.speed.append(obs.speed)
        self.yaw_rate.append(obs.yaw_rate)
        self.accel_x.append(obs.accel_x)
        self.accel_y.append(obs.accel_y)
        # the observation holds the 10 Hz steering sample between updates: record each sample once, at the
        # step it appeared, so interpolation does not see a staircase
        if not math.isfinite(obs.steer):
            self.nonfinite += 1
        elif (
            not self.steer_t
            or obs.steer != self.steer[-1]
            or obs.t - self.steer_t[-1] >= self.steering_period - 1e-9
        ):
            self.steer_t.append(obs.t)
            self.steer.append(obs.steer)

    def drive(self) -> dict | None:
        """What the recorded stretch was and how well it was driven: {"path": name, "s": [first, last] [m],
        "lateral_mean_abs": mean |e_lat| [m]}; None without a reference path."""
        if not self.lateral_n:
            return None
        return {"path": self.path_name, "s": [self.s_first, self.s_last],
                "lateral_mean_abs": self.lateral_abs_sum / self.lateral_n}  # fmt: skip

    def log(self) -> Log:
        t = np.asarray(self.t)
        imu = {"t": t, "yaw_rate": np.asarray(self.yaw_rate), "accel_x": np.asarray(self.accel_x),
               "accel_y": np.asarray(self.accel_y)}  # fmt: skip
        streams = {
            "imu": imu,
            "speed": {"t": t, "speed": np.asarray(self.speed)},
            "steering": {"t": np.asarray(self.steer_t), "angle": np.asarray(self.steer)},
        }
        log = Log(streams, {"source": "lifelong-execution"})
        self.clear()
        return log


class LifelongController:
    """Algorithm 1 around a PolicyController: drives, collects, updates at t_update or section boundaries."""

    def __init__(self, controller: PolicyController, updater: Updater, background: bool = False):
        self.controller = controller
        self.updater = updater
        self.background = background
        if background:
            # the update thread holds the GIL in numpy/torch code; Python hands it back to the control thread
            # only every switch interval (5 ms by default), half a control period. 0.5 ms bounds that wait.
            sys.setswitchinterval(min(sys.getswitchinterval(), 0.0005))
        self.recorder = ObservationRecorder()
        self.results: list[UpdateResult] = []
        self._t_last = None
        self._section = None
        self._thread: threading.Thread | None = None

    @property
    def config(self) -> LifelongConfig:
        return self.updater.config

    def reset(self) -> None:
        self.controller.reset()
        self.recorder.clear()
        self._t_last = None
        self._section = None

    def __call__(self, obs: Observation) -> float:
        # a NaN or Inf time stamp (the recorder leaves that step out) neither starts nor ends an interval:
        # taken as the start, it made every later interval NaN long and no update ever came due
        finite = math.isfinite(obs.t)
        if self._t_last is None and finite:
            self._t_last, self._section = obs.t, obs.section
        started = self._t_last is not None
        due = finite and started and obs.t - self._t_last >= self.config.t_update
        boundary = started and self.config.update_at_sections and obs.section != self._section
        if (due or boundary) and not self._busy():
            self.flush()
            self._section = obs.section
            if finite:
                self._t_last = obs.t
        self.recorder.add(obs)
        return self.controller(obs)

    def close(self, timeout: float | None = None) -> UpdateResult | None:
        """End the loop without losing what was driven: wait for an update in flight (up to `timeout` [s];
        TimeoutError if it is still running), then update on what was collected since, in this thread.
        Returns that update's result (None: too little to learn from). A loop stopped without `close` leaves
        its buffered drive unlearned, and an update still running in the (daemon) thread ends with the
        process, unrecorded."""
        self.join(timeout)
        if self._busy():
            raise TimeoutError(f"the lifelong update still runs after {timeout} s; call close() again")
        background, self.background = self.background, False
        try:
            return self.flush()
        finally:
            self.background = background

    def __enter__(self) -> LifelongController:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _busy(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def judge(self, timeout: float | None = None) -> dict | None:
        """The road's verdict (`Updater.judge`) on the drive collected since the last update, instead of an
        update on it: how a run ends. It waits for an update in flight first (up to `timeout` [s]:
        TimeoutError, with nothing judged and the buffer kept, as `close`). The buffer is dropped; after a
        rollback the parent steers. A verdict that fails (the store's rollback on a full disk) is handled as
        `_run` handles a failed update: it is warned about and returned with its error ({"rolled_back":
        False, "error": ...}), the version in force steering on."""
        self.join(timeout)
        if self._busy():
            raise TimeoutError(f"the lifelong update still runs after {timeout} s; call judge() again")
        drive = self.recorder.drive()
        self.recorder.clear()
        try:
            road = self.updater.judge(drive)
        except Exception as e:
            warnings.warn(f"the road's verdict failed, the policy in force stays: {e!r}", RuntimeWarning, 2)
            road = {"rolled_back": False, "error": f"the road's verdict failed: {e!r}"}
        if self.updater.policy is not self.controller.policy:
            self.controller.set_policy(self.updater.policy)
        return road

    def flush(self) -> UpdateResult | None:
        """Run an update on what was collected since the last one (Alg. 1 lines 9-13).

        Only the buffer hand-over happens here, on the control thread (the recorder is swapped for an empty
        one); turning it into a log and samples, and the update itself, run in `_run` (in the background
        thread when `background`), so the control step that starts an update stays short: building the log
        of 100 s of driving on the control thread took 2-4 ms of that step. While an update is still running
        nothing starts (None): the loop keeps collecting, and the next flush takes it all."""
        if self._busy():  # a second thread would publish out of order, and join() would wait for one only
            return None
        window = self.controller.policy.window
        t = self.recorder.t  # one recorded observation per control step, at whatever rate the loop runs
        span = t[-1] - t[0] if len(t) > 1 else 0.0
        if span <= window + 0.5:
            self.recorder.clear()
            return None
        if (span - window) * DEFAULT_RATE < self.config.min_samples:  # too little yet: keep collecting
            return None
        recorded, self.recorder = self.recorder, ObservationRecorder(self.recorder.steering_period)
        if self.background:
            self._thread = threading.Thread(target=self._run, args=(recorded, window), daemon=True)
            self._thread.start()
            return None
        return self._run(recorded, window)

    def _run(self, recorded: ObservationRecorder, window: float) -> UpdateResult | None:
        """The update on one recorded stretch. It never raises into the control loop (the thread or the
        control step that flushed): a sensor glitch, a full disk or a bug in an update costs that update,
        which is recorded in `results` with its error and warned about, not the steering. The steps the
        recorder left out for a non-finite sensor value (which the safety filter held) are counted in the
        update's record (`record["nonfinite"]`)."""
        t_start = recorded.t[0] if recorded.t else None
        try:
            nonfinite, drive = recorded.nonfinite, recorded.drive()
            data = samples_from_log(recorded.log(), window=window)
            data.meta["nonfinite"] = nonfinite  # into the update's record, and so the store's history
            if len(data) < self.config.min_samples:  # sensor gaps removed more than the span promised
                reason = (f"update skipped: {len(data)} samples once the sensor gaps were left out, fewer "
                          f"than min_samples {self.config.min_samples}")  # fmt: skip
                result = self.updater.skip(data, reason)
            else:
                if drive is not None:  # the stretch and its tracking, for the road's verdict (`_road`)
                    data.meta["drive"] = drive
                result = self.updater.update(data)
        except Exception as e:
            policy = self.updater.policy
            record = {"method": self.config.method, "samples": len(recorded), "t_start": t_start,
                      "screened": 0, "kept": 0, "memory_size": len(self.updater.memory.delta),
                      "train_seconds": 0.0, "seconds": 0.0, "accepted": False, "rejected_by": "error",
                      "gate_reasons": [f"update failed: {e!r}"], "version": None}  # fmt: skip
            warnings.warn(f"lifelong update failed, the policy in force stays: {e!r}", RuntimeWarning, 2)
            result = UpdateResult(False, None, policy, record)
        self.results.append(result)
        if result.policy is not self.controller.policy:  # accepted, or the store's incumbent (a rollback)
            self.controller.set_policy(result.policy)  # Alg. 1 line 11: takes effect at the next step
        return result

    def join(self, timeout: float | None = None) -> None:
        if self._thread is not None:
            self._thread.join(timeout)


# ---------------------------------------------------------------------------------------------------------
# lineages and the evolve experiment (what `llpl evolve` runs)
def new_lineage(
    policy: Policy,
    demo: Samples,
    folder,
    memory_fraction: float = 0.1,
    rng: np.random.Generator | None = None,
):
    """Algorithm 1 lines 1-2 on disk: a knowledge store in `folder` whose first version is `policy` (with
    its imitation's validation as its metrics), with M initialised by a random `memory_fraction` of the
    demonstration. Returns the open store."""
    from llpl.learn.knowledge import initial_memory
    from llpl.learn.store import KnowledgeStore

    rng = rng if rng is not None else np.random.default_rng(0)
    memory = initial_memory(demo, fraction=memory_fraction, rng=rng)
    store = KnowledgeStore(folder, create=True)
    meta = {**policy.meta, "settings": policy.settings(), "version": None}
    il = policy.meta.get("il") or {}  # what `train_il` measured, as the first version's metrics
    metrics = {k: il[k] for k in ("val_mse", "val_rmse", "train_mse", "train_samples", "val_samples",
                                  "epochs", "best_epoch") if k in il}  # fmt: skip
    try:
        version = store.init_lineage(policy.to_bytes(), meta, memory, demo, metrics)
    except BaseException:
        store.close()
        raise
    policy.meta["version"] = version
    return store


def open_lineage(folder) -> tuple[object, Policy]:
    """(store, incumbent policy) of an existing lineage."""
    from llpl.learn.store import KnowledgeStore

    store = KnowledgeStore(folder)
    try:
        version, data, _ = store.incumbent()
        policy = Policy.from_bytes(data, f"{folder} (version {version})")
    except BaseException:  # an incumbent that does not load: the store is closed, not left open
        store.close()
        raise
    policy.meta["version"] = version
    return store, policy


@dataclass(frozen=True)
class EvolveConfig:
    iterations: int = 2  # revisits after the initial drive (the paper's DLC: 1st and 2nd revisit)
    update_every: str = "revisit"  # "revisit": after each full drive; "section": at every section boundary
    closed_loop: bool = True  # the gate's closed-loop check: the candidate re-drives the last stretch
    # it may be this much worse in mean |e_lat| than the incumbent; negative (the default): this much better
    closed_loop_tol: float = CLOSED_LOOP_TOL
    closed_loop_abs: float = CLOSED_LOOP_ABS  # ... plus this [m]
    gate_model: str = GATE_MODEL  # the vehicle model the closed-loop check simulates (ks, st, std, mb)
    # how the policy sees the path, in the drives and in the closed-loop check
    target: TargetConfig = field(default_factory=TargetConfig)

    def __post_init__(self):
        if self.update_every not in ("revisit", "section"):
            raise ValueError(f"update_every must be 'revisit' or 'section', got {self.update_every!r}")
        if self.iterations < 0:
            raise ValueError("iterations must be >= 0")
        from llpl.vehicle.models import get_model

        get_model(self.gate_model)  # a clear error for an unknown model


def evolve(
    policy: Policy,
    path,
    vehicle,
    lifelong: LifelongConfig,
    config: EvolveConfig = EvolveConfig(),
    sim_config=None,
    store=None,
    memory=None,
    demo: Samples | None = None,
    seed: int = 0,
    generator: torch.Generator | None = None,
    progress=None,
    on_drive=None,
) -> tuple[dict, list]:
    """Drive `path` 1 + iterations times with the lifelong controller; returns (results, logs).

    results: per drive ("iterations"): metrics per section, completed, and the update records (screened,
    kept, memory size, seconds, gate decision and reasons); logs: the executed log of every drive.
    `on_drive(results, logs)` is called after each drive, before its update (its entry has no "updates"
    yet), and again after the update, with both as far as they go (what an interrupted run has to show)."""
    from llpl.sim.rollout import SimConfig, rollout

    sim_config = sim_config or SimConfig()
    if memory is None:
        memory = store.memory(policy.meta.get("version")) if store is not None else None
    if memory is None:
        raise ValueError("evolve needs an episodic memory: a knowledge store or an explicit Memory")
    lifelong = replace(lifelong, update_at_sections=config.update_every == "section")
    checks = None
    if config.closed_loop:  # each update's check re-drives the stretch its data were driven on
        built: dict[tuple, object] = {}  # one check per stretch: a policy drives a stretch once

        def checks(drive):
            span = redrive_stretch(path, drive)
            if span not in built:
                tol, abs_tol = config.closed_loop_tol, config.closed_loop_abs
                built[span] = closed_loop_check(path, vehicle, sim_config, seed, tol, abs_tol, *span,
                                                config.target, config.gate_model)  # fmt: skip
            return built[span]

    updater = Updater(policy, memory, lifelong, generator, store, demo, closed_loop_for=checks)
    ctrl = LifelongController(PolicyController(policy, vehicle, target=config.target), updater)
    results, logs = [], []
    summary = {
        "method": lifelong.method,
        "track": path.name,
        "vehicle": vehicle.name,
        "seed": seed,
        "lifelong": _record(lifelong),
        "evolve": _record(config),
        "memory_size": len(updater.memory),
        "iterations": results,
    }
    for it in range(config.iterations + 1):
        version = ctrl.controller.policy.meta.get("version")
        n_before = len(ctrl.results)
        r = rollout(path, vehicle, ctrl, sim_config, seed=seed + it,
                    progress=(lambda f, it=it: progress(it, f)) if progress else None)  # fmt: skip
        entry = {
            "iteration": it,
            "label": "initial" if it == 0 else f"revisit {it}",
            "policy_version": version,
            "completed": r.completed,
            "metrics": r.metrics,
            "safety": dict(ctrl.controller.safety.counts),
        }
        results.append(entry)
        logs.append(r.log)
        if on_drive is not None:  # the drive, before its update: an interrupted update loses no drive
            on_drive(summary, logs)
        road = None
        if it < config.iterations:  # the data of the last part (or the whole drive) -> one more update
            ctrl.flush()
        else:  # no update after the last drive, but the road's verdict on the version that drove it
            road = ctrl.judge()
        entry["updates"] = _record([u.record for u in ctrl.results[n_before:]])
        if road is not None:
            entry["road"] = _record(road)
        summary["memory_size"] = len(updater.memory)
        # the store's, which an operator's rollback may have changed since the loop last looked
        summary["incumbent_version"] = (
            store.incumbent_version() if store is not None else updater.policy.meta.get("version")
        )
        if on_drive is not None:
            on_drive(summary, logs)
    return summary, logs
