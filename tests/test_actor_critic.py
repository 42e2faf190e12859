import copy

import numpy as np
import pytest
import torch

from llpl.baselines.actor_critic import (
    ACConfig,
    ActorCriticAgent,
    Critic,
    Transitions,
    _pairs,
    actor_loss,
    critic_loss,
    demo_transitions,
    log_transitions,
    polyak,
    reward,
    td_target,
)
from llpl.data.features import Samples
from llpl.policy.controller import PolicyController
from llpl.policy.mlp import Normaliser, Policy, PolicyNet
from llpl.sim.rollout import rollout
from llpl.track import double_lane_change

torch.set_num_threads(1)  # 2 shared cores: one thread is faster than two fighting (architecture.md)


def _demo(n=3000, rate=100.0, seed=0) -> Samples:
    rng = np.random.default_rng(seed)
    t = np.arange(n) / rate
    s = np.column_stack(
        [10 + rng.normal(0, 2, n), rng.normal(0, 0.1, n), rng.normal(0, 0.3, n), rng.normal(0, 0.05, n)]
    )
    delta = 0.5 * s[:, 1] + 0.3 * s[:, 2] + rng.normal(0, 0.005, n)
    return Samples(s, delta, t, {"window": 0.3, "rate": rate})


def _policy(demo: Samples, steer_max=0.3) -> Policy:
    torch.manual_seed(0)
    return Policy(PolicyNet(steer_max), Normaliser.fit(demo.s), 0.3)


def test_reward_is_minus_the_sum_of_squared_errors_and_steering():
    assert reward(0.5, -0.1, 0.2) == pytest.approx(-(0.25 + 0.01 + 0.04))


def test_demonstration_is_relabelled_with_its_own_future_as_reference():
    demo = _demo(500)
    tr = demo_transitions(demo, ACConfig(transition_period=0.1))
    # e_y = e_psi = 0 by eq. (7): only the steering effort is penalised
    np.testing.assert_allclose(tr.r, -np.square(tr.delta))
    # s' is the sample 0.1 s (10 samples at 100 Hz) later
    assert len(tr) == 490
    np.testing.assert_array_equal(tr.s_next, demo.s[10:])
    np.testing.assert_array_equal(tr.s, demo.s[:490])
    # its action: the mean demonstrated steering over those 0.1 s
    np.testing.assert_allclose(tr.delta[:3], [demo.delta[k : k + 10].mean() for k in range(3)], atol=1e-15)


def test_transition_pairs_skip_gaps_and_run_boundaries():
    t = np.concatenate([np.arange(0, 1, 0.01), np.arange(1.5, 2.5, 0.01), np.arange(0, 1, 0.01)])
    k, j = _pairs(t, 0.1, 0.5)
    assert np.all(np.abs(t[j] - t[k] - 0.1) < 0.05)
    # nothing crosses the 0.5 s gap or the restart of time in the third run
    assert not np.any((t[k] < 1.0) & (t[j] >= 1.5))
    assert not np.any((k < 200) & (j >= 200))
    assert len(k) == 3 * 90


def test_critic_learns_constant_reward_value_r_over_one_minus_gamma():
    torch.manual_seed(0)
    g = torch.Generator().manual_seed(0)
    gamma, r_const = 0.5, -1.0
    critic, actor = Critic(hidden=(32, 32)), PolicyNet(0.3)
    critic_t = copy.deepcopy(critic)
    opt = torch.optim.Adam(critic.parameters(), lr=3e-3)
    z = torch.randn(128, 4, generator=g)
    zn = torch.randn(128, 4, generator=g)
    d = 0.3 * torch.rand(128, generator=g) - 0.15
    r = torch.full((128,), r_const)
    for _ in range(600):
        y = td_target(r, zn, gamma, critic_t, actor, 0.3)
        loss = critic_loss(critic, z, d, y, 0.3)
        opt.zero_grad()
        loss.backward()
        opt.step()
        polyak(critic_t, critic, 0.1)
    with torch.no_grad():
        q = critic(torch.randn(256, 4, generator=g), torch.zeros(256))
    assert float(q.mean()) == pytest.approx(r_const / (1 - gamma), abs=0.05)  # = -2


def test_actor_loss_with_lambda_zero_is_behaviour_cloning():
    torch.manual_seed(1)
    actor, critic = PolicyNet(0.3), Critic()
    z, d = torch.randn(64, 4), 0.1 * torch.randn(64)
    total, bc, pg = actor_loss(actor, critic, z, d, 0.0, 0.3)
    expected = ((actor(z) - d) ** 2).mean()
    assert float(total.detach()) == pytest.approx(float(expected.detach()), rel=1e-6)
    assert float(bc.detach()) == float(total.detach()) and float(pg) == 0.0
    total_l, bc_l, pg_l = actor_loss(actor, critic, z, d, 0.05, 0.3)
    q = critic(z, actor(z) / 0.3).mean().detach()
    assert float(pg_l.detach()) == pytest.approx(-float(q), rel=1e-5)
    assert float(total_l.detach()) == pytest.approx(
        float(bc_l.detach()) + 0.05 * float(pg_l.detach()), rel=1e-5
    )


def test_polyak_moves_targets_by_tau_towards_the_source():
    torch.manual_seed(2)
    src, tgt = Critic(hidden=(8,)), Critic(hidden=(8,))
    before = [p.detach().clone() for p in tgt.parameters()]
    polyak(tgt, src, 0.1)
    for b, t, s in zip(before, tgt.parameters(), src.parameters(), strict=True):
        torch.testing.assert_close(t, 0.9 * b + 0.1 * s)


def test_warm_up_updates_change_the_actor_by_behaviour_cloning_only():
    demo = _demo()
    agent = ActorCriticAgent(ACConfig(steps_per_update=5, batch=64), torch.Generator().manual_seed(0))
    agent.pretrain(demo, _policy(demo))
    # lambda is 0 for the first two updates and 0.05 after
    for _ in range(3):
        agent._update_on(Transitions.concat([]))
    assert [u["lambda"] for u in agent.curves] == [0.0, 0.0, 0.05]
    assert agent.curves[0]["pg_loss"] == 0.0 and agent.curves[2]["pg_loss"] != 0.0


def test_pretrain_copies_the_shared_initial_policy_without_touching_it():
    demo = _demo()
    shared = _policy(demo)
    agent = ActorCriticAgent(ACConfig(steps_per_update=20, batch=64))
    agent.pretrain(demo, shared)
    s = demo.s[:50]
    np.testing.assert_allclose(agent.policy.predict(s), shared.predict(s), atol=1e-7)
    before = shared.predict(s)
    agent._update_on(demo_transitions(demo, agent.config))
    np.testing.assert_array_equal(shared.predict(s), before)
    assert np.max(np.abs(agent.policy.predict(s) - before)) > 0
    # the numpy fast path follows the trained weights
    assert agent.policy.act(s[0]) == pytest.approx(float(agent.policy.predict(s[:1])[0]), abs=1e-5)


@pytest.fixture(scope="module")
def initial(bmw):
    """A small IL initial policy that drives the DLC at 12 m/s (2-minute demonstration, 20 epochs; measured
    0.0135 m mean |e_y|), and its demonstration."""
    from llpl.data.features import samples_from_log
    from llpl.learn.imitation import ILConfig, train_il
    from llpl.sim.drivers import record_demonstration

    demo = samples_from_log(record_demonstration(2.0, bmw, seed=0))
    cfg = ILConfig(max_epochs=20, patience=20, stride=2)
    pol, _ = train_il(demo, cfg, torch.Generator().manual_seed(0), steer_max=bmw.steer_max)
    return pol, demo


class _Spy:
    """A controller wrapper that keeps every observation and command."""

    def __init__(self, ctrl):
        self.ctrl, self.obs, self.commands = ctrl, [], []

    def reset(self):
        self.ctrl.reset()
        self.obs, self.commands = [], []

    def __call__(self, obs):
        u = self.ctrl(obs)
        self.obs.append(obs)
        self.commands.append(u)
        return u


def _agent(initial, **config) -> ActorCriticAgent:
    pol, demo = initial
    agent = ActorCriticAgent(ACConfig(**config), torch.Generator().manual_seed(0))
    agent.pretrain(demo, pol)
    return agent


def test_without_exploration_the_actor_drives_exactly_as_the_policy_controller(initial, bmw):
    path = double_lane_change(12.0, bmw.width)
    agent = _agent(initial)
    ctrl = agent.controller(bmw, explore=False)
    ours = rollout(path, bmw, ctrl)
    spy = _Spy(PolicyController(initial[0], bmw))
    theirs = rollout(path, bmw, spy)
    assert ours.completed and not ours.metrics["dlc"]["left_lane"]
    np.testing.assert_array_equal(ours.log["control"]["command"], theirs.log["control"]["command"])
    np.testing.assert_array_equal(ctrl.commands, spy.commands)
    assert ours.metrics["dlc"]["lateral_mean_abs"] == theirs.metrics["dlc"]["lateral_mean_abs"]
    # one recorded input per control step of the log (rollout calls the controller once per logged step)
    assert len(ctrl.inputs) == len(ours.log["control"]["t"])


def test_after_an_update_the_same_controller_drives_with_the_updated_weights(initial, bmw):
    path = double_lane_change(12.0, bmw.width)
    agent = _agent(initial, steps_per_update=20, batch=64)
    ctrl = agent.controller(bmw, explore=True, rng=np.random.default_rng(0))
    r = rollout(path, bmw, ctrl, s_end=40.0)
    agent.update(r.log)
    ctrl.explore = False
    after = rollout(path, bmw, ctrl, s_end=60.0).log["control"]["command"]
    updated = rollout(path, bmw, PolicyController(agent.policy.copy(), bmw), s_end=60.0)
    initial_policy = rollout(path, bmw, PolicyController(initial[0], bmw), s_end=60.0)
    np.testing.assert_array_equal(after, updated.log["control"]["command"])
    assert np.max(np.abs(after - initial_policy.log["control"]["command"])) > 0


def test_transitions_are_the_inputs_the_actor_saw_and_reward_its_commands(initial, bmw):
    path = double_lane_change(12.0, bmw.width)
    agent = _agent(initial)
    spy = _Spy(agent.controller(bmw, explore=True, rng=np.random.default_rng(0)))
    res = rollout(path, bmw, spy, s_end=40.0)
    ctrl, c = spy.ctrl, res.log["control"]
    tr = log_transitions(res.log, ctrl.inputs, agent.policy.normaliser, agent.config)
    n = len(tr)
    seen = np.asarray(ctrl.inputs)
    assert n == len(c["t"]) - 10
    # standardised by the fixed normaliser, s is what the network saw, and s' 10 steps (0.1 s) later
    np.testing.assert_allclose(agent.policy.normaliser(tr.s), seen[:n], atol=1e-12)
    np.testing.assert_allclose(agent.policy.normaliser(tr.s_next), seen[10 : 10 + n], atol=1e-12)
    # the action: the mean of the ten commands that moved the vehicle from s to s' (each command alone had
    # carried a tenth of what steering does to s', under nine independent noise draws)
    held = np.array([c["command"][k : k + 10].mean() for k in range(n)])
    np.testing.assert_allclose(tr.delta, held, atol=1e-12)
    np.testing.assert_allclose(tr.r, reward(c["e_lat"][:n], c["e_psi"][:n], held), atol=1e-12)
    # the command is the PolicyController's (replayed on the same observations) plus exploration noise
    pc = PolicyController(agent.policy, bmw)
    noise = c["command"] - np.array([pc(o) for o in spy.obs])
    # 10 % of the demonstration's largest steering angle (the paper's "maximum steering value")
    sigma = 0.1 * np.max(np.abs(initial[1].delta))
    assert agent.demo_steer_max < agent.steer_max
    assert np.std(noise) == pytest.approx(sigma, rel=0.15)
    assert abs(np.mean(noise)) < 0.3 * sigma


def test_an_update_on_a_log_the_last_controller_did_not_drive_is_refused(initial, bmw):
    path = double_lane_change(12.0, bmw.width)
    agent = _agent(initial, steps_per_update=5, batch=64)
    with pytest.raises(RuntimeError, match="driven by agent.controller"):
        agent.update(rollout(path, bmw, PolicyController(initial[0], bmw), s_end=10.0).log)
    first = rollout(path, bmw, agent.controller(bmw, explore=True), s_end=20.0)
    rollout(path, bmw, agent.controller(bmw, explore=True), s_end=30.0)
    with pytest.raises(ValueError, match="not the drive of this log"):
        agent.update(first.log)
    with pytest.raises(ValueError, match="not this log"):
        log_transitions(first.log, np.zeros((5, 4)), agent.policy.normaliser, agent.config)
