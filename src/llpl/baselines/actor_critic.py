"""The offline-to-online actor-critic baseline (paper sec. IV-C, eq. 21-24; after Nair et al. 2018, the
paper's ref. [25], without its Q-filter).

Actor pi_w: the LLPL policy's network (`llpl.policy.mlp.PolicyNet`, 2x64 tanh, steer_max * tanh output)
on the same four standardised features (`llpl.data.features.FEATURES`), initialised as a copy of the same
imitation-learned initial policy (`llpl.learn.imitation.train_il` on the same demonstration): behaviour
cloning on the demonstration IS the IL initial policy. Its normaliser (mean, std, training range) is kept
fixed, so actor and critic see the same inputs throughout.

Critic Q_phi(s, delta): four fully connected hidden layers of 128 units (ReLU) on (z, delta / steer_max).

Driving (`ActorCriticController`): the actor drives exactly as the LLPL and IL policies do, through
`llpl.policy.controller.PolicyController` on the actor's `Policy` (its target construction: the arc target,
the course frame, delay compensation, the handling of requests outside the training range, and its safety
filter; steps 1-5 of that module), plus the exploration noise: command = the PolicyController's command +
N(0, sigma^2), clipped to the vehicle's steering limit. (With a plain target, the reference pose Δt ahead,
every IL policy leaves the lane, so a baseline driving with it would measure its wrapper, not RL.) The noise
is added after the safety filter, which does not see it: its rate limit acts on the policy's commands. After
an update the controller drives with the new weights: it holds the agent's policy object, whose numpy weights
`Policy.refresh` replaces after the update, and reads them through that object at every step.

Transitions. A transition is (s_k, a_k, r_k, s_k') with s_k' the input `transition_period` (0.1 s) later;
every control step (100 Hz) starts one. Its action a_k is the mean of the commands sent from step k until s_k'
(ten of them), what moved the vehicle from s_k to s_k': with the command of step k alone, the nine independent
noise draws after it drowned its own effect on s_k', the critic learned a tenth of what steering does, and its
action gradient was mostly that of -delta^2 (towards less steering). The actor's output is read as the command
held over a transition (its deterministic part changes little in 0.1 s). Why not the next 10 ms step: the
steering needs about a second to show in the lateral error, and bootstrapping through a hundred 10 ms steps
propagates value far too slowly from a few minutes of data; at 0.1 s steps gamma = 0.95 spans about 2 s of
driving.
The states of driven data are what the actor actually saw: the controller records, at every control step,
the PolicyController's network input (standardised and brought into the training range, `last_input`), and
`log_transitions` stores it un-standardised (z std + mean), so the fixed normaliser gives back exactly that
z; the demonstration's are its samples. The commands are those sent (the log's control stream). Where the
PolicyController steers a request beyond the range by extrapolating along the arc (its step 2b), that
command is not the network's own output for the recorded input (the input is the arc at the range's edge):
such steps are kept as they are, the applied command in the state the network saw, like every command the
safety filter or the noise changed; so the critic values the command actually sent, and the BC term pulls
the network's output at the range's edge towards the extrapolated steering there.

Reward r_k = -e_y,k^2 - e_psi,k^2 - a_k^2 (eq. 21's delta_k^2 with the transition's action) [m^2, rad^2
as numbers], `llpl.sim.env.reward` (the Gymnasium environment's too): a_k of the commands sent (exploration
noise included), not of the wheel angle the servo reached; e_y and e_psi the path errors in the log's
control stream.

The demonstration's reward (the paper leaves it open). The demonstration was driven in an open area with
no reference path. We use the inverse-dynamics relabelling of eq. (7): the demonstration's own future
trajectory is its reference (that is exactly what its features s_k = (x_k, dx*_k) say), so e_y = e_psi = 0
and r_k = -a_k^2. Bias this brings, stated plainly: (1) on demonstration states the critic learns that
only steering effort costs, so Q there is higher (less negative) than for path data at similar features,
and its action gradient points to smaller |delta| everywhere the demonstration dominates, i.e. the
policy-gradient term pulls towards under-steering (cutting corners) and only BC holds it back; (2) the
demonstration's "reference" moves with its own actions (its s_k' is whatever it did), so these are not
transitions of the tracking MDP, and bootstrapping over them is optimistic. Both grow with lambda, which
is one reason the paper needs lambda as small as 0.05.

Losses. Critic, eq. (21): mean (y_k - Q_phi(s_k, a_k))^2 with y_k = r_k + gamma Q_phi'(s_k',
pi_w'(s_k')) from the target networks (the paper prints the difference without the square; a regression
loss needs it). Actor, eq. (22)-(24): L_BC + lambda L_PG, L_BC = mean (pi_w(s_k) - a_k)^2 over
demonstration + collected data (squared, as in the IL of eq. 8; the paper's ||.||_2 of a scalar is |.|),
L_PG = -mean Q_phi(s_k, pi_w(s_k)); lambda = 0.05, and lambda = 0 for the first two updates (warm-up).
Means instead of the paper's sums keep the same lambda ratio and batch-size-independent step sizes.
Targets follow by Polyak averaging: theta' <- (1 - tau) theta' + tau theta after every gradient step.

Online: exploration noise N(0, (0.1 delta_max)^2), white, on every command while driving (100 Hz), delta_max
being the demonstration's largest |steering angle| (the paper: "10 % of the maximum steering value", chosen
"to avoid the control fluctuation"). The other reading, 10 % of the vehicle's steering limit (1.066 rad for
CommonRoad's BMW 320i, so 0.107 rad), made the actor leave the DLC's lane at 12 m/s in 5 of 5 seeds even
before any update (a 2-minute demonstration's policy, which drives it at 0.0135 m without noise); 1-2 % of
that limit kept it in the lane. One update after each section, `steps_per_update` minibatch steps on the
demonstration plus ALL data collected so far.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import torch

from llpl.data.features import Samples
from llpl.policy.controller import PolicyController, TargetConfig
from llpl.policy.mlp import Normaliser, Policy, PolicyNet
from llpl.sim.env import reward  # eq. (21), the same function as the Gymnasium environment's
from llpl.types import Log, Observation
from llpl.vehicle.params import Vehicle


@dataclass(frozen=True)
class ACConfig:
    gamma: float = 0.95  # discount per transition
    transition_period: float = 0.1  # time from s_k to s_k' [s]
    tau: float = 0.005  # Polyak rate of the target networks
    lam: float = 0.05  # lambda of eq. (22)
    warmup_updates: int = 2  # updates with lambda = 0 (BC only)
    noise: float = 0.1  # exploration std as a fraction of the demonstration's largest |steering angle|
    critic_hidden: tuple[int, ...] = (128, 128, 128, 128)
    lr_actor: float = 1e-4  # Adam
    lr_critic: float = 3e-4  # Adam
    batch: int = 256
    steps_per_update: int = 500  # minibatch steps after each section
    gap_tolerance: float = 0.5  # a demonstration pair whose time gap is off by more than this share of
    # transition_period spans a gap in the data and is dropped

    def __post_init__(self):
        if not 0.0 <= self.gamma < 1.0:
            raise ValueError(f"gamma must be in [0, 1), got {self.gamma}")
        if not 0.0 < self.tau <= 1.0:
            raise ValueError(f"tau must be in (0, 1], got {self.tau}")
        if self.lam < 0 or self.noise < 0 or self.transition_period <= 0:
            raise ValueError("lam and noise must be >= 0 and transition_period > 0 s")


class Transitions(NamedTuple):
    s: np.ndarray  # (N, 4) features, FEATURES order
    delta: np.ndarray  # (N,) action [rad]
    r: np.ndarray  # (N,) reward
    s_next: np.ndarray  # (N, 4)

    def __len__(self) -> int:
        return len(self.r)

    @staticmethod
    def concat(parts: list[Transitions]) -> Transitions:
        parts = [p for p in parts if len(p)]
        if not parts:
            return Transitions(np.zeros((0, 4)), np.zeros(0), np.zeros(0), np.zeros((0, 4)))
        return Transitions(*(np.concatenate([getattr(p, f) for p in parts]) for f in Transitions._fields))


# ---------------------------------------------------------------------------------------------------------
# data (pure functions)
def _pairs(t: np.ndarray, period: float, tolerance: float) -> tuple[np.ndarray, np.ndarray]:
    """(k, k') index pairs with k' the first sample at or after t[k] + period, kept if t[k'] - t[k] is
    within tolerance * period of `period`: pairs across gaps are dropped, and so are pairs across the
    boundary of concatenated runs (where t stops increasing), each run being searched on its own."""
    t = np.asarray(t, dtype=float)
    starts = np.concatenate([[0], np.flatnonzero(np.diff(t) <= 0) + 1, [len(t)]]) if len(t) else [0, 0]
    ks, js = [], []
    for a, b in zip(starts[:-1], starts[1:], strict=True):
        tt = t[a:b]
        k = np.arange(len(tt))
        j = np.searchsorted(tt, tt + period - 1e-9)
        inside = j < len(tt)
        j = np.minimum(j, len(tt) - 1)
        ok = inside & (j > k) & (np.abs(tt[j] - tt - period) <= tolerance * period)
        ks.append(a + k[ok])
        js.append(a + j[ok])
    return np.concatenate(ks).astype(np.int64), np.concatenate(js).astype(np.int64)


def _held(delta: np.ndarray, k: np.ndarray, j: np.ndarray) -> np.ndarray:
    """The action of each transition (k, j): the mean of the commands delta[k:j] that drove the vehicle from
    s_k to s_j (`_pairs` never spans a gap or a run boundary)."""
    c = np.concatenate([[0.0], np.cumsum(np.asarray(delta, dtype=float))])
    return (c[j] - c[k]) / (j - k)


def demo_transitions(demo: Samples, config: ACConfig = ACConfig()) -> Transitions:
    """Demonstration transitions, relabelled by eq. (7): its own future is its reference, so
    e_y = e_psi = 0 and r_k = -a_k^2, a_k the mean steering over the transition (`_held`)."""
    k, j = _pairs(demo.t, config.transition_period, config.gap_tolerance)
    d = _held(demo.delta, k, j)
    return Transitions(demo.s[k], d, reward(0.0, 0.0, d), demo.s[j])


def log_transitions(log: Log, inputs: np.ndarray, normaliser: Normaliser, config: ACConfig) -> Transitions:
    """Transitions of a driven log: the states are `inputs` (M, 4), the standardised network input of each of
    the log's M control steps as the controller recorded it, stored un-standardised (so `normaliser` gives
    them back); the actions are the mean command over each transition (`_held`), the reward eq. (21)'s on
    the log's control stream."""
    c = log["control"]
    z = np.asarray(inputs, dtype=float).reshape(-1, 4)
    if len(z) != len(c["t"]):
        raise ValueError(
            f"{len(z)} recorded inputs for a log of {len(c['t'])} control steps: the inputs are not "
            "this log's"
        )
    s = z * normaliser.std + normaliser.mean
    k, j = _pairs(c["t"], config.transition_period, config.gap_tolerance)
    a = _held(c["command"], k, j)
    return Transitions(s[k], a, reward(c["e_lat"][k], c["e_psi"][k], a), s[j])


# ---------------------------------------------------------------------------------------------------------
# networks and losses (small pure functions of tensors)
class Critic(torch.nn.Module):
    """Q(z (N, 4), a (N,)) -> (N,); a = delta / steer_max."""

    def __init__(self, n_in: int = 4, hidden: tuple[int, ...] = (128, 128, 128, 128)):
        super().__init__()
        layers: list[torch.nn.Module] = []
        width = n_in + 1
        for h in hidden:
            layers += [torch.nn.Linear(width, h), torch.nn.ReLU()]
            width = h
        layers.append(torch.nn.Linear(width, 1))
        self.body = torch.nn.Sequential(*layers)

    def forward(self, z: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        return self.body(torch.cat([z, a.unsqueeze(-1)], dim=-1)).squeeze(-1)


def td_target(r, z_next, gamma: float, critic_target: Critic, actor_target: PolicyNet, steer_max: float):
    """y = r + gamma Q_phi'(s', pi_w'(s')), eq. (21); no gradient."""
    with torch.no_grad():
        a_next = actor_target(z_next) / steer_max
        return r + gamma * critic_target(z_next, a_next)


def critic_loss(critic: Critic, z, delta, y, steer_max: float) -> torch.Tensor:
    """Eq. (21): mean (y - Q_phi(s, delta))^2."""
    return ((y - critic(z, delta / steer_max)) ** 2).mean()


def actor_loss(actor: PolicyNet, critic: Critic, z, delta, lam: float, steer_max: float):
    """Eq. (22)-(24): (L_BC + lambda L_PG, L_BC, L_PG); L_BC = mean (pi(s) - delta)^2,
    L_PG = -mean Q(s, pi(s)). With lambda = 0 the critic is not evaluated (BC only)."""
    pi = actor(z)
    bc = ((pi - delta) ** 2).mean()
    if lam == 0.0:
        return bc, bc, torch.zeros(())
    pg = -critic(z, pi / steer_max).mean()
    return bc + lam * pg, bc, pg


def polyak(target: torch.nn.Module, source: torch.nn.Module, tau: float) -> None:
    """theta' <- (1 - tau) theta' + tau theta, in place."""
    with torch.no_grad():
        for pt, ps in zip(target.parameters(), source.parameters(), strict=True):
            pt.mul_(1.0 - tau).add_(ps, alpha=tau)


# ---------------------------------------------------------------------------------------------------------
class ActorCriticController:
    """The actor as a `Controller`: the LLPL policy's own `PolicyController` on the actor (its target
    construction and safety filter), plus exploration noise N(0, sigma^2) when `explore`, clipped to the
    vehicle's steering limit. Records per control step the network's input and the command sent."""

    def __init__(
        self,
        agent: ActorCriticAgent,
        vehicle: Vehicle,
        explore: bool,
        rng: np.random.Generator,
        target: TargetConfig = TargetConfig(),
    ):
        self.agent, self.vehicle, self.explore, self.rng = agent, vehicle, explore, rng
        self.policy_controller = PolicyController(agent.policy, vehicle, target=target)
        self.sigma = agent.config.noise * agent.demo_steer_max  # exploration std [rad]
        self.inputs: list[np.ndarray] = []  # the standardised input the network saw, every step
        self.commands: list[float] = []  # the command sent, every step

    def reset(self) -> None:
        self.policy_controller.reset()
        self.inputs, self.commands = [], []

    def __call__(self, obs: Observation) -> float:
        pc = self.policy_controller
        delta = pc(obs)
        self.inputs.append(pc.last_input.copy())  # overwritten by the next step: keep a copy
        if self.explore and self.sigma > 0:
            delta += float(self.rng.normal(0.0, self.sigma))
        lim = self.vehicle.steer_max
        delta = min(max(delta, -lim), lim)
        self.commands.append(delta)
        return delta


class ActorCriticAgent:
    """Offline-to-online actor-critic: `pretrain(demo)`, `controller(...)` to drive, `update(log)` after
    each section, `noise_free_controller(...)` to measure the policy without the noise; `curves` holds
    what each update returned."""

    def __init__(self, config: ACConfig = ACConfig(), generator: torch.Generator | None = None):
        self.config = config
        self.g = generator if generator is not None else torch.Generator().manual_seed(0)
        self.policy: Policy | None = None
        self.collected: list[Transitions] = []
        self.curves: list[dict] = []  # one dict per update
        self.n_updates = 0
        self._driver: ActorCriticController | None = None  # the last controller handed out

    # ------------------------------------------------------------------ offline
    def pretrain(self, demo: Samples, policy: Policy | None = None, il_config=None) -> dict:
        """Initialise from the demonstration: the actor copies `policy` (the IL initial policy shared with
        LLPL) or, without one, is trained by IL here; the critic starts from random weights."""
        torch.set_num_threads(1)
        stats: dict = {}
        if policy is None:
            from llpl.learn.imitation import ILConfig, train_il

            policy, stats = train_il(demo, il_config or ILConfig(), generator=self.g)
        self.policy = policy.copy()  # our own weights: fine-tuning must not touch the shared policy
        self.policy.meta = {**self.policy.meta, "trained_by": "actor-critic"}
        self.actor = self.policy.net
        self.steer_max = self.policy.steer_max
        self.demo_steer_max = float(np.max(np.abs(demo.delta)))  # what the exploration noise scales with
        self.actor_target = copy.deepcopy(self.actor)
        torch.manual_seed(int(torch.randint(0, 2**31 - 1, (1,), generator=self.g)))  # critic init
        self.critic = Critic(hidden=self.config.critic_hidden)
        self.critic_target = copy.deepcopy(self.critic)
        self.opt_actor = torch.optim.Adam(self.actor.parameters(), lr=self.config.lr_actor)
        self.opt_critic = torch.optim.Adam(self.critic.parameters(), lr=self.config.lr_critic)
        self.demo = demo_transitions(demo, self.config)
        if len(self.demo) == 0:
            raise ValueError("the demonstration yields no transitions (shorter than transition_period?)")
        return {"il": stats, "demo_transitions": len(self.demo)}

    def controller(
        self,
        vehicle: Vehicle,
        explore: bool = False,
        rng: np.random.Generator | None = None,
        target: TargetConfig = TargetConfig(),
    ) -> ActorCriticController:
        """The actor as a controller (`ActorCriticController`); `update` learns from the drive of the last
        controller handed out."""
        if self.policy is None:
            raise RuntimeError("call pretrain(demo) before driving")
        rng = rng if rng is not None else np.random.default_rng(0)
        self._driver = ActorCriticController(self, vehicle, explore, rng, target)
        return self._driver

    def noise_free_controller(self, vehicle: Vehicle, target: TargetConfig = TargetConfig()):
        """The actor as it stands, without the exploration noise, to measure what the policy has learned:
        not the last controller handed out, so `update` still learns from the online drive."""
        if self.policy is None:
            raise RuntimeError("call pretrain(demo) before driving")
        return ActorCriticController(self, vehicle, False, np.random.default_rng(0), target)

    # ------------------------------------------------------------------ online
    def update(self, section_log: Log) -> dict:
        """One update after a section driven by the last controller handed out: add its transitions (the
        states the controller recorded, `log_transitions`), then `steps_per_update` minibatch steps on the
        demonstration plus all collected data. Returns this update's curve entry.
        `rollout` calls the controller once per control step and the simulation logs a control row for
        each call (before the plant, so also on the step that ends the run): the record and the log's rows
        are one to one, and a record whose commands are not the log's is refused."""
        driver = self._driver
        if driver is None:
            raise RuntimeError("update needs a section driven by agent.controller(...) since the last update")
        commands = section_log["control"]["command"]
        if len(driver.commands) != len(commands) or not np.array_equal(driver.commands, commands):
            raise ValueError(
                f"the last controller's record ({len(driver.commands)} control steps) is not the drive of "
                f"this log ({len(commands)} control steps): update after each drive, with its own log"
            )
        new = log_transitions(section_log, np.asarray(driver.inputs), self.policy.normaliser, self.config)
        self._driver = None  # one update per drive
        entry = self._update_on(new)
        entry["section_return"] = _section_return(section_log)
        return entry

    def _update_on(self, new: Transitions) -> dict:
        """Add `new` to the collected data and run one update on demonstration + everything collected."""
        torch.set_num_threads(1)
        c = self.config
        self.collected.append(new)
        data = Transitions.concat([self.demo, *self.collected])
        norm = self.policy.normaliser
        z = torch.as_tensor(norm(data.s), dtype=torch.float32)
        zn = torch.as_tensor(norm(data.s_next), dtype=torch.float32)
        d = torch.as_tensor(data.delta, dtype=torch.float32)
        r = torch.as_tensor(data.r, dtype=torch.float32)
        lam = 0.0 if self.n_updates < c.warmup_updates else c.lam  # warm-up: BC only
        closses, alosses, bcs, pgs, qs = [], [], [], [], []
        self.actor.train()
        for _ in range(c.steps_per_update):
            b = torch.randint(0, len(r), (c.batch,), generator=self.g)
            y = td_target(r[b], zn[b], c.gamma, self.critic_target, self.actor_target, self.steer_max)
            lc = critic_loss(self.critic, z[b], d[b], y, self.steer_max)
            self.opt_critic.zero_grad()
            lc.backward()
            self.opt_critic.step()
            la, bc, pg = actor_loss(self.actor, self.critic, z[b], d[b], lam, self.steer_max)
            self.opt_actor.zero_grad()
            la.backward()
            self.opt_actor.step()
            polyak(self.critic_target, self.critic, c.tau)
            polyak(self.actor_target, self.actor, c.tau)
            closses.append(float(lc.detach()))
            alosses.append(float(la.detach()))
            bcs.append(float(bc.detach()))
            pgs.append(float(pg.detach()))
            qs.append(float(y.mean()))
        self.actor.eval()
        self.policy.refresh()  # the numpy copy the controller drives with
        entry = {
            "update": self.n_updates,
            "lambda": lam,
            "critic_loss": float(np.mean(closses)),
            "actor_loss": float(np.mean(alosses)),
            "bc_loss": float(np.mean(bcs)),
            "pg_loss": float(np.mean(pgs)),
            "mean_td_target": float(np.mean(qs)),
            "section_return": float("nan"),
            "section_mean_reward": float(new.r.mean()) if len(new) else float("nan"),
            "new_transitions": len(new),
            "transitions": len(data),
        }
        self.curves.append(entry)
        self.n_updates += 1
        return entry


def _section_return(log: Log) -> float:
    """The undiscounted return of a driven section per control step: sum of eq. (21)'s reward over its
    control steps (100 Hz)."""
    c = log["control"]
    return float(reward(c["e_lat"], c["e_psi"], c["command"]).sum())
