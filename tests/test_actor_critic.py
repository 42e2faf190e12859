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


def test_log_transitions_rebuild_what_the_controller_saw_and_reward_its_commands(bmw):
    demo = _demo()
    agent = ActorCriticAgent(ACConfig())
    agent.pretrain(demo, _policy(demo, steer_max=0.2))
    path = double_lane_change(12.0, bmw.width)
    ctrl = agent.controller(bmw, explore=True, rng=np.random.default_rng(0))
    res = rollout(path, bmw, ctrl, s_end=40.0)
    tr = log_transitions(res.log, path, bmw, agent.policy.window, agent.config)
    live = np.asarray(ctrl.trace)[: len(tr)]
    np.testing.assert_allclose(tr.s, live, atol=1e-9)
    c = res.log["control"]
    np.testing.assert_allclose(tr.delta, c["command"][: len(tr)])
    np.testing.assert_allclose(tr.r, reward(c["e_lat"], c["e_psi"], c["command"])[: len(tr)])
    np.testing.assert_allclose(tr.s_next, np.asarray(ctrl.trace)[10 : 10 + len(tr)], atol=1e-9)
    # exploration noise: about 10 % of the actor's steer_max
    noise = c["command"] - np.array([agent.policy.act_z(_clip(agent.policy, s)) for s in ctrl.trace])
    assert np.std(noise) == pytest.approx(0.1 * 0.2, rel=0.15)


def _clip(policy, s):
    n = policy.normaliser
    return np.minimum(np.maximum(n(s), n.z_lo), n.z_hi)
